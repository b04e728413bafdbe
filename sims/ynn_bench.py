"""`bench.bench` at 160 and 1024 lanes with YNNPACK fusion off (the package's default) or on:

    HIPEXO_CACHE_DIR= python sims/ynn_bench.py off|on   (~1.5 min each, 2-core CPU)
"""
import json
import sys
from hipexo_jax.experiment import bench
from hipexo_jax.core import runtime
if len(sys.argv) != 2 or sys.argv[1] not in ("on", "off"):
  sys.exit("ynn_bench.py: error: give on or off (YNNPACK fusion)")
if sys.argv[1] == "on":
  runtime.CPU_COMPILER_OPTIONS = {}  # XLA's default: YNNPACK takes dots by its cost model
for n in (160, 1024):
  r = bench.bench(n_subjects=n, seconds=2.0, repeats=3)
  print(
    json.dumps(
      {
        "ynnpack": sys.argv[1],
        "subjects": n,
        **{
          k: round(r[k], 3) for k in ("bare_steps_per_s", "full_steps_per_s", "compile_s", "bare_wall_s", "full_wall_s")
        },
      }
    ),
    flush=True,
  )
