"""Failure classes on scripted per-window records (no physics): each cause is recognized, and
every subject gets exactly one class."""

import numpy as np
import pytest

from hipexo_jax.report import failures

BOUNDS = ((15.0, 40.0), (30.0, 55.0))
T, TOL, COUNT = 0.16, 0.01, 10


def classify(eta, tp=None, to=None, converged=False, rejected=0.0):
  n = len(eta)
  tp = np.full(n, 25.0) if tp is None else np.asarray(tp, float)
  to = np.full(n, 40.0) if to is None else np.asarray(to, float)
  return failures.classify_one(np.asarray(eta, float), tp, to, converged, T, TOL, COUNT, BOUNDS, rejected)


def test_each_cause():
  rng = np.random.default_rng(0)
  walk = lambda n: 25 + np.cumsum(rng.normal(0, 1.0, n))  # a timing that keeps moving
  assert classify([0.2] * 20, converged=True) == "converged"
  # At the offset bound, η̄ still above η_t: the target is beyond the box.
  assert classify([0.19] * 20, to=np.full(20, 55.0), tp=walk(20)) == "pinned_at_bound"
  # Not moving while far from the target.
  assert classify([0.2] * 20) == "learner_stuck"
  assert classify(list(0.16 + 0.03 * np.sin(np.arange(20))), tp=walk(20), rejected=0.6) == "learner_stuck"
  # In tolerance for 6 windows, then out while the timing stays put: the human moved η.
  eta = [0.2] * 4 + [0.161] * 6 + [0.175] * 3 + [0.16, 0.2]
  tp = np.r_[walk(4), np.full(11, 30.0)]
  assert classify(eta, tp=tp, to=np.full(15, 45.0)) == "target_moved"
  # Near the target throughout but never 10 in a row (runs of 2), timing moving.
  eta = [0.165, 0.171, 0.158, 0.149, 0.163, 0.172] * 4
  assert classify(eta, tp=walk(24)) == "noise_broke_run"
  # Far and moving at the cap.
  assert classify(list(0.22 + 0.01 * rng.normal(size=20)), tp=walk(20)) == "far_at_cap"
  assert classify([np.nan] * 5) == "far_at_cap"  # never closed a window


def test_classes_add_up():
  import xarray as xr
  rng = np.random.default_rng(1)
  n, u = 30, 40
  eta = 0.16 + rng.normal(0, 0.02, (n, u))
  eta[:, 30:] = np.nan
  ds = xr.Dataset({"eta": (("subject", "update"), eta),
                   "t_peak": (("subject", "update"), 15 + 25 * rng.uniform(size=(n, u))),
                   "t_offset": (("subject", "update"), 30 + 25 * rng.uniform(size=(n, u))),
                   "converged": (("subject",), rng.uniform(size=n) < 0.3)})
  cls = failures.classify(ds, T, TOL, COUNT, BOUNDS)
  assert cls.shape == (n,) and set(cls) <= set(failures.CLASSES)
  tab = failures.table(cls, np.array(["none", "error_based"] * 15))
  assert sum(tab["all"].values()) == n
  assert tab["all"]["converged"] == int(ds["converged"].sum())
  assert sum(tab["none"].values()) + sum(tab["error_based"].values()) == n


@pytest.mark.parametrize("bad", [{"tail": 0}])
def test_tail_must_be_positive(bad):
  with pytest.raises(ValueError, match="tail"):
    failures.classify_one(np.full(5, 0.2), np.full(5, 25.0), np.full(5, 40.0), False, T, TOL, COUNT, BOUNDS,
                          **bad)


def test_a_walker_that_fell_is_classed_fell_and_counted():
  """A walker study (its dataset has `fell`): a subject that fell before converging is `fell`
  whatever its records; one that converged stays `converged`; the table has the row, a tracked
  study's does not; the summary counts the falls by kind."""
  import xarray as xr
  from hipexo_jax.report import summary
  eta = np.full((3, 4), 0.2)
  ds = xr.Dataset(
    {
      "eta": (("subject", "update"), eta),
      "t_peak": (("subject", "update"), np.full((3, 4), 25.0)),
      "t_offset": (("subject", "update"), np.full((3, 4), 40.0)),
      "converged": (("subject",), np.array([0, 1, 0])),
      "fell": (("subject",), np.array([1, 0, 0])),
      "fall_kind": (("subject",), np.array([3, 0, 0])),
      "fall_time_s": (("subject",), np.array([4.5, np.inf, np.inf])),
    }
  )
  classes = failures.classify(ds, T, TOL, COUNT, BOUNDS)
  assert list(classes) == ["fell", "converged", "learner_stuck"]
  models = np.array(["none"] * 3)
  assert failures.table(classes, models, walker=True)["all"]["fell"] == 1
  assert "fell" not in failures.table(classes[1:], models[1:])["all"]
  assert summary.falls(ds) == {"fell": 1, "subjects": 3, "kinds": {"off_back": 1}, "median_fall_time_s": 4.5}
