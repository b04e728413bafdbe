"""The chunk size from the measured cost curve: the wall time a study of N subjects is expected
to take with chunks of C lanes, chunked as `hipexo run` runs them (each chunk's loop compacting as
its subjects stop, `experiment.stream`), from two measured things only:

- the per-step cost against lanes on this backend (`stream.STEP_US`, `hipexo bench --subjects N`),
- the simulated times at which subjects stop (a stored study's `sim_time_s`; default the held-out
  256 adults under BO, the main job's personalizer: results/heldout256/test/bayesopt/study.nc),

plus one compile per loop width (`--compile-s`, measured: `hipexo bench`'s full_compile_s). The
model is `core.progress`'s (the ETA's): `loop_wall` of each chunk, Monte Carlo over which
subjects land in which chunk.

  python sims/chunk_choice.py --subjects 48 --out results/chunk_choice.json
"""

import argparse
import json
import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))


def main(argv=None):
  import xarray as xr
  from hipexo_jax.core import progress
  from hipexo_jax.experiment import stream
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--subjects", type=int, default=48)
  ap.add_argument("--study", default="results/heldout256/test/bayesopt/study.nc")
  ap.add_argument("--chunks", type=int, nargs="*", default=[4, 8, 12, 16, 24, 32, 48, 64])
  ap.add_argument("--compile-s", type=float, default=24.0, help="one loop width's compile, s (default: hipexo bench's)")
  ap.add_argument("--draws", type=int, default=400)
  ap.add_argument("--out")
  a = ap.parse_args(argv)
  ends = xr.load_dataset(a.study)["sim_time_s"].values.astype(float)
  rng = np.random.default_rng(0)
  us = lambda w: stream.relative_cost(w) * 1e-6 * 1000.0  # wall s per simulated s at w lanes
  picks = [rng.choice(ends, a.subjects, replace=False) for _ in range(a.draws)]  # the same for every row
  rows = {}
  for c in a.chunks:
    c = min(c, a.subjects)
    for compact in (None, 0.5):
      sched = progress.Schedule(width_of=stream.compacted_width, relative_cost=stream.relative_cost,
                                threshold=compact, compile_s=a.compile_s)
      walls = []
      for pick in picks:
        compiled, wall = {c}, a.compile_s
        for i in range(0, a.subjects, c):
          part = pick[i:i + c]
          size = len(part)
          if size not in compiled:
            wall, compiled = wall + a.compile_s, compiled | {size}
          wall += progress.loop_wall(part, size, us(size), sched, 0.0, compiled)
          # widths compiled during the chunk (the compaction's): counted once over the study
          w = size
          for k in range(size - 1, 0, -1):
            if compact is not None and k <= compact * w:
              nw = stream.compacted_width(k, w)
              if nw < w:
                w = nw
                compiled = compiled | {w}
        walls.append(wall)
      rows[f"{c}{'_compacted' if compact else ''}"] = {"chunk": c, "compacted": compact is not None,
                                                       "wall_s_median": float(np.median(walls))}
  for r in rows.values():
    print(f"chunk {r['chunk']:3d} {'compacted' if r['compacted'] else 'chunked  '}: {r['wall_s_median']:6.0f} s")
  best = min((r for r in rows.values() if r["compacted"]), key=lambda r: r["wall_s_median"])
  print(f"best compacted chunk for {a.subjects} subjects: {best['chunk']}")
  if a.out:
    pathlib.Path(a.out).write_text(json.dumps({"subjects": a.subjects, "study": a.study, "compile_s": a.compile_s,
                                               "step_us": stream.STEP_US, "rows": rows, "best": best}, indent=1))


if __name__ == "__main__":
  sys.exit(main())
