"""Calibrate the exoskeleton's free parameters to the paper's nominal subject.

Free parameters: admittance virtual inertia M_a and damping B_a, and cuff damping (cuff stiffness,
rotor inertia, joint friction and the human's gains keep their documented defaults; see
`hipexo_jax/defaults.py`). Targets (paper, nominal subject 80 kg, 1.72 m, 1.3 m/s):

  zero-torque mode   eta = 0.34, peak positive power = 31 W
  assisted mode      eta = 0.16 must lie inside the timing bounds (t_peak 15-40 %, t_offset 30-55 %)

Why a grid and not `jax.grad`: eta, the peak power and the cycle boundaries all come from
detected gait events (thresholded, masked), so their gradients with respect to the parameters are
zero almost everywhere. A batched grid is cheap instead: every candidate is one element of the
vmapped batch, so one compiled call scores all of them.

Stage 1 scores each candidate in zero-torque mode over 3 seeds with
    J = |eta - 0.34| / 0.04 + |P_peak - 31 W| / 11 W
(the denominators are half-widths of the target bands [0.30, 0.38] and [20, 42] W). Stage 2 runs
the assisted (t_peak, t_offset) landscape for the best candidates and keeps the first whose
landscape brackets eta = 0.16 with the nearest grid point within 0.01 of it.

Writes hipexo_jax/assets/calibration.json (the package's defaults) with what was reached.
Run:  python sims/calibrate.py        (about 3 minutes on a 2-core CPU)
"""

import argparse
import datetime
import itertools
import json
import pathlib
import time

import numpy as np

from hipexo_jax.physics import defaults
from hipexo_jax.experiment import evaluate
from hipexo_jax.people import subjects

OUT = pathlib.Path(defaults.CALIBRATION)
GRID = {
    "virtual_inertia_kgm2": (0.2, 0.25, 0.3, 0.35, 0.4),
    "virtual_damping_nms": (-1.0, -0.75, -0.5, -0.25, 0.0),
    "cuff_damping_nms_rad": (2.0, 5.0),
}
SEEDS = (0, 1, 2)
TARGET_ETA_ZT, TARGET_P_ZT = 0.34, 31.0


def split(cand):
  ctrl = {k: v for k, v in cand.items() if k != "cuff_damping_nms_rad"}
  return {"cuff_damping_nms_rad": cand["cuff_damping_nms_rad"]}, ctrl


def stage1(n_cycles):
  cands = [dict(zip(GRID, v)) for v in itertools.product(*GRID.values())]
  nominal = subjects.Subject()
  built = subjects.build([nominal] * len(cands))
  exo, ctrl = zip(*(split(c) for c in cands))
  etas, pows = [], []
  for seed in SEEDS:
    r = evaluate.simulate([nominal] * len(cands), "zero-torque", n_cycles=n_cycles, seed=seed,
                          exo=list(exo), ctrl=list(ctrl), built=built)
    etas.append(np.nanmean(r["eta"][:, 0], 1))
    pows.append(np.nanmean(r["peak_power_w"][:, 0], 1))
  eta, pw = np.mean(etas, 0), np.mean(pows, 0)
  score = np.abs(eta - TARGET_ETA_ZT) / 0.04 + np.abs(pw - TARGET_P_ZT) / 11.0
  score = np.where(np.isfinite(score), score, np.inf)
  order = np.argsort(score)
  return [(cands[i], float(eta[i]), float(pw[i]), float(score[i])) for i in order]


def stage2(cand, n_cycles):
  exo, ctrl = split(cand)
  land = evaluate.landscape(n_cycles=n_cycles, exo=exo, ctrl=ctrl)
  eta = np.asarray(land["eta"])
  finite = np.isfinite(eta)
  brackets = bool(np.nanmin(eta) < 0.16 < np.nanmax(eta))
  i, k = np.unravel_index(np.nanargmin(np.where(finite, np.abs(eta - 0.16), np.inf)), eta.shape)
  return land, brackets, (land["peak_pct"][i], land["offset_pct"][k])


def main():
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[1])
  ap.add_argument("--cycles", type=int, default=10)
  ap.add_argument("--candidates", type=int, default=4, help="stage-2 candidates to try")
  args = ap.parse_args()
  t0 = time.time()
  ranked = stage1(args.cycles)
  print("stage 1 (zero-torque) best:")
  for cand, eta, pw, score in ranked[:args.candidates]:
    print(f"  {cand}  eta={eta:.3f}  P_peak={pw:.1f} W  J={score:.2f}")
  chosen = None
  for cand, eta, pw, score in ranked[:args.candidates]:
    land, brackets, best = stage2(cand, args.cycles)
    i, k = land["peak_pct"].index(best[0]), land["offset_pct"].index(best[1])
    near = land["eta"][i, k]
    print(f"  landscape of {cand}: eta in [{np.nanmin(land['eta']):.3f}, {np.nanmax(land['eta']):.3f}],"
          f" nearest to 0.16 at {best} (eta={near:.3f})")
    if brackets and abs(near - 0.16) <= 0.01:
      chosen = (cand, eta, pw, score, land, best)
      break
  if chosen is None:
    raise SystemExit("calibration failed: no candidate brackets eta = 0.16 inside the bounds")
  cand, eta, pw, score, land, best = chosen
  exo, ctrl = split(cand)
  i, k = land["peak_pct"].index(best[0]), land["offset_pct"].index(best[1])
  result = {
      "about": "Written by sims/calibrate.py; read by hipexo_jax.defaults as the package defaults.",
      "date": datetime.date.today().isoformat(),
      "method": f"batched grid search (stage 1: zero-torque over seeds {SEEDS}; stage 2: assisted landscape)",
      "grid": GRID,
      "exo": exo,
      "controller": ctrl,
      "reached": {
          "zero_torque_eta": round(eta, 4),
          "zero_torque_peak_positive_power_w": round(pw, 2),
          "assist_eta_range": [round(float(np.nanmin(land["eta"])), 4), round(float(np.nanmax(land["eta"])), 4)],
          "assist_timing_nearest_eta_0.16_pct": list(best),
          "assist_eta_there": round(float(land["eta"][i, k]), 4),
          "assist_peak_positive_power_w_there": round(float(land["peak_positive_power_w"][i, k]), 2),
          "assist_human_effort_nm_there": round(float(land["human_effort"][i, k]), 3),
      },
      "landscape": {k2: (np.round(np.asarray(v, float), 4).tolist() if k2 not in ("peak_pct", "offset_pct") else v)
                    for k2, v in land.items()},
  }
  OUT.write_text(json.dumps(result, indent=1).replace("NaN", "null") + "\n")
  print(f"wrote {OUT} in {time.time() - t0:.0f} s")
  print(json.dumps(result["reached"], indent=1))


if __name__ == "__main__":
  main()
