"""Tune the walker's reflex gains per class of body and speed (docs/walker.md), every class's
CMA-ES generation walked in one batch (a GPU's width), and ship them:

    python sims/tune_walker_classes.py --seconds 10 --generations 80 --state out/classes.pkl
    python sims/tune_walker_classes.py --state out/classes.pkl --generations 0 --write --check-seconds 60

The classes (`CLASSES`): the `adults` preset's range cut into speed (0.9-1.7 m/s, four bins) by
height (1.40-1.95 m, two bins), each tuned on four bodies spread inside its box (BMI 22 and 30 at
the quartiles of its height and speed bins), so its gains are asked to carry a class, not one body;
the eight corners of the accepted box (30-200 kg, 1.2-2.2 m, 0.4-2.0 m/s) that `tests` and the issue
walk (the four speed corners and the four mass-by-height corners at 1.3 m/s), one body each; and the
shipped `nominal` class (80 kg, 1.72 m, 1.3 m/s), its gains kept, its box cut to its own region
(`NOMINAL_BOX`) once classes are written beside it. Every
class starts from the nominal class's gains (`--from`). `--state` holds every class's pycma state
and best (pickled, written atomically after each generation), so a run cut short (a device call's
10 minutes) goes on from its last generation. `--write` walks each class's best on its bodies in
zero torque and at the paper's timing for `--check-seconds` and writes every class into
`hipexo_jax/physics/assets/walker_reflex.json` with its walk check and provenance.
`--bodies-per-class N` tunes each adult class on N bodies: its four and the first subjects of a
held-out `adults` population (`--body-seed`, not 0) that the class carries (`population_bodies`).
"""

import argparse
import datetime
import json
import os
import pathlib
import pickle
import platform
import subprocess
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
ASSET = ROOT / "hipexo_jax" / "physics" / "assets" / "walker_reflex.json"
NOMINAL_X = ROOT / "results" / "walker_tuning" / "x_stage20s_4conditions_cpu.npy"


def _adult_classes():
  out = []
  speeds = [(0.9, 1.1), (1.1, 1.3), (1.3, 1.5), (1.5, 1.7)]
  heights = [(1.40, 1.68), (1.68, 1.95)]
  for s_lo, s_hi in speeds:
    for h_lo, h_hi in heights:
      q = lambda lo, hi, f: lo + f * (hi - lo)
      bodies = []
      for fh, bmi, fs in ((0.25, 22.0, 0.25), (0.75, 30.0, 0.25), (0.25, 30.0, 0.75), (0.75, 22.0, 0.75)):
        h = q(h_lo, h_hi, fh)
        bodies.append([round(bmi * h * h, 1), round(h, 3), round(q(s_lo, s_hi, fs), 3)])
      masses = [b[0] for b in bodies]
      out.append({"name": f"adult_v{s_lo:.1f}-{s_hi:.1f}_h{h_lo:.2f}-{h_hi:.2f}", "bodies": bodies,
                  "box": {"mass_kg": [round(0.9 * min(masses), 1), round(1.1 * max(masses), 1)],
                          "height_m": [h_lo, h_hi], "speed_mps": [s_lo, s_hi]}})
  return out


def _corner_classes():
  corners = [(30.0, 1.2, 0.4), (30.0, 1.2, 2.0), (200.0, 2.2, 0.4), (200.0, 2.2, 2.0), (30.0, 2.2, 1.3),
             (200.0, 1.2, 1.3), (30.0, 1.2, 1.3), (200.0, 2.2, 1.3)]
  span = {"mass_kg": (30.0, 200.0), "height_m": (1.2, 2.2), "speed_mps": (0.4, 2.0)}
  out = []
  for b in corners:
    box = {}
    for (ax, (lo, hi)), v in zip(span.items(), b):
      w = (hi - lo) / 6  # a sixth of the range on the inside of the corner (the centre axis: +-1/12)
      box[ax] = [v, v + w] if v == lo else [v - w, v] if v == hi else [v - w / 2, v + w / 2]
      box[ax] = [round(x, 3) for x in box[ax]]
    out.append({"name": f"corner_{b[0]:g}kg_{b[1]:g}m_{b[2]:g}mps", "bodies": [list(b)], "box": box})
  return out


CLASSES = _adult_classes() + _corner_classes()
NOMINAL_BOX = {"mass_kg": [75.0, 85.0], "height_m": [1.68, 1.76], "speed_mps": [1.25, 1.35]}


def population_bodies(classes, per_class: int, seed: int, pool: int = 4096) -> list[dict]:
  """`classes` with each adult class's bodies filled up to `per_class` from the `adults` preset
  (seed `seed`, not the studies' 0: held out from every population run), taking the first
  subjects whose own class (`tuned.class_of`, the shipped boxes) it is, so a class is tuned on the
  bodies it will carry (their BMI spread, not only its box's four corners). Corner classes keep
  their one body."""
  from hipexo_jax.people import population
  from hipexo_jax.physics.walker import tuned
  subs = population.sample("adults", pool, seed=seed)[0]
  pool_bodies = [(round(float(s.body_mass_kg), 1), round(float(s.height_m), 3), round(float(s.speed_mps), 3))
                 for s in subs]
  owner = [(tuned.class_of(*b) or {"name": None})["name"] for b in pool_bodies]
  out = []
  for c in classes:
    bodies = [list(b) for b in c["bodies"]]
    if c["name"].startswith("adult_"):
      extra = [list(b) for b, o in zip(pool_bodies, owner) if o == c["name"]]
      bodies += extra[: max(0, per_class - len(bodies))]
    out.append({**c, "bodies": bodies})
  return out


def _save(path: pathlib.Path, obj):
  tmp = path.with_name(path.name + ".tmp")
  tmp.write_bytes(pickle.dumps(obj))
  tmp.replace(path)


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--seconds", type=float, default=10.0, help="walk per candidate, body and condition, s")
  ap.add_argument("--generations", type=int, default=50)
  ap.add_argument("--popsize", type=int, default=32)
  ap.add_argument("--sigma", type=float, default=0.5, help="CMA-ES step, in the search's scaled units")
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--from", dest="x0", default=str(NOMINAL_X),
                  help="every class's start (.npy), or 'asset': each class from its own shipped gains, else from "
                       "those of the shipped class nearest its box's centre")
  ap.add_argument("--state", default="out/walker_classes.pkl", help="the run's state: resumed if it exists")
  ap.add_argument(
    "--conditions",
    type=int,
    default=4,
    choices=(1, 2, 3, 4),
    help="walk the first N of walker_tune.CONDITIONS (zero torque, then the paper's timing, ...)",
  )
  ap.add_argument("--lane-batch", type=int, default=None,
                  help="walk a generation in calls of this many lanes (default: 256 on a CPU, all in one elsewhere)")
  ap.add_argument("--only", nargs="*", help="tune only these classes (names; default all)")
  ap.add_argument("--bodies-per-class", type=int, default=0,
                  help="fill each adult class up to this many bodies from the adults preset (`population_bodies`; "
                       "default 0: its four box bodies)")
  ap.add_argument("--body-seed", type=int, default=1, help="the population seed of --bodies-per-class (not 0)")
  ap.add_argument("--budget-s", type=float, default=None, help="stop after the generation that passes this wall time")
  ap.add_argument("--write", action="store_true", help="check every class's best and write the package's asset")
  ap.add_argument("--check-seconds", type=float, default=60.0)
  args = ap.parse_args(argv)
  if args.seconds <= 0 or args.popsize < 4 or args.generations < 0 or args.bodies_per_class < 0:
    ap.error("--seconds must be > 0, --popsize >= 4, --generations >= 0, --bodies-per-class >= 0")
  if args.bodies_per_class and args.body_seed == 0:
    ap.error("--body-seed must not be 0 (seed 0's adults are the population runs' and the studies' subjects)")
  import jax
  import hipexo_jax  # noqa: F401  (quiet mjx import)
  from hipexo_jax.experiment import walker_tune as T
  from hipexo_jax.physics.walker import sim as W

  classes = [c for c in CLASSES if not args.only or c["name"] in args.only]
  if args.only and len(classes) != len(args.only):
    ap.error(f"--only: unknown class; allowed: {', '.join(c['name'] for c in CLASSES)}")
  if args.bodies_per_class:
    classes = population_bodies(classes, args.bodies_per_class, args.body_seed)
  state_path = pathlib.Path(args.state)
  state_path.parent.mkdir(parents=True, exist_ok=True)
  state = pickle.loads(state_path.read_bytes()) if state_path.is_file() else None
  names = [c["name"] for c in classes]
  if state is not None and names != state["names"] and args.write and not args.generations \
     and set(names) <= set(state["names"]):
    # --write of some of a state's classes (--only, no tuning): those classes' bests alone
    state = {**state, "names": names, "bests": [state["bests"][state["names"].index(n)] for n in names],
             **({"bodies": {n: state["bodies"][n] for n in names}} if "bodies" in state else {})}
  if state is not None and names != state["names"]:
    ap.error(f"--state {state_path} holds other classes: {state['names']}")
  bodies_of = {c["name"]: c["bodies"] for c in classes}
  if state is not None and "bodies" in state and any(state["bodies"][n] != bodies_of[n] for n in names):
    ap.error(f"--state {state_path} was tuned on other bodies (--bodies-per-class / --body-seed differ)")
  t0 = time.time()
  if args.generations > 0:
    def keep(g, strategies, bests, costs, walked):
      prev = state["history"] if state else []
      _save(
        state_path,
        {
          "names": [c["name"] for c in classes],
          "bodies": bodies_of,
          "strategies": strategies,
          "bests": bests,
          "best_costs": costs,
          "history": prev + hist,
          "seconds": args.seconds,
          "popsize": args.popsize,
          "conditions": args.conditions,
          "backend": jax.default_backend(),
          "wall_s": (state["wall_s"] if state else 0.0) + time.time() - t0,
        },
      )
    hist = []
    log = lambda s: (hist.append(s), print(s, flush=True))
    if args.x0 == "asset":
      from hipexo_jax.physics.walker import tuned
      centre = lambda c: [0.5 * sum(c["box"][ax]) for ax in tuned.AXES]
      x0s = np.stack([T.encode(*tuned.for_body(*centre(c))) for c in classes])
      print("starts:", {c["name"]: tuned.class_of(*centre(c))["name"] for c in classes}, flush=True)
    else:
      x0s = np.tile(np.load(args.x0), (len(classes), 1))
    T.tune_classes(
      [[tuple(b) for b in c["bodies"]] for c in classes],
      args.seconds,
      args.generations,
      args.popsize,
      args.sigma,
      args.seed,
      x0s=x0s,
      conditions=T.CONDITIONS[: args.conditions],
      strategies=state["strategies"] if state else None,
      log=log,
      on_generation=keep,
      budget_s=args.budget_s,
      lane_batch=args.lane_batch or (T.CPU_LANES if jax.default_backend() == "cpu" else None),
    )
    state = pickle.loads(state_path.read_bytes())
    print(f"{len(state['history'])} generations in all, {state['wall_s']:.0f} s", flush=True)
  if not args.write:
    return 0
  if state is None:
    ap.error(f"--write: no tuning state at {state_path}")
  commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
  old = json.loads(ASSET.read_text())["classes"] if ASSET.is_file() else []
  written = {}
  # Every class's best on its own bodies, all classes in one batch per mode (one compile).
  decoded = [T.decode(state["bests"][k], T.base_vector()) for k in range(len(classes))]
  owner = [k for k, c in enumerate(classes) for _ in c["bodies"]]
  walks = {mode: T.simulate([tuple(b) for c in classes for b in c["bodies"]], mode, seconds=args.check_seconds,
                            seed=args.seed, params=[decoded[k] for k in owner])
           for mode in ("zero-torque", "assist")}
  owner = np.asarray(owner)
  for k, c in enumerate(classes):
    rp, start = decoded[k]
    bodies = [tuple(b) for b in c["bodies"]]
    check = {}
    for mode, r in walks.items():
      s = T.summary(jax.tree.map(lambda a: np.asarray(a)[owner == k], r), float(np.mean([b[0] for b in bodies])))
      check[mode] = {k2: s[k2] for k2 in ("falls", "fall_kinds", "metabolic_w_kg", "cost_of_transport",
                                          "speed_error", "stride_s")}
    print(c["name"], json.dumps(check), flush=True)
    written[c["name"]] = {
      **c,
      "reflex": {f: float(getattr(rp, f)) for f in T.SEARCH if not f.startswith("start_")},
      "start": {n: float(v) for n, v in zip(W.START, np.asarray(start))},
      "walk_check": {"seconds": args.check_seconds, "bodies": len(bodies), **check},
      "provenance": {
        "commit": commit,
        "command": "python " + " ".join(sys.argv),
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "machine_check": f"{platform.node()}, {os.cpu_count()} cores, {jax.default_backend()}",
        "tuning_backend": state.get("backend"),
        "tuning_wall_s": round(state["wall_s"]),
        "generations": len(state["history"]),
        "stage_seconds": state["seconds"],
        "popsize": state["popsize"],
        "conditions": state.get("conditions"),
        "bodies_per_class": args.bodies_per_class or None,
        "body_seed": args.body_seed if args.bodies_per_class else None,
        "from": args.x0 if args.x0 == "asset" else os.path.relpath(args.x0, ROOT),
        "stages": "results/walker_tuning/README.md",
      },
    }
  # The nominal class keeps its gains but, beside classes of its own region, only its own box (the
  # paper's subject and the bodies nearest it), not the whole range it covered alone.
  old = [{**c, "box": NOMINAL_BOX} if c["name"] == "nominal" else c for c in old]
  merged = [c for c in old if c["name"] not in written] + list(written.values())
  tmp = ASSET.with_suffix(".json.tmp")
  tmp.write_text(json.dumps({"note": "written by sims/tune_walker.py and sims/tune_walker_classes.py; docs/walker.md",
                             "classes": merged}, indent=1) + "\n")
  tmp.replace(ASSET)
  print(f"wrote {len(written)} classes into {ASSET}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
