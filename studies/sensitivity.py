"""The tuning study: how LSPI's success across a population depends on its settings, one at a time
around the defaults, on the same subjects, against the ceiling (the oracle on those subjects).

Settings: α, η_t, R_x, R_u, γ, exploration, the initial gains' range, the window length, the
policy-update period, LSTD-Q on all samples or the last window's, and out-of-bounds keep/clip.
Settings that differ only in traced fields run as lanes of one compiled loop (`runner.lane_groups`).
Each setting is a resumable study in OUT/<setting>/; OUT/sweep.nc holds the per-setting summaries;
OUT/sensitivity.json the success rate with its 95 % Wilson interval and median time per setting,
each against the default on the same subjects (subjects gained and lost, McNemar's exact p and
Holm's adjustment over the settings), the oracle's ceiling and the largest effects;
OUT/sensitivity.png one panel per parameter.

  python studies/sensitivity.py --subjects 256 --chunk-size 256 --out out/studies/sensitivity   # one GPU
  python studies/sensitivity.py --subjects 8 --out out/studies/sensitivity                      # the CPU
"""

import math
import sys

import numpy as np

import _common
from hipexo_jax.report import plots
from hipexo_jax.report import stats
from hipexo_jax.study import runner
from hipexo_jax.study.spec import StudySpec

# One-at-a-time levels around the defaults (alpha 7, eta_t 0.16, r_x 1, r_u 1e-3 I, gamma 0.5,
# exploration 2 %, initial gains U(-1, 1), window 5 cycles, policy update every 15 samples,
# samples "all", out of bounds "keep").
LEVELS = {
    "alpha": (3.5, 14.0),
    "eta_target": (0.14, 0.18),
    "r_x": (0.3, 3.0),
    "r_u": (((1e-4, 0.0), (0.0, 1e-4)), ((1e-2, 0.0), (0.0, 1e-2))),
    "gamma": (0.2, 0.8),
    "explore_std_pct": ((1.0, 1.0), (3.0, 3.0)),
    "init_gain": (0.3, 3.0),  # K0 ~ U(-g, g) on both components
    "window_cycles": (3, 8),
    "update_period": (10, 25),
    "samples": ("window",),
    "out_of_bounds": ("clip",),
}


def label(name, value):
  if name == "r_u":
    return f"r_u={value[0][0]:g}I"
  if name == "explore_std_pct":
    return f"explore={value[0]:g}%"
  if isinstance(value, str):
    return f"{name}={value}"
  return f"{name}={value:g}"


def vary(base, name, value):
  if name == "init_gain":
    return _common.vary(base, init_gain_low=(-value, -value), init_gain_high=(value, value))
  return _common.vary(base, **{name: value})


def settings(base: StudySpec, only=None, oracle: bool = True):
  out = [("default", base)]
  for name, values in LEVELS.items():
    if only and name not in only:
      continue
    out += [(label(name, v), vary(base, name, v)) for v in values]
  if oracle:
    out.append(("oracle", _common.vary(base, personalizer="oracle")))
  return out


def summarize(sweep, studies) -> dict:
  """Per setting: success with its Wilson interval and the median time; against the default on the
  same subjects (`stats.paired_studies`: subjects gained and lost, McNemar's exact p, the paired
  difference's interval, the paired median time difference and Wilcoxon's p; both p-values
  Holm-adjusted over the settings)."""
  rows = {}
  base = studies["default"]
  for name, ds in studies.items():
    conv = ds["converged"].values.astype(bool)
    t = ds["assisted_time_s"].values[conv]
    rows[name] = {"subjects": int(len(conv)), "success_rate": float(conv.mean()),
                  "success_ci95": stats.wilson(int(conv.sum()), len(conv)),
                  "median_time_s": float(np.median(t)) if len(t) else None}
    if name != "default":
      rows[name]["vs_default"] = stats.paired_studies(base, ds)
  others = [n for n in rows if n not in ("default", "oracle")]
  stats.adjust_family([rows[n]["vs_default"] for n in others])
  effects = sorted(
    ((n, rows[n]["vs_default"]) for n in others), key=lambda t: (-abs(t[1]["difference"]), t[1]["p_mcnemar"])
  )
  return {"settings": rows, "ceiling_oracle": rows.get("oracle"),
          "effects_on_success_largest_first": [{"setting": n, "minus_default": v["difference"], "gained": v["gained"],
                                                "lost": v["lost"], "p_mcnemar": v["p_mcnemar"], "p_holm": v["p_holm"],
                                                "median_time_difference_s": v["median_time_difference_s"],
                                                "p_holm_time": v["p_holm_time"]}
                                               for n, v in effects]}


def plot(summary, path):
  plt = plots.pyplot()
  if plt is None:
    return None
  rows = summary["settings"]
  names = list(LEVELS)
  cols = 4
  fig, axes = plt.subplots(math.ceil(len(names) / cols), cols, figsize=(16, 3.2 * math.ceil(len(names) / cols)),
                           squeeze=False)
  d = rows["default"]
  for ax, name in zip(axes.flat, names):
    pts = [("default", d)] + [
      (k, v)
      for k, v in rows.items()
      if k.startswith(("init_gain" if name == "init_gain" else "explore" if name == "explore_std_pct" else name) + "=")
    ]
    xs = np.arange(len(pts))
    y = [v["success_rate"] for _, v in pts]
    lo = [v["success_rate"] - v["success_ci95"][0] for _, v in pts]
    hi = [v["success_ci95"][1] - v["success_rate"] for _, v in pts]
    ax.errorbar(xs, y, yerr=[lo, hi], fmt="o", capsize=4)
    if summary["ceiling_oracle"]:
      ax.axhline(summary["ceiling_oracle"]["success_rate"], color="g", ls="--", lw=1, label="oracle (ceiling)")
    ax.axhline(d["success_rate"], color="0.5", lw=0.8)
    ax.set_xticks(xs, [k.split("=", 1)[-1] if k != "default" else "default" for k, _ in pts], fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_title(name, fontsize=10)
    ax.set_ylabel("success (95 % CI)")
  for ax in list(axes.flat)[len(names):]:
    ax.axis("off")
  axes.flat[0].legend(fontsize=8)
  n = rows["default"]["subjects"]
  fig.suptitle(
    f"LSPI success by setting, one at a time, {n} subjects each (grey: default; green: the oracle's ceiling)"
  )
  return plots.save(fig, path)


def main(argv=None):
  ap = _common.parser(__doc__, subjects=4, out="out/studies/sensitivity", partial=True)
  ap.add_argument("--only", nargs="*", choices=list(LEVELS), help="vary only these settings")
  ap.add_argument("--no-oracle", action="store_true", help="skip the ceiling (it measures every subject's landscape)")
  args = ap.parse_args(argv)
  sweep, studies = runner.run_sweep(settings(_common.base_spec(args), args.only, not args.no_oracle), args.out,
                                   progress=not args.quiet, lanes=args.lanes, partial=args.partial)
  if "default" not in studies:
    raise ValueError(f"out={args.out!r} is not allowed with --partial: the default setting has no finished chunk yet")
  summary = summarize(sweep, studies)
  if args.partial:
    summary = {"partial": sweep.attrs["partial"], **summary}
    print(f"partial: {sweep.attrs['partial']}")
  out = _common.report_dir(args)
  _common.write_json(out / "sensitivity.json", summary)
  plots.sweep(sweep, out / "sweep.png", "LSPI sensitivity (one at a time)")
  plot(summary, out / "sensitivity.png")
  for name, r in summary["settings"].items():
    lo, hi = r["success_ci95"]
    t = "-" if r["median_time_s"] is None else f"{r['median_time_s']:.0f} s"
    v = r.get("vs_default")
    vs = (
      ""
      if v is None
      else f"  vs default +{v['gained']}/-{v['lost']} (McNemar p {v['p_mcnemar']:.2g}"
      + (
        f", Holm {v['p_holm']:.2g}; paired time {v['median_time_difference_s'] or 0:+.0f} s, Holm p "
        f"{v['p_holm_time']:.2g})"
        if "p_holm" in v
        else ")"
      )
    )
    print(f"  {name:22s} success {r['success_rate']:.2f} [{lo:.2f}, {hi:.2f}]  median time {t}{vs}")
  return 0


if __name__ == "__main__":
  sys.exit(_common.run(main))
