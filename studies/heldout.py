"""Which online personalizer to use: tuned on one population, reported on another (issue 17).

1. Training population (`--train-seed`, `--train-subjects`): its landscapes (`landscapes.population`,
   OUT/train/landscapes.nc) fit the population prior (`prior.py`, OUT/prior.json); with `--tune`,
   the LSPI variants' levels (shrinking exploration's floor × LSTD-Q forgetting, as lanes of one
   loop) are chosen on it (highest success, then shortest median time; OUT/train/tune/).
2. Held-out population (`--seed`, `--subjects`, all adaptation models): every method on the same
   subjects, OUT/test/<setting>/: the paper's LSPI, each LSPI variant alone and all together, BO
   with and without the marginal-likelihood fit of its hyperparameters, CMA-ES with and without the
   prior's start, and the oracle (the ceiling).
3. With `--changes`, the speed (× `--speed-factor`) and load (+ `--load-kg`) changes after
   `--change-after` s of assisted walking (the stopping rule counting from the change), for the methods named in
   `--change-methods`: the fraction that re-held |η̄ − η_t| <= tol for stop_count windows after the
   change and the median time to do so (OUT/changes/).

OUT/heldout.json: per setting the success rate with its 95 % Wilson interval, the median and 90th
percentile assisted time to converge (of those converged), the median effort reduction, the share
of the oracle's success, per adaptation model too; each method against the paper's LSPI and the
oracle on the same subjects (subjects gained and lost, McNemar's exact p, Holm-adjusted); the
tuning population and the chosen levels.
OUT/compare.png: the time-to-converge distributions.

  python studies/heldout.py --train-subjects 256 --subjects 256 --chunk-size 256 --tune --changes   # one GPU
  python studies/heldout.py --train-subjects 32 --subjects 16 --chunk-size 16 --out out/studies/heldout  # the CPU

With `--stored` it computes nothing and reports from each method's OUT/test/<method>/study.nc, each
checked to be that method's study (`runner.stored`): the committed results/heldout256/ keeps only
those files, so methods run in different sessions are reported together from them.
"""

import dataclasses
import pathlib
import sys

import numpy as np

import _common
from hipexo_jax.experiment import landscapes
from hipexo_jax.personalize import prior as prior_lib
from hipexo_jax.personalize.bayesopt import BOConfig
from hipexo_jax.personalize.cmaes import CMAESConfig
from hipexo_jax.report import plots
from hipexo_jax.report import stats
from hipexo_jax.report import summary
from hipexo_jax.study import dataset
from hipexo_jax.study import runner
from hipexo_jax.study.spec import StudySpec

# A priori levels, used without --tune (and the grid --tune chooses from).
FLOORS = (0.5, 0.25, 0.0)
FORGETS = (1.0, 0.98, 0.95)
DEFAULT_LEVELS = {"explore_floor": 0.25, "forget": 0.98}
NAMES = ("lspi", "lspi_shrink", "lspi_forget", "lspi_prior", "lspi_all", "bayesopt", "bayesopt_fit", "cmaes",
         "cmaes_prior", "oracle")


def check_training(args):
  """The training population's arguments (`--train-seed`, `--train-subjects`), before any work."""
  if args.train_seed == args.seed:
    raise ValueError(f"train_seed={args.train_seed} is not allowed: must differ from --seed (the held-out population)")
  if not isinstance(args.train_subjects, int) or args.train_subjects < 8:
    raise ValueError(f"train_subjects={args.train_subjects!r} is not allowed: an integer >= 8")


def train_prior(args, out: pathlib.Path):
  path = out / "prior.json"
  if path.exists():
    return prior_lib.load(str(path))
  land_path = out / "train" / "landscapes.nc"
  if land_path.exists():
    ds = dataset.load(land_path)
  else:
    ds = landscapes.population(args.preset, args.train_subjects, args.train_seed,
                               chunk_size=min(args.chunk_size or args.train_subjects, args.train_subjects),
                               progress=not args.quiet)
    land_path.parent.mkdir(parents=True, exist_ok=True)
    dataset.write(ds, land_path)
  p = prior_lib.fit(ds)
  p.save(path)
  return p


def tune(base: StudySpec, out: pathlib.Path, progress: bool) -> dict:
  """The (explore_floor, forget) of the highest success, then shortest median, on `base`."""
  settings = [
    (f"floor={f:g},forget={g:g}", _common.vary(base, explore_floor=f, forget=g)) for f in FLOORS for g in FORGETS
  ]
  _, studies = runner.run_sweep(settings, out, progress=progress)
  score = {}
  for (name, _), (f, g) in zip(settings, [(f, g) for f in FLOORS for g in FORGETS]):
    s = summary.summarize(studies[name])
    score[(f, g)] = (s["success_rate"], -(s["median_assisted_time_s"] or np.inf))
  f, g = max(score, key=score.get)
  return {
    "explore_floor": f,
    "forget": g,
    "scores": {
      f"floor={a:g},forget={b:g}": {"success_rate": v[0], "median_time_s": -v[1]} for (a, b), v in score.items()
    },
  }


def settings(base: StudySpec, levels: dict, prior) -> list:
  lv = {k: levels[k] for k in ("explore_floor", "forget")}
  out = [
      ("lspi", _common.vary(base, personalizer="lspi")),
      ("lspi_shrink", _common.vary(base, personalizer="lspi", explore_floor=lv["explore_floor"])),
      ("lspi_forget", _common.vary(base, personalizer="lspi", forget=lv["forget"])),
      ("lspi_prior", _common.vary(base, personalizer="lspi", prior=prior)),
      ("lspi_all", _common.vary(base, personalizer="lspi", prior=prior, **lv)),
      ("bayesopt", _common.vary(base, personalizer="bayesopt")),
      ("bayesopt_fit", _common.vary(base, personalizer=BOConfig(fit_hypers=True))),
      ("cmaes", _common.vary(base, personalizer="cmaes")),
      ("cmaes_prior", _common.vary(base, personalizer=CMAESConfig(prior=prior))),
      ("oracle", _common.vary(base, personalizer="oracle")),
  ]
  assert tuple(n for n, _ in out) == NAMES
  return out


def row(ds, ceiling=None) -> dict:
  s = summary.summarize(ds)
  conv = ds["converged"].values.astype(bool)
  def pick(d, mask):
    k = int(conv[mask].sum())
    return {
      "subjects": d["subjects"],
      "success_rate": d["success_rate"],
      "success_ci95": stats.wilson(k, int(mask.sum())),
      "median_time_to_converge_s": d["median_assisted_time_s"],
      "p90_time_to_converge_s": d["p90_assisted_time_s"],
      "effort_reduction": d["median_effort_reduction"],
    }

  models = ds["adaptation_model"].values
  out = pick(s, np.ones_like(conv))
  out["share_of_ceiling"] = None if not ceiling else s["success_rate"] / ceiling
  out["by_adaptation_model"] = {m: pick(v, models == m) for m, v in s["by_adaptation_model"].items()}
  if "failure_classes" in s:
    out["failure_classes"] = s["failure_classes"]["all"]
  return out


def leader(rows: dict):
  """The learner (not the oracle) with the highest success rate, then the shortest median time."""
  learners = [n for n in rows if n != "oracle"]
  return max(learners, key=lambda n: (rows[n]["success_rate"], -(rows[n]["median_time_to_converge_s"] or np.inf)),
             default=None)


def paired_rows(studies: dict, ceiling) -> dict:
  """`row` per method, with each method against the paper's LSPI, against the oracle and against
  the leader (`leader`: whether any other learner differs from the best one) on the same subjects
  (`stats.paired_studies`; success and time p-values Holm-adjusted over the methods of each)."""
  rows = {name: row(ds, ceiling) for name, ds in studies.items()}
  for ref in dict.fromkeys([r for r in ("lspi", "oracle", leader(rows)) if r in studies]):
    others = [n for n in studies if n != ref]
    for n in others:
      rows[n][f"vs_{ref}"] = stats.paired_studies(studies[ref], studies[n])
    stats.adjust_family([rows[n][f"vs_{ref}"] for n in others])
    if ref not in ("lspi", "oracle"):
      for n in others:
        rows[n]["vs_leader"] = dict(rows[n].pop(f"vs_{ref}"), leader=ref)
  return rows


def change_spec(spec: StudySpec, t_event: float, **event) -> StudySpec:
  """`spec` with a change (`event`: a StudySpec event field) at trial time `t_event` (s), its
  stopping rule counting only the updates from the change on (`stop_after_s`): a run walks on
  through a hold before the change and stops once it re-holds after it (`stats.hold_time`'s test)."""
  spec = dataclasses.replace(spec, event_time_s=t_event, **event)
  return dataclasses.replace(spec, protocol=spec.protocol.replace(stop_after_s=t_event))


def changes(base: StudySpec, methods: list, named: dict, args, out: pathlib.Path) -> dict:
  """Re-hold after a speed and a load change (each run stops once it re-holds after the change)."""
  count, p = base.protocol.stop_count, base.protocol
  t_event = p.zero_torque_s + args.change_after
  res = {}
  for kind, ev in (("speed", {"event_speed_factor": args.speed_factor}), ("load", {"event_load_kg": args.load_kg})):
    runs = [(m, change_spec(named[m], t_event, **ev)) for m in methods]
    if args.partial and not any(runner.finished_chunks(sp, out / kind / m) for m, sp in runs):
      print(f"hipexo: partial: no {kind}-change run has a finished chunk yet; left out", file=sys.stderr)
      continue
    _, studies = runner.run_sweep(runs, out / kind, progress=not args.quiet, lanes=args.lanes, partial=args.partial)
    res[kind] = {}  # each row's "subjects" says how many a partial report has
    for m, ds in studies.items():
      after = stats.hold_time(ds["time_s"].values, ds["eta"].values, p.eta_target, p.stop_tol, count,
                               after_s=t_event) - t_event
      ok = np.isfinite(after)
      res[kind][m] = {
        "subjects": int(len(after)),
        "re_held": float(ok.mean()),
        "re_held_ci95": stats.wilson(int(ok.sum()), len(ok)),
        "median_time_to_re_hold_s": float(np.median(after[ok])) if ok.any() else None,
      }
  return res


def main(argv=None):
  ap = _common.parser(__doc__, subjects=16, out="out/studies/heldout", partial=True)
  ap.add_argument(
    "--train-seed", type=int, default=1, help="the tuning population's seed (default 1; --seed is the held-out one)"
  )
  ap.add_argument("--train-subjects", type=int, default=32)
  ap.add_argument("--tune", action="store_true", help="choose the LSPI variants' levels on the training population")
  ap.add_argument("--only", nargs="*", help=f"run and report only these methods (default: all of {', '.join(NAMES)})")
  ap.add_argument("--changes", action="store_true", help="also the speed- and load-change comparison")
  ap.add_argument(
    "--stored",
    action="store_true",
    help="compute nothing: report from each method's stored OUT/test/<method>/study.nc (a committed result, "
    "its chunk files gone), each checked to be that method's study",
  )
  ap.add_argument("--change-methods", nargs="*", default=["lspi", "lspi_all", "bayesopt", "cmaes"])
  ap.add_argument("--change-after", type=float, default=240.0, help="s of assisted walking before the change")
  ap.add_argument("--speed-factor", type=float, default=1.2)
  ap.add_argument("--load-kg", type=float, default=10.0)
  args = ap.parse_args(argv)
  check_training(args)
  if args.partial and args.tune:
    raise ValueError("tune=True is not allowed with --partial (a partial report computes nothing)")
  for flag in ("partial", "tune", "changes"):
    if args.stored and getattr(args, flag):
      raise ValueError(f"{flag}=True is not allowed with --stored (a stored report reads the methods' study.nc only)")
  for field, ms in (("change_methods", args.change_methods), ("only", args.only or [])):
    for m in ms:
      if m not in NAMES:
        raise ValueError(f"{field}={m!r} is not allowed: must be among {', '.join(NAMES)}")
  base = _common.base_spec(args)
  if args.changes:  # the events' fields checked now, before anything runs
    if not args.change_after > 0:
      raise ValueError(f"change_after={args.change_after!r} is not allowed: must be > 0 s")
    t = base.protocol.zero_torque_s + args.change_after
    dataclasses.replace(base, event_time_s=t, event_speed_factor=args.speed_factor)
    dataclasses.replace(base, event_time_s=t, event_load_kg=args.load_kg)
  out = pathlib.Path(args.out)
  out.mkdir(parents=True, exist_ok=True)
  for flag in ("partial", "stored"):
    if getattr(args, flag) and not (out / "prior.json").exists():
      raise ValueError(
        f"out={args.out!r} is not allowed with --{flag}: no prior.json there yet (the run fits it first)"
      )
  p = train_prior(args, out)
  levels = dict(DEFAULT_LEVELS, chosen="a priori")
  if args.tune:
    train = dataclasses.replace(base, seed=args.train_seed, subjects=args.train_subjects,
                                chunk_size=min(base.chunk_size, args.train_subjects))
    levels = dict(tune(train, out / "train" / "tune", not args.quiet), chosen="tuned on the training population")
  named = dict(settings(base, levels, p))
  chosen = [(n, sp) for n, sp in named.items() if not args.only or n in args.only]
  if args.stored:
    studies = {n: runner.stored(sp, out / "test" / n) for n, sp in chosen}
  else:
    _, studies = runner.run_sweep(chosen, out / "test", progress=not args.quiet, lanes=args.lanes, partial=args.partial)
  ceiling = summary.summarize(studies["oracle"])["success_rate"] if "oracle" in studies else None
  n = int(next(iter(studies.values())).sizes["subject"])
  res = {"held_out": {"preset": base.preset, "seed": base.seed, "subjects": n},
         "tuned_on": {"preset": base.preset, "seed": args.train_seed, "subjects": args.train_subjects,
                      "prior": p.as_dict(), "levels": levels},
         "methods": paired_rows(studies, ceiling),
         "leader": None,
         # every commit that computed a chunk of any method (methods may come from several runs)
         "git_commit": ",".join(sorted({c for ds in studies.values() for c in ds.attrs["git_commit"].split(",")}))}
  res["leader"] = leader(res["methods"])
  if args.partial:
    res = {"partial": next(iter(studies.values())).attrs["partial"], **res}
    print(f"partial: {res['partial']}")
  if args.changes:
    res["changes"] = changes(base, args.change_methods, named, args, out / "changes")
  rep = _common.report_dir(args)
  plots.compare(studies, rep, base.protocol)
  _common.write_json(rep / "heldout.json", res)
  for name, r in res["methods"].items():
    lo, hi = r["success_ci95"]
    t = r["median_time_to_converge_s"]
    share = "-" if r["share_of_ceiling"] is None else f"{r['share_of_ceiling']:.2f}"
    vs = ""
    for key, ref in (("vs_lspi", "lspi"), ("vs_leader", res["leader"])):
      v = r.get(key)
      vs += "" if v is None else (f"  vs {ref} +{v['gained']}/-{v['lost']} (Holm p {v['p_holm']:.2g}), paired time "
                                  f"{v['median_time_difference_s'] or 0:+.0f} s (Holm p {v['p_holm_time']:.2g})")
    print(f"  {name:14s} success {r['success_rate']:.2f} [{lo:.2f}, {hi:.2f}]  median "
          f"{'-' if t is None else f'{t:.0f} s'}  share of ceiling {share}{vs}")
  return 0


if __name__ == "__main__":
  sys.exit(_common.run(main))
