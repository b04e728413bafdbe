"""The ETA's model of a loop's remaining wall time (`core.progress`) against hand computations."""

import numpy as np
import pytest

from hipexo_jax.core import progress

HALVING = progress.Schedule(width_of=lambda k, w: max(w // 2, 1) if k <= w // 2 else w,
                            relative_cost=lambda w: float(w), threshold=0.5, compile_s=0.0)


def test_a_compacting_loop_is_costed_width_by_width():
  """Eight lanes ending at 1..8 s of loop time, a loop-second costing in proportion to the lanes,
  1 wall s at 8: 4 s at 8 lanes, then 4 walk (width 4: 2 s at 0.5), then 2 (width 2: 1 s at
  0.25), then 1 (width 1: 1 s at 0.125) = 5.375 s; without compaction 8 s; each new width's
  compile added once."""
  finish = np.arange(1.0, 9.0)
  assert progress.loop_wall(finish, 8, 1.0, HALVING, 0.0, set()) == pytest.approx(4 + 2 * 0.5 + 0.25 + 0.125)
  assert progress.loop_wall(finish, 8, 1.0, progress.Schedule(), 0.0, set()) == pytest.approx(8.0)
  with_compile = progress.Schedule(HALVING.width_of, HALVING.relative_cost, 0.5, compile_s=10.0)
  # widths 2 and 1
  assert progress.loop_wall(finish, 8, 1.0, with_compile, 0.0, {4}) == pytest.approx(5.375 + 2 * 10.0)
  # nothing compacts while subjects are queued (before `open_at`)
  assert progress.loop_wall(finish, 8, 1.0, HALVING, 8.0, set()) == pytest.approx(8.0)


def test_the_expected_remaining_time_of_chunks_to_come():
  """Every subject seen so far ended at 5 s (so every draw ends there): the current chunk's two
  walking subjects at 3 s owe 2 s, two more chunks of 8 owe 5 s each, at 2 wall s per loop s."""
  ends = progress.EndTimes(bound_s=100.0)
  ends.events.extend([5.0] * 20)
  got = progress.expected_remaining_s(ends, [3.0, 3.0], 0, 8, [8, 8], True, rate=2.0, width=8, draws=20)
  assert got == pytest.approx(2.0 * (2.0 + 5.0 + 5.0))
  # the same chunks compacting: all of a chunk's lanes end together, so the cost does not change
  got = progress.expected_remaining_s(ends, [3.0, 3.0], 0, 8, [8, 8], True, rate=2.0, width=8, sched=HALVING, draws=20)
  assert got == pytest.approx(2.0 * (2.0 + 5.0 + 5.0))


def test_no_stop_seen_yet_errs_long():
  """With no subject stopped every draw runs to the bound: the ETA is an upper bound."""
  ends = progress.EndTimes(bound_s=60.0)
  got = progress.expected_remaining_s(ends, [10.0] * 4, 0, 4, [], True, rate=1.0, draws=10)
  assert got == pytest.approx(50.0)


def test_end_times_are_kaplan_meier_against_scipy():
  """Without a prior: SciPy's Kaplan-Meier (`scipy.stats.ecdf` of right-censored data) at every
  event, ties and censored times included."""
  from scipy import stats
  rng = np.random.default_rng(3)
  ev = np.round(rng.uniform(10, 90, 40))  # ties on whole seconds
  ce = np.round(rng.uniform(10, 90, 25)) + 0.5
  ends = progress.EndTimes(bound_s=100.0)
  ends.events.extend(ev.tolist())
  t, s = ends.survival(ce)
  ref = stats.ecdf(stats.CensoredData(uncensored=ev, right=ce)).sf
  np.testing.assert_allclose(s, ref.evaluate(t), rtol=1e-12)


def test_a_prior_counts_as_its_weight_and_the_run_outweighs_it():
  """A prior of end times at 100 s counted as 16 subjects: alone it is the estimate (everyone ends
  at 100 s); 16 of the run's own subjects ending at 50 s weigh as much (S = 1/2 after 50 s), 48
  three times as much (S = 1/4)."""
  ends = progress.EndTimes(bound_s=200.0, prior=[100.0] * 64, prior_weight=16.0)
  t, s = ends.survival([])
  np.testing.assert_allclose(s, [0.0]) and np.testing.assert_array_equal(t, [100.0])
  ends.events.extend([50.0] * 16)
  np.testing.assert_allclose(ends.survival([])[1], [0.5, 0.0])
  ends.events.extend([50.0] * 32)
  np.testing.assert_allclose(ends.survival([])[1], [0.25, 0.0])
  rng = np.random.default_rng(0)
  draws = ends.sample(rng, 4000, 0.0, [])
  assert set(np.unique(draws)) == {50.0, 100.0} and abs(np.mean(draws == 50.0) - 0.75) < 0.03


def test_the_prior_is_found_for_the_protocol_it_was_measured_on_only():
  """The main job's protocol (the paper's, BO) has the held-out study's end times from subject 48
  on (none of the main job's own 48); a protocol no stored study ran (the suite's short one) has
  none."""
  import json
  from short import SHORT
  from hipexo_jax.study import config, eta_prior
  main = config.study_spec(None, personalizer="bayesopt").protocol
  q = eta_prior.for_protocol(main)
  assert q is not None and len(q) == 65 and np.all(np.diff(q) >= 0) and q[-1] <= 1080.0
  entry = [e for e in json.loads(eta_prior.ASSET.read_text())["entries"] if e["quantiles_s"] == list(q)][0]
  assert "subjects 48-" in entry["source"]
  assert eta_prior.for_protocol(SHORT) is None


def _progress(subjects, t, running, wall_s, bound_s=100.0):
  return progress.Progress(subjects, 0.0, wall_s, np.full(subjects, float(t)), np.full(subjects, running), bound_s)


def test_waiting_chunks_go_to_the_worker_that_frees_first():
  """A cluster bar (no screen) of 2 workers and 4 chunks of 4: every subject seen so far ended at
  50 s of its loop; chunks 0 and 1 run at 1 wall s per loop s, chunk 0 at 10 s, chunk 1 at 30 s
  (owing 40 and 20 s). Chunk 2 goes to chunk 1's worker (free at 20 s: done at 70 s), chunk 3 to
  chunk 0's (free at 40 s: done at 90 s); a warm worker's start-up (0 here) and the assembly's 3 s
  (at the table's speed, no table) after: 93 s."""
  bar = progress.ClusterBar([4, 4, 4, 4], "test", 2, finish_s=3.0)
  bar.bar.disable = True
  clock = [0.0]
  bar.clock = lambda: clock[0]
  for j in (0, 1):
    bar.task_started(j, 4)
  bar.ends = progress.EndTimes(bound_s=100.0)
  bar.ends.events.extend([50.0] * 8)
  for j, t in ((0, 10.0), (1, 30.0)):
    bar.task_progress(j, _progress(4, t, True, t))
  assert bar.eta_s() == pytest.approx(93.0)
  bar.task_done(1)  # chunk 1 finished: 2 waiting chunks, one free worker
  assert bar.eta_s() == pytest.approx(max(40.0 + 50.0, 50.0 + 0.0) + 3.0)


def test_the_assembly_allowance_scales_with_the_machines_speed():
  """A fixed allowance measured where the cost table was measured runs as much slower here as the
  loop does, within [0.5, 4]."""
  sched = progress.Schedule(reference_rate=lambda w: 0.001 * w)
  assert sched.finish_scale(0.096, 48) == pytest.approx(2.0)
  assert sched.finish_scale(10.0, 48) == 4.0 and sched.finish_scale(0.001, 48) == 0.5
  assert progress.Schedule().finish_scale(0.5, 48) == 1.0


def test_every_bar_is_a_bar_and_the_trace_forwards_every_call(tmp_path, monkeypatch):
  """The one bar interface (`progress.Bar`): the study's, stream's and cluster's bars and a
  cluster worker's remote bar derive from it; the ETA trace forwards each of its calls, in order
  and with their arguments, to the bar it wraps, and pickles them at `close`."""
  import pickle

  from hipexo_jax.core import progress as P
  from hipexo_jax.study import cluster
  for cls in (P.StudyBar, P.StreamBar, P.ClusterBar, cluster._Remote):
    assert issubclass(cls, P.Bar), cls
  seen = []

  class Rec(P.Bar):
    def chunk_started(self, lanes):
      seen.append(("chunk_started", lanes))

    def __call__(self, p):
      seen.append(("__call__", p))

    def task_done(self, j):
      seen.append(("task_done", j))

    def close(self):
      seen.append(("close",))

  monkeypatch.setenv("HIPEXO_ETA_TRACE", str(tmp_path / "trace.pkl"))
  t = P._traced(Rec(), "study", {"chunks": 1})
  t.chunk_started(8)
  t("p")
  t.chunk_done()  # Rec keeps Bar's default: nothing
  t.task_done(3)
  t.close()
  assert seen == [("chunk_started", 8), ("__call__", "p"), ("task_done", 3), ("close",)]
  events = pickle.loads((tmp_path / "trace.pkl").read_bytes())
  assert events[0] == ("study", {"chunks": 1})
  assert [(e[0], e[3]) for e in events[1:]] == [("chunk_started", (8,)), ("__call__", ("p",)), ("chunk_done", ()),
                                               ("task_done", (3,)), ("close", ())]
