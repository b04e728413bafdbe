"""`hipexo` command line: the parser, and `main`, which runs one command (`commands.py`).

Only light modules at import (the standard library and `core`'s limits and validation), so that
`hipexo --help` and every bad-argument error answer at once; the commands, which import JAX and
MuJoCo, are imported once the arguments are parsed. That import, in `main`, and the public API's
in `hipexo_jax/__init__.py` are the package's only deferred imports of its own modules.
"""

import argparse
import sys

from hipexo_jax.cli.guard import guarded
from hipexo_jax.core import limits, runtime
from hipexo_jax.core.errors import EXIT_BAD_INPUT

def _add_subject_args(p):
  m, h, v = (limits.SUBJECT_RANGES[k] for k in ("body_mass_kg", "height_m", "speed_mps"))
  p.add_argument("--mass", type=float, default=80.0, help=f"body mass, kg ({m[0]:g}-{m[1]:g}; 80: the paper's subject)")
  p.add_argument("--height", type=float, default=1.72, help=f"height, m ({h[0]:g}-{h[1]:g})")
  p.add_argument("--speed", type=float, default=1.3, help=f"treadmill speed, m/s ({v[0]:g}-{v[1]:g})")
  p.add_argument("--seed", type=int, default=0, help="the noise's seed (0..2**32-1)")
  p.add_argument("--json", action="store_true", help="print one JSON object on stdout")




class _Help(argparse.RawDescriptionHelpFormatter):
  """Help that shows every option's default (an option without one says what it falls back to)."""

  def _get_help_string(self, action):
    h = action.help or ""
    if action.default not in (None, False, argparse.SUPPRESS) and "%(default)" not in h:
      h += " (default: %(default)s)"
    return h


_P, _O = limits.PEAK_BOUNDS_PCT, limits.OFFSET_BOUNDS_PCT
_ST = limits.STUDY


def _add_study_args(p, out: str, chunk: int):
  p.add_argument("--config", help="TOML with [study] (see studies/adults.toml) and [protocol] tables; "
                 "the options below override its [study]")
  p.add_argument(
    "--subjects",
    type=int,
    default=None,
    help=f"subjects of the population, 0..N-1 (integer >= 1; default: the config's, else {_ST['subjects']})",
  )
  p.add_argument("--seed", type=int, default=None,
                 help=f"the population's seed (0..2**32-1; default: the config's, else {_ST['seed']})")
  p.add_argument("--chunk-size", dest="chunk_size", type=int, default=None,
                 help=f"subjects per compiled chunk, each written atomically (default: the config's, else "
                      f"min({chunk}, subjects))")
  p.add_argument("--out", default=out, help="folder of the study (resumable: finished chunks are kept)")
  p.add_argument("--human", choices=limits.HUMANS, default=None,
                 help="the wearer (overrides the config's [protocol] human; default tracked): legs that track a "
                      "normative gait, or the muscle-driven reflex walker (docs/walker.md), whose falls are counted")
  p.add_argument("--json", action="store_true", help="print the result as one JSON object on stdout (no progress)")
  _add_quiet_arg(p)


def _add_quiet_arg(p):
  p.add_argument("--quiet", action="store_true", help="no progress bar (it is shown only on a terminal anyway)")


def _add_lanes_arg(p):
  p.add_argument("--lanes", type=int, default=None,
                 help="stream the subjects through this many lanes of one compiled loop, a finished subject's "
                      "lane taking the next (same results; default: chunk after chunk)")


def _add_cluster_args(p):
  p.add_argument(
    "--workers",
    type=int,
    default=None,
    help="worker processes of a local Dask cluster, each with its share of the cores, running the "
    "chunks at once (integer >= 1; 1: this process alone; more than the chunks are not started; "
    "default: $HIPEXO_WORKERS, else 1 on a GPU machine (local workers would share its GPU), else one per 2 cores: 1 "
    "on a 2-core machine, whose one process already keeps both busy); the same dataset bit for bit",
  )
  p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                 help="run the chunks on an existing Dask cluster instead (tcp://host:8786, or tls:// with Dask's "
                      "security settings; docs/cluster.md)")


def _add_velocity_arg(p):
  p.add_argument("--velocity-cutoff-hz", dest="velocity_cutoff_hz", type=float, default=None,
                 help=f"cut-off of the encoder-velocity filter behind the power and eta, Hz "
                      f"({limits.VELOCITY_CUTOFF_HZ[0]:g}-{limits.VELOCITY_CUTOFF_HZ[1]:g}; default: the device's 40)")


def _simulate_command(add):
  """`hipexo simulate`'s arguments."""
  p = add("simulate", "simulate subjects in one mode (free walking, the exo worn at zero torque, or "
          "assisting at one timing) and print per-cycle results")
  p.add_argument("--mode", choices=limits.MODES, default="zero-torque", help="what the exo does")
  p.add_argument(
    "--peak", type=float, default=25.0, help=f"t_peak with --mode assist, %% of gait cycle ({_P[0]:g}-{_P[1]:g})"
  )
  p.add_argument("--offset", type=float, default=35.0,
                 help=f"t_offset with --mode assist, %% of gait cycle ({_O[0]:g}-{_O[1]:g}, greater than t_peak)")
  p.add_argument(
    "--subjects", type=int, default=1, help="copies of the subject (integer >= 1), each with its own noise"
  )
  p.add_argument("--cycles", type=int, default=10, help="gait cycles recorded per subject")
  p.add_argument("--sides", choices=tuple(limits.SIDES), default="left",
                 help="with --mode assist: the assisted hips (the paper's device: the left; the hip-exo studies "
                      "whose metabolic savings docs/walker.md compares: both); measures are of the left side")
  p.add_argument("--human", choices=limits.HUMANS, default="tracked",
                 help="the wearer: legs that track a normative gait on a fixed pelvis, or the muscle-driven reflex "
                      "walker (docs/walker.md), which can fall")
  p.add_argument(
    "--seconds",
    type=float,
    default=60.0,
    help=f"with --human walker: simulated seconds ({limits.WALK_SECONDS[0]:g}-{limits.WALK_SECONDS[1]:g}); "
    "the second half is measured",
  )
  _add_subject_args(p)
  _add_velocity_arg(p)
  p.set_defaults(fn="simulate")


def _landscape_command(add):
  """`hipexo landscape`'s arguments."""
  p = add("landscape", "assisted eta, power and effort over the (peak, offset) grid of one subject; "
          "with --preset, of every subject of a population")
  p.add_argument("--cycles", type=int, default=None, help="cycles per grid cell (default: 10; with --preset 20, >= 10)")
  p.add_argument(
    "--out", help="also write the grid to this JSON file (with --preset: a folder; default there: out/landscapes)"
  )
  p.add_argument("--preset", choices=limits.PRESETS, help="a population: every subject's landscape")
  p.add_argument("--subjects", type=int, default=16, help="with --preset: subjects 0..N-1")
  p.add_argument(
    "--chunk-size", type=int, default=None, help="with --preset: subjects per compiled chunk (default: min(N, 8))"
  )
  p.add_argument(
    "--first", type=int, default=0, help="with --preset: the first subject's id (subjects FIRST..FIRST+N-1)"
  )
  p.add_argument(
    "--adapted",
    action="store_true",
    help="with --preset: each subject's own adaptation model on, measured after --warmup cycles at each timing",
  )
  p.add_argument(
    "--warmup", type=int, default=None, help="with --preset: cycles walked before measuring (default 5; --adapted 150)"
  )
  _add_quiet_arg(p)
  _add_subject_args(p)
  _add_velocity_arg(p)
  p.set_defaults(fn="landscape")


def _paper_command(add):
  """`hipexo paper`'s arguments."""
  p = add("paper", "the paper's LSPI experiment on its nominal subject (80 kg, 1.72 m, 1.3 m/s)")
  p.add_argument("--trials", type=int, default=4, help="independent trials (integer >= 1)")
  p.add_argument("--seed", type=int, default=0, help="the trials' seed (0..2**32-1)")
  p.add_argument("--out", default="out/paper", help="folder for summary.json and plots ('' for none)")
  p.add_argument("--config", help="TOML file with a [protocol] table (fields of ProtocolConfig)")
  p.add_argument("--json", action="store_true", help="print the summary as one JSON object on stdout")
  _add_quiet_arg(p)
  p.set_defaults(fn="paper")


def _run_command(add):
  """`hipexo run`'s arguments."""
  p = add(
    "run",
    f"a population study (resumable) into --out: the protocol for every subject, with the "
    f"config's personalizer (default {limits.RUN_PERSONALIZER}, the held-out population's winner; "
    f"the paper's LSPI: [protocol] personalizer = \"lspi\"); defaults {_ST['subjects']} {_ST['preset']}, seed "
    f"{_ST['seed']}",
  )
  _add_study_args(p, "out/run", _ST["chunk_size"])
  _add_lanes_arg(p)
  _add_cluster_args(p)
  p.set_defaults(fn="run")


def _compare_command(add):
  """`hipexo compare`'s arguments."""
  p = add(
    "compare",
    "the personalizers on the same subjects (one resumable study each): by default LSPI, Bayesian "
    "optimization, CMA-ES, a fixed timing and the oracle (the ceiling); metabolic_bo, metabolic_cmaes and "
    "metabolic_refine optimize the measured metabolic cost (40-min cap; then every method walks its answer 2 min)",
  )
  _add_study_args(p, "out/compare", 64)
  p.add_argument("--methods", nargs="+", default=list(limits.COMPARE_DEFAULT), choices=limits.PERSONALIZERS,
                 help="which personalizers; the oracle (the ceiling) is added unless --no-oracle")
  p.add_argument("--no-oracle", dest="no_oracle", action="store_true", help="leave out the oracle's ceiling")
  p.add_argument(
    "--metabolic-cap",
    dest="metabolic_cap",
    type=float,
    default=2400.0,
    metavar="S",
    help="the metabolic methods' cap on assisted walking, s (default 2400: 40 min; at least the protocol's)",
  )
  _add_lanes_arg(p)
  _add_cluster_args(p)
  p.set_defaults(fn="compare")


def _bench_command(add):
  """`hipexo bench`'s arguments."""
  p = add(
    "bench", "steps/s of the bare MJX step and of the full stack (heavy on a CPU: try --subjects 64 --seconds 0.5)"
  )
  p.add_argument("--subjects", type=int, default=1024, help="subjects stepped at once")
  p.add_argument("--seconds", type=float, default=2.0, help="simulated seconds per subject")
  p.add_argument("--impl", default=None, choices=limits.IMPLS,
                 help="MJX implementation of the physics step (default: $HIPEXO_IMPL, else jax; warp needs "
                      "warp-lang; not with --kernels/--profile)")
  mode = p.add_mutually_exclusive_group()
  mode.add_argument("--protocol", action="store_true",
                    help="instead: wall time of the whole paper protocol for --subjects subjects")
  mode.add_argument(
    "--kernels",
    action="store_true",
    help="instead: kernels (fusions, copies, custom calls) per loop iteration of the compiled bare and full loops",
  )
  mode.add_argument(
    "--profile",
    action="store_true",
    help="instead: where the full stack's time goes, by source file and line (one traced call of --seconds)",
  )
  mode.add_argument("--walker", action="store_true",
                    help="instead: the reflex walker's 1 kHz step (zero torque) beside the tracked human's, "
                         "--subjects lanes of distinct bodies, compile apart (docs/walker.md)")
  mode.add_argument("--population", type=int, default=None, metavar="N",
                    help="instead: the real job (the whole protocol for N adults, seed 0) in each of --modes "
                         "through --lanes lanes: wall, start-up, subjects/min, subject-steps/s, work efficiency")
  p.add_argument(
    "--lanes",
    type=int,
    default=None,
    help=f"with --population: lanes (= chunk size when chunked; default min(N, {limits.STUDY['chunk_size']}))",
  )
  p.add_argument("--modes", nargs="+", default=["chunked", "compacted", "streamed", "streamed_compacted"],
                 choices=("chunked", "compacted", "streamed", "streamed_compacted"),
                 help="with --population: which ways to run it, in this order (compacted: chunk after chunk, each "
                      "loop narrowing as its subjects stop, hipexo run's default)")
  p.add_argument("--workers", type=int, default=None, metavar="W",
                 help="with --population: instead of --modes, `hipexo run`'s study of N adults in this process and "
                      "then on a local Dask cluster of W worker processes (W >= 2), side by side: wall, cores busy, "
                      "the cluster's start-up, each worker's peak memory, the same results")
  p.add_argument("--config", help="with --population: TOML with a [protocol] table (default: the paper's)")
  p.add_argument("--out", help="with --population: also write the result to this JSON file")
  p.add_argument("--json", action="store_true", help="print the result as one JSON object on stdout")
  p.set_defaults(fn="bench")


class _Parser(argparse.ArgumentParser):
  """argparse with a one-line error (what was wrong and where to look), not the usage block: a bad
  choice or a missing value reads like every other bad input (`core.errors`)."""

  def error(self, message):
    command = self.prog.split()[1:]  # a subcommand's parser is "hipexo simulate"
    where = f" (hipexo {' '.join(command)} --help for usage)" if command else " (hipexo --help for usage)"
    print(f"hipexo: error: {message}{where}", file=sys.stderr)
    raise SystemExit(EXIT_BAD_INPUT)


def parser():
  ap = _Parser(prog="hipexo", description=__doc__, formatter_class=_Help)
  sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
  add = lambda name, help: sub.add_parser(name, help=help, description=help, formatter_class=_Help)
  _simulate_command(add)
  _landscape_command(add)
  _paper_command(add)
  _run_command(add)
  _compare_command(add)
  _bench_command(add)
  return ap


def main(argv=None) -> int:
  """Runs `hipexo` with `argv` (default: the process's); returns the exit code (`core.errors`)."""
  try:
    args = parser().parse_args(argv)
  except SystemExit as e:  # --help (0) or a bad argument (2, said in one line by `_Parser`)
    return int(e.code or 0)
  try:
    runtime.use_host_cores()  # before JAX starts
  except ValueError as e:
    print(f"hipexo: error: {e}", file=sys.stderr)
    return EXIT_BAD_INPUT
  from hipexo_jax.cli import commands  # the deferred import (module docstring): JAX starts here
  return guarded(lambda: commands.run(args), "hipexo")


if __name__ == "__main__":
  sys.exit(main())
