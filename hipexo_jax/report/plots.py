"""Figures of studies, sweeps, comparisons and landscapes (matplotlib, Agg; skipped with a note
where matplotlib is not importable)."""

import json
import pathlib
import sys

import numpy as np

from hipexo_jax.core import storage
from hipexo_jax.report import failures, stats, summary
from hipexo_jax.report.contour import REFERENCE_PCT


def pyplot():
  """matplotlib.pyplot on the Agg backend, or None (with a note on stderr) where matplotlib is
  not importable, e.g. a bare accelerator machine: the datasets are still written and can be
  plotted elsewhere."""
  try:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
  except ImportError:
    print("hipexo: plots skipped: matplotlib is not importable", file=sys.stderr)
    return None
  return plt


def save(fig, path) -> pathlib.Path:
  """tight_layout, write the PNG, close the figure."""
  import matplotlib.pyplot as plt
  fig.tight_layout()
  try:
    return storage.atomic_write(
      path, lambda p: fig.savefig(p, dpi=90, format=pathlib.Path(path).suffix.lstrip(".") or "png")
    )
  finally:
    plt.close(fig)


def _protocol(ds) -> dict:
  return json.loads(ds.attrs["config"])["protocol"]


def _assisted_times(ds):
  """Each window's assisted walking time (s) per (subject, update): its trial time less the
  subject's start of assistance (its simulated time at the stop less its assisted time; within a
  50-step block)."""
  start = ds["sim_time_s"].values - ds["assisted_time_s"].values
  return ds["time_s"].values - start[:, None]


def converged_fraction(ds, grid):
  """The fraction of all subjects converged by each assisted time in `grid` (s): a cumulative
  curve whose censoring is the cap (a subject that has not converged by then never does)."""
  conv = ds["converged"].values.astype(bool)
  t = ds["assisted_time_s"].values[conv]
  n = ds.sizes["subject"]
  return np.array([np.sum(t <= g) for g in grid]) / max(n, 1)


def _curves(a, groups, cap_s, colors=None):
  """Converged-fraction curves of `groups` ({label: dataset}) on axis `a`, each with its final
  success rate's 95 % Wilson interval at the cap; the legend (placed below the axes) names k/n."""
  grid = np.linspace(0.0, cap_s, 400)
  for j, (label, ds) in enumerate(groups.items()):
    n = ds.sizes["subject"]
    k = int(ds["converged"].values.astype(bool).sum())
    lo, hi = stats.wilson(k, n)
    color = None if colors is None else colors[j]
    (line,) = a.step(grid, converged_fraction(ds, grid), where="post", color=color, label=f"{label}: {k}/{n}")
    if n:
      a.errorbar([cap_s * (1.005 + 0.012 * j)], [k / n], yerr=[[k / n - lo], [hi - k / n]], color=line.get_color(),
                 capsize=3, fmt="o", ms=3)
  a.axvline(cap_s, color="0.5", lw=0.8, ls="--")
  a.text(cap_s, 1.01, " cap", fontsize=8, color="0.4", va="bottom")
  a.set_xlim(0, cap_s * (1.02 + 0.012 * len(groups)))
  a.set_ylim(0, 1.05)
  a.set_xlabel("assisted walking time (s)")
  a.set_ylabel("fraction converged (of all)")
  a.legend(fontsize=8, loc="upper left", bbox_to_anchor=(0.0, -0.18), ncol=2, frameon=False)


def _by_model(ds):
  models = ds["adaptation_model"].values if "adaptation_model" in ds else np.array(["none"] * ds.sizes["subject"])
  return {str(m): ds.isel(subject=np.flatnonzero(models == m)) for m in np.unique(models)}


def _band(a, x, y, bins, label, color):
  """Median and 10-90 % band of y over bins of x, drawn where a bin holds >= 3 values (the panels
  bin so that every subject of the group is in every bin; the label names how many)."""
  idx = np.digitize(x, bins) - 1
  q = np.full((len(bins) - 1, 3), np.nan)
  for b in range(len(bins) - 1):
    v = y[(idx == b) & np.isfinite(y)]
    if len(v) >= 3:
      q[b] = np.percentile(v, (10, 50, 90))
  mid = 0.5 * (bins[1:] + bins[:-1])
  ok = np.isfinite(q[:, 1])
  a.fill_between(mid[ok], q[ok, 0], q[ok, 2], alpha=0.2, color=color)
  a.plot(mid[ok], q[ok, 1], color=color, label=label)


def study(ds, out_dir) -> list[pathlib.Path]:
  """convergence.png, the question "did it converge?": the fraction of subjects converged against
  assisted walking time (the cap is the censoring), overall and per adaptation model, with n and
  each final rate's 95 % interval; and the window errors |η̄ − η_t| of the converged subjects
  over their runs scaled to each one's stop, beside those of the others over their whole run
  (every subject of a group in every bin: no panel is made of survivors). population.png: success by body mass, speed
  and adaptation model (95 %
  intervals, n on each bar), the final timings of converged and not converged subjects."""
  plt = pyplot()
  if plt is None:
    return []
  out = pathlib.Path(out_dir)
  return [_convergence_figure(plt, ds, out / "convergence.png"), _population_figure(plt, ds, out / "population.png")]


def _convergence_figure(plt, ds, path: pathlib.Path) -> pathlib.Path:
  """`study`'s convergence.png."""
  proto = _protocol(ds)
  eta_t, tol, cap = proto["eta_target"], proto["stop_tol"], float(proto["max_assist_s"])
  conv = ds["converged"].values.astype(bool)
  n_all = ds.sizes["subject"]
  fig, ax = plt.subplots(1, 3, figsize=(16, 4.8))
  _curves(ax[0], {"all": ds, **_by_model(ds)}, cap, colors=["k"] + [f"C{i}" for i in range(8)])
  ax[0].set_title("did it converge?", fontsize=10)
  t_as = _assisted_times(ds)
  err = np.abs(ds["eta"].values - eta_t)
  progress = t_as / np.maximum(ds["assisted_time_s"].values[:, None], 1e-9)  # 0: assistance starts, 1: the stop
  if conv.any():
    _band(
      ax[1],
      progress[conv].ravel(),
      err[conv].ravel(),
      np.linspace(0.0, 1.0, 11),
      f"converged (n={int(conv.sum())})",
      "C2",
    )
  ax[1].axhline(tol, color="k", lw=0.8, ls="--", label=f"tolerance ±{tol:g}")
  ax[1].set_xlabel("share of the subject's assisted time until its stop (each subject in every bin)")
  ax[1].set_ylabel("|η̄ − η_t| of a window (median, 10-90 %)")
  ax[1].set_title("converged subjects, their runs scaled to the stop", fontsize=10)
  if (~conv).any():
    _band(
      ax[2],
      t_as[~conv].ravel(),
      err[~conv].ravel(),
      np.linspace(0.0, cap, 16),
      f"not converged (n={int((~conv).sum())})",
      "C3",
    )
  ax[2].axhline(tol, color="k", lw=0.8, ls="--", label=f"tolerance ±{tol:g}")
  ax[2].set_xlabel("assisted walking time (s)")
  ax[2].set_title("subjects that did not converge, their whole run", fontsize=10)
  for a in ax[1:]:
    a.set_yscale("log")
    a.legend(fontsize=8, loc="upper right")
  fig.suptitle(f"Convergence: {summary.title(ds)}; success {conv.mean():.2f} ({int(conv.sum())}/{n_all}) "
               f"within the {cap:g} s cap (10 windows in η_t ± {tol:g})", fontsize=10)
  return save(fig, path)


def _population_figure(plt, ds, path: pathlib.Path) -> pathlib.Path:
  """`study`'s population.png."""
  conv = ds["converged"].values.astype(bool)
  fig, ax = plt.subplots(2, 2, figsize=(11, 8))
  for a, v, label in (
    (ax[0, 0], "body_mass_kg", "body mass (kg), quartiles"),
    (ax[0, 1], "speed_mps", "speed (m/s), quartiles"),
  ):
    x = ds[v].values
    edges = np.quantile(x, np.linspace(0, 1, 5))
    idx = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, 3)
    _rate_bars(a, [conv[idx == b] for b in range(4)], [f"{edges[b]:.2f}-{edges[b + 1]:.2f}" for b in range(4)])
    a.set_xlabel(label)
  models = _by_model(ds)
  _rate_bars(ax[1, 0], [m["converged"].values.astype(bool) for m in models.values()], list(models))
  ax[1, 0].set_xlabel("adaptation model")
  for j, (name, m) in enumerate(models.items()):
    c = m["converged"].values.astype(bool)
    ax[1, 1].scatter(m["final_t_offset"].values[c], m["final_t_peak"].values[c], s=10, color=f"C{j}",
                     label=f"{name}: converged ({int(c.sum())})")
    ax[1, 1].scatter(m["final_t_offset"].values[~c], m["final_t_peak"].values[~c], s=18, marker="x", color=f"C{j}",
                     label=f"{name}: not ({int((~c).sum())})")
  ax[1, 1].set_xlabel("final t_offset (% of gait cycle)")
  ax[1, 1].set_ylabel("final t_peak (% of gait cycle)")
  ax[1, 1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
  fig.suptitle(f"Population: {summary.title(ds)}; bars: success with 95 % Wilson intervals", fontsize=10)
  return save(fig, path)


def _rate_bars(a, groups, labels):
  """Success rate per group (bool arrays) with its 95 % Wilson interval and k/n above each bar."""
  k = np.array([int(g.sum()) for g in groups])
  n = np.array([len(g) for g in groups])
  rate = np.where(n > 0, k / np.maximum(n, 1), np.nan)
  ci = np.array([stats.wilson(int(a_), int(b_)) for a_, b_ in zip(k, n)])
  a.bar(range(len(groups)), rate, yerr=[rate - ci[:, 0], ci[:, 1] - rate], capsize=3, color="C0")
  for j in range(len(groups)):
    a.text(j, 1.06, f"{k[j]}/{n[j]}", ha="center", fontsize=8)
  a.set_xticks(range(len(groups)), labels, fontsize=8)
  a.set_ylim(0, 1.15)
  a.set_ylabel("success rate")


def sweep(sweep, path, title: str = ""):
  """Success rate and median action updates per setting (bar charts)."""
  plt = pyplot()
  if plt is None:
    return None
  names = [str(s) for s in sweep["setting"].values]
  fig, ax = plt.subplots(2, 1, figsize=(max(6, 0.45 * len(names)), 6), sharex=True)
  ax[0].bar(range(len(names)), sweep["success_rate"].values)
  ax[0].set_ylabel("success rate")
  ax[0].set_ylim(0, 1)
  ax[1].bar(range(len(names)), sweep["median_action_updates"].values)
  ax[1].set_ylabel("median action updates\n(converged)")
  ax[1].set_xticks(range(len(names)), names, rotation=60, ha="right", fontsize=8)
  if title:
    ax[0].set_title(title)
  return save(fig, path)
def landscapes(ds, path, max_subjects: int = 12):
  """η_t contours of a sample of subjects over the timing square (colour: body mass), and the
  reachable fraction against body mass, speed and the subject's adaptation model."""
  plt = pyplot()
  if plt is None:
    return None
  target = float(json.loads(ds.attrs["config"])["eta_target"])
  fig, ax = plt.subplots(1, 4, figsize=(17, 4))
  peaks, offsets = ds["peak"].values, ds["offset"].values
  mass = ds["body_mass_kg"].values
  cmap = plt.get_cmap("viridis")
  norm = plt.Normalize(np.nanmin(mass), max(np.nanmax(mass), np.nanmin(mass) + 1))
  for s in range(min(max_subjects, ds.sizes["subject"])):
    eta = ds["eta"].values[s]
    if np.nanmin(eta) <= target <= np.nanmax(eta):
      ax[0].contour(offsets, peaks, np.where(np.isfinite(eta), eta, np.nan), levels=[target],
                    colors=[cmap(norm(mass[s]))], linewidths=1.2)
  ax[0].scatter([REFERENCE_PCT[1]], [REFERENCE_PCT[0]], marker="x", color="k", label="generic (25, 35) %")
  ax[0].set_xlabel("t_offset (% of gait cycle)")
  ax[0].set_ylabel("t_peak (% of gait cycle)")
  ax[0].set_title(f"η = {target:g} contours (colour: body mass)")
  ax[0].legend(loc="lower right", fontsize=8)
  fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap=cmap), ax=ax[0], label="body mass (kg)")
  reach = ds["reachable"].values.astype(bool)
  for a, key, label in ((ax[1], "body_mass_kg", "body mass (kg)"), (ax[2], "speed_mps", "speed (m/s)")):
    x = ds[key].values
    edges = np.unique(np.quantile(x, np.linspace(0, 1, 5)))
    idx = np.clip(np.digitize(x, edges[1:-1]), 0, len(edges) - 2)
    frac = [reach[idx == b].mean() if np.any(idx == b) else np.nan for b in range(len(edges) - 1)]
    cnt = [int(np.sum(idx == b)) for b in range(len(edges) - 1)]
    mids = 0.5 * (edges[:-1] + edges[1:])
    a.bar(mids, frac, width=0.8 * np.diff(edges), edgecolor="k")
    for m, f, c in zip(mids, frac, cnt):
      a.text(m, (f if np.isfinite(f) else 0) + 0.02, f"n={c}", ha="center", fontsize=8)
    a.set_ylim(0, 1.1)
    a.set_xlabel(label + " (quartile bins)")
    a.set_ylabel("fraction with η_t reachable in the bounds")
  models = sorted(set(ds["adaptation_model"].values))
  am = ds["adaptation_model"].values
  ax[3].bar(models, [reach[am == m].mean() for m in models], edgecolor="k")
  for j, m in enumerate(models):
    ax[3].text(j, reach[am == m].mean() + 0.02, f"n={int(np.sum(am == m))}", ha="center", fontsize=8)
  ax[3].set_ylim(0, 1.1)
  ax[3].set_ylabel("fraction reachable")
  ax[3].set_title("by adaptation model (off while measured)", fontsize=10)
  fig.suptitle(f"η landscapes of {ds.sizes['subject']} {ds.attrs['preset']} subjects (seed {ds.attrs['seed']}): "
               f"{reach.mean():.0%} can reach η_t = {target:g} inside the timing bounds")
  return save(fig, path)


def compare(studies: dict, out: pathlib.Path, cfg):
  """compare.png: per method, the fraction of subjects converged against assisted time (its
  legend naming k/M converged), the time to converge of the converged (n on every box), and the
  outcome: converged, or why not (`failures.py`), as bars labelled with the method and k/M, the
  legend beside the axes."""
  plt = pyplot()
  if plt is None:
    return None
  names = list(studies)
  first = next(iter(studies.values()))
  m_all = first.sizes["subject"]
  kk = {n: int(ds["converged"].values.astype(bool).sum()) for n, ds in studies.items()}
  fig, ax = plt.subplots(1, 3, figsize=(18, 5), gridspec_kw={"width_ratios": [1.2, 1.0, 1.2]})
  _curves(ax[0], studies, float(cfg.max_assist_s))
  ax[0].set_title("did it converge? (each method on the same subjects)", fontsize=10)
  times = [ds["assisted_time_s"].values[ds["converged"].values.astype(bool)] for ds in studies.values()]
  ax[1].boxplot([t_ if len(t_) else [np.nan] for t_ in times])
  top = max([float(np.nanmax(t_)) for t_ in times if len(t_)] or [1.0])
  for j, t_ in enumerate(times):  # n of each box, in a row above them all
    ax[1].text(j + 1, top * 1.06, f"n={len(t_)}", ha="center", va="bottom", fontsize=8)
  ax[1].set_ylim(0, top * 1.15)
  ax[1].set_xticks(range(1, len(names) + 1), [f"{n}\n{kk[n]}/{m_all}" for n in names], fontsize=8,
                   rotation=30 if len(names) > 5 else 0)
  ax[1].set_ylabel("assisted time to converge (s), converged only")
  ax[1].set_title("how soon (boxes: quartiles, whiskers 1.5 IQR)", fontsize=10)
  left = np.zeros(len(names))
  for c in failures.CLASSES:
    share = np.array([np.mean(ds["failure_class"].values == c) if "failure_class" in ds else np.nan
                      for ds in studies.values()])
    ax[2].barh(range(len(names)), share, left=left, label=c.replace("_", " "))
    left += np.nan_to_num(share)
  ax[2].set_yticks(range(len(names)), [f"{n} ({kk[n]}/{m_all})" for n in names], fontsize=8)
  ax[2].invert_yaxis()
  ax[2].set_xlim(0, 1)
  ax[2].set_xlabel("share of subjects")
  ax[2].set_title("outcome: converged, or why not", fontsize=10)
  ax[2].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
  cfg0 = json.loads(first.attrs["config"])
  fig.suptitle(f"Personalizers on the same {m_all} subjects ({cfg0['preset']}, seed {cfg0['seed']})", fontsize=10)
  return save(fig, out / "compare.png")


def _binned_medians(ax, x, ys: dict, label: str, bins: int = 4):
  """Per quantile bin of x: each y's median and its 95 % interval (`stats.median_ci`), side by
  side, n under each bin."""
  edges = np.unique(np.quantile(x, np.linspace(0, 1, bins + 1)))
  idx = np.clip(np.digitize(x, edges[1:-1]), 0, len(edges) - 2)
  mids = np.arange(len(edges) - 1)
  for j, (name, y) in enumerate(ys.items()):
    m = [stats.median_ci(y[idx == b]) for b in mids]
    med = np.array([v[0] for v in m])
    lo, hi = (np.array([v[q] for v in m]) for q in (1, 2))
    err = np.clip(np.abs(np.stack([med - lo, hi - med])), 0, 5)
    err = np.where(np.isfinite(err), err, 0)
    ax.errorbar(mids + 0.15 * (j - (len(ys) - 1) / 2), med, yerr=err, fmt="o", capsize=3, label=name)
  ax.set_xticks(mids, [f"{edges[b]:.3g}–{edges[b + 1]:.3g}\nn={int(np.sum(idx == b))}" for b in mids], fontsize=7)
  ax.set_xlabel(label + " (quartile bins)")
  ax.axhline(1.0, color="0.6", lw=0.8, ls=":")
  ax.axhline(0.0, color="0.6", lw=0.8)


def proxy_gap(ds, path):
  """proxy_gap.png of a landscape dataset: what reaching η_t buys each subject. The share of the
  available reduction (zero torque − the optimum in the bounds) captured at the η_t contour point
  nearest (25, 35) %, for the metabolic power of the modelled muscles and, beside it, the hip
  extensor torque: its distribution, by body mass, height and speed (medians, 95 % intervals, n),
  by adaptation model; and where the optima lie against the contour points."""
  plt = pyplot()
  if plt is None:
    return None
  measures = {"metabolic": "metabolic power", "extensor": "extensor torque RMS"}
  share = {label: ds[f"{m}_share_contour"].values for m, label in measures.items()}
  reach = ds["reachable"].values.astype(bool)
  fig, ax = plt.subplots(2, 3, figsize=(16, 8.5))
  a = ax[0, 0]
  for label, y in share.items():
    y = np.sort(y[np.isfinite(y)])
    med, lo, hi = stats.median_ci(y)
    a.step(y, np.arange(1, len(y) + 1) / max(len(y), 1), where="post",
           label=f"{label}: median {med:.2f} [{lo:.2f}, {hi:.2f}], n={len(y)}")
  a.axvline(1.0, color="0.6", ls=":")
  a.set_xlabel("share of the available reduction captured at the η_t point")
  a.set_ylabel("fraction of subjects (η_t reachable)")
  a.legend(fontsize=8, loc="upper left")
  a.set_title(f"{int(reach.sum())} of {len(reach)} subjects can reach η_t in the bounds", fontsize=10)
  a = ax[0, 1]
  a.add_patch(plt.Rectangle((30, 15), 25, 25, fill=False, color="0.5"))
  a.plot([30, 45], [25, 40], color="0.5", ls="--", lw=0.8, label="minimum gap")
  jit = lambda v: v + np.random.default_rng(0).uniform(-0.4, 0.4, len(v))
  for m, marker in (("metabolic", "o"), ("extensor", "s")):
    a.scatter(jit(ds[f"{m}_optimum_t_offset"].values), jit(ds[f"{m}_optimum_t_peak"].values), s=10, marker=marker,
              alpha=0.5, label=f"{measures[m]} optimum (on a bound: {ds[f'{m}_optimum_at_bound'].values.mean():.0%})")
  a.scatter(ds["metabolic_contour_t_offset"].values, ds["metabolic_contour_t_peak"].values, s=10, marker="x",
            color="k", alpha=0.5, label="η_t point nearest (25, 35) %")
  a.set_xlabel("t_offset (% of gait cycle)")
  a.set_ylabel("t_peak (% of gait cycle)")
  a.set_xlim(28, 57)
  a.set_ylim(13, 42)
  a.legend(fontsize=7, loc="lower right")
  a.set_title("where the effort is lowest, and where η_t lies", fontsize=10)
  for a, key, label in ((ax[0, 2], "body_mass_kg", "body mass (kg)"), (ax[1, 0], "height_m", "height (m)"),
                        (ax[1, 1], "speed_mps", "speed (m/s)")):
    _binned_medians(a, ds[key].values, share, label)
    a.set_ylabel("share captured at η_t (median, 95 % CI)")
    a.legend(fontsize=7)
  a = ax[1, 2]
  am = ds["adaptation_model"].values
  models = sorted(set(am))
  for j, (label, y) in enumerate(share.items()):
    for i, md in enumerate(models):
      med, lo, hi = stats.median_ci(y[am == md])
      err = np.nan_to_num(np.clip([[med - lo], [hi - med]], 0, 5))
      a.errorbar(
        i + 0.15 * (j - 0.5), med, yerr=err, fmt="o", capsize=3, color=f"C{j}", label=label if i == 0 else None
      )
  a.set_xticks(range(len(models)), [f"{md}\nn={int(np.sum(am == md))}" for md in models], fontsize=8)
  a.axhline(1.0, color="0.6", lw=0.8, ls=":")
  a.axhline(0.0, color="0.6", lw=0.8)
  cfg = json.loads(ds.attrs["config"])
  a.set_title("by adaptation model (" + ("on, " + str(cfg.get("warmup_cycles")) + " cycles at each timing"
                                         if cfg.get("adapted") else "off while measured") + ")", fontsize=10)
  a.legend(fontsize=7)
  fig.suptitle(f"What reaching η_t = {cfg['eta_target']:g} buys: {ds.sizes['subject']} {ds.attrs['preset']} subjects "
               f"(seed {ds.attrs['seed']}); 1 = the subject's own optimum, 0 = zero torque")
  return save(fig, path)


def target_sweep(sweeps: dict, eta_opt: dict, features: dict, path, n: int, title: str):
  """target_sweep.png: for each effort measure, the median share of the available reduction an η
  tracker captures against its target (with the fraction of subjects that can reach the target);
  the distribution of η at each subject's optimum; η at the metabolic optimum against what the
  exo can sense (`features`: name -> (values, label))."""
  plt = pyplot()
  if plt is None:
    return None
  fig, ax = plt.subplots(1, 2 + len(features), figsize=(5 * (2 + len(features)), 4))
  a = ax[0]
  for j, (name, sw) in enumerate(sweeps.items()):
    a.plot(
      sw["targets"], sw["median_share"], "o-", ms=3, color=f"C{j}", label=f"{name} (best η_t {sw['best_target']:.2f})"
    )
  first = next(iter(sweeps.values()))
  b = a.twinx()
  b.plot(first["targets"], first["reachable_fraction"], color="0.6", ls="--", label="reachable")
  b.set_ylabel("fraction that can reach the target", color="0.4")
  b.set_ylim(0, 1.05)
  a.axvline(0.16, color="k", lw=0.8, ls=":")
  a.set_xlabel("η target")
  a.set_ylabel(f"median share captured (n={n})")
  a.legend(fontsize=8, loc="lower left")
  a = ax[1]
  for j, (name, e) in enumerate(eta_opt.items()):
    e = e[np.isfinite(e)]
    a.hist(e, bins=25, alpha=0.5, color=f"C{j}", label=f"{name}: median {np.median(e):.3f}, n={len(e)}")
  a.axvline(0.16, color="k", lw=0.8, ls=":", label="η_t = 0.16")
  a.set_xlabel("η at the subject's effort optimum")
  a.set_ylabel("subjects")
  a.legend(fontsize=8)
  e = next(iter(eta_opt.values()))
  for a, (x, label) in zip(ax[2:], features.values()):
    a.scatter(x, e, s=8, alpha=0.6)
    a.set_xlabel(label)
    a.set_ylabel(f"η at the {next(iter(eta_opt))} optimum")
  fig.suptitle(title)
  return save(fig, path)
