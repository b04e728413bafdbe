"""What reaching η_t buys the wearer (issue 36): the proxy gap across a population.

From a population's landscapes (`hipexo landscape --preset adults --subjects N --seed S [--adapted]`,
LANDSCAPES/landscapes.nc: every subject's η, metabolic power of the modelled muscles and hip
extensor torque over the timing grid, and at zero torque) and, optionally, the stored studies of
the same subjects (`--studies DIR`: every DIR/<method>/study.nc, e.g. results/heldout256/test), per
subject and for each effort measure (the metabolic power, and the extensor torque RMS beside it):

  (a) zero torque, (b) where each personalizer stopped (its final timing, bilinear on the grid;
  converged subjects and all), (c) the η_t contour point nearest (25, 35) %, and the contour's best
  point, (d) the subject's optimum in the bounds (grid plus a local quadratic, `report.effort`);

the share of the available reduction (a − d) captured by (b) and (c); its medians with 95 %
intervals by body mass, height and speed quartile and by adaptation model; the η target that
serves the population best (the median share an η tracker captures, targets 0.06-0.30); and
whether a per-subject target follows from what the exo can sense (η at each subject's optimum
against stride time, body mass, height and η₀, 10-fold cross-validated R²).

Writes OUT/proxy_gap.json, OUT/proxy_gap.png and OUT/target_sweep.png:

  python studies/proxy_gap.py results/proxy_gap256/landscapes.nc --studies results/heldout256/test --out
  results/proxy_gap256
"""

import argparse
import json
import pathlib
import sys

import numpy as np

import _common
from hipexo_jax.core import storage
from hipexo_jax.experiment import landscapes
from hipexo_jax.report import effort, plots, stats
from hipexo_jax.study import dataset

TARGETS = np.round(np.arange(0.06, 0.305, 0.01), 3)
GROUPS = {"body_mass_kg": "body mass", "height_m": "height", "speed_mps": "speed"}


def _ci(x) -> dict:
  m, lo, hi = stats.median_ci(x)
  n = int(np.sum(np.isfinite(np.asarray(x, float))))
  return {"median": m, "ci95": [lo, hi], "n": n}


def _studies(folder, ds) -> dict:
  """{method: (final timings (n, 2), converged (n,))} of the stored studies in `folder` on the
  landscapes' subjects: each study.nc trusted only if intact (`dataset.read_trusted` against its
  manifest) and on the same subjects (ids and bodies)."""
  out = {}
  for d in sorted(pathlib.Path(folder).iterdir()):
    if not (d / "study.nc").is_file():
      continue
    st = dataset.read_trusted(d, json.loads((d / "manifest.json").read_text()))
    ids = ds["subject"].values
    pos = {int(s): i for i, s in enumerate(st["subject"].values)}
    if not all(int(s) in pos for s in ids):
      raise ValueError(f"studies={str(folder)!r} is not allowed: {d.name} lacks some of the landscapes' subjects")
    sel = np.array([pos[int(s)] for s in ids])
    if (
      not np.allclose(st["body_mass_kg"].values[sel], ds["body_mass_kg"].values) or st.attrs["seed"] != ds.attrs["seed"]
    ):
      raise ValueError(f"studies={str(folder)!r} is not allowed: {d.name} is not on the landscapes' subjects "
                       "(seed or bodies differ)")
    t = np.stack([st["final_t_peak"].values[sel], st["final_t_offset"].values[sel]], -1).astype(float)
    out[d.name] = (t, st["converged"].values[sel].astype(bool))
  return out


def _by_group(ds, y) -> dict:
  out = {}
  for key in GROUPS:
    x = ds[key].values
    edges = np.unique(np.quantile(x, np.linspace(0, 1, 5)))
    idx = np.clip(np.digitize(x, edges[1:-1]), 0, len(edges) - 2)
    out[key] = [{"range": [float(edges[b]), float(edges[b + 1])], **_ci(y[idx == b])} for b in range(len(edges) - 1)]
  am = ds["adaptation_model"].values
  out["adaptation_model"] = {str(m): _ci(y[am == m]) for m in np.unique(am)}
  return out


def analyze(ds, methods: dict) -> dict:
  land = {k: ds[k].values for k in landscapes.GRIDS}
  land.update(peak_pct=ds["peak"].values.astype(float), offset_pct=ds["offset"].values.astype(float))
  cfg = json.loads(ds.attrs["config"])
  target = float(cfg["eta_target"])
  mass = ds["body_mass_kg"].values
  out = {"subjects": int(ds.sizes["subject"]), "preset": ds.attrs["preset"], "seed": int(ds.attrs["seed"]),
         "adapted": bool(cfg.get("adapted", False)), "warmup_cycles": cfg.get("warmup_cycles"),
         "eta_target": target, "reachable_fraction": float(ds["reachable"].values.mean()),
         "landscapes_commit": ds.attrs.get("git_commit"), "measures": {}}
  timings = {m: t for m, (t, _) in methods.items()}
  sweeps, eta_opt, gaps = {}, {}, {}
  for measure, key in landscapes.EFFORTS.items():
    zero = ds[f"zero_{key}"].values.astype(float)
    gap = gaps[measure] = effort.proxy_gap(land, key, zero, target, timings=timings)
    with np.errstate(all="ignore"):
      red = {k: 1 - gap[k] / gap["zero"] for k in ("optimum", "contour", "contour_best", *timings)}
    m = {"zero_median": _ci(zero), "optimum_reduction": _ci(red["optimum"]),
         "contour_reduction": _ci(red["contour"]), "share_contour": _ci(gap["share_contour"]),
         "share_contour_best": _ci(gap["share_contour_best"]),
         "share_contour_positive_fraction": float(np.mean(gap["share_contour"][np.isfinite(gap["share_contour"])] > 0)),
         "optimum_at_bound_fraction": float(gap["optimum_at_bound"].mean()),
         "optimum_t_peak": _ci(gap["optimum_t_peak"]), "optimum_t_offset": _ci(gap["optimum_t_offset"]),
         "by": _by_group(ds, gap["share_contour"]), "personalizers": {}}
    if measure == "metabolic":
      m["zero_w_kg"] = _ci(zero / mass)
      m["optimum_w_kg"] = _ci(gap["optimum"] / mass)
    for name, (_, conv) in methods.items():
      m["personalizers"][name] = {"share_all": _ci(gap[f"share_{name}"]), "reduction_all": _ci(red[name]),
                                  "share_converged": _ci(gap[f"share_{name}"][conv]),
                                  "reduction_converged": _ci(red[name][conv]), "converged": int(conv.sum())}
    sw = effort.target_sweep(land, key, zero, TARGETS)
    m["target_sweep"] = {
      "targets": sw["targets"].tolist(),
      "median_share": sw["median_share"].tolist(),
      "reachable_fraction": sw["reachable_fraction"].tolist(),
      "best_target": sw["best_target"],
      "median_share_at_best": float(np.nanmax(sw["median_share"])),
      "best_reachable_target": sw["best_reachable_target"],
      "median_share_at_best_reachable": float(
        sw["median_share"][int(np.argmin(np.abs(TARGETS - sw["best_reachable_target"])))]
      )
      if np.isfinite(sw["best_reachable_target"])
      else None,
      "median_share_at_0.16": float(sw["median_share"][int(np.argmin(np.abs(TARGETS - 0.16)))]),
    }
    e = effort.eta_at_optimum(land, key)
    feats = {"stride_s": ds["stride_s"].values, "body_mass_kg": mass, "height_m": ds["height_m"].values,
             "eta0": ds["zero_eta"].values}
    pr = effort.predictability(e, feats)
    per_subject = np.array([effort.tracked({k: (v[s:s + 1] if k in landscapes.GRIDS else v) for k, v in land.items()},
                                           key, float(pr["cv_predictions"][s]))[0]
                            if np.isfinite(pr["cv_predictions"][s]) else np.nan for s in range(len(e))])
    m["eta_at_optimum"] = _ci(e)
    m["eta_at_optimum_predictable"] = {k: v for k, v in pr.items() if k != "cv_predictions"}
    m["share_with_predicted_target"] = _ci(effort.share(zero, per_subject, gap["optimum"]))
    out["measures"][measure] = m
    sweeps[measure], eta_opt[measure] = sw, e
  return out, sweeps, eta_opt, gaps


def join(paths):
  """One landscape dataset from parts of one population run (`--first`): the same settings apart
  from the subjects, no subject twice; refused in one line otherwise."""
  import xarray as xr
  parts = []
  for p in paths:
    if not pathlib.Path(p).is_file():
      raise ValueError(f"landscapes={p!r} is not allowed: no such file")
    ds = xr.load_dataset(p)
    if "metabolic_w" not in ds or "zero_metabolic_w" not in ds:
      raise ValueError(f"landscapes={p!r} is not allowed: it has no muscle grids (made before issue 36); "
                       "run hipexo landscape --preset again")
    parts.append(ds)
  same = lambda ds: {k: v for k, v in json.loads(ds.attrs["config"]).items() if k not in ("subjects", "first")}
  for p, ds in zip(paths[1:], parts[1:]):
    if same(ds) != same(parts[0]):
      raise ValueError(
        f"landscapes={p!r} is not allowed: its settings differ from {paths[0]!r}'s (only the subjects may)"
      )
  if len(parts) == 1:
    return parts[0]
  ds = xr.concat(parts, "subject").sortby("subject")
  if len(np.unique(ds["subject"].values)) != ds.sizes["subject"]:
    raise ValueError("landscapes: some subjects are in more than one part")
  ds.attrs = dict(parts[0].attrs)
  cfg = json.loads(ds.attrs["config"])
  cfg.update(subjects=int(ds.sizes["subject"]), first=int(ds["subject"].values.min()))
  ds.attrs["config"] = json.dumps(cfg)
  ds.attrs["git_commit"] = ",".join(sorted({str(d.attrs.get("git_commit")) for d in parts}))
  return ds


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("landscapes", nargs="+", help="landscapes.nc of `hipexo landscape --preset` (several: parts of one "
                                                 "population run with --first, joined in subject order)")
  ap.add_argument("--studies", help="a folder of stored studies (<method>/study.nc) of the same subjects")
  ap.add_argument("--out", default="out/proxy_gap")
  args = ap.parse_args(argv)
  ds = join(args.landscapes)
  methods = _studies(args.studies, ds) if args.studies else {}
  storage.check_out_dir(args.out)
  out = pathlib.Path(args.out)
  out.mkdir(parents=True, exist_ok=True)
  result, sweeps, eta_opt, gaps = analyze(ds, methods)
  storage.write_json(out / "proxy_gap.json", result)
  for measure, gap in gaps.items():  # the figure draws what was computed here, from the grids
    ds = ds.assign({f"{measure}_{k}": ("subject", np.asarray(v)) for k, v in gap.items()})
  plots.proxy_gap(ds, out / "proxy_gap.png")
  feats = {"stride_s": (ds["stride_s"].values, "stride time (s)"), "eta0": (ds["zero_eta"].values, "η₀ (zero torque)")}
  plots.target_sweep(sweeps, eta_opt, feats, out / "target_sweep.png", result["subjects"],
                     f"{result['subjects']} {result['preset']} subjects (seed {result['seed']}, adaptation "
                     f"{'on' if result['adapted'] else 'off'}): which η target serves them")
  for measure, m in result["measures"].items():
    f = lambda d: f"{d['median']:.2f} [{d['ci95'][0]:.2f}, {d['ci95'][1]:.2f}]"
    print(
      f"{measure}: optimum saves {f(m['optimum_reduction'])} (median, 95 % CI) against zero torque; "
      f"the eta_t point nearest (25, 35) % captures {f(m['share_contour'])} of it (n={m['share_contour']['n']}); "
      f"optimum on a bound for {m['optimum_at_bound_fraction']:.0%}; best single target "
      f"{m['target_sweep']['best_target']:.2f} ({m['target_sweep']['median_share_at_best']:.2f} vs "
      f"{m['target_sweep']['median_share_at_0.16']:.2f} at 0.16; among targets half can reach: "
      f"{m['target_sweep']['best_reachable_target']:.2f}, "
      f"{m['target_sweep']['median_share_at_best_reachable'] or float('nan'):.2f}); "
      f"eta at the optimum from sensed features: "
      f"CV R² {m['eta_at_optimum_predictable']['cv_r2']:.2f}"
    )
    for name, p in m["personalizers"].items():
      print(f"  {name}: share where it stopped {f(p['share_all'])} (all), {f(p['share_converged'])} "
            f"({p['converged']} converged)")
  print(f"wrote {out}/proxy_gap.json, proxy_gap.png, target_sweep.png")
  return 0


if __name__ == "__main__":
  sys.exit(_common.run(main))
