"""The held-out study (`heldout.py`) and the tuning study (`sensitivity.py`) at population scale, in
the fewest compiled loops: a GPU lease pays ~1 min of compile and ~150 s of per-step latency per
loop whatever its lane count, so every LSPI setting of both studies (25 × the subjects) runs as
lanes of one loop; then the oracle, CMA-ES (with and without the prior), BO, BO with the
hyperparameter fit and the eight speed- and load-change runs (`heldout.py --changes`) as lanes of one more
(`runner.compute(methods=True)`: each lane runs every method and walks its own, bit-identical to
each method's own run). On a CPU, where a loop's time is its arithmetic and two BO members in
one loop hang XLA:CPU (`Lanes.gpu_only`), those run one loop each instead.

It only computes chunks, most valuable first, into OUT/heldout/ and OUT/sensitivity/ exactly as the
two scripts would (the same specs, so the same fingerprints); a run cut off resumes. Afterwards the
two scripts, pointed at those folders with the same arguments, find every chunk done and only
assemble (on any machine):

  python studies/at_scale.py --subjects 256 --train-subjects 256 --out out/scale      # one GPU
  python studies/heldout.py --subjects 256 --train-subjects 256 --chunk-size 256 --changes --out out/scale/heldout
  python studies/sensitivity.py --subjects 256 --chunk-size 256 --out out/scale/sensitivity

On a CPU the same job streams settings x subjects through --lanes lanes and writes each chunk as
its last subject finishes, so a run cut off loses at most the chunks in flight (then assemble with
the same --chunk-size):

  python studies/at_scale.py --subjects 256 --train-subjects 256 --chunk-size 32 --lanes 256 --out out/scale_cpu

With --partial it computes nothing (it only copies the finished chunks of the two settings the
studies share, `share`) and reports what a run into OUT has finished so far, both
studies on the leading chunks that all their settings have finished (heldout.py and
sensitivity.py --partial, into OUT/heldout/partial/ and OUT/sensitivity/partial/).
"""

import pathlib
import shutil
import sys

import jax

import _common
import heldout
import sensitivity
from hipexo_jax.core import storage
from hipexo_jax.study import runner


def share(same: dict, h: pathlib.Path, s: pathlib.Path):
  """The tuning study's settings whose spec equals a held-out method's (`same`: name -> method) get
  that method's finished chunk files and manifest: the same files (same spec, same fingerprint),
  each copied atomically, so a copy is never half there."""
  for a, b in same.items():
    src, dst = h / "test" / b, s / a
    if not (src / "manifest.json").exists():
      continue
    (dst / "chunks").mkdir(parents=True, exist_ok=True)
    for f in [src / "manifest.json", *sorted((src / "chunks").glob("chunk_*.npz"))]:
      t = dst / f.relative_to(src)
      if not t.exists():
        storage.atomic_write(t, lambda p, f=f: shutil.copyfile(f, p))


def report_partial(args, h: pathlib.Path, s: pathlib.Path) -> int:
  common = ["--subjects", str(args.subjects), "--seed", str(args.seed), "--preset", args.preset,
            "--chunk-size", str(args.chunk_size), "--partial"] + (["--config", args.config] if args.config else []) + (
            ["--quiet"] if args.quiet else [])
  changes = [] if args.no_changes else ["--changes", "--change-after", str(args.change_after)]
  heldout.main(common + ["--train-seed", str(args.train_seed), "--train-subjects", str(args.train_subjects),
                         "--out", str(h)] + changes)
  return sensitivity.main(common + ["--out", str(s)])


def main(argv=None):
  ap = _common.parser(__doc__, subjects=256, out="out/scale", partial=True)
  ap.add_argument("--train-seed", type=int, default=1)
  ap.add_argument("--train-subjects", type=int, default=256)
  ap.add_argument("--no-changes", action="store_true", help="skip the speed- and load-change runs")
  ap.add_argument("--change-after", type=float, default=240.0, help="as heldout.py's (default 240 s)")
  ap.add_argument("--part", choices=("all", "lspi", "methods"), default="all",
                  help="only the LSPI settings' loop, or only the other methods' (a lease too short for both)")
  args = ap.parse_args(argv)
  heldout.check_training(args)
  args.chunk_size = args.chunk_size or args.subjects
  base = _common.base_spec(args)
  out = pathlib.Path(args.out)
  h, s = out / "heldout", out / "sensitivity"
  h.mkdir(parents=True, exist_ok=True)
  if args.partial and not (h / "prior.json").exists():
    raise ValueError(
      f"out={args.out!r} is not allowed with --partial: no heldout/prior.json there yet (the run fits it first)"
    )
  sens = dict(sensitivity.settings(base))
  prior = heldout.train_prior(args, h)  # the training population's landscapes, then the prior
  named = dict(heldout.settings(base, dict(heldout.DEFAULT_LEVELS), prior))
  # The tuning study's default and oracle are the held-out study's lspi and oracle where their specs
  # are equal (with the package's default protocol they are): computed once, the files copied.
  same = {a: b for a, b in (("default", "lspi"), ("oracle", "oracle")) if sens[a] == named[b]}
  if args.partial:
    share(same, h, s)
    return report_partial(args, h, s)
  lspi = [n for n in named if n.startswith("lspi")]
  if args.part in ("all", "lspi"):
    runner.compute([(h / "test" / n, named[n]) for n in lspi] +
                  [(s / n, sp) for n, sp in sens.items() if n not in same], progress=not args.quiet, lanes=args.lanes)
  # On a CPU these run one after another: the held-out methods first (BO's 256 took 62 min of
  # 2-core CPU beside the LSPI job once a080015 gathered its update), then the eight
  # change runs (each walks at least to the change and its re-hold), so that a run cut off has
  # finished the most methods.
  runs = [(h / "test" / n, named[n]) for n in ("oracle", "cmaes", "cmaes_prior", "bayesopt", "bayesopt_fit")]
  if not args.no_changes:
    t = base.protocol.zero_torque_s + args.change_after
    for kind, ev in (("speed", {"event_speed_factor": 1.2}), ("load", {"event_load_kg": 10.0})):
      for m in ("lspi", "lspi_all", "bayesopt", "cmaes"):
        runs.append((h / "changes" / kind / m, heldout.change_spec(named[m], t, **ev)))
  if args.part in ("all", "methods"):
    runner.compute(runs, progress=not args.quiet, lanes=args.lanes, methods=jax.default_backend() != "cpu")
  share(same, h, s)
  return 0


if __name__ == "__main__":
  sys.exit(_common.run(main))
