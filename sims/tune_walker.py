"""Tune the walker's reflex controller (docs/walker.md) by batched CMA-ES and ship the result.

    python sims/tune_walker.py --seconds 15 --generations 200 --checkpoint out/walker/x.npy
    python sims/tune_walker.py --from out/walker/x.npy --seconds 60 --sigma 0.3 --generations 100 --write

Each stage starts from the last checkpoint (`--from`; the search vector of
`experiment.walker_tune.SEARCH`, scaled units around the published gains) and saves its best
candidate at every improvement (`--checkpoint`), so a stage cut short resumes from what it found.
`--write` checks the best candidate's walk on the class's bodies (`--check-seconds`) and writes
`hipexo_jax/physics/assets/walker_reflex.json` (the class's gains, start posture, the walk check
and the provenance: commit, machine, command, date, generations, seconds of CPU).
"""

import argparse
import datetime
import json
import os
import pathlib
import platform
import subprocess
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
ASSET = ROOT / "hipexo_jax" / "physics" / "assets" / "walker_reflex.json"
NOMINAL = {"name": "nominal", "bodies": [[80.0, 1.72, 1.3]],
           "box": {"mass_kg": [30.0, 200.0], "height_m": [1.2, 2.2], "speed_mps": [0.4, 2.0]}}


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--seconds", type=float, default=15.0, help="walk per candidate and body, s")
  ap.add_argument("--generations", type=int, default=100)
  ap.add_argument("--popsize", type=int, default=48)
  ap.add_argument("--sigma", type=float, default=1.0, help="CMA-ES step, in the search's scaled units")
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--from", dest="x0", help="start from this checkpoint (.npy)")
  ap.add_argument("--checkpoint", default="out/walker/x.npy")
  ap.add_argument("--write", action="store_true", help="check the best and write the package's asset")
  ap.add_argument("--check-seconds", type=float, default=60.0)
  ap.add_argument("--budget-s", type=float, default=None, help="stop after the generation that passes this wall time")
  ap.add_argument("--history", help="write the per-generation history (JSON) here")
  args = ap.parse_args(argv)
  import hipexo_jax  # noqa: F401  (quiet mjx import)
  from hipexo_jax.experiment import walker_tune as T
  from hipexo_jax.physics.walker import sim as W

  ckpt = pathlib.Path(args.checkpoint)
  ckpt.parent.mkdir(parents=True, exist_ok=True)
  x0 = np.load(args.x0) if args.x0 else None
  t0 = time.time()
  if args.generations > 0:
    def keep(x, cost):  # atomic: a run stopped mid-write leaves the last whole checkpoint
      tmp = ckpt.with_name(ckpt.stem + ".tmp.npy")
      np.save(tmp, x)
      tmp.replace(ckpt)
    r = T.tune([tuple(b) for b in NOMINAL["bodies"]], args.seconds, args.generations, args.popsize, args.sigma,
               args.seed, x0=x0, on_best=keep, log=lambda s: print(s, flush=True), budget_s=args.budget_s)
    x = r.x
    if args.history:
      pathlib.Path(args.history).write_text(json.dumps({"command": "python " + " ".join(sys.argv), "history": r.history,
                                                         "best_cost": r.cost}) + "\n")
    print(f"best cost {r.cost:.4f} after {args.generations} generations, {time.time() - t0:.0f} s", flush=True)
  else:
    x = x0
  if not args.write:
    return 0
  rp, start = T.decode(x, T.base_vector())
  check = T.simulate([tuple(b) for b in NOMINAL["bodies"]], seconds=args.check_seconds, seed=args.seed,
                     params=(rp, start))
  summary = T.summary(check, NOMINAL["bodies"][0][0])
  print(json.dumps(summary), flush=True)
  commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
  entry = {
    **{k: v for k, v in NOMINAL.items()},
    "reflex": {f: float(getattr(rp, f)) for f in T.SEARCH if not f.startswith("start_")},
    "start": {k: float(v) for k, v in zip(W.START, np.asarray(start))},
    "walk_check": {
      "seconds": args.check_seconds,
      **{
        k: summary[k] for k in ("fell", "fall_kinds", "metabolic_w_kg", "cost_of_transport", "speed_error", "stride_s")
      },
    },
    "provenance": {
      "commit": commit,
      "machine": f"{platform.node()}, {os.cpu_count()} cores, CPU",
      "command": "python " + " ".join(sys.argv),
      "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
      "wall_s": round(time.time() - t0, 1),
      **(
        {"stage_seconds": args.seconds, "generations": args.generations, "popsize": args.popsize}
        if args.generations > 0
        else {}
      ),
      **({"from": args.x0} if args.x0 else {}),
      "stages": "results/walker_tuning/README.md",
    },
  }
  old = json.loads(ASSET.read_text()) if ASSET.is_file() else {"classes": []}
  classes = [c for c in old["classes"] if c["name"] != entry["name"]] + [entry]
  tmp = ASSET.with_suffix(".json.tmp")
  note = "written by sims/tune_walker.py; docs/walker.md"
  tmp.write_text(json.dumps({"note": note, "classes": classes}, indent=1) + "\n")
  tmp.replace(ASSET)
  print(f"wrote {ASSET}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
