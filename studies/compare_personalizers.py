"""LSPI against Bayesian optimization, CMA-ES and a fixed timing on the same subjects
(`hipexo_jax.compare`), and, with --speed-change, how each copes with a mid-trial change of
treadmill speed (the stopping rule off, so each keeps personalizing; re-hold time measured from
the change as in studies/reconvergence.py).

  python studies/compare_personalizers.py --subjects 64 --out out/studies/compare
  python studies/compare_personalizers.py --subjects 32 --speed-change 1.2 --out out/studies/compare
"""

import dataclasses
import json
import sys

import numpy as np

import _common
from hipexo_jax.study import compare
from hipexo_jax.report import stats
from hipexo_jax.study import runner


def speed_change(base, factor, after_s, out):
  count = base.protocol.stop_count
  spec = _common.vary(base, stop_count=10 ** 6)
  t_event = spec.protocol.zero_torque_s + after_s
  spec = dataclasses.replace(spec, event_time_s=t_event, event_speed_factor=factor)
  settings = [(m, _common.vary(spec, personalizer=m)) for m in compare.DEFAULT_METHODS]
  _, studies = runner.run_sweep(settings, out, progress=False)
  p = spec.protocol
  res = {}
  for m, ds in studies.items():
    after = stats.hold_time(ds["time_s"].values, ds["eta"].values, p.eta_target, p.stop_tol, count,
                             after_s=t_event) - t_event
    res[m] = {"held_after_change": float(np.mean(np.isfinite(after))),
              "median_time_to_hold_after_change_s": float(np.nanmedian(after)) if np.isfinite(after).any() else None}
  return res


def main(argv=None):
  ap = _common.parser(__doc__, subjects=8, out="out/studies/compare")
  ap.add_argument("--speed-change", type=float, default=None, help="speed factor of a mid-trial change")
  ap.add_argument("--change-after", type=float, default=300.0, help="s of assisted walking before the change")
  args = ap.parse_args(argv)
  base = _common.base_spec(args)
  res = compare.run(base, args.out, progress=not args.quiet)
  if args.speed_change is not None:
    sc = speed_change(base, args.speed_change, args.change_after, f"{args.out}/speed_change")
    for m in res:
      res[m]["speed_change"] = sc[m]
  _common.write_json(f"{args.out}/compare.json", res)
  print(json.dumps(res, indent=1, default=float))
  return 0


if __name__ == "__main__":
  sys.exit(_common.run(main))
