"""Population study runner: chunk-size invariance, resume after SIGKILL, dataset schema."""

import contextlib
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from hipexo_jax import protocol, study

from short import CHUNK, SHORT, SHORT_TOML  # noqa: E402  (the suite's shared short protocol)


def spec(chunk):
  return study.StudySpec(preset="adults", subjects=5, seed=4, chunk_size=chunk, protocol=SHORT)


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
  out = tmp_path_factory.mktemp("ref")
  study.run_study(spec(CHUNK), out, progress=False)
  return out


@pytest.fixture(scope="module")
def reference(finished):
  import xarray as xr
  return xr.load_dataset(finished / "study.nc")


def _truncate(path):
  path.write_bytes(path.read_bytes()[:-100])


def _flip_byte(path):
  b = bytearray(path.read_bytes())
  b[len(b) // 2] ^= 0x01  # inside an array's data
  path.write_bytes(bytes(b))


def _foreign(path):  # chunk 0 of another study (another seed) put in its place
  import shutil
  import tempfile
  other = pathlib.Path(tempfile.mkdtemp())
  sp = spec(CHUNK)
  study.run_study(sp.__class__(**{**sp.__dict__, "seed": 5}), other, progress=False)
  shutil.copy(other / "chunks" / path.name, path)


@pytest.mark.parametrize("damage,why", [(_truncate, "damaged"), (_flip_byte, "damaged"), (_foreign, "another study")])
def test_damaged_chunk_is_moved_aside_and_recomputed(finished, reference, tmp_path, capsys, damage, why):
  """A truncated, bit-flipped or foreign chunk is named in one line, kept in chunks/damaged/, and
  recomputed: the resumed dataset equals the uninterrupted one."""
  import shutil
  import xarray as xr
  out = tmp_path / "s"
  shutil.copytree(finished, out)
  (out / "study.nc").unlink()
  chunk = out / "chunks" / "chunk_00000.npz"
  damage(chunk)
  capsys.readouterr()
  ds = xr.load_dataset(study.run_study(spec(CHUNK), out, progress=False))
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and "chunk_00000.npz" in err[0] and why in err[0] and "moved to" in err[0], err
  assert len(list((out / "chunks" / "damaged").iterdir())) == 1
  for v in reference.data_vars:
    np.testing.assert_array_equal(ds[v].values, reference[v].values, err_msg=v)


def test_missing_manifest_is_rebuilt_only_for_the_same_study(finished, tmp_path):
  """Without manifest.json a rerun with another seed is refused (its chunks are never relabelled);
  with the same study the manifest is rebuilt from the chunks' fingerprints and nothing reruns."""
  import shutil
  out = tmp_path / "s"
  shutil.copytree(finished, out)
  (out / "manifest.json").unlink()
  sp = spec(CHUNK)
  with pytest.raises(ValueError, match="manifest.json is missing") as e:
    study.run_study(sp.__class__(**{**sp.__dict__, "seed": 9}), out, progress=False)
  assert "\n" not in str(e.value)
  assert not (out / "manifest.json").exists()
  before = {c.name: c.stat().st_mtime_ns for c in (out / "chunks").glob("*.npz")}
  study.run_study(sp, out, progress=False)
  assert (out / "manifest.json").exists()
  assert {c.name: c.stat().st_mtime_ns for c in (out / "chunks").glob("*.npz")} == before


def test_schema_and_attributes(reference):
  ds = reference
  assert ds.sizes["subject"] == 5 and ds.sizes["update"] == SHORT.capacity
  for v in ("eta", "x", "t_peak", "t_offset", "time_s"):
    assert ds[v].dims == ("subject", "update")
  for v in ("converged", "action_updates", "assisted_time_s", "body_mass_kg", "zero_torque_eta",
            "assisted_human_effort_nm", "policy_updates", "unstable_policy_updates", "policy_fallbacks"):
    assert ds[v].dims == ("subject",)
  for a in ("config", "seed", "version", "git_commit", "assembled_at_commit", "preset"):
    assert a in ds.attrs
  from hipexo_jax import runtime
  assert ds.attrs["git_commit"] == runtime.git_commit()  # every chunk computed by this process's code
  assert list(ds.subject.values) == [0, 1, 2, 3, 4]


def test_chunk_size_invariance(reference, tmp_path):
  """Chunks of 2 give the chunks-of-4 dataset; the 3 chunks (other bodies each) share one trace."""
  import xarray as xr
  from hipexo_jax import trials
  before = trials.advance_batch.cache_size()
  other = xr.load_dataset(study.run_study(spec(2), tmp_path, progress=False))
  assert trials.advance_batch.cache_size() - before <= 1
  for v in reference.data_vars:
    np.testing.assert_array_equal(other[v].values, reference[v].values, err_msg=v)


@pytest.mark.parametrize("lanes", [None, 1])
def test_resume_after_sigkill(reference, tmp_path, lanes):
  """Killed after its first chunk file, chunked or streamed; the rerun (either way) gives the
  uninterrupted dataset."""
  import xarray as xr
  code = ("import sys; from hipexo_jax import study; sys.path.insert(0, %r); import test_study as t; "
          "study.run_study(t.spec(t.CHUNK), %r, progress=False, lanes=%r)") % (str(pathlib.Path(__file__).parent),
                                                                              str(tmp_path), lanes)
  proc = subprocess.Popen([sys.executable, "-c", code], start_new_session=True)
  chunks = tmp_path / "chunks"
  deadline = time.time() + 600
  def finished():
    return sorted(chunks.glob("chunk_*.npz")) if chunks.exists() else []
  while time.time() < deadline and not finished():
    time.sleep(0.05)
  os.killpg(proc.pid, signal.SIGKILL)
  proc.wait()
  done = finished()
  # 2 chunks: one finished (streamed through one lane, the 5th subject walks after chunk 0 is written)
  assert len(done) == 1 and not (tmp_path / "study.nc").exists()
  resumed = xr.load_dataset(study.run_study(spec(CHUNK), tmp_path, progress=False, lanes=None if lanes else 2))
  for v in reference.data_vars:
    np.testing.assert_array_equal(resumed[v].values, reference[v].values, err_msg=v)


def test_streamed_rerun_keeps_the_finished_subjects_of_an_unfinished_chunk(reference, tmp_path, monkeypatch, capsys):
  """A streamed run stopped after 2 of chunk 0's 4 subjects leaves their rows in chunks/pending/
  and no chunk file; with one row then damaged, the rerun streams only the 3 other subjects (and
  the damaged one's again, named on stderr, kept in chunks/damaged/), writes the uninterrupted
  dataset bit for bit, and drops the rows once chunk 0 is written."""
  import xarray as xr
  from hipexo_jax import trials
  real, runs = trials.stream, []

  def stop_after(n):
    def stream(jobs, cfg, lanes, seed=0, on_done=None, progress=None, refill=None):
      runs.append(len(jobs))
      seen = []

      def done(idx, r):
        on_done(idx, r)
        seen.extend(idx)
        if len(seen) >= n:
          raise KeyboardInterrupt
      return real(jobs, cfg, lanes, seed=seed, on_done=done, progress=progress, refill=refill)
    return stream
  monkeypatch.setattr(trials, "stream", stop_after(2))
  with pytest.raises(KeyboardInterrupt):
    study.run_study(spec(CHUNK), tmp_path, progress=False, lanes=1)
  pending = tmp_path / "chunks" / "pending" / "chunk_00000"
  rows = sorted(p.name for p in pending.glob("row_*.npz"))
  assert rows == ["row_00000.npz", "row_00001.npz"] and not list((tmp_path / "chunks").glob("chunk_*.npz"))
  _truncate(pending / "row_00001.npz")
  monkeypatch.setattr(trials, "stream", stop_after(10 ** 6))
  resumed = xr.load_dataset(study.run_study(spec(CHUNK), tmp_path, progress=False, lanes=2))
  assert runs == [5, 5 - 1]  # the first run's 5 subjects; then all but the intact row's
  err = capsys.readouterr().err
  assert "row_00001.npz: damaged" in err and len(list((tmp_path / "chunks" / "damaged").iterdir())) == 1
  assert not pending.exists()
  for v in reference.data_vars:
    np.testing.assert_array_equal(resumed[v].values, reference[v].values, err_msg=v)


def _copy_chunks(finished, dst, chunks):
  import shutil
  (dst / "chunks").mkdir(parents=True)
  shutil.copy(finished / "manifest.json", dst / "manifest.json")
  for i in chunks:
    shutil.copy(finished / "chunks" / f"chunk_{i:05d}.npz", dst / "chunks" / f"chunk_{i:05d}.npz")


def test_partial_dataset_is_the_finished_prefix_read_only(finished, reference, tmp_path):
  """An unfinished study (chunk 1 of 2 missing, then chunk 0 damaged) reads as its leading
  finished chunks: the first 4 subjects of the finished dataset, bit for bit, labelled partial;
  nothing in the folder is written, moved or recomputed."""
  sp = spec(CHUNK)
  _copy_chunks(finished, tmp_path, [0])
  assert study.finished_chunks(sp, tmp_path) == 1
  ds = study.partial_dataset(sp, tmp_path, 1)
  assert ds.attrs["partial"] == "the first 1 of 2 chunks: 4 of 5 subjects" and ds.attrs["subjects"] == 4
  first = reference.isel(subject=slice(0, CHUNK))
  assert set(ds.data_vars) == set(reference.data_vars)
  for v in reference.data_vars:
    np.testing.assert_array_equal(ds[v].values, first[v].values, err_msg=v)
  with pytest.raises(ValueError, match="chunk_00001.npz"):  # a chunk not finished is not read as one
    study.partial_dataset(sp, tmp_path, 2)
  with pytest.raises(ValueError, match="chunks=3"):
    study.partial_dataset(sp, tmp_path, 3)
  _flip_byte(tmp_path / "chunks" / "chunk_00000.npz")
  before = sorted(p.name for p in tmp_path.rglob("*"))
  assert study.finished_chunks(sp, tmp_path) == 0
  assert sorted(p.name for p in tmp_path.rglob("*")) == before  # the damaged file stays where the run will find it
  assert not (tmp_path / "study.nc").exists()
  other = sp.__class__(**{**sp.__dict__, "seed": 5})
  with pytest.raises(ValueError, match="different study"):
    study.finished_chunks(other, tmp_path)


def test_partial_sweep_pairs_the_settings_on_their_common_prefix(finished, reference, tmp_path, capsys):
  """A partial sweep: a setting with both chunks and one with only the first are read on the first
  (the same 4 subjects), a setting with none is left out and named; no sweep.nc is written. With
  no finished chunk anywhere it is a clear error."""
  sp = spec(CHUNK)
  _copy_chunks(finished, tmp_path / "a", [0, 1])
  _copy_chunks(finished, tmp_path / "b", [0])
  settings = [("a", sp), ("b", sp), ("c", sp)]
  sweep, studies = study.run_sweep(settings, tmp_path, progress=False, partial=True)
  assert list(studies) == ["a", "b"] and list(sweep["setting"].values) == ["a", "b"]
  assert "no finished chunk yet for c" in capsys.readouterr().err
  for ds in studies.values():
    np.testing.assert_array_equal(ds["converged"].values, reference["converged"].values[:CHUNK])
  assert sweep.attrs["partial"].startswith("the first 1 of 2 chunks")
  assert not (tmp_path / "sweep.nc").exists() and not (tmp_path / "c").exists()
  with pytest.raises(ValueError, match="no setting has a finished chunk"):
    study.run_sweep([("c", sp)], tmp_path, progress=False, partial=True)


def test_other_study_in_same_folder_refused(reference, tmp_path):
  study.run_study(spec(CHUNK).__class__(**{**spec(CHUNK).__dict__, "subjects": 1}), tmp_path, progress=False)
  with pytest.raises(ValueError, match="different study"):
    study.run_study(spec(CHUNK), tmp_path, progress=False)


def test_cli_run_writes_dataset_summary_and_plots(tmp_path):
  from hipexo_jax import cli
  cfg = tmp_path / "study.toml"
  cfg.write_text(f"[study]\npreset = 'adults'\nsubjects = 3\nchunk_size = {CHUNK}\nseed = 4\n" + SHORT_TOML)
  out = tmp_path / "out"
  assert cli.main(["run", "--config", str(cfg), "--out", str(out), "--json"]) == 0
  import json
  s = json.loads((out / "summary.json").read_text())
  for k in ("subjects", "success_rate", "median_action_updates", "median_assisted_time_s", "by_adaptation_model"):
    assert k in s
  by = s["by_adaptation_model"]
  assert s["subjects"] == 3 and set(by) <= {"none", "error_based", "error_effort"}
  assert sum(v["subjects"] for v in by.values()) == 3
  assert (out / "study.nc").exists() and (out / "convergence.png").exists() and (out / "population.png").exists()


@pytest.mark.parametrize("toml,field", [
    ("[study]\nsubjects = 0\n", "study.subjects"),
    ("[study]\npreset = 'kids'\n", "study.preset"),
    ("[study]\nchunk = 3\n", "study.chunk"),
    ("[protocol]\ngamma = 0.5\n", "protocol.gamma"),  # LSPI's: belongs in [protocol.personalizer]
    ("[protocol.personalizer]\ngamma = 2.0\n", "protocol.personalizer.gamma"),
    ("[protocol.personalizer]\nmethod = 'sgd'\n", "protocol.personalizer.method"),
    ("[protocol.personalizer]\nmethod = 'cmaes'\nsigma0 = 0.0\n", "protocol.personalizer.sigma0"),
    ("[study]\nadaptation = 'lazy'\n", "study.adaptation"),
    ("[study]\nevent_speed_factor = 3.0\n", "study.event_speed_factor"),
])
def test_cli_run_bad_config(toml, field, tmp_path, capsys):
  from hipexo_jax import cli
  cfg = tmp_path / "c.toml"
  cfg.write_text(toml)
  assert cli.main(["run", "--config", str(cfg), "--out", str(tmp_path / "o")]) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and field in err[0], err


def test_settings_as_lanes_equal_separate_studies(tmp_path, monkeypatch):
  """A sweep over traced fields runs its settings as lanes of one loop (2 settings × 2 subjects:
  the suite's 4-lane shape); each setting's dataset equals its own study's (chunks of 2). The
  varied setting changes every kind of traced field: a float (γ), the window length, the update
  period, the two rules (samples, out of bounds) and the variants (shrinking exploration,
  forgetting, a population prior: per-subject initial timings)."""
  import dataclasses
  import xarray as xr
  from hipexo_jax import prior
  pr = prior.Prior(feature_mean=(75.0, 1.75, 1.1), feature_scale=(15.0, 0.1, 0.1),
                   timing_coef=((26.0, 1.5, -1.0, 2.0), (44.0, 1.0, 0.5, -1.5)), gain=(-8.0, -4.0), alpha=7.0)
  base = study.StudySpec(preset="adults", subjects=2, seed=4, chunk_size=2, protocol=SHORT)
  varied = SHORT.replace(gamma=0.8, window_cycles=3, update_period=2, samples="window", out_of_bounds="clip",
                        explore_floor=0.2, forget=0.9, prior=pr)
  settings = [("default", base), ("varied", dataclasses.replace(base, protocol=varied))]
  assert [len(g) for g in study.lane_groups(settings)] == [2]
  _, lanes = study.run_sweep(settings, tmp_path / "sweep", progress=False)
  for name, spec in settings:
    alone = xr.load_dataset(study.run_study(spec, tmp_path / name, progress=False))
    for v in alone.data_vars:
      a, b = lanes[name][v].values, alone[v].values
      np.testing.assert_array_equal(a, b, err_msg=f"{name}/{v}")
  # The varied window length reaches the loop: fewer windows fit the same 12 s (2 vs 4 for the
  # subject that does not stop; the other stops after 3 windows either way).
  assert lanes["varied"]["action_updates"].values.sum() < lanes["default"]["action_updates"].values.sum()
  # Streamed, a group reruns only the settings' chunks that are missing: here varied's, 2 subjects.
  from hipexo_jax import trials
  real, runs = trials.stream, []
  monkeypatch.setattr(trials, "stream", lambda jobs, *a, **k: runs.append(len(jobs)) or real(jobs, *a, **k))
  chunk = tmp_path / "sweep" / "varied" / "chunks" / "chunk_00000.npz"
  before = dict(np.load(chunk))
  chunk.unlink()
  study.compute([(tmp_path / "sweep" / n, sp) for n, sp in settings], progress=False, lanes=4)
  assert runs == [2]
  after = dict(np.load(chunk))
  assert set(after) == set(before)
  for k in before:
    if k not in ("_git_commit", "_sha256"):
      np.testing.assert_array_equal(after[k], before[k], err_msg=k)


def _methods_settings(oracle: bool):
  import dataclasses
  base = study.StudySpec(preset="adults", subjects=2, seed=4, chunk_size=2, protocol=SHORT)
  return [("lspi", base),
          ("bo_speed", dataclasses.replace(base, event_time_s=6.0, event_speed_factor=1.2,
                                           protocol=SHORT.replace(personalizer="bayesopt")))] + (
      [("oracle", dataclasses.replace(base, protocol=SHORT.replace(personalizer="oracle")))] if oracle else [])


def _assert_methods_equal_alone(tmp_path, settings, way, lanes=None):
  import xarray as xr
  study.compute([(tmp_path / way / n, s) for n, s in settings], progress=False, lanes=lanes, methods=True)
  for name, spec in settings:
    alone = xr.load_dataset(study.run_study(spec, tmp_path / "alone" / name, progress=False))
    got = xr.load_dataset(study.run_study(spec, tmp_path / way / name, progress=False))  # only assembles
    assert set(got.data_vars) == set(alone.data_vars), (way, name, set(got.data_vars) ^ set(alone.data_vars))
    for v in alone.data_vars:
      assert got[v].equals(alone[v]), (way, name, v)
    own = {"bayesopt": "observations", "oracle": "oracle_t_peak"}.get(spec.protocol.personalizer.name)
    assert own is None or own in got.data_vars, (name, own)  # its own diagnostics, under its own names


def test_methods_as_lanes_equal_separate_studies(tmp_path):
  """Studies that differ in their personalizer and event (`compute(methods=True)`): the paper's
  LSPI and Bayesian optimization with a speed change run as lanes of one loop (2 × 2 subjects);
  every study's dataset equals its own run's, variable by variable and bit for bit (NaNs equal)."""
  settings = _methods_settings(oracle=False)
  assert study.lane_groups(settings) == [] and [len(g) for g in study.lane_groups(settings, methods=True)] == [2]
  _assert_methods_equal_alone(tmp_path, settings, "lanes")


@pytest.mark.slow
def test_methods_with_the_oracle_chunked_and_streamed_equal_separate_studies(tmp_path):
  """With the oracle too (per-subject parameters from its landscape run): as lanes of one loop
  (3 × 2 subjects) and streamed together through 3 lanes (jobs: studies × subjects)."""
  settings = _methods_settings(oracle=True)
  _assert_methods_equal_alone(tmp_path, settings, "lanes")
  _assert_methods_equal_alone(tmp_path, settings, "streamed", lanes=3)


def test_lanes_personalizer_names_and_rules():
  from hipexo_jax import personalizers
  lanes = personalizers.Lanes((personalizers.config("lspi"), personalizers.config("bayesopt")))
  assert lanes.one_cpu_device  # a member's rule is the loop's
  r = {"converged": 1, "0:n_policy_updates": 2, "1:n_policy_updates": 3, "1:gp_noise": 4}
  assert lanes.member_outputs(r, 1) == {"converged": 1, "n_policy_updates": 3, "gp_noise": 4}
  assert lanes.member_outputs(r, 0) == {"converged": 1, "n_policy_updates": 2}
  p = lanes.params(1, lanes.members[1].traced())
  assert int(p.which) == 1
  with pytest.raises(ValueError, match="members"):
    personalizers.Lanes(())
  # two members with batched LAPACK solves in one loop: refused on a CPU, before anything compiles
  from hipexo_jax import trials
  two_bo = personalizers.Lanes((personalizers.config("bayesopt"), personalizers.config("bayesopt", fit_hypers=True)))
  assert two_bo.gpu_only and not lanes.gpu_only
  with pytest.raises(ValueError, match="GPU only"):
    trials.check_devices(SHORT.replace(personalizer=two_bo))


@pytest.mark.parametrize("k,n", [(0, 8), (5, 10), (243, 256), (256, 256)])
def test_wilson_interval_matches_scipy(k, n):
  from scipy import stats
  from hipexo_jax import report
  ref = stats.binomtest(k, n).proportion_ci(0.95, method="wilson")
  np.testing.assert_allclose(report.wilson(k, n), (ref.low, ref.high), atol=1e-3)  # z = 1.96 vs 1.95996


def test_paired_comparison_against_closed_forms():
  """`report.paired` on scripted outcomes: McNemar's exact p is 2 · 0.5^k when every discordant
  pair goes one way; the conditional interval's end is the Clopper–Pearson bound (α/2)^(1/k) mapped
  to (g + l)/n · (2θ − 1); balanced discordance gives p = 1 and an interval symmetric about 0;
  Wilcoxon's exact p for 5 positive differences is 2 / 2^5."""
  from hipexo_jax import report
  base = np.array([1, 1, 0, 0, 0, 0], bool)
  new = np.array([1, 1, 1, 1, 1, 0], bool)
  r = report.paired(base, new, [10.0, 20, np.nan, np.nan, np.nan, np.nan], [12.0, 18, 5, 5, 5, np.nan])
  assert (r["gained"], r["lost"], r["subjects"]) == (3, 0, 6)
  assert r["difference"] == pytest.approx(0.5)
  assert r["p_mcnemar"] == pytest.approx(2 * 0.5 ** 3)
  np.testing.assert_allclose(r["difference_ci95"], (3 / 6 * (2 * 0.025 ** (1 / 3) - 1), 0.5), rtol=1e-6)
  assert r["time_both_converged"] == 2 and r["median_time_difference_s"] == pytest.approx(0.0)
  assert report.paired(new, base)["difference_ci95"] == pytest.approx((-0.5, -3 / 6 * (2 * 0.025 ** (1 / 3) - 1)))
  bal = report.paired(np.array([1, 1, 0, 0, 1], bool), np.array([0, 0, 1, 1, 1], bool))
  assert bal["p_mcnemar"] == pytest.approx(1.0) and bal["difference"] == 0.0
  assert bal["difference_ci95"][0] == pytest.approx(-bal["difference_ci95"][1])
  same = report.paired(base, base)
  assert same["p_mcnemar"] == 1.0 and same["difference_ci95"] == (0.0, 0.0)
  ones = np.ones(5, bool)
  w = report.paired(ones, ones, np.zeros(5), np.arange(1.0, 6.0))
  assert w["p_wilcoxon_time"] == pytest.approx(2 / 2 ** 5) and w["median_time_difference_s"] == 3.0
  with pytest.raises(ValueError, match="converged"):
    report.paired(base, new[:5])


def test_holm_adjustment_by_hand():
  from hipexo_jax import report
  assert report.holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
  assert report.holm([0.5, 0.001]) == pytest.approx([0.5, 0.002])
  assert report.holm([0.9, 0.8]) == pytest.approx([1.0, 1.0])
  fam = [{"p_mcnemar": 0.01, "p_wilcoxon_time": None}, {"p_mcnemar": 0.04, "p_wilcoxon_time": 0.01}]
  report.adjust_family(fam)
  assert [c["p_holm"] for c in fam] == pytest.approx([0.02, 0.04])
  assert [c["p_holm_time"] for c in fam] == pytest.approx([1.0, 0.02])


def test_paired_studies_refuse_different_subjects(reference):
  from hipexo_jax import report
  r = report.paired_studies(reference, reference)
  assert r["gained"] == r["lost"] == 0 and r["subjects"] == reference.sizes["subject"]
  other = reference.assign(body_mass_kg=reference["body_mass_kg"] + 1.0)
  with pytest.raises(ValueError, match="same subjects"):
    report.paired_studies(reference, other)


def test_checksum_catches_what_zip_does_not(finished, tmp_path):
  """An array changed and the zip rewritten with valid CRCs (a chunk edited by hand or by another
  tool) fails the chunk's own checksum."""
  import shutil
  out = tmp_path / "s"
  shutil.copytree(finished, out)
  path = out / "chunks" / "chunk_00000.npz"
  with np.load(path) as z:
    data = {k: z[k] for k in z.files}
  data["converged"] = ~data["converged"]
  np.savez(path, **data)
  got, problem = study.read_chunk(path)
  assert got is None and problem == "damaged (checksum mismatch)"


@contextlib.contextmanager
def holding(out, seconds: float):
  """Another process holding `out`'s lock for `seconds` (killed on exit): yields its Popen."""
  code = ("import sys, time, pathlib; from hipexo_jax import study\n"
          "with study.locked(pathlib.Path(sys.argv[1])):\n  print('held', flush=True); time.sleep(float(sys.argv[2]))\n")
  holder = subprocess.Popen([sys.executable, "-c", code, str(out), str(seconds)], stdout=subprocess.PIPE, text=True)
  try:
    assert holder.stdout.readline().strip() == "held"
    yield holder
  finally:
    holder.kill()
    holder.wait()
    holder.stdout.close()


def test_second_writer_is_refused_naming_the_holder(tmp_path, capsys):
  """While one process holds a study folder, `hipexo run` into it exits 3 with one line naming the
  holder's pid, before anything is computed; the lock goes with its holder."""
  from hipexo_jax import cli, runtime
  out = tmp_path / "o"
  with holding(out, 60) as holder:
    cfg = tmp_path / "c.toml"
    cfg.write_text(f"[study]\nsubjects = 1\nchunk_size = 1\n" + SHORT_TOML)
    assert cli.main(["run", "--config", str(cfg), "--out", str(out)]) == runtime.EXIT_LOCKED
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"pid {holder.pid}" in err[0], err
    assert not (out / "chunks").exists()
  with study.locked(out):  # released by the holder's death
    pass


def test_lock_waits_when_asked(tmp_path, monkeypatch):
  """With HIPEXO_LOCK_WAIT, a second writer waits for the holder instead of refusing; a bad value
  is refused in one line naming the variable."""
  out = tmp_path / "o"
  with holding(out, 3):
    monkeypatch.setenv("HIPEXO_LOCK_WAIT", "0.5")
    with pytest.raises(study.Locked, match="after waiting 0.5 s"):
      with study.locked(out):
        pass
    monkeypatch.setenv("HIPEXO_LOCK_WAIT", "120")
    t0 = time.time()
    with study.locked(out):  # acquired once the holder exits
      assert 1.0 < time.time() - t0 < 60  # it waited for the holder (3 s of sleep)
  monkeypatch.setenv("HIPEXO_LOCK_WAIT", "soon")
  with pytest.raises(ValueError, match="HIPEXO_LOCK_WAIT"):
    with study.locked(out):
      pass


def _flip_data_byte(path, value):
  """One bit of a variable's values, wherever the file puts them: the float64 `value` (netCDF3
  stores big-endian) becomes another number, its last bit flipped."""
  b = bytearray(path.read_bytes())
  i = b.find(np.array([value], ">f8").tobytes())
  assert i > 0
  b[i + 7] ^= 0x01
  path.write_bytes(bytes(b))


def test_stored_study_is_trusted_only_if_intact_and_the_same(finished, reference, tmp_path):
  """`stored` reads a finished study from study.nc alone (its chunks gone, as in results/): the
  same dataset; a truncated or bit-flipped file, another study's, or one without a digest is
  refused in one line."""
  import shutil
  out = tmp_path / "s"
  shutil.copytree(finished, out)
  shutil.rmtree(out / "chunks")
  ds = study.stored(spec(CHUNK), out)
  assert ds.attrs["data_sha256"] == study.digest(reference) == study.digest(ds)
  for v in reference.data_vars:
    np.testing.assert_array_equal(ds[v].values, reference[v].values, err_msg=v)
  sp = spec(CHUNK)
  with pytest.raises(ValueError, match="different study") as e:
    study.stored(sp.__class__(**{**sp.__dict__, "seed": 9}), out)
  assert "\n" not in str(e.value)
  mass = float(reference["body_mass_kg"].values[1])
  for name, damage in (("truncated", _truncate), ("flipped", lambda p: _flip_data_byte(p, mass))):
    bad = tmp_path / name
    shutil.copytree(out, bad)
    damage(bad / "study.nc")
    with pytest.raises(ValueError, match="damaged") as e:
      study.stored(sp, bad)
    assert "\n" not in str(e.value)
  old = reference.copy()
  del old.attrs["data_sha256"]
  study.write_dataset(old, out / "study.nc")
  with pytest.raises(ValueError, match="no data_sha256"):
    study.stored(sp, out)
  shutil.rmtree(out)
  with pytest.raises(ValueError, match="no study.nc"):
    study.stored(sp, out)
