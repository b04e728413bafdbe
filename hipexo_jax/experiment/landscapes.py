"""Per-subject η landscapes of a population, and what they say about each subject's target.

`run(subjects, ...)` walks every subject at every valid timing of a grid (t_offset − t_peak >=
the protocol's minimum gap) in assisted mode, with the adaptation model off, as lanes of one
batched run (lane = subject × grid cell; lane (i, c) uses PRNG stream fold_in(key(seed),
subject_id · n_cells + c), so a subject's landscape does not depend on the batch). Per subject
and cell: the mean η over `n_cycles` cycles, the window-to-window standard deviation of η̄ over
windows of `window_cycles` cycles, the peak positive power and the human's effort.

What each landscape says about the subject's target (the contour, its slope, the window noise)
is `report.contour.analyze`; `population` runs and analyses a preset population into one dataset.
"""

import dataclasses
import json
import math
from collections.abc import Sequence

import numpy as np

from hipexo_jax.core import progress as progress_lib
from hipexo_jax.core import runtime
from hipexo_jax.experiment import batch as batch_lib, evaluate
from hipexo_jax.people import population as population_lib
from hipexo_jax.physics import metrics, profile
from hipexo_jax.people.subjects import Subject
from hipexo_jax.core.validation import check_range
from hipexo_jax.report import effort
from hipexo_jax.report.contour import REFERENCE_PCT, analyze

PEAKS_PCT = (15.0, 20.0, 25.0, 30.0, 35.0, 40.0)
OFFSETS_PCT = (30.0, 35.0, 40.0, 45.0, 50.0, 55.0)


def cells(peaks=PEAKS_PCT, offsets=OFFSETS_PCT, min_gap_pct: float = 5.0) -> list:
  """(peak index, offset index) of the valid grid cells: t_offset − t_peak >= min_gap_pct."""
  return [(i, k) for i, p in enumerate(peaks) for k, o in enumerate(offsets) if o - p >= min_gap_pct - 1e-9]


GRIDS = ("eta", "window_sd", "peak_positive_power_w", "human_effort_nm", "metabolic_w", "gluteus_rms",
         "activation_sq", "flexor_rms_nm", "reserve_rms_nm")  # per (subject, peak, offset)
ZERO_STREAM = 1 << 30  # the zero-torque lane of subject id i uses PRNG stream fold_in(key(seed), ZERO_STREAM + i)


def run(subjects: Sequence[Subject], subject_ids=None, seed: int = 0, peaks=PEAKS_PCT, offsets=OFFSETS_PCT,
        n_cycles: int = 20, window_cycles: int = 5, warmup_cycles: int = 5, min_gap_pct: float = 5.0,
        ctrl=None, adapted: bool = False, progress=None) -> dict:
  """Grids (subject, peak, offset) of η (mean), η̄'s window SD, peak power (W), the human's hip
  extensor effort (N·m) and the muscles' cycle means (`metrics.MUSCLE_FIELDS`: metabolic power W,
  gluteus maximus activation RMS, Σa², flexor torque RMS, reserve RMS), NaN at invalid cells; and
  the same muscle means and extensor effort of each subject walking in zero-torque mode
  (`zero_<name>`, (subject,)), one more lane per subject. Events are off; so is the adaptation
  model, unless `adapted` (then each cell, and zero torque, is measured after `warmup_cycles` of
  walking at it with the subject's own model)."""
  n = len(subjects)
  if n < 1:
    raise ValueError("subjects: need at least 1 subject")
  if not isinstance(window_cycles, int) or window_cycles < 1 or n_cycles < 2 * window_cycles:
    raise ValueError(f"window_cycles={window_cycles!r} is not allowed: an integer >= 1 with at least two "
                     f"windows in cycles={n_cycles!r}")
  if not isinstance(warmup_cycles, int) or isinstance(warmup_cycles, bool) or not 1 <= warmup_cycles <= 2000:
    raise ValueError(f"warmup_cycles={warmup_cycles!r} is not allowed: must be an integer in [1, 2000]")
  for p in peaks:
    check_range("peaks", p, *profile.PEAK_BOUNDS_PCT)
  for o in offsets:
    check_range("offsets", o, *profile.OFFSET_BOUNDS_PCT)
  ids = np.arange(n) if subject_ids is None else np.asarray(subject_ids)
  grid = cells(peaks, offsets, min_gap_pct)
  if not grid:
    raise ValueError("peaks, offsets: no valid timing in the grid")
  batch_lib.check_size(n * (len(grid) + 1), f"subjects × (grid cells + zero torque) ({n} × {len(grid) + 1})")
  still = [dataclasses.replace(s, event_time_s=math.inf, **({} if adapted else {"adaptation": "none"}))
           for s in subjects]
  lanes = [(i, c) for i in range(n) for c in range(len(grid))]
  timing = np.array([(peaks[grid[c][0]], offsets[grid[c][1]]) for _, c in lanes] + [REFERENCE_PCT] * n, np.float32)
  r = evaluate.simulate(
    [still[i] for i, _ in lanes] + still,
    ["assist"] * len(lanes) + ["zero-torque"] * n,
    timing_pct=timing,
    n_cycles=n_cycles,
    warmup_cycles=warmup_cycles,
    seed=seed,
    ctrl=ctrl,
    subject_ids=[int(ids[i]) * len(grid) + c for i, c in lanes] + [ZERO_STREAM + int(i) for i in ids],
    progress=progress,
  )
  n_w = n_cycles // window_cycles
  shape = (n, len(peaks), len(offsets))
  out = {k: np.full(shape, np.nan) for k in GRIDS}
  mean = {"peak_positive_power_w": "peak_power_w", "human_effort_nm": "effort_rms_nm",
          **{k: k for k in metrics.MUSCLE_FIELDS if k != "gluteus_peak"}}
  for j, (i, c) in enumerate(lanes):
    pi, oi = grid[c]
    eta = r["eta"][j, 0]
    out["eta"][i, pi, oi] = np.mean(eta)
    out["window_sd"][i, pi, oi] = np.std(eta[:n_w * window_cycles].reshape(n_w, window_cycles).mean(-1), ddof=1)
    for k, src in mean.items():
      out[k][i, pi, oi] = np.mean(r[src][j, 0])
  z = len(lanes) + np.arange(n)
  for k, src in {"eta": "eta", **mean}.items():  # zero_eta: η₀, what the exo measures in zero-torque mode
    if k != "peak_positive_power_w":
      out[f"zero_{k}"] = np.mean(r[src][z, 0], axis=-1)
  return {"peak_pct": np.asarray(peaks, float), "offset_pct": np.asarray(offsets, float), **out}


EFFORTS = {"metabolic": "metabolic_w", "extensor": "human_effort_nm"}  # the proxy gap's effort measures


def population(preset: str = "adults", n: int = 16, seed: int = 0, chunk_size: int = 8, n_cycles: int = 20,
               window_cycles: int = 5, eta_target: float = 0.16, tol: float = 0.01, count: int = 10,
               adaptation: str = "mixed", progress: bool = True, ctrl=None, adapted: bool = False,
               warmup_cycles: int = 5, first: int = 0):
  """The landscapes of subjects first..first+n-1 of a population preset, analysed, as one xarray
  dataset (dims subject, peak, offset, point). Subjects run `chunk_size` at a time (× the grid's
  cells and one zero-torque lane as lanes). The subject's sampled adaptation model is recorded; it
  is off while measuring unless `adapted` (`run`). Per subject, besides the η contour
  (`report.contour.analyze`): for each effort measure of `EFFORTS` (`metabolic_*`: the modelled
  muscles' metabolic power; `extensor_*`: the hip extensor torque RMS), the proxy gap of
  `report.effort.proxy_gap`."""
  import xarray as xr
  for name, v in (("subjects", n), ("chunk_size", chunk_size)):
    if not isinstance(v, int) or isinstance(v, bool) or v < 1:
      raise ValueError(f"{name}={v!r} is not allowed: must be an integer >= 1")
  if not isinstance(first, int) or isinstance(first, bool) or first < 0:
    raise ValueError(f"first={first!r} is not allowed: must be an integer >= 0")
  lanes_per = len(cells()) + 1
  batch_lib.check_size(
    min(chunk_size, n) * lanes_per, f"chunk_size × (grid cells + 1) ({min(chunk_size, n)} × {lanes_per})"
  )
  subs, meta = population_lib.sample(preset, first + n, seed, adaptation=adaptation)
  subs, meta = subs[first:], {k: v[first:] for k, v in meta.items()}
  parts = []
  starts = range(0, n, chunk_size)
  bar = progress_lib.study_bar(progress, len(starts), desc="landscapes", subjects=n * lanes_per,
                               chunk_size=chunk_size * lanes_per)
  for a in starts:
    chunk = subs[a:a + chunk_size]
    pad = chunk_size - len(chunk)  # one compiled shape for every chunk
    ids = list(meta["subject_id"][a:a + chunk_size])
    if bar is not None:
      bar.chunk_started(chunk_size * lanes_per)
    r = run(chunk + [chunk[-1]] * pad, ids + [ids[-1]] * pad, seed=seed, n_cycles=n_cycles,
            window_cycles=window_cycles, ctrl=ctrl, progress=bar, adapted=adapted, warmup_cycles=warmup_cycles)
    parts.append({k: (v[:len(chunk)] if k not in ("peak_pct", "offset_pct") else v) for k, v in r.items()})
    if bar is not None:
      bar.chunk_done()
  if bar is not None:
    bar.close()
  land = {k: (parts[0][k] if k in ("peak_pct", "offset_pct") else np.concatenate([p[k] for p in parts]))
          for k in parts[0]}
  an = analyze(land, eta_target, tol, count)
  grid3 = ("subject", "peak", "offset")
  data = {k: (grid3, land[k].astype(np.float32)) for k in GRIDS}
  data.update({k: (("subject",), v.astype(np.float32)) for k, v in land.items() if k.startswith("zero_")})
  for k, v in an.items():
    data[k] = (("subject", "point"), v.astype(np.float32)) if v.ndim == 2 else (("subject",), v)
  data["reachable"] = (("subject",), an["reachable"].astype(np.int32))
  for measure, key in EFFORTS.items():
    gap = effort.proxy_gap(land, key, land[f"zero_{key}"], eta_target)
    for k, v in gap.items():
      data[f"{measure}_{k}"] = (("subject",), v.astype(np.int32) if v.dtype == bool else v.astype(np.float32))
  for k in ("body_mass_kg", "height_m", "speed_mps", "stride_s"):
    data[k] = (("subject",), np.array([getattr(s, k) for s in subs]))
  data["adaptation_model"] = (("subject",), np.array([s.adaptation for s in subs]).astype(str))
  data["male"] = (("subject",), meta["male"].astype(np.int32))
  ds = xr.Dataset(data, coords={"subject": meta["subject_id"].astype(np.int32), "peak": land["peak_pct"],
                                "offset": land["offset_pct"], "point": np.arange(an["contour_t_peak"].shape[1])})
  ds.attrs.update({"title": "hipexo_jax population landscapes", "preset": preset, "seed": seed,
                   "config": json.dumps({"preset": preset, "subjects": n, "first": first, "seed": seed,
                                         "adaptation": adaptation, "adapted": adapted,
                                         "warmup_cycles": warmup_cycles, "n_cycles": n_cycles,
                                         "window_cycles": window_cycles,
                                         "eta_target": eta_target, "tol": tol, "count": count,
                                         "reference_pct": list(REFERENCE_PCT), "ctrl": ctrl or {}}),
                   "version": runtime.VERSION, "git_commit": runtime.git_commit(),
                   "units": "timings % of gait cycle; power W (metabolic_w: the modelled muscles, both legs); "
                            "effort N·m; activations 0-1; slopes per %; share_*: of the reduction available"})
  return ds
