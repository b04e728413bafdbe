"""The ETA's prior of when subjects stop (`core.progress.EndTimes`): for each personalizer setting
of a stored study, 65 quantiles of its subjects' simulated end times (`sim_time_s`), keyed by the
study's whole protocol table, written to hipexo_jax/study/assets/end_times.json. Only subjects
from `--first` on are used, so that a run of the first subjects of the same population (the main
job: ids 0-47 of adults seed 0) is not estimated from its own subjects.

  python sims/end_time_prior.py results/heldout256/test/*/study.nc --first 48
"""

import argparse
import json
import pathlib
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
OUT = ROOT / "hipexo_jax" / "study" / "assets" / "end_times.json"


def main(argv=None):
  import xarray as xr
  sys.path.insert(0, str(ROOT))
  from hipexo_jax.core import runtime, storage
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("studies", nargs="+")
  ap.add_argument("--first", type=int, default=48, help="the first subject id used (default 48)")
  ap.add_argument("--out", default=str(OUT))
  a = ap.parse_args(argv)
  entries = []
  for path in a.studies:
    ds = xr.load_dataset(path)
    cfg = json.loads(ds.attrs["config"])
    t = ds["sim_time_s"].values[ds["subject"].values >= a.first].astype(float)
    if len(t) < 16:
      print(f"{path}: {len(t)} subjects from id {a.first}: too few, left out", file=sys.stderr)
      continue
    q = np.quantile(t, np.linspace(0, 1, 65))
    entries.append(
      {
        "protocol": cfg["protocol"],
        "source": f"{path}, subjects {a.first}-{int(ds['subject'].max())} "
        f"({cfg['preset']}, seed {cfg['seed']}; {len(t)} subjects)",
        "quantiles_s": [round(float(x), 2) for x in q],
      }
    )
    print(f"{path}: {len(t)} subjects, median {np.median(t):.0f} s, at the bound {np.mean(t >= t.max() - 1):.2f}")
  storage.write_json(
    pathlib.Path(a.out),
    {
      "about": "the ETA's prior of subjects' simulated end times (sims/end_time_prior.py)",
      "git_commit": runtime.git_commit(),
      "entries": entries,
    },
  )
  print(f"wrote {a.out}")


if __name__ == "__main__":
  sys.exit(main())
