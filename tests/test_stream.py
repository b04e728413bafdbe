"""Streaming lanes (issue 18): subjects through a fixed set of lanes give the chunked results."""

import json

import numpy as np
import pytest

from hipexo_jax.experiment import trials
from hipexo_jax.experiment import stream
from hipexo_jax.study import runner
from hipexo_jax.study.spec import StudySpec

from short import CHUNK, SHORT, SHORT_TOML  # noqa: E402  (the suite's shared short protocol)

pytestmark = pytest.mark.p1


# the whole range (30 s on the suite's p1 worker); test_study's streamed study stays in the default run
@pytest.mark.slow
def test_streamed_subjects_equal_their_runs_alone_at_the_corners():
  """The corners of the accepted bodies and speeds and the nominal subject, 5 jobs queued through
  the suite's 4 lanes (the fifth takes the first lane that frees, mid-run): every result
  bit-identical to the same subjects' chunked runs, and the stream compiles no new loop."""
  from hipexo_jax.people.subjects import RANGES, Subject
  m, h, v = RANGES["body_mass_kg"], RANGES["height_m"], RANGES["speed_mps"]
  subs = [
    Subject(body_mass_kg=m[0], height_m=h[0], speed_mps=v[1]),
    Subject(body_mass_kg=m[1], height_m=h[1], speed_mps=v[0]),
    Subject(),
    Subject(body_mass_kg=m[1], height_m=h[0], speed_mps=v[1], adaptation="error_effort"),
    Subject(body_mass_kg=m[0], height_m=h[1], speed_mps=v[0]),
  ]
  first = trials.run(subs[:CHUNK], SHORT, seed=5)
  last = trials.run(subs[CHUNK:] * CHUNK, SHORT, seed=5, subject_ids=[CHUNK] * CHUNK)
  ref = {k: np.concatenate([first[k], last[k][:1]]) for k in first}
  got = {}
  def on_done(idx, r):
    for j, i in enumerate(idx):
      got[int(i)] = {k: x[j] for k, x in r.items()}
  compiled = trials.advance_batch.cache_size()
  st = stream.stream([(s, i, None) for i, s in enumerate(subs)], SHORT, lanes=CHUNK, seed=5, on_done=on_done, refill=1,
                     compact=0.5)  # 4 lanes: narrower than the compaction's least width, so never compacted
  assert st.widths == (CHUNK,)
  assert trials.advance_batch.cache_size() == compiled  # the chunked runs' loop: a refill is no recompile
  assert sorted(got) == list(range(5)) and st.lanes == CHUNK and st.segments > 1
  for k in ref:
    for i in range(5):
      np.testing.assert_array_equal(got[i][k], ref[k][i], err_msg=f"{k}[{i}]")
  assert 0 < st.occupancy <= 1


def test_zero_lanes_is_refused(tmp_path):
  with pytest.raises(ValueError, match="lanes"):
    runner.run_study(
      StudySpec(subjects=CHUNK, seed=4, chunk_size=CHUNK, protocol=SHORT), tmp_path, progress=False, lanes=0
    )


@pytest.mark.slow
def test_bench_population_reports_both_ways(tmp_path, capsys):
  from hipexo_jax.cli import main as cli
  cfg = tmp_path / "short.toml"
  cfg.write_text(SHORT_TOML)
  assert cli.main(["bench", "--population", "5", "--lanes", str(CHUNK), "--config", str(cfg), "--json",
                   "--modes", "chunked", "streamed"]) == 0
  out = json.loads(capsys.readouterr().out)
  assert out["same_results"] is True and out["population"] == 5 and out["lanes"] == CHUNK
  for m in ("chunked", "streamed"):
    x = out[m]
    assert (
      x["wall_s"] > 0 and 0 < x["work_efficiency"] <= 1 and x["subjects_per_min"] == pytest.approx(300 / x["wall_s"])
    )
    assert x["lane_steps_needed"] <= x["lane_steps_computed"]
  # chunked: 2 loops of 4 lanes, every lane to its loop's end; the second loop holds 1 subject
  assert out["chunked"]["work_efficiency"] < out["streamed"]["work_efficiency"]
  assert cli.main(["bench", "--population", "0"]) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and "subjects" in err[0]


@pytest.mark.slow
def test_sweep_streams_settings_by_subjects(tmp_path):
  """Two settings that differ in traced fields, streamed together through 3 lanes (settings ×
  subjects as jobs): each setting's dataset is its chunked lane group's."""
  base = StudySpec(subjects=CHUNK, seed=6, chunk_size=CHUNK, protocol=SHORT)
  settings = [("a", base), ("b", base.__class__(**{**base.__dict__, "protocol": SHORT.replace(alpha=14.0)}))]
  _, chunked = runner.run_sweep(settings, tmp_path / "chunked", progress=False)
  _, streamed = runner.run_sweep(settings, tmp_path / "streamed", progress=False, lanes=3)
  for name in ("a", "b"):
    for k in chunked[name].data_vars:
      assert chunked[name][k].equals(streamed[name][k]), (name, k)
  assert not chunked["a"]["eta"].equals(chunked["b"]["eta"])  # the settings differ


@pytest.mark.slow
@pytest.mark.parametrize("method", ["lspi", "bayesopt", "cmaes"])
def test_a_compacted_loop_gives_every_subject_its_own_results(method):
  """Eight subjects in one 8-lane loop (four fast walkers, 30 kg, 1.2 m, 2.0 m/s, and four slow
  ones, 200 kg, 2.2 m, 0.4 m/s, so that half stop first), compacting once at most half walk: the
  loop narrows to 4 lanes, and every subject's results are bit-identical to the ones a 4-lane
  chunked loop gives it; for the paper's LSPI, BO (the main job's) and CMA-ES."""
  from hipexo_jax.people.subjects import Subject
  from hipexo_jax.personalize import registry
  cfg = SHORT if method == "lspi" else SHORT.replace(personalizer=registry.config(method))
  fast = [Subject(body_mass_kg=30.0 + i, height_m=1.2, speed_mps=2.0, adaptation=a)
          for i, a in enumerate(("none", "error_based", "error_effort", "none"))]
  slow = [Subject(body_mass_kg=200.0 - i, height_m=2.2, speed_mps=0.4, adaptation=a)
          for i, a in enumerate(("error_effort", "none", "error_based", "none"))]
  subs = [x for pair in zip(fast, slow) for x in pair]  # interleaved: the walking lanes are gathered
  ref = [trials.run(subs[i:i + CHUNK], cfg, seed=7, subject_ids=list(range(i, i + CHUNK))) for i in (0, CHUNK)]
  got = {}
  def on_done(idx, r):
    for j, i in enumerate(idx):
      got[int(i)] = {k: x[j] for k, x in r.items()}
  st = stream.stream([(s, i, None) for i, s in enumerate(subs)], cfg, lanes=2 * CHUNK, seed=7, on_done=on_done,
                     compact=0.5)
  assert st.widths == (2 * CHUNK, CHUNK), st.widths
  for i in range(2 * CHUNK):
    for k, v in ref[i // CHUNK].items():
      np.testing.assert_array_equal(got[i][k], v[i % CHUNK], err_msg=f"{k}[{i}]")


def test_compaction_narrows_by_halvings_to_the_least_width_that_holds_the_walkers():
  """`compacted_width` over every width up to 130 lanes and every count of walkers, on 1, 2 and 4
  devices: never fewer lanes than walk, a multiple of the device count when it narrows, a halving
  (or more) of the loop, loops narrower than COMPACT_MIN_WIDTH left as they are; and a few by hand."""
  from hipexo_jax.core import sharding
  for n_dev in (1, 2, 4):
    for width in range(1, 131):
      width = sharding.padded_size(width, n_dev)
      for walking in range(1, width + 1):
        w = stream.compacted_width(walking, width, n_dev)
        assert walking <= w <= width
        if w < width:
          assert width >= stream.COMPACT_MIN_WIDTH and w <= -(-width // 2) + n_dev and w % n_dev == 0
  assert stream.compacted_width(3, 24) == 6 and stream.compacted_width(7, 24) == 12
  assert stream.compacted_width(1, 64) == 4 and stream.compacted_width(4, 4) == 4
  assert stream.compacted_width(13, 24) == 24  # more than half walk: no narrower halving holds them


def test_relative_cost_follows_the_measured_table(monkeypatch):
  """A loop-second's cost against width (`STEP_US`): SciPy's log-log linear interpolation of the
  table between its widths, the first row's below it, proportional to the lanes past its end, on
  each backend's row; and the GPU row is the committed measurement's (results/gpu_cost_h100/, µs a
  step = 10⁶ · lanes / the full stack's subject-steps/s), not typed by hand."""
  import json
  import pathlib
  import jax
  from scipy.interpolate import interp1d
  for backend, table in stream.STEP_US.items():
    monkeypatch.setattr(jax, "default_backend", lambda b=backend: b)
    stream.relative_cost.cache_clear()
    try:
      w, u = np.array(table, float).T
      ref = interp1d(np.log(w), np.log(u))
      for x in np.unique(np.geomspace(w[0], w[-1], 40).round()):
        assert stream.relative_cost(int(x)) == pytest.approx(float(np.exp(ref(np.log(x)))), rel=1e-9), (backend, x)
      assert stream.relative_cost(max(int(w[0]) // 2, 1)) == pytest.approx(u[0])
      assert stream.relative_cost(int(4 * w[-1])) == pytest.approx(4 * u[-1])
    finally:
      stream.relative_cost.cache_clear()
  root = pathlib.Path(__file__).resolve().parents[1] / "results" / "gpu_cost_h100"
  for lanes, us in stream.STEP_US["gpu"]:
    b = json.loads((root / f"bench_{lanes}.json").read_text())
    assert b["subjects"] == lanes and us == pytest.approx(1e6 * lanes / b["full_steps_per_s"], abs=0.05)


@pytest.mark.parametrize("text,want", [("", "backend"), ("0.25", 0.25), ("off", None), ("OFF", None)])
def test_the_compaction_threshold_is_a_setting(monkeypatch, text, want):
  import jax
  monkeypatch.setenv("HIPEXO_COMPACT_AT", text)
  expect = stream.COMPACT_AT.get(jax.default_backend()) if want == "backend" else want
  assert stream.compact_default() == expect


@pytest.mark.parametrize("text", ["1.5", "0", "half"])
def test_a_bad_compaction_threshold_is_one_line(monkeypatch, capsys, text):
  from hipexo_jax.cli import main as cli
  monkeypatch.setenv("HIPEXO_COMPACT_AT", text)
  assert cli.main(["run", "--subjects", "2", "--out", "/nonexistent/never-written"]) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and "HIPEXO_COMPACT_AT" in err[0], err


@pytest.mark.slow  # 9 s on the p1 worker; test_study's interrupted streamed study stays in the default run
def test_an_interrupted_stream_takes_its_walking_lanes_up_where_they_stood(tmp_path):
  """A stream interrupted after its second segment (the suite's 4 lanes, every subject still
  walking) saves the lanes' state; the next call with the same checkpoint and the jobs in another
  order resumes them: every result bit-identical to the subjects' chunked run, and the file is
  removed once all have finished."""
  from hipexo_jax.core import interrupt
  from hipexo_jax.experiment import inflight
  from hipexo_jax.people.subjects import RANGES, Subject
  m, h, v = RANGES["body_mass_kg"], RANGES["height_m"], RANGES["speed_mps"]
  subs = [Subject(body_mass_kg=m[0], height_m=h[0], speed_mps=v[1]), Subject(),
          Subject(body_mass_kg=m[1], height_m=h[1], speed_mps=v[0], adaptation="error_effort"),
          Subject(body_mass_kg=m[1], height_m=h[0], speed_mps=v[1], adaptation="error_based")]
  ref = trials.run(subs, SHORT, seed=3)
  jobs = [(s, i, None) for i, s in enumerate(subs)]
  keys = [f"subject-{i}" for i in range(CHUNK)]
  path = tmp_path / "inflight.npz"
  got, calls = {}, []
  def on_done(idx, r):
    for j, i in enumerate(idx):
      got[int(i)] = {k: x[j] for k, x in r.items()}
  def stop_once(p):
    calls.append(p)
    if len(calls) == 1:
      interrupt.STATE.pending = True  # as a Ctrl-C held until the next segment's check
  with pytest.raises(KeyboardInterrupt):
    stream.stream(jobs, SHORT, lanes=CHUNK, seed=3, on_done=on_done, progress=stop_once, checkpoint=path, job_keys=keys)
  assert path.exists() and not got, "every subject was still walking: nothing handed over, the lanes saved"
  saved = inflight.load(path, keys)
  assert sorted(saved["lane_keys"]) == keys and (saved["blocks"] > 0).all() and (saved["blocks"] < saved["total"]).all()
  back = [3, 0, 2, 1]  # the caller's order differs: the keys, not the positions, name the lanes' jobs
  got_back = {}
  def on_done_back(idx, r):
    for j, i in enumerate(idx):
      got_back[back[int(i)]] = {k: x[j] for k, x in r.items()}
  st = stream.stream([jobs[i] for i in back], SHORT, lanes=CHUNK, seed=3, on_done=on_done_back, checkpoint=path,
                     job_keys=[keys[i] for i in back])
  assert not path.exists() and sorted(got_back) == list(range(CHUNK)) and st.widths == (CHUNK,)
  for k in ref:
    for i in range(CHUNK):
      np.testing.assert_array_equal(got_back[i][k], ref[k][i], err_msg=f"{k}[{i}]")


def test_a_damaged_or_foreign_inflight_state_is_named_and_not_trusted(tmp_path, capsys):
  """`inflight.load` refuses a truncated file, one whose bytes changed (checksum) and one none of
  whose lanes' jobs the run has, each with a line on stderr; an intact one loads, a lane whose job
  finished since dropped."""
  import jax
  import jax.numpy as jnp
  from hipexo_jax.experiment import inflight
  loop = {"q": jnp.arange(6.0).reshape(3, 2), "key": jax.random.split(jax.random.key(0), 3)}
  path = tmp_path / "inflight.npz"
  inflight.save(path, "static", loop, ["a", "", "b"], [4, 9, 2], 12)
  ok = inflight.load(path, ["a", "b", "c"])
  assert ok["lane_keys"] == ["a", "", "b"] and ok["total"] == 12 and ok["blocks"].tolist() == [4, 9, 2]
  back = inflight.restore(ok, "static", loop)
  np.testing.assert_array_equal(back["q"], loop["q"])
  assert inflight.restore(ok, "another static", loop) is None
  part = inflight.load(path, ["a", "c"])  # b finished since: its lane dropped, a's taken up
  assert part["lane_keys"] == ["a", "", ""] and "1 of its lanes" in capsys.readouterr().err
  assert inflight.load(path, ["x"]) is None and "none of its lanes" in capsys.readouterr().err
  raw = bytearray(path.read_bytes())
  path.write_bytes(raw[:len(raw) // 2])
  assert inflight.load(path, ["a", "b"]) is None and "unreadable" in capsys.readouterr().err
  inflight.save(path, "static", {"q": loop["q"] + 1}, ["a", "", "b"], [4, 9, 2], 12)
  with np.load(path) as f:
    z = dict(f)
  z["leaf_0000"] = z["leaf_0000"] * 2
  np.savez(path, **z)
  assert inflight.load(path, ["a", "b"]) is None and "checksum" in capsys.readouterr().err


@pytest.mark.slow  # a 2-lane loop's compile of its own
def test_a_saved_narrow_loop_is_taken_up_in_a_wider_one(tmp_path):
  """Two subjects' lanes saved mid-walk from a 2-lane stream are taken up by a 4-lane one whose
  other lanes take the queued subjects: all four results bit-identical to their chunked run."""
  from hipexo_jax.core import interrupt
  from hipexo_jax.people.subjects import RANGES, Subject
  m, h, v = RANGES["body_mass_kg"], RANGES["height_m"], RANGES["speed_mps"]
  subs = [
    Subject(body_mass_kg=m[1], height_m=h[1], speed_mps=v[0]),
    Subject(adaptation="error_effort"),
    Subject(body_mass_kg=m[0], height_m=h[0], speed_mps=v[1]),
    Subject(body_mass_kg=m[1], height_m=h[0], speed_mps=v[1]),
  ]
  ref = trials.run(subs, SHORT, seed=4)
  jobs, keys = [(s, i, None) for i, s in enumerate(subs)], [f"s{i}" for i in range(CHUNK)]
  path = tmp_path / "inflight.npz"
  def stop(p):
    interrupt.STATE.pending = True
  with pytest.raises(KeyboardInterrupt):
    stream.stream(jobs[:2], SHORT, lanes=2, seed=4, on_done=lambda *a: None, progress=stop, checkpoint=path,
                  job_keys=keys[:2])
  got = {}
  def on_done(idx, r):
    for j, i in enumerate(idx):
      got[int(i)] = {k: x[j] for k, x in r.items()}
  st = stream.stream(jobs, SHORT, lanes=CHUNK, seed=4, on_done=on_done, checkpoint=path, job_keys=keys)
  assert st.widths == (CHUNK,) and sorted(got) == list(range(CHUNK)) and not path.exists()
  for k in ref:
    for i in range(CHUNK):
      np.testing.assert_array_equal(got[i][k], ref[k][i], err_msg=f"{k}[{i}]")


def test_the_walker_never_compacts_by_default():
  """The walker's loop is not width-invariant, and compaction happens at a wall-time-sized
  segment's end, so its default is never (a compacting walker run did not repeat itself); the
  tracked human keeps its backend's, and an explicit threshold stands for either."""
  import jax
  from hipexo_jax.experiment.protocol import ProtocolConfig
  assert stream._checked_compact("default", ProtocolConfig(human="walker")) is None
  assert stream._checked_compact("default", ProtocolConfig()) == stream.COMPACT_AT.get(jax.default_backend())
  assert stream._checked_compact(0.25, ProtocolConfig(human="walker")) == 0.25
