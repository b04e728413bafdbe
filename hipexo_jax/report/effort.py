"""Where a subject's effort is lowest on a measured landscape grid, and what the η_t target gives up
(NumPy; grids from `experiment.landscapes.run`).

- `optimum`: the grid cell of lowest effort, refined by a local quadratic: the full quadratic
  f(p, o) = c + b·x + ½ xᵀAx (6 coefficients) fitted by least squares to the valid cells of the
  3 × 3 neighbourhood of the best cell (at least 6 cells), minimized over that neighbourhood's
  box intersected with the bounds and the minimum gap (on a 0.25 % lattice, so that a saddle or a
  concave fit still gives the box's best point, never an extrapolation). Where the fit has fewer
  than 6 valid cells, the grid cell stands. The refined value is the quadratic's, not a
  measurement (`optimum` also returns the grid minimum): clipped to [min − s, min], s the spread
  of the fitted cells' values, so that it is never above a measured cell nor an extrapolation
  below the neighbourhood's range.
- `at`: a grid's value at any timing inside it, bilinear between the four cells around it, the
  weights renormalized over those that are valid (at the minimum-gap edge some are not).
- `proxy_gap`: per subject, the effort at zero torque, at the η_t contour point nearest the
  reference timing, at the contour's best point, at given timings (a personalizer's converged
  ones), and at the optimum; and the share of the available reduction (zero − optimum) that each
  captures: (zero − at) / (zero − optimum).
"""

import numpy as np

from hipexo_jax.report.contour import REFERENCE_PCT, contour_points

LATTICE_PCT = 0.25


def at(grid, peaks, offsets, t) -> float:
  """Bilinear value of `grid` (rows = peaks) at timing t = (peak, offset) %, over the valid corners
  of the cell that holds t; NaN outside the grid or where no corner is valid."""
  peaks, offsets = np.asarray(peaks, float), np.asarray(offsets, float)
  p, o = float(t[0]), float(t[1])
  if not (peaks[0] - 1e-9 <= p <= peaks[-1] + 1e-9 and offsets[0] - 1e-9 <= o <= offsets[-1] + 1e-9):
    return np.nan
  i = int(np.clip(np.searchsorted(peaks, p) - 1, 0, len(peaks) - 2))
  k = int(np.clip(np.searchsorted(offsets, o) - 1, 0, len(offsets) - 2))
  u = (p - peaks[i]) / (peaks[i + 1] - peaks[i])
  v = (o - offsets[k]) / (offsets[k + 1] - offsets[k])
  w = np.array([(1 - u) * (1 - v), (1 - u) * v, u * (1 - v), u * v])
  g = np.array([grid[i, k], grid[i, k + 1], grid[i + 1, k], grid[i + 1, k + 1]], float)
  ok = np.isfinite(g) & (w > 1e-12)
  if not ok.any():
    return np.nan
  return float(np.sum(w[ok] * g[ok]) / np.sum(w[ok]))


def _features(x):
  p, o = x[:, 0], x[:, 1]
  return np.stack([np.ones_like(p), p, o, p * p, p * o, o * o], -1)


def optimum(grid, peaks, offsets, min_gap_pct: float = 5.0) -> dict:
  """The lowest-effort timing of one subject's grid (module docstring): `grid_t`, `grid_value`,
  `t` (refined), `value` (refined), `refined` (whether the quadratic was used), `at_bound`
  (the refined point on a bound of the timing square or the minimum gap, within the lattice)."""
  peaks, offsets = np.asarray(peaks, float), np.asarray(offsets, float)
  if not np.any(np.isfinite(grid)):
    nan2 = np.array([np.nan, np.nan])
    return {"grid_t": nan2, "grid_value": np.nan, "t": nan2, "value": np.nan, "refined": False, "at_bound": False}
  i, k = np.unravel_index(np.nanargmin(grid), grid.shape)
  grid_t, grid_v = np.array([peaks[i], offsets[k]]), float(grid[i, k])
  ii, kk = range(max(i - 1, 0), min(i + 2, len(peaks))), range(max(k - 1, 0), min(k + 2, len(offsets)))
  pts = np.array([(peaks[a], offsets[b]) for a in ii for b in kk if np.isfinite(grid[a, b])])
  vals = np.array([grid[a, b] for a in ii for b in kk if np.isfinite(grid[a, b])])
  t, value, refined = grid_t, grid_v, False
  if len(pts) >= 6:
    scale = np.array([peaks[-1] - peaks[0], offsets[-1] - offsets[0]])
    centre = grid_t
    z = (pts - centre) / scale
    coef, *_ = np.linalg.lstsq(_features(z), vals, rcond=None)
    lp = np.arange(peaks[min(ii)], peaks[max(ii)] + 1e-9, LATTICE_PCT)
    lo = np.arange(offsets[min(kk)], offsets[max(kk)] + 1e-9, LATTICE_PCT)
    cand = np.array([(a, b) for a in lp for b in lo if b - a >= min_gap_pct - 1e-9])
    f = _features((cand - centre) / scale) @ coef
    j = int(np.argmin(f))
    t, value, refined = cand[j], float(np.clip(f[j], grid_v - (vals.max() - vals.min()), grid_v)), True
  lim = LATTICE_PCT / 2
  at_bound = bool(abs(t[0] - peaks[0]) < lim or abs(t[0] - peaks[-1]) < lim or abs(t[1] - offsets[0]) < lim
                  or abs(t[1] - offsets[-1]) < lim or abs((t[1] - t[0]) - min_gap_pct) < lim)
  return {"grid_t": grid_t, "grid_value": grid_v, "t": np.asarray(t, float), "value": value, "refined": refined,
          "at_bound": at_bound}


def share(zero, value, best):
  """(zero − value) / (zero − best): the share of the available reduction a timing captures
  (1 at the optimum, 0 at zero-torque cost, negative where it costs more than zero torque); NaN
  where nothing is available (zero <= best)."""
  zero, value, best = (np.asarray(x, float) for x in (zero, value, best))
  with np.errstate(all="ignore"):
    return np.where(zero - best > 0, (zero - value) / (zero - best), np.nan)


def proxy_gap(land: dict, key: str, zero, eta_target: float = 0.16, reference=REFERENCE_PCT,
              timings: dict | None = None, min_gap_pct: float = 5.0) -> dict:
  """Per subject (arrays (n,)), for the effort grid `land[key]` (n, peaks, offsets) and the
  zero-torque effort `zero` (n,): `zero`, `optimum` (refined value) with `optimum_t_peak`/
  `optimum_t_offset`, `optimum_at_bound`, `grid_optimum`; `contour` (at the η_t contour point
  nearest `reference`) and `contour_best` (lowest along the contour), NaN where η_t is not
  reachable; for each name in `timings` ({name: (n, 2) timings}) the value there; and
  `share_<name>` for contour, contour_best and each timing."""
  peaks, offsets = land["peak_pct"], land["offset_pct"]
  grids, eta = np.asarray(land[key], float), np.asarray(land["eta"], float)
  n = grids.shape[0]
  out = {"zero": np.asarray(zero, float)}
  for name in ("optimum", "optimum_t_peak", "optimum_t_offset", "grid_optimum", "contour", "contour_best",
               "contour_t_peak", "contour_t_offset"):
    out[name] = np.full(n, np.nan)
  out["optimum_at_bound"] = np.zeros(n, bool)
  for name, tt in (timings or {}).items():
    out[name] = np.array([at(grids[s], peaks, offsets, tt[s]) if np.all(np.isfinite(tt[s])) else np.nan
                          for s in range(n)])
  for s in range(n):
    opt = optimum(grids[s], peaks, offsets, min_gap_pct)
    out["optimum"][s], out["grid_optimum"][s] = opt["value"], opt["grid_value"]
    out["optimum_t_peak"][s], out["optimum_t_offset"][s] = opt["t"]
    out["optimum_at_bound"][s] = opt["at_bound"]
    c = contour_points(eta[s], peaks, offsets, eta_target)
    if len(c):
      vals = np.array([at(grids[s], peaks, offsets, p) for p in c])
      near = int(np.argmin(np.hypot(c[:, 0] - reference[0], c[:, 1] - reference[1])))
      out["contour"][s], out["contour_best"][s] = vals[near], np.nanmin(vals)
      out["contour_t_peak"][s], out["contour_t_offset"][s] = c[near]
  for name in ("contour", "contour_best", *(timings or {})):
    out[f"share_{name}"] = share(out["zero"], out[name], out["optimum"])
  return out


def tracked(land: dict, key: str, target: float, reference=REFERENCE_PCT) -> np.ndarray:
  """Per subject, the effort where a personalizer that holds η at `target` ends up: the contour
  point nearest `reference` where the contour exists; where it does not, the valid grid cell of η
  nearest the target (the bound it runs into)."""
  peaks, offsets = land["peak_pct"], land["offset_pct"]
  grids, eta = np.asarray(land[key], float), np.asarray(land["eta"], float)
  out = np.full(grids.shape[0], np.nan)
  for s in range(grids.shape[0]):
    c = contour_points(eta[s], peaks, offsets, target)
    if len(c):
      t = c[int(np.argmin(np.hypot(c[:, 0] - reference[0], c[:, 1] - reference[1])))]
      out[s] = at(grids[s], peaks, offsets, t)
    elif np.any(np.isfinite(eta[s])):
      out[s] = grids[s].flat[np.nanargmin(np.abs(eta[s] - target))]
  return out


def target_sweep(land: dict, key: str, zero, targets, reference=REFERENCE_PCT) -> dict:
  """For each η target: the median over subjects of the share of the available reduction captured
  where an η tracker ends up (`tracked`), and the fraction of subjects that can reach it;
  `best_target`: the target of the largest median share; `best_reachable_target`: the same among
  the targets at least `REACH` of the subjects can reach (a target below everyone's reach is not
  one a stopping rule can hold: the tracker only runs into a bound), NaN if none."""
  best = np.array([optimum(g, land["peak_pct"], land["offset_pct"])["value"] for g in np.asarray(land[key], float)])
  shares = np.stack([share(zero, tracked(land, key, t, reference), best) for t in targets])  # (targets, n)
  eta = np.asarray(land["eta"], float)
  reach = np.array([[np.nanmin(e) <= t <= np.nanmax(e) for e in eta] for t in targets])
  med = np.nanmedian(shares, axis=1)
  ok = reach.mean(1) >= REACH
  best_ok = float(np.asarray(targets)[ok][int(np.nanargmax(med[ok]))]) if ok.any() else float("nan")
  return {"targets": np.asarray(targets, float), "median_share": med, "shares": shares,
          "reachable_fraction": reach.mean(1), "best_target": float(np.asarray(targets)[int(np.nanargmax(med))]),
          "best_reachable_target": best_ok}


REACH = 0.5  # `target_sweep`: the fraction of subjects that must be able to reach a target


def eta_at_optimum(land: dict, key: str) -> np.ndarray:
  """Per subject, η at its effort optimum (`optimum`, refined), bilinear on the η grid: the target
  that would lead an η tracker there."""
  peaks, offsets = land["peak_pct"], land["offset_pct"]
  out = []
  for g, e in zip(np.asarray(land[key], float), np.asarray(land["eta"], float)):
    out.append(at(e, peaks, offsets, optimum(g, peaks, offsets)["t"]))
  return np.array(out)


def predictability(y, features: dict, folds: int = 10, seed: int = 0) -> dict:
  """Whether y (per subject) follows from `features` ({name: (n,)}): ordinary least squares on the
  standardized features with an intercept, scored by `folds`-fold cross-validated R² (1 − SSE of
  the held-out predictions / SSE about the training folds' means); also the in-sample R² and each
  feature's standardized coefficient. R² near 0 or below: the features do not predict y."""
  y = np.asarray(y, float)
  X = np.stack([np.asarray(v, float) for v in features.values()], -1)
  ok = np.isfinite(y) & np.all(np.isfinite(X), -1)
  y, X = y[ok], X[ok]
  n = len(y)
  if n < max(folds, X.shape[1] + 2):
    return {"subjects": int(n), "cv_r2": np.nan, "r2": np.nan, "coefficients": {},
            "cv_predictions": np.full(len(ok), np.nan)}
  Z = (X - X.mean(0)) / np.where(X.std(0) > 0, X.std(0), 1.0)
  A = np.column_stack([np.ones(n), Z])
  order = np.random.default_rng(seed).permutation(n)
  pred = np.empty(n)
  base = np.empty(n)
  for f in range(folds):
    test = order[f::folds]
    train = np.setdiff1d(order, test)
    coef, *_ = np.linalg.lstsq(A[train], y[train], rcond=None)
    pred[test] = A[test] @ coef
    base[test] = y[train].mean()
  coef, *_ = np.linalg.lstsq(A, y, rcond=None)
  sse = lambda p: float(np.sum((y - p) ** 2))
  held_out = np.full(len(ok), np.nan)
  held_out[ok] = pred
  r2 = lambda p, ref: 1 - sse(p) / sse(ref) if sse(ref) > 0 else np.nan  # undefined where y does not vary
  return {"subjects": int(n), "cv_r2": r2(pred, base), "r2": r2(A @ coef, np.full(n, y.mean())),
          "coefficients": {k: float(c) for k, c in zip(features, coef[1:])}, "cv_predictions": held_out}


def gap_summary(ds, measure: str, mask) -> dict:
  """Medians over the subjects in `mask` of what a landscape dataset says of effort `measure`."""
  def med(name, sel=None):
    v = ds[f"{measure}_{name}"].values[mask if sel is None else mask & sel]
    v = v[np.isfinite(v)]
    return float(np.median(v)) if len(v) else None
  with np.errstate(all="ignore"):
    red = 1.0 - ds[f"{measure}_optimum"].values / ds[f"{measure}_zero"].values
    red_c = 1.0 - ds[f"{measure}_contour"].values / ds[f"{measure}_zero"].values
  finite = lambda v: v[mask & np.isfinite(v)]
  return {
    "median_optimum_reduction": float(np.median(finite(red))) if finite(red).size else None,
    "median_contour_reduction": float(np.median(finite(red_c))) if finite(red_c).size else None,
    "median_share_at_contour": med("share_contour"),
    "median_share_at_best_contour_point": med("share_contour_best"),
    "optimum_at_bound_fraction": float(ds[f"{measure}_optimum_at_bound"].values[mask].mean()) if mask.any() else None,
    "median_optimum_t_peak": med("optimum_t_peak"),
    "median_optimum_t_offset": med("optimum_t_offset"),
  }


def population_summary(ds, measures) -> dict:
  """What a population's landscape dataset (`experiment.landscapes.population`) says, as medians:
  how many can reach eta_t inside the bounds, how steady a window is there, how far the contour lies
  from the paper's timing, the zero-torque cost, and per effort measure in `measures` its
  `gap_summary` over everyone."""
  reach = ds["reachable"].values.astype(bool)
  everyone = np.ones_like(reach)
  mass = ds["body_mass_kg"].values
  return {
    "subjects": int(ds.sizes["subject"]),
    "reachable_fraction": float(reach.mean()),
    "median_p_hold_reachable": float(np.nanmedian(ds["p_hold"].values[reach])) if reach.any() else None,
    "median_window_sd_reachable": float(np.nanmedian(ds["window_sd_near"].values[reach])) if reach.any() else None,
    "median_distance_from_generic_pct": float(np.nanmedian(ds["distance_pct"].values[reach])) if reach.any() else None,
    "median_zero_torque_metabolic_w_kg": float(np.median(ds["zero_metabolic_w"].values / mass)),
    **{measure: gap_summary(ds, measure, everyone) for measure in measures},
  }


def landscape_effort(land, eta_target: float = 0.16) -> dict:
  """One subject's effort analysis of `evaluate.landscape`'s grids: per measure
  its zero-torque value, optimum (grid and refined) and the value at the eta_t contour point
  nearest (25, 35) %."""
  out = {}
  for measure, key, zkey in (("metabolic", "metabolic_w", "metabolic_w"), ("extensor", "human_effort", "human_effort")):
    one = {k: np.asarray(v)[None] for k, v in land.items() if k not in ("peak_pct", "offset_pct", "zero_torque")}
    one.update(peak_pct=np.asarray(land["peak_pct"], float), offset_pct=np.asarray(land["offset_pct"], float))
    g = proxy_gap(one, key, [land["zero_torque"][zkey]], eta_target)
    out[measure] = {k: (bool(v[0]) if v.dtype == bool else float(v[0])) for k, v in g.items()}
  return out
