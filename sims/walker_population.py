"""How many of a population the shipped walker carries (docs/walker.md): every subject of the
`adults` preset walks `--seconds` at zero torque and at each `--timing`, with its class's gains;
the share that did not fall, and every fall counted and classified (kind, time, body), never dropped:

    python sims/walker_population.py --subjects 256 --seconds 60 --out results/walker_population_256.json

Subjects are the population sampler's (seed `--seed`), so subject i is the same person as in the
studies; the walker uses their body and speed (not their stride variability or adaptation model).
`--corners` walks instead the paper's subject (80 kg, 1.72 m, 1.3 m/s) and the corners of the
accepted box: mass × height at the slowest and fastest speed (0.4, 2.0 m/s), and the four
mass-height corners at 1.3 m/s."""


import argparse
import json
import pathlib
import platform
import subprocess
import sys
import time

import numpy as np

CORNERS = [(80.0, 1.72, 1.3), (30.0, 1.2, 0.4), (30.0, 1.2, 2.0), (200.0, 2.2, 0.4), (200.0, 2.2, 2.0),
           (30.0, 2.2, 1.3), (200.0, 1.2, 1.3), (30.0, 1.2, 1.3), (200.0, 2.2, 1.3)]


def _by_class(names, fell) -> dict:
  """{class name: [walked, bodies]} (the class each body takes its gains from)."""
  out = {}
  for name, f in zip(names, fell):
    row = out.setdefault(name, [0, 0])
    row[0] += int(not f)
    row[1] += 1
  return out


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--subjects", type=int, default=64)
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--seconds", type=float, default=60.0)
  ap.add_argument("--timing", type=float, nargs=2, action="append", metavar=("PEAK", "OFFSET"),
                  help="assisted timings (%%; default the paper's 25 35)")
  ap.add_argument("--corners", action="store_true", help="the paper's subject and the box's corners instead")
  ap.add_argument("--select", type=float, default=0.0, metavar="SECONDS",
                  help="first choose each subject's gains by walking every class's for SECONDS in each check "
                       "condition (walker_tune.select_gains); 0: each subject's class (default)")
  ap.add_argument("--select-conditions", type=int, default=4, choices=(1, 2, 3, 4),
                  help="with --select: walk the first N of walker_tune.CONDITIONS (zero torque, the paper's timing, "
                       "the box's earliest and latest profiles; default all four, as the protocol's check)")
  ap.add_argument("--out")
  args = ap.parse_args(argv)
  import jax
  import hipexo_jax  # noqa: F401
  from hipexo_jax.experiment import walker_tune as T
  from hipexo_jax.people import population
  from hipexo_jax.physics.walker import sim as W
  from hipexo_jax.physics.walker import tuned
  if args.corners:
    bodies = CORNERS
  else:
    subs = population.sample("adults", args.subjects, seed=args.seed)[0]
    bodies = [(s.body_mass_kg, s.height_m, s.speed_mps) for s in subs]
  conditions = [("zero-torque", (25.0, 35.0))] + [("assist", tuple(t)) for t in (args.timing or [(25.0, 35.0)])]
  res = {"subjects": len(bodies), "bodies": "corners" if args.corners else "adults", "seed": args.seed,
         "seconds": args.seconds, "conditions": {}}
  own = [(tuned.class_of(*b) or {"name": "published"})["name"] for b in bodies]
  chosen, params = own, None
  if args.select > 0:
    t0 = time.time()
    cs, rank, found = T.select_gains(bodies, args.select, args.seed, T.CONDITIONS[:args.select_conditions])
    chosen, params = [c["name"] for c in cs], [tuned.gains(c) for c in cs]
    res["selection"] = {"seconds": args.select, "conditions": args.select_conditions,
                        "own_class": int((rank == 0).sum()), "other_class": int((rank > 0).sum()),
                        "none_walked": int((~found).sum()),
                        "wall_s": round(time.time() - t0, 1)}
    print("selection", json.dumps(res["selection"]), flush=True)
  # Every condition's walkers in one batch (a GPU's width; a CPU walks it in calls of
  # `CPU_LANES`), subject i with the same key in each.
  t0 = time.time()
  n = len(bodies)
  lanes = [(b, mode, timing) for mode, timing in conditions for b in bodies]
  r_all = T.simulate([b for b, _, _ in lanes], [mo for _, mo, _ in lanes], np.array([t for _, _, t in lanes]),
                     args.seconds, args.seed, ids=np.tile(np.arange(n), len(conditions)),
                     params=None if params is None else params * len(conditions))
  res["wall_s"] = round(time.time() - t0, 1)
  for j, (mode, timing) in enumerate(conditions):
    r = jax.tree.map(lambda a: np.asarray(a)[j * n:(j + 1) * n], r_all)
    fell = np.asarray(r.fallen, bool)
    name = mode if mode == "zero-torque" else f"assist {timing[0]:g}/{timing[1]:g}"
    falls = [{"subject": int(i), "class": chosen[i], "own_class": own[i],
              "kind": W.FALL_KINDS[int(r.fall_kind[i])], "time_s": float(r.fall_time_s[i]),
              "body_mass_kg": bodies[i][0], "height_m": bodies[i][1], "speed_mps": bodies[i][2]}
             for i in np.flatnonzero(fell)]
    kinds = [f["kind"] for f in falls]
    ok = ~fell
    res["conditions"][name] = {
        "walked": int(ok.sum()), "share_walked": float(ok.mean()), "falls": len(falls),
        "fall_kinds": {k: kinds.count(k) for k in sorted(set(kinds))}, "fall_list": falls,
        "by_class": _by_class(chosen, fell),
        "median_metabolic_w_kg": float(np.median(np.asarray(r.metabolic_w)[ok] / np.array([b[0] for b in bodies])[ok]))
        if ok.any() else None}
    print(name, json.dumps({k: v for k, v in res["conditions"][name].items() if k != "fall_list"}), flush=True)
  print(f"{len(lanes)} walks in {res['wall_s']} s ({jax.default_backend()})", flush=True)
  commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
  res["provenance"] = {"command": "python " + " ".join(sys.argv), "git_commit": commit,
                       "machine": f"{platform.node()}, {jax.default_backend()}: {jax.devices()[0].device_kind}",
                       "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
  if args.out:
    pathlib.Path(args.out).write_text(json.dumps(res, indent=1) + "\n")
  return 0


if __name__ == "__main__":
  sys.exit(main())
