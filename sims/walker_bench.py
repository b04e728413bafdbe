"""The walker's 1 kHz step cost beside the tracked human's on this machine (docs/walker.md):

    python sims/walker_bench.py --lanes 1 4 16 64 --seconds 2 --out results/walker_bench_cpu.json

Subject-steps per second of each, zero-torque mode, the same spread of bodies, compile apart
(`experiment.walker_tune.bench_steps`)."""

import argparse
import json
import pathlib
import subprocess
import sys


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--lanes", type=int, nargs="+", default=[1, 4, 16, 64])
  ap.add_argument("--seconds", type=float, default=2.0)
  ap.add_argument("--out")
  ap.add_argument("--walker-only", action="store_true", help="skip the tracked human's loop")
  args = ap.parse_args(argv)
  import hipexo_jax  # noqa: F401
  from hipexo_jax.experiment import walker_tune
  rows = []
  for n in args.lanes:
    r = walker_tune.bench_steps(n, args.seconds, tracked_too=not args.walker_only)
    rows.append(r)
    print(json.dumps({k: (round(v, 1) if isinstance(v, float) else v) for k, v in r.items()}), flush=True)
  if args.out:
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    pathlib.Path(args.out).write_text(json.dumps({"command": "python " + " ".join(sys.argv), "git_commit": commit,
                                                  "rows": rows}, indent=1) + "\n")
  return 0


if __name__ == "__main__":
  sys.exit(main())
