"""Population landscapes: the contour analysis against closed forms, and a subject's landscape
independent of the batch it is measured in."""

import math

import numpy as np
import pytest
from scipy import stats

from hipexo_jax.core import segments
from hipexo_jax.experiment import landscapes
from hipexo_jax.people import subjects
from hipexo_jax.personalize.oracle import OracleConfig
from hipexo_jax.report import contour

P, O = np.array(landscapes.PEAKS_PCT), np.array(landscapes.OFFSETS_PCT)


def planar(a=0.2, gp=-0.002, go=-0.001):
  return a + gp * (P[:, None] - 15) + go * (O[None] - 30)


def test_contour_points_lie_on_the_target_of_a_planar_landscape():
  eta = planar()
  c = contour.contour_points(eta, P, O, 0.16)
  assert len(c) >= 5
  np.testing.assert_allclose(0.2 - 0.002 * (c[:, 0] - 15) - 0.001 * (c[:, 1] - 30), 0.16, atol=1e-12)
  np.testing.assert_allclose(contour.slope_at(eta, P, O, (27.0, 41.0)), [-0.002, -0.001], rtol=1e-9)


def test_unreachable_and_exact_cells():
  assert len(contour.contour_points(planar(a=0.4), P, O, 0.16)) == 0  # everywhere above the target
  eta = np.full((len(P), len(O)), 0.2)
  eta[2, 3] = 0.16
  c = contour.contour_points(eta, P, O, 0.16)
  np.testing.assert_array_equal(c, [[P[2], O[3]]])  # touches the target at one cell, counted once


def test_p_hold_is_the_normal_probability_to_the_power_of_the_count():
  sd, tol = 0.004, 0.01
  ref = (stats.norm.cdf(tol / sd) - stats.norm.cdf(-tol / sd)) ** 10
  assert math.isclose(contour.p_hold(sd, tol, 10), ref, rel_tol=1e-12)
  assert contour.p_hold(0.0, tol, 10) == 1.0


def test_analyze_picks_the_contour_point_nearest_the_reference():
  eta = planar()[None]
  land = {"peak_pct": P, "offset_pct": O, "eta": eta, "window_sd": np.where(np.isfinite(eta), 0.003, np.nan)}
  an = contour.analyze(land)
  assert an["reachable"][0]
  # The contour 0.002 (p − 15) + 0.001 (o − 30) = 0.04; nearest to (25, 35) % on the grid's edges.
  c = contour.contour_points(eta[0], P, O, 0.16)
  d = np.hypot(c[:, 0] - 25, c[:, 1] - 35)
  np.testing.assert_allclose([an["near_t_peak"][0], an["near_t_offset"][0]], c[np.argmin(d)])
  assert math.isclose(an["p_hold"][0], contour.p_hold(0.003, 0.01, 10))


COARSE = dict(peaks=(15.0, 40.0), offsets=(30.0, 55.0), n_cycles=10, window_cycles=5, warmup_cycles=3)


@pytest.mark.slow
def test_a_subjects_landscape_does_not_depend_on_the_batch():
  # Two corners of the accepted range: the lightest, shortest, fastest and the heaviest, slowest.
  a = subjects.Subject(body_mass_kg=30.0, height_m=1.2, speed_mps=2.0, adaptation="error_based")
  b = subjects.Subject(body_mass_kg=200.0, height_m=2.2, speed_mps=0.4)
  pair = landscapes.run([a, b], subject_ids=[0, 1], seed=5, **COARSE)
  # b first, next to another subject (a copy of b on another stream): the same landscape for b.
  # (Batch-size invariance of the lanes is test_sim.py's subject-alone test.)
  other = landscapes.run([b, b], subject_ids=[1, 9], seed=5, **COARSE)
  for k in (*landscapes.GRIDS, "zero_metabolic_w", "zero_gluteus_rms", "zero_eta"):
    np.testing.assert_array_equal(pair[k][1], other[k][0], err_msg=k)
  # the muscles' grids beside η: a metabolic power (W) above the heat floor, activations in [0, 1]
  assert np.all(pair["metabolic_w"][np.isfinite(pair["eta"])] > 50.0)
  assert np.all((pair["zero_gluteus_rms"] >= 0) & (pair["zero_gluteus_rms"] <= 1))
  assert not np.array_equal(other["eta"][0], other["eta"][1])  # its own stream: not a copy
  valid = np.isfinite(pair["eta"])
  assert valid.sum() == 2 * 3  # (15, 30), (15, 55), (40, 55): t_offset − t_peak >= 5 %
  assert np.all((pair["eta"][valid] > 0) & (pair["eta"][valid] < 1))
  assert np.all(pair["window_sd"][valid] > 0)


@pytest.mark.parametrize("kw,field", [(dict(window_cycles=6), "window_cycles"), (dict(peaks=(10.0,)), "peaks"),
                                      (dict(offsets=(60.0,)), "offsets")])
def test_bad_input(kw, field):
  with pytest.raises(ValueError, match=field):
    landscapes.run([subjects.Subject()], **{**COARSE, **kw})


@pytest.mark.slow
def test_oracle_landscape_at_the_corners_of_the_body_range():
  """The oracle's per-subject parameters (its adapted landscape) on the two corner bodies: every
  valid cell a ratio, contour points inside the box with the minimum gap, and the fallback timing
  the valid cell whose η is nearest η_t."""
  from hipexo_jax.experiment import oracle as oracle_lib, protocol
  bodies = [subjects.Subject(30.0, 1.2, 2.0, adaptation="error_effort"), subjects.Subject(200.0, 2.2, 0.4)]
  cfg = protocol.ProtocolConfig()
  oracle = OracleConfig(n_cycles=10, warmup_cycles=3)
  land = landscapes.run(bodies, [0, 1], seed=2, n_cycles=10, warmup_cycles=3, adapted=True)
  # what oracle_lib.subject_params(oracle, bodies, [0, 1], 2, cfg) returns
  params = oracle_lib.from_landscapes(oracle, land, cfg)
  lo, hi = np.array([cfg.peak_bounds_pct, cfg.offset_bounds_pct]).T
  for s, q in enumerate(params):
    eta = land["eta"][s]
    valid = np.isfinite(eta)
    assert valid.sum() == (O[None] - P[:, None] >= cfg.min_gap_pct).sum() and np.all(
      (eta[valid] > 0) & (eta[valid] < 1)
    ), eta
    pts = q.points[np.isfinite(q.points[:, 0])]
    assert np.all((pts >= lo - 1e-4) & (pts <= hi + 1e-4)) and np.all(pts[:, 1] - pts[:, 0] >= cfg.min_gap_pct - 1e-4)
    i, k = np.unravel_index(np.nanargmin(np.abs(eta - cfg.eta_target)), eta.shape)
    np.testing.assert_array_equal(q.closest, [P[i], O[k]])


@pytest.mark.slow
def test_fixed_mode_runs_in_segments_give_the_one_call_results(monkeypatch):
  """`evaluate.simulate` with a progress callback runs in segments (here of one 50-step block
  each after the first 0.3 s): the same per-cycle arrays as one call, and reports that grow."""
  from hipexo_jax.experiment import evaluate
  from hipexo_jax.people.subjects import Subject
  bodies = [Subject(), Subject(body_mass_kg=200.0, height_m=2.2, speed_mps=0.4)]
  kw = dict(timing_pct=(25.0, 40.0), n_cycles=3, warmup_cycles=2, seed=2)
  one = evaluate.simulate(bodies, "assist", **kw)
  seen = []
  monkeypatch.setattr(segments, "FIRST_SEGMENT_S", 0.3)
  monkeypatch.setattr(segments, "SEGMENT_WALL_S", 1e-9)
  seg = evaluate.simulate(bodies, "assist", progress=seen.append, **kw)
  for k in one:
    np.testing.assert_array_equal(seg[k], one[k], err_msg=k)
  assert len(seen) > 10 and seen[-1].finished and not seen[-1].running.any()
  assert np.all(np.diff(np.stack([p.sim_time_s for p in seen]), axis=0) >= 0)
