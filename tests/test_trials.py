"""Whole protocol runs (physics + LSPI): determinism and batch invariance, on a short protocol."""

import numpy as np
import pytest

from hipexo_jax.core import segments
from hipexo_jax.experiment import trials
from hipexo_jax.report import stats

from short import CHUNK, SHORT  # noqa: E402  (the suite's shared short protocol)

pytestmark = pytest.mark.p1
KEYS = ("rec_eta", "rec_t_peak", "rec_t_offset", "rec_u", "action_updates", "converged",
        "assisted_time_s", "t_peak", "t_offset", "final_gain", "rec_metabolic_w", "assisted_metabolic_w")


# CHUNK lanes throughout, the study tests' shape: one compiled loop. (Batch-size invariance of the
# protocol is test_study.py's chunk-size invariance; of the trial loop, test_sim.py's.)
BATCH = [0, 1, 2, 0][:CHUNK]


@pytest.fixture(scope="module")
def pair(bodies):
  return trials.run([bodies[i] for i in BATCH], SHORT, seed=7)


def test_deterministic(bodies, pair):
  again = trials.run([bodies[i] for i in BATCH], SHORT, seed=7)
  for k in KEYS:
    np.testing.assert_array_equal(again[k], pair[k], err_msg=k)


def assert_same_subject(a, i, b, j):
  # Bit-identical: nothing in a subject's computation reduces across the batch (the learner keeps
  # running sums rather than reducing a buffer; see lspi.py), so no tolerance is needed.
  for k in KEYS:
    np.testing.assert_array_equal(a[k][i], b[k][j], err_msg=k)


def test_batch_invariance(bodies, pair):
  # Subject 1 (stream id 1) at another batch position, next to other bodies and streams.
  swapped = trials.run([bodies[2], bodies[0], bodies[1], bodies[1]], SHORT, seed=7, subject_ids=[5, 6, 1, 9])
  assert_same_subject(swapped, 2, pair, 1)


def test_protocol_ran_and_records_are_consistent(pair):
  n = pair["action_updates"]
  assert np.all(n >= 3)  # several windows happened within the cap
  for i in range(len(n)):
    k = int(min(n[i], SHORT.capacity))
    assert np.all(np.isfinite(pair["rec_eta"][i, :k]))
    assert np.all(np.isnan(pair["rec_eta"][i, k:]))
    tp, to = pair["rec_t_peak"][i, :k], pair["rec_t_offset"][i, :k]
    assert np.all((tp >= 15) & (tp <= 40) & (to >= 30) & (to <= 55) & (to - tp >= 5 - 1e-4))
    # x is eq. 3 of the recorded window mean.
    np.testing.assert_allclose(pair["rec_x"][i, :k], 7 * (pair["rec_eta"][i, :k] - 0.16), rtol=1e-5, atol=1e-6)
  # A converged trial stopped inside the tolerance; zero-torque eta was measured before assisting.
  conv = pair["converged"].astype(bool)
  assert np.all(np.abs(pair["eta_final"][conv] - 0.16) <= 0.01 + 1e-6)
  for k in ("eta", "peak_positive_power_w", "human_effort_nm"):
    assert np.all(np.isfinite(pair[f"zero_torque_{k}"])), k


def test_population_prior_sets_each_subjects_start(bodies, pair):
  """With a prior (`prior.py`), each subject starts at its own predicted timing with the prior's
  gain (the same compiled loop: the prior reaches it only as traced parameters), and the run
  goes on from there; without one, the shared random start."""
  from hipexo_jax.personalize import prior
  p = prior.Prior(feature_mean=(75.0, 1.75, 1.1), feature_scale=(15.0, 0.1, 0.1),
                  timing_coef=((26.0, 1.5, -1.0, 2.0), (44.0, 1.0, 0.5, -1.5)), gain=(-8.0, -4.0), alpha=7.0)
  subs = [bodies[i] for i in BATCH]
  r = trials.run(subs, SHORT.replace(prior=p), seed=7)
  bounds = np.array([SHORT.peak_bounds_pct, SHORT.offset_bounds_pct])
  want = np.stack([p.timing(s, bounds, SHORT.min_gap_pct) for s in subs])
  np.testing.assert_array_equal(r["initial_timing"], want)
  np.testing.assert_array_equal(r["initial_gain"], np.tile(np.float32(p.gain), (len(subs), 1)))
  assert not np.array_equal(pair["initial_timing"], want)
  assert np.all(r["action_updates"] > 0)


def test_segments_do_not_change_results_and_report_progress(bodies, pair, monkeypatch):
  """A run split into many short segments (0.3 s of simulated time each, the progress callback
  after each) gives bit-identical results to the same run in ~4 s-wall segments; the callback sees
  every subject's simulated time grow, and the last report is the finished run."""
  seen = []
  monkeypatch.setattr(segments, "FIRST_SEGMENT_S", 0.3)
  monkeypatch.setattr(segments, "SEGMENT_WALL_S", 1e-9)  # every later segment: one block
  r = trials.run([bodies[i] for i in BATCH], SHORT, seed=7, progress=seen.append)
  for k in KEYS + ("sim_time_s", "rec_time_s"):
    np.testing.assert_array_equal(r[k], pair[k], err_msg=k)
  assert len(seen) > 20
  times = np.stack([p.sim_time_s for p in seen])
  assert np.all(np.diff(times, axis=0) >= 0) and seen[-1].finished and not any(p.finished for p in seen[:-1])
  np.testing.assert_allclose(seen[-1].sim_time_s, r["sim_time_s"])
  assert seen[-1].running.sum() == 0 or np.max(seen[-1].sim_time_s) >= seen[-1].max_time_s - 0.1
  assert all(p.subjects == len(BATCH) and p.compile_s >= 0 for p in seen)


def test_a_change_run_that_stops_at_the_re_hold_is_the_rule_off_run_until_then():
  """A speed change at t = 6 s on 4 adults, every window in tolerance (tol 0.5): with the stopping
  rule counting from the change (`heldout.change_spec`'s `stop_after_s`) each run stops at the
  update that `stats.hold_time(after_s=6)` finds in the run with the rule off, and its records
  up to there are that run's, bit for bit (the physics and the learner unchanged; at the stop the
  timing holds)."""
  from hipexo_jax.people import population
  subs, _ = population.sample("adults", CHUNK, seed=4, event={"event_time_s": 6.0, "event_speed_factor": 1.2})
  cfg = SHORT.replace(stop_tol=0.5)
  off = trials.run(subs, cfg.replace(stop_count=10 ** 6), seed=7)
  on = trials.run(subs, cfg.replace(stop_after_s=6.0), seed=7)
  hold = stats.hold_time(off["rec_time_s"], off["rec_eta"], cfg.eta_target, cfg.stop_tol, cfg.stop_count, after_s=6.0)
  assert np.isfinite(hold).all() and on["converged"].all() and not off["converged"].any()
  n = on["action_updates"]
  assert (n < off["action_updates"]).all()  # it stopped before the cap
  for i in range(CHUNK):
    assert on["rec_time_s"][i, n[i] - 1] == hold[i]
    for k in ("rec_time_s", "rec_eta"):  # every window, the stopping one included
      np.testing.assert_array_equal(on[k][i, :n[i]], off[k][i, :n[i]], err_msg=k)
    for k in ("rec_t_peak", "rec_t_offset", "rec_u"):  # the actions before it (at the stop the timing holds)
      np.testing.assert_array_equal(on[k][i, :n[i] - 1], off[k][i, :n[i] - 1], err_msg=k)
    assert (on["rec_u"][i, n[i] - 1] == 0).all() and on["rec_t_peak"][i, n[i] - 1] == on["rec_t_peak"][i, n[i] - 2]
