"""Per-subject η landscapes of a population, and what they say about each subject's target.

`run(subjects, ...)` walks every subject at every valid timing of a grid (t_offset − t_peak >=
the protocol's minimum gap) in assisted mode, with the adaptation model off, as lanes of one
batched run (lane = subject × grid cell; lane (i, c) uses PRNG stream fold_in(key(seed),
subject_id · n_cells + c), so a subject's landscape does not depend on the batch). Per subject
and cell: the mean η over `n_cycles` cycles, the window-to-window standard deviation of η̄ over
windows of `window_cycles` cycles, the peak positive power and the human's effort.

Per subject (`analyze`, NumPy):
- the η_t contour inside the bounds: the points where η crosses η_t along the grid's edges
  (linear interpolation between neighbouring valid cells);
- `reachable`: the contour exists (some valid cell at or above η_t and some at or below);
- the contour point nearest to a reference timing (default the generic timing (25, 35) %), and the
  local slope of η there (∂η/∂t_peak, ∂η/∂t_offset, per %, from the grid by bilinear
  interpolation of the cell-wise finite differences);
- the window-to-window SD of η̄ at the nearest grid cell, and `p_hold`: the probability that
  `stop_count` consecutive windows all fall within ±tol of η_t when the timing sits exactly on the
  contour and the windows are independent Normal(η_t, sd²) — the ceiling that window noise alone
  puts on the stopping rule (what the windows' correlation does to it is not in this number).
"""

import dataclasses
import json
import math
from typing import Sequence

import numpy as np

from hipexo_jax import batch as batch_lib, evaluate, profile
from hipexo_jax.subjects import Subject
from hipexo_jax.validation import check_range

PEAKS_PCT = (15.0, 20.0, 25.0, 30.0, 35.0, 40.0)
OFFSETS_PCT = (30.0, 35.0, 40.0, 45.0, 50.0, 55.0)
REFERENCE_PCT = (25.0, 35.0)  # the generic timing (`personalizers.FixedConfig`)


def cells(peaks=PEAKS_PCT, offsets=OFFSETS_PCT, min_gap_pct: float = 5.0) -> list:
  """(peak index, offset index) of the valid grid cells: t_offset − t_peak >= min_gap_pct."""
  return [(i, k) for i, p in enumerate(peaks) for k, o in enumerate(offsets) if o - p >= min_gap_pct - 1e-9]


def run(subjects: Sequence[Subject], subject_ids=None, seed: int = 0, peaks=PEAKS_PCT, offsets=OFFSETS_PCT,
        n_cycles: int = 20, window_cycles: int = 5, warmup_cycles: int = 5, min_gap_pct: float = 5.0,
        ctrl=None, adapted: bool = False, progress=None) -> dict:
  """Grids (subject, peak, offset) of η (mean), η̄'s window SD, peak power (W) and effort (N·m),
  NaN at invalid cells. Events are off; so is the adaptation model, unless `adapted` (then each
  cell is measured after `warmup_cycles` of walking at it with the subject's own model)."""
  n = len(subjects)
  if n < 1:
    raise ValueError("subjects: need at least 1 subject")
  if not isinstance(window_cycles, int) or window_cycles < 1 or n_cycles < 2 * window_cycles:
    raise ValueError(f"window_cycles={window_cycles!r} is not allowed: an integer >= 1 with at least two "
                     f"windows in cycles={n_cycles!r}")
  for p in peaks:
    check_range("peaks", p, *profile.PEAK_BOUNDS_PCT)
  for o in offsets:
    check_range("offsets", o, *profile.OFFSET_BOUNDS_PCT)
  ids = np.arange(n) if subject_ids is None else np.asarray(subject_ids)
  grid = cells(peaks, offsets, min_gap_pct)
  if not grid:
    raise ValueError("peaks, offsets: no valid timing in the grid")
  batch_lib.check_size(n * len(grid), f"subjects × grid cells ({n} × {len(grid)})")
  still = [dataclasses.replace(s, event_time_s=math.inf, **({} if adapted else {"adaptation": "none"}))
           for s in subjects]
  lanes = [(i, c) for i in range(n) for c in range(len(grid))]
  timing = np.array([(peaks[grid[c][0]], offsets[grid[c][1]]) for _, c in lanes], np.float32)
  r = evaluate.simulate([still[i] for i, _ in lanes], "assist", timing_pct=timing, n_cycles=n_cycles,
                        warmup_cycles=warmup_cycles, seed=seed, ctrl=ctrl,
                        subject_ids=[int(ids[i]) * len(grid) + c for i, c in lanes], progress=progress)
  n_w = n_cycles // window_cycles
  shape = (n, len(peaks), len(offsets))
  out = {k: np.full(shape, np.nan) for k in ("eta", "window_sd", "peak_positive_power_w", "human_effort_nm")}
  for j, (i, c) in enumerate(lanes):
    pi, oi = grid[c]
    eta = r["eta"][j, 0]
    out["eta"][i, pi, oi] = np.mean(eta)
    out["window_sd"][i, pi, oi] = np.std(eta[:n_w * window_cycles].reshape(n_w, window_cycles).mean(-1), ddof=1)
    out["peak_positive_power_w"][i, pi, oi] = np.mean(r["peak_power_w"][j, 0])
    out["human_effort_nm"][i, pi, oi] = np.mean(r["effort_rms_nm"][j, 0])
  return {"peak_pct": np.asarray(peaks, float), "offset_pct": np.asarray(offsets, float), **out}


def contour_points(eta, peaks, offsets, target: float) -> np.ndarray:
  """(K, 2) timings where the grid's η crosses `target` along the edges between neighbouring
  valid (finite) cells, by linear interpolation; a cell exactly at the target counts once."""
  pts = []
  for i in range(len(peaks)):
    for k in range(len(offsets)):
      e = eta[i, k]
      if not np.isfinite(e):
        continue
      if e == target:
        pts.append((peaks[i], offsets[k]))
        continue
      for di, dk in ((1, 0), (0, 1)):
        j, m = i + di, k + dk
        if j >= len(peaks) or m >= len(offsets) or not np.isfinite(eta[j, m]) or eta[j, m] == target:
          continue
        if (e - target) * (eta[j, m] - target) < 0:
          a = (target - e) / (eta[j, m] - e)
          pts.append((peaks[i] + a * (peaks[j] - peaks[i]), offsets[k] + a * (offsets[m] - offsets[k])))
  return np.array(pts, float).reshape(-1, 2)


def slope_at(eta, peaks, offsets, t) -> np.ndarray:
  """(∂η/∂t_peak, ∂η/∂t_offset) per %, at timing t: the one-sided differences of the grid cell
  that holds t (its corners that are valid), averaged."""
  peaks, offsets = np.asarray(peaks), np.asarray(offsets)
  i = int(np.clip(np.searchsorted(peaks, t[0]) - 1, 0, len(peaks) - 2))
  k = int(np.clip(np.searchsorted(offsets, t[1]) - 1, 0, len(offsets) - 2))
  dp = [(eta[i + 1, m] - eta[i, m]) / (peaks[i + 1] - peaks[i]) for m in (k, k + 1)]
  do = [(eta[j, k + 1] - eta[j, k]) / (offsets[k + 1] - offsets[k]) for j in (i, i + 1)]
  f = lambda v: float(np.nanmean(v)) if np.any(np.isfinite(v)) else np.nan
  return np.array([f(dp), f(do)])


def p_hold(sd: float, tol: float, count: int) -> float:
  """P(`count` independent Normal(η_t, sd²) windows all within ±tol of η_t)."""
  if not np.isfinite(sd):
    return np.nan
  if sd <= 0:
    return 1.0
  return math.erf(tol / (sd * math.sqrt(2))) ** count


def analyze(land: dict, eta_target: float = 0.16, tol: float = 0.01, count: int = 10,
            reference=REFERENCE_PCT) -> dict:
  """Per-subject arrays from `run`'s grids (module docstring); contour points padded with NaN to
  the grid's edge count."""
  peaks, offsets = land["peak_pct"], land["offset_pct"]
  n = land["eta"].shape[0]
  k_max = 2 * len(peaks) * len(offsets)
  pts = np.full((n, k_max, 2), np.nan)
  out = {k: np.full(n, np.nan) for k in ("near_t_peak", "near_t_offset", "slope_peak", "slope_offset",
                                          "window_sd_near", "p_hold", "distance_pct")}
  out["reachable"] = np.zeros(n, bool)
  out["closest_eta"] = np.full(n, np.nan)
  for s in range(n):
    eta = land["eta"][s]
    c = contour_points(eta, peaks, offsets, eta_target)
    pts[s, :len(c)] = c
    out["closest_eta"][s] = eta.flat[np.nanargmin(np.abs(eta - eta_target))]
    if len(c) == 0:
      continue
    out["reachable"][s] = True
    d = np.hypot(c[:, 0] - reference[0], c[:, 1] - reference[1])
    t = c[np.argmin(d)]
    out["near_t_peak"][s], out["near_t_offset"][s], out["distance_pct"][s] = t[0], t[1], d.min()
    out["slope_peak"][s], out["slope_offset"][s] = slope_at(eta, peaks, offsets, t)
    i, k = int(np.argmin(np.abs(peaks - t[0]))), int(np.argmin(np.abs(offsets - t[1])))
    sd = land["window_sd"][s, i, k]
    if not np.isfinite(sd):  # the nearest grid point is invalid: the nearest valid one
      sds = land["window_sd"][s]
      dd = np.hypot(*np.meshgrid(peaks - t[0], offsets - t[1], indexing="ij"))
      sd = sds.flat[np.nanargmin(np.where(np.isfinite(sds), dd, np.nan))]
    out["window_sd_near"][s] = sd
    out["p_hold"][s] = p_hold(float(sd), tol, count)
  out["contour_t_peak"], out["contour_t_offset"] = pts[..., 0], pts[..., 1]
  return out


def population(preset: str = "adults", n: int = 16, seed: int = 0, chunk_size: int = 8, n_cycles: int = 20,
               window_cycles: int = 5, eta_target: float = 0.16, tol: float = 0.01, count: int = 10,
               adaptation: str = "mixed", progress: bool = True, ctrl=None):
  """The landscapes of subjects 0..n-1 of a population preset, analysed, as one xarray dataset
  (dims subject, peak, offset, point). Subjects run `chunk_size` at a time (× the grid's cells as
  lanes); the subject's sampled adaptation model is recorded (it is off while measuring)."""
  import xarray as xr
  from hipexo_jax import population as population_lib, runtime
  import hipexo_jax
  for name, v in (("subjects", n), ("chunk_size", chunk_size)):
    if not isinstance(v, int) or isinstance(v, bool) or v < 1:
      raise ValueError(f"{name}={v!r} is not allowed: must be an integer >= 1")
  batch_lib.check_size(min(chunk_size, n) * len(cells()), f"chunk_size × grid cells ({min(chunk_size, n)} × {len(cells())})")
  subs, meta = population_lib.sample(preset, n, seed, adaptation=adaptation)
  parts = []
  starts = range(0, n, chunk_size)
  from hipexo_jax import progress as progress_lib
  bar = progress_lib.study_bar(progress, len(starts), desc="landscapes")
  for a in starts:
    chunk = subs[a:a + chunk_size]
    pad = chunk_size - len(chunk)  # one compiled shape for every chunk
    ids = list(meta["subject_id"][a:a + chunk_size])
    if bar is not None:
      bar.chunk_started(chunk_size * len(cells()))
    r = run(chunk + [chunk[-1]] * pad, ids + [ids[-1]] * pad, seed=seed, n_cycles=n_cycles,
            window_cycles=window_cycles, ctrl=ctrl, progress=bar)
    parts.append({k: (v[:len(chunk)] if k not in ("peak_pct", "offset_pct") else v) for k, v in r.items()})
    if bar is not None:
      bar.chunk_done()
  if bar is not None:
    bar.close()
  land = {k: (parts[0][k] if k in ("peak_pct", "offset_pct") else np.concatenate([p[k] for p in parts]))
          for k in parts[0]}
  an = analyze(land, eta_target, tol, count)
  grid3 = ("subject", "peak", "offset")
  data = {k: (grid3, land[k].astype(np.float32)) for k in ("eta", "window_sd", "peak_positive_power_w", "human_effort_nm")}
  for k, v in an.items():
    data[k] = (("subject", "point"), v.astype(np.float32)) if v.ndim == 2 else (("subject",), v)
  data["reachable"] = (("subject",), an["reachable"].astype(np.int32))
  for k in ("body_mass_kg", "height_m", "speed_mps", "stride_s"):
    data[k] = (("subject",), np.array([getattr(s, k) for s in subs]))
  data["adaptation_model"] = (("subject",), np.array([s.adaptation for s in subs]).astype(str))
  data["male"] = (("subject",), meta["male"].astype(np.int32))
  ds = xr.Dataset(data, coords={"subject": meta["subject_id"].astype(np.int32), "peak": land["peak_pct"],
                                "offset": land["offset_pct"], "point": np.arange(an["contour_t_peak"].shape[1])})
  ds.attrs.update({"title": "hipexo_jax population landscapes", "preset": preset, "seed": seed,
                   "config": json.dumps({"preset": preset, "subjects": n, "seed": seed, "adaptation": adaptation,
                                         "n_cycles": n_cycles, "window_cycles": window_cycles,
                                         "eta_target": eta_target, "tol": tol, "count": count,
                                         "reference_pct": list(REFERENCE_PCT), "ctrl": ctrl or {}}),
                   "version": hipexo_jax.__version__, "git_commit": runtime.git_commit(),
                   "units": "timings % of gait cycle; power W; effort N·m; slopes per %"})
  return ds


def plot(ds, path, max_subjects: int = 12):
  """η_t contours of a sample of subjects over the timing square (colour: body mass), and the
  reachable fraction against body mass, speed and the subject's adaptation model."""
  from hipexo_jax import report
  plt = report.pyplot()
  if plt is None:
    return None
  target = float(json.loads(ds.attrs["config"])["eta_target"])
  fig, ax = plt.subplots(1, 4, figsize=(17, 4))
  peaks, offsets = ds["peak"].values, ds["offset"].values
  mass = ds["body_mass_kg"].values
  cmap = plt.get_cmap("viridis")
  norm = plt.Normalize(np.nanmin(mass), max(np.nanmax(mass), np.nanmin(mass) + 1))
  for s in range(min(max_subjects, ds.sizes["subject"])):
    eta = ds["eta"].values[s]
    if np.nanmin(eta) <= target <= np.nanmax(eta):
      ax[0].contour(offsets, peaks, np.where(np.isfinite(eta), eta, np.nan), levels=[target],
                    colors=[cmap(norm(mass[s]))], linewidths=1.2)
  ax[0].scatter([REFERENCE_PCT[1]], [REFERENCE_PCT[0]], marker="x", color="k", label="generic (25, 35) %")
  ax[0].set_xlabel("t_offset (% of gait cycle)")
  ax[0].set_ylabel("t_peak (% of gait cycle)")
  ax[0].set_title(f"η = {target:g} contours (colour: body mass)")
  ax[0].legend(loc="lower right", fontsize=8)
  fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap=cmap), ax=ax[0], label="body mass (kg)")
  reach = ds["reachable"].values.astype(bool)
  for a, key, label in ((ax[1], "body_mass_kg", "body mass (kg)"), (ax[2], "speed_mps", "speed (m/s)")):
    x = ds[key].values
    edges = np.unique(np.quantile(x, np.linspace(0, 1, 5)))
    idx = np.clip(np.digitize(x, edges[1:-1]), 0, len(edges) - 2)
    frac = [reach[idx == b].mean() if np.any(idx == b) else np.nan for b in range(len(edges) - 1)]
    cnt = [int(np.sum(idx == b)) for b in range(len(edges) - 1)]
    mids = 0.5 * (edges[:-1] + edges[1:])
    a.bar(mids, frac, width=0.8 * np.diff(edges), edgecolor="k")
    for m, f, c in zip(mids, frac, cnt):
      a.text(m, (f if np.isfinite(f) else 0) + 0.02, f"n={c}", ha="center", fontsize=8)
    a.set_ylim(0, 1.1)
    a.set_xlabel(label + " (quartile bins)")
    a.set_ylabel("fraction with η_t reachable in the bounds")
  models = sorted(set(ds["adaptation_model"].values))
  am = ds["adaptation_model"].values
  ax[3].bar(models, [reach[am == m].mean() for m in models], edgecolor="k")
  for j, m in enumerate(models):
    ax[3].text(j, reach[am == m].mean() + 0.02, f"n={int(np.sum(am == m))}", ha="center", fontsize=8)
  ax[3].set_ylim(0, 1.1)
  ax[3].set_ylabel("fraction reachable")
  ax[3].set_title("by adaptation model (off while measured)", fontsize=10)
  fig.suptitle(f"η landscapes of {ds.sizes['subject']} {ds.attrs['preset']} subjects (seed {ds.attrs['seed']}): "
               f"{reach.mean():.0%} can reach η_t = {target:g} inside the timing bounds")
  return report.save(fig, path)
