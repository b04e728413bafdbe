"""Statistics of population results: intervals of success rates, paired comparisons of two methods
on the same subjects, Holm's adjustment of a family, and the stopping rule's time read off records."""

import math

import numpy as np
from scipy import stats


def wilson(k: int, n: int, level: float = 0.95):
  """The Wilson score interval of a binomial proportion k / n (SciPy's `binomtest(...).proportion_ci`);
  NaNs for n = 0."""
  if n == 0:
    return (math.nan, math.nan)
  ci = stats.binomtest(int(k), int(n)).proportion_ci(level, method="wilson")
  return (float(ci.low), float(ci.high))


def median_ci(x, level: float = 0.95):
  """(median, low, high): the sample median of the finite values of x and its distribution-free
  interval from the order statistics (SciPy's `quantile_test(...).confidence_interval`, the
  binomial argument of the sign test); NaNs for no values, the interval NaN for fewer than 2."""
  x = np.asarray(x, float)
  x = x[np.isfinite(x)]
  if len(x) == 0:
    return (math.nan, math.nan, math.nan)
  m = float(np.median(x))
  if len(x) < 2:
    return (m, math.nan, math.nan)
  ci = stats.quantile_test(x, q=m, p=0.5).confidence_interval(level)
  return (m, float(ci.low), float(ci.high))


def paired(base_converged, converged, base_time_s=None, time_s=None) -> dict:
  """Two personalizers (or settings) on the same subjects, subject by subject: `converged` against
  `base_converged` (bool arrays, one entry per subject, in the same order).

  Success: the discordant counts (`gained`: converged here only, `lost`: in the base only), the
  difference of the success rates, McNemar's exact test (two-sided binomial test of `gained` among
  the discordant pairs, p = 0.5) and a 95 % interval of the difference conditional on the number of
  discordant pairs: (g + l)/n · (2θ − 1) over θ's Clopper–Pearson interval. Paired, this is far
  more sensitive than comparing two Wilson intervals: subjects that every setting fails (or
  passes) carry no information about the difference, and they do not widen it.

  Time (given both times, s): on the subjects that converged in both, the median of the paired
  differences (this minus the base) and Wilcoxon's signed-rank p; None where fewer than 2 differ."""
  a, b = np.asarray(base_converged, bool), np.asarray(converged, bool)
  if a.shape != b.shape or a.ndim != 1:
    raise ValueError(f"converged: shape {b.shape} is not allowed: must equal base_converged's {a.shape}, one axis")
  n, gained, lost = len(a), int((b & ~a).sum()), int((a & ~b).sum())
  out = {"subjects": n, "gained": gained, "lost": lost, "difference": float(b.mean() - a.mean()) if n else math.nan}
  k = gained + lost
  if k == 0:
    out.update(p_mcnemar=1.0, difference_ci95=(0.0, 0.0))
  else:
    t = stats.binomtest(gained, k, 0.5)
    ci = t.proportion_ci(0.95, method="exact")
    out.update(p_mcnemar=float(t.pvalue), difference_ci95=(k / n * (2 * ci.low - 1), k / n * (2 * ci.high - 1)))
  if base_time_s is not None and time_s is not None:
    both = a & b
    d = np.asarray(time_s, float)[both] - np.asarray(base_time_s, float)[both]
    out["time_both_converged"] = int(both.sum())
    out["median_time_difference_s"] = float(np.median(d)) if len(d) else None
    out["p_wilcoxon_time"] = float(stats.wilcoxon(d).pvalue) if np.count_nonzero(d) >= 2 else None
  return out


def paired_studies(base, ds) -> dict:
  """`paired` on two study datasets of the same subjects (their `subject` coordinates and bodies
  must be equal: a ValueError otherwise, since unpaired subjects make the paired test wrong)."""
  if not (np.array_equal(base["subject"].values, ds["subject"].values)
          and np.array_equal(base["body_mass_kg"].values, ds["body_mass_kg"].values)):
    raise ValueError(
      "subjects: the two studies are not on the same subjects; a paired comparison needs the same population"
    )
  return paired(
    base["converged"].values, ds["converged"].values, base["assisted_time_s"].values, ds["assisted_time_s"].values
  )


def adjust_family(comparisons: list) -> None:
  """Holm-adjusts a family of `paired` results in place: `p_holm` from `p_mcnemar` and, where the
  times were compared, `p_holm_time` from `p_wilcoxon_time` (a missing p counts as 1)."""
  for key, out in (("p_mcnemar", "p_holm"), ("p_wilcoxon_time", "p_holm_time")):
    if key == "p_wilcoxon_time" and not any(key in c for c in comparisons):
      continue
    for c, p in zip(comparisons, holm([1.0 if c.get(key) is None else c[key] for c in comparisons])):
      c[out] = p


def holm(pvalues) -> list:
  """Holm's step-down adjustment of a family of p-values (same order; each capped at 1): the k-th
  smallest is multiplied by (m − k + 1) and the results made non-decreasing in that order."""
  p = np.asarray(pvalues, float)
  order = np.argsort(p, kind="stable")
  adj = np.maximum.accumulate(np.minimum(1.0, p[order] * (len(p) - np.arange(len(p)))))
  out = np.empty_like(adj)
  out[order] = adj
  return [float(v) for v in out]


def hold_time(time_s, eta, eta_target: float, tol: float, count: int, after_s: float = -np.inf):
  """Per subject: the time of the action update that completes the first run of `count`
  consecutive updates with |η̄ − η_t| <= tol among the updates at or after `after_s` (the
  stopping rule's test, applied to recorded updates); NaN where none. Arrays (subject, update)."""
  time_s, eta = np.asarray(time_s, float), np.asarray(eta, float)
  after = np.broadcast_to(np.asarray(after_s, float).reshape(-1, 1) if np.ndim(after_s) else after_s,
                          time_s.shape)
  ok = (np.abs(eta - eta_target) <= tol) & (time_s >= after) & np.isfinite(time_s)
  # Length of the run of consecutive ok updates ending at each update (vectorized over subjects).
  c = np.cumsum(ok, 1)
  run = c - np.maximum.accumulate(np.where(ok, 0, c), 1)
  hit = run >= count
  first = np.argmax(hit, 1)
  return np.where(hit.any(1), time_s[np.arange(len(first)), first], np.nan)
