"""Why a subject did not converge: one cause per subject, decided from its own records.

Every subject that did not meet the stopping rule within the cap gets exactly one class, tried in
this order (the first that fits):

1. `pinned_at_bound`: over the last `tail` windows the timing sat at a bound of the box (within
   0.5 %) while η̄ stayed on one side of η_t: the target lies outside the box in the direction the
   bound blocks (an unreachable target shows this way);
2. `learner_stuck`: the timing barely moved over the last `tail` windows (range < 1 % on both
   axes) although η̄ was outside the tolerance in most of them, or the learner rejected at least
   half of its policy updates (LSPI's counts, where the personalizer reports them);
3. `target_moved`: a run of at least `stop_count // 2` windows inside the tolerance happened, and
   later windows left it while the timing moved less than 1 %: the human (adaptation) or an event
   moved η at a fixed timing;
4. `noise_broke_run`: the last `tail` windows were near the target (median |η̄ − η_t| <= 1.5 tol)
   with in-tolerance runs too short for the rule: the window noise broke the run;
5. `far_at_cap`: none of these: still far from the target at the cap.

Converged subjects are `converged`. A walker (`human = "walker"`) that fell before it converged is
`fell`, whatever its records show (its protocol ended at the fall); the tracked human cannot fall
and its tables have no such row. The thresholds are ours; they are fields of `classify`.
"""

import numpy as np

CLASSES = ("converged", "pinned_at_bound", "learner_stuck", "target_moved", "noise_broke_run", "far_at_cap")
FELL = "fell"  # a walker's class on top of these (module docstring)


def _runs(mask):
  """Lengths of the runs of True in a 1-D boolean array."""
  runs, n = [], 0
  for m in mask:
    if m:
      n += 1
    elif n:
      runs.append(n)
      n = 0
  if n:
    runs.append(n)
  return runs


def classify_one(eta, t_peak, t_offset, converged: bool, eta_target: float, tol: float, stop_count: int,
                 bounds, rejected_share: float = 0.0, tail: int = 10) -> str:
  """The class of one subject from its per-window records (NaN after the last window)."""
  if not isinstance(tail, int) or tail < 1:
    raise ValueError(f"tail={tail!r} is not allowed: must be an integer >= 1")
  if converged:
    return "converged"
  ok = np.isfinite(eta)
  eta, tp, to = eta[ok], t_peak[ok], t_offset[ok]
  if len(eta) == 0:
    return "far_at_cap"
  err = eta - eta_target
  inside = np.abs(err) <= tol
  k = min(tail, len(eta))
  e_t, tp_t, to_t = err[-k:], tp[-k:], to[-k:]
  (p_lo, p_hi), (o_lo, o_hi) = bounds
  at_bound = ((np.abs(tp_t - p_lo) <= 0.5) | (np.abs(tp_t - p_hi) <= 0.5) |
              (np.abs(to_t - o_lo) <= 0.5) | (np.abs(to_t - o_hi) <= 0.5))
  one_side = np.all(e_t > tol) or np.all(e_t < -tol)
  if np.all(at_bound) and one_side:
    return "pinned_at_bound"
  still = np.ptp(tp_t) < 1.0 and np.ptp(to_t) < 1.0
  if (still and np.mean(np.abs(e_t) > tol) > 0.5) or rejected_share >= 0.5:
    return "learner_stuck"
  runs = _runs(inside)
  if runs and max(runs) >= max(stop_count // 2, 2):
    first_end = None
    n = 0
    for j, m in enumerate(inside):  # end of the first long run
      n = n + 1 if m else 0
      if n >= max(stop_count // 2, 2):
        first_end = j
    after = slice(first_end + 1, None)
    left = ~inside[after]
    if left.any():
      moved = max(np.ptp(tp[first_end:]), np.ptp(to[first_end:]))
      if moved < 1.0:
        return "target_moved"
  if np.median(np.abs(e_t)) <= 1.5 * tol:
    return "noise_broke_run"
  return "far_at_cap"


def classify(ds, eta_target: float, tol: float, stop_count: int, bounds, tail: int = 10) -> np.ndarray:
  """One class (`CLASSES`) per subject of a study dataset."""
  n = ds.sizes["subject"]
  rej = np.zeros(n)
  if "policy_updates" in ds:
    bad = ds["rejected_policy_updates"].values + ds["unstable_policy_updates"].values
    tot = bad + ds["policy_updates"].values
    rej = np.where(tot > 0, bad / np.maximum(tot, 1), 0.0)
  fell = ds["fell"].values.astype(bool) if "fell" in ds else np.zeros(n, bool)
  return np.array([FELL if fell[s] and not bool(ds["converged"].values[s]) else
                   classify_one(ds["eta"].values[s], ds["t_peak"].values[s], ds["t_offset"].values[s],
                                bool(ds["converged"].values[s]), eta_target, tol, stop_count, bounds,
                                float(rej[s]), tail) for s in range(n)])


def table(classes, models, walker: bool = False) -> dict:
  """{model or "all": {class: count}} with every class listed (zeros included; `fell` for a walker
  study)."""
  names = CLASSES + ((FELL,) if walker else ())
  out = {"all": {c: int(np.sum(classes == c)) for c in names}}
  for m in np.unique(models):
    out[str(m)] = {c: int(np.sum((classes == c) & (models == m))) for c in names}
  return out
