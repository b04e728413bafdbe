"""The adaptation models on the walker (docs/walker.md): a body walks at zero torque, then assisted
at the paper's timing on its left side, once per model (`walker_tune.adaptation_walk`), and the
metabolic and gluteus changes between the two phases' last seconds are reported per model:

    python sims/walker_adaptation.py --out results/walker_adaptation.json
"""

import argparse
import json
import sys


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--body", type=float, nargs=3, default=[80.0, 1.72, 1.3], metavar=("KG", "M", "M_S"))
  ap.add_argument("--zero-torque-s", type=float, default=30.0)
  ap.add_argument("--assist-s", type=float, default=60.0)
  ap.add_argument("--out")
  args = ap.parse_args(argv)
  from hipexo_jax.core import runtime, storage
  from hipexo_jax.experiment import walker_tune as T
  from hipexo_jax.physics import human
  rows = []
  for model in human.ADAPTATION_MODELS:
    r = T.adaptation_walk(tuple(args.body), model, args.zero_torque_s, args.assist_s)
    rows.append(r)
    print(json.dumps(r), flush=True)
  res = {"body": args.body, "zero_torque_s": args.zero_torque_s, "assist_s": args.assist_s, "timing_pct": [25, 35],
         "measured": "the last 20 s of each phase", "rows": rows, "provenance": runtime.provenance(sys.argv)}
  if args.out:
    storage.write_json(args.out, res)
  return 0


if __name__ == "__main__":
  sys.exit(main())
