"""Population summaries and plots from a study dataset (`study.nc`)."""

import json
import math
import pathlib

import numpy as np


def pyplot():
  """matplotlib.pyplot on the Agg backend, or None (with a note on stderr) where matplotlib is
  not importable, e.g. a bare accelerator machine: the datasets are still written and can be
  plotted elsewhere."""
  try:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
  except ImportError:
    import sys
    print("hipexo: plots skipped: matplotlib is not importable", file=sys.stderr)
    return None
  return plt


def json_safe(obj):
  """NaN/inf → None, tuples → lists, NumPy scalars → Python numbers, recursively."""
  if isinstance(obj, dict):
    return {str(k): json_safe(v) for k, v in obj.items()}
  if isinstance(obj, (list, tuple)):
    return [json_safe(v) for v in obj]
  if isinstance(obj, (np.floating, float)):
    return float(obj) if np.isfinite(obj) else None
  if isinstance(obj, np.integer):
    return int(obj)
  return obj


def write_json(path, obj) -> pathlib.Path:
  """Writes `json_safe(obj)` to `path` atomically (a temporary file, then os.replace)."""
  from hipexo_jax import storage
  text = json.dumps(json_safe(obj), indent=1) + "\n"
  return storage.atomic_write(path, lambda p: p.write_text(text))


def save(fig, path) -> pathlib.Path:
  """tight_layout, write the PNG, close the figure."""
  import matplotlib.pyplot as plt
  from hipexo_jax import storage
  fig.tight_layout()
  try:
    return storage.atomic_write(path, lambda p: fig.savefig(p, dpi=90, format=pathlib.Path(path).suffix.lstrip(".") or "png"))
  finally:
    plt.close(fig)


def summarize(ds) -> dict:
  conv = ds["converged"].values.astype(bool)
  def stats(mask):
    c = conv[mask]
    upd = ds["action_updates"].values[mask][c]
    t = ds["assisted_time_s"].values[mask][c]
    zt, asst = ds["zero_torque_human_effort_nm"].values[mask], ds["assisted_human_effort_nm"].values[mask]
    with np.errstate(all="ignore"):
      red = 1.0 - asst / zt
    red = red[np.isfinite(red)]
    return {"subjects": int(mask.sum()), "success_rate": float(c.mean()) if mask.any() else None,
            "median_action_updates": float(np.median(upd)) if len(upd) else None,
            "median_assisted_time_s": float(np.median(t)) if len(t) else None,
            "p90_assisted_time_s": float(np.percentile(t, 90)) if len(t) else None,  # of those converged
            "median_effort_reduction": float(np.median(red)) if len(red) else None}
  everyone = np.ones_like(conv)
  models = ds["adaptation_model"].values if "adaptation_model" in ds else np.array(["none"] * len(conv))
  out = stats(everyone)
  out["by_adaptation_model"] = {str(m): stats(models == m) for m in np.unique(models)}
  if "failure_class" in ds:  # why the others did not converge (`failures.py`), overall and per model
    from hipexo_jax import failures
    out["failure_classes"] = failures.table(ds["failure_class"].values, models)
  out["seed"] = int(ds.attrs["seed"])
  out["config"] = json.loads(ds.attrs["config"])
  out["git_commit"] = ds.attrs["git_commit"]
  return out


def title(ds) -> str:
  """A study's size, population, seed and personalizer, for figure titles."""
  cfg = json.loads(ds.attrs["config"])
  method = cfg["protocol"].get("personalizer", {}).get("method", "?")
  return f"{ds.sizes['subject']} subjects ({cfg['preset']}, seed {cfg['seed']}), personalizer {method}"


def plots(ds, out_dir) -> list[pathlib.Path]:
  """convergence.png: η and timings over action updates (median and 10-90 % band of the subjects
  still learning, with their number); population.png: action updates to stop, success by
  body-mass and speed quartile (n per bar), final timings of the converged subjects."""
  plt = pyplot()
  if plt is None:
    return []
  out = pathlib.Path(out_dir)
  paths = []
  proto = json.loads(ds.attrs["config"])["protocol"]
  eta_t, tol = proto["eta_target"], proto["stop_tol"]
  k = ds["update"].values
  n_all = ds.sizes["subject"]
  fig, ax = plt.subplots(4, 1, figsize=(7, 9.5), sharex=True, gridspec_kw={"height_ratios": [3, 3, 3, 1.4]})
  for a, (v, label) in zip(ax, (("eta", "η, window mean"), ("t_peak", "t_peak (% of gait cycle)"),
                                ("t_offset", "t_offset (% of gait cycle)"))):
    x = ds[v].values
    n = np.sum(np.isfinite(x), 0)
    keep = n >= max(3, 0.1 * x.shape[0])
    with np.errstate(all="ignore"):
      lo, med, hi = (np.nanpercentile(x[:, keep], q, 0) for q in (10, 50, 90))
    a.fill_between(k[keep], lo, hi, alpha=0.3, label="10-90 % of subjects still learning")
    a.plot(k[keep], med, label="median")
    a.set_ylabel(label)
  ax[0].axhspan(eta_t - tol, eta_t + tol, color="g", alpha=0.15, label=f"target η_t = {eta_t:g} ± {tol:g}")
  ax[0].legend(fontsize=8)
  n = np.sum(np.isfinite(ds["eta"].values), 0)
  ax[3].plot(k, n, color="0.3")
  ax[3].set_ylabel("subjects\nstill learning")
  ax[3].set_ylim(0, n_all * 1.05)
  ax[3].set_xlabel("action update (one per window of gait cycles)")
  fig.suptitle(f"Convergence: {title(ds)}\n(bands drawn while >= 10 % of the subjects still learn)", fontsize=10)
  paths.append(save(fig, out / "convergence.png"))

  conv = ds["converged"].values.astype(bool)
  fig, ax = plt.subplots(2, 2, figsize=(10, 7.5))
  ax[0, 0].hist(ds["action_updates"].values[conv], bins=20)
  ax[0, 0].set_xlabel(f"action updates to stop (the {int(conv.sum())} converged subjects)")
  ax[0, 0].set_ylabel("subjects")
  for a, v, label in ((ax[0, 1], "body_mass_kg", "body-mass quartile (kg)"), (ax[1, 0], "speed_mps", "speed quartile (m/s)")):
    x = ds[v].values
    edges = np.quantile(x, np.linspace(0, 1, 5))
    idx = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, 3)
    counts = [int(np.sum(idx == b)) for b in range(4)]
    rates = [conv[idx == b].mean() if counts[b] else 0 for b in range(4)]
    bars = a.bar(range(4), rates)
    for b, bar in enumerate(bars):
      a.annotate(f"n={counts[b]}", (bar.get_x() + bar.get_width() / 2, bar.get_height()), ha="center",
                 va="bottom", fontsize=8)
    a.set_xticks(range(4), [f"{edges[b]:.2f}-{edges[b + 1]:.2f}" for b in range(4)], fontsize=7)
    a.set_xlabel(label)
    a.set_ylabel("success rate")
    a.set_ylim(0, 1.1)
  ax[1, 1].scatter(ds["final_t_peak"].values[conv], ds["final_t_offset"].values[conv], s=8)
  ax[1, 1].set_xlabel("final t_peak (% of gait cycle)")
  ax[1, 1].set_ylabel("final t_offset (% of gait cycle)")
  ax[1, 1].set_title(f"converged subjects only (n={int(conv.sum())})", fontsize=9)
  fig.suptitle(f"Population: {title(ds)}; success {conv.mean():.2f}", fontsize=10)
  paths.append(save(fig, out / "population.png"))
  return paths


def wilson(k: int, n: int, z: float = 1.96):
  """95 % Wilson score interval of a binomial proportion k / n."""
  if n == 0:
    return (math.nan, math.nan)
  p = k / n
  c = (p + z * z / (2 * n)) / (1 + z * z / n)
  h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
  return (c - h, c + h)


def paired(base_converged, converged, base_time_s=None, time_s=None) -> dict:
  """Two personalizers (or settings) on the same subjects, subject by subject: `converged` against
  `base_converged` (bool arrays, one entry per subject, in the same order).

  Success: the discordant counts (`gained`: converged here only, `lost`: in the base only), the
  difference of the success rates, McNemar's exact test (two-sided binomial test of `gained` among
  the discordant pairs, p = 0.5) and a 95 % interval of the difference conditional on the number of
  discordant pairs: (g + l)/n · (2θ − 1) over θ's Clopper–Pearson interval. Paired, this is far
  more sensitive than comparing two Wilson intervals: subjects that every setting fails (or
  passes) carry no information about the difference, and they do not widen it.

  Time (given both times, s): on the subjects that converged in both, the median of the paired
  differences (this minus the base) and Wilcoxon's signed-rank p; None where fewer than 2 differ."""
  from scipy import stats
  a, b = np.asarray(base_converged, bool), np.asarray(converged, bool)
  if a.shape != b.shape or a.ndim != 1:
    raise ValueError(f"converged: shape {b.shape} is not allowed: must equal base_converged's {a.shape}, one axis")
  n, gained, lost = len(a), int((b & ~a).sum()), int((a & ~b).sum())
  out = {"subjects": n, "gained": gained, "lost": lost, "difference": float(b.mean() - a.mean()) if n else math.nan}
  k = gained + lost
  if k == 0:
    out.update(p_mcnemar=1.0, difference_ci95=(0.0, 0.0))
  else:
    t = stats.binomtest(gained, k, 0.5)
    ci = t.proportion_ci(0.95, method="exact")
    out.update(p_mcnemar=float(t.pvalue), difference_ci95=(k / n * (2 * ci.low - 1), k / n * (2 * ci.high - 1)))
  if base_time_s is not None and time_s is not None:
    both = a & b
    d = np.asarray(time_s, float)[both] - np.asarray(base_time_s, float)[both]
    out["time_both_converged"] = int(both.sum())
    out["median_time_difference_s"] = float(np.median(d)) if len(d) else None
    out["p_wilcoxon_time"] = float(stats.wilcoxon(d).pvalue) if np.count_nonzero(d) >= 2 else None
  return out


def paired_studies(base, ds) -> dict:
  """`paired` on two study datasets of the same subjects (their `subject` coordinates and bodies
  must be equal: a ValueError otherwise, since unpaired subjects make the paired test wrong)."""
  if not (np.array_equal(base["subject"].values, ds["subject"].values)
          and np.array_equal(base["body_mass_kg"].values, ds["body_mass_kg"].values)):
    raise ValueError("subjects: the two studies are not on the same subjects; a paired comparison needs the same population")
  return paired(base["converged"].values, ds["converged"].values, base["assisted_time_s"].values, ds["assisted_time_s"].values)


def adjust_family(comparisons: list) -> None:
  """Holm-adjusts a family of `paired` results in place: `p_holm` from `p_mcnemar` and, where the
  times were compared, `p_holm_time` from `p_wilcoxon_time` (a missing p counts as 1)."""
  for key, out in (("p_mcnemar", "p_holm"), ("p_wilcoxon_time", "p_holm_time")):
    if key == "p_wilcoxon_time" and not any(key in c for c in comparisons):
      continue
    for c, p in zip(comparisons, holm([1.0 if c.get(key) is None else c[key] for c in comparisons])):
      c[out] = p


def holm(pvalues) -> list:
  """Holm's step-down adjustment of a family of p-values (same order; each capped at 1): the k-th
  smallest is multiplied by (m − k + 1) and the results made non-decreasing in that order."""
  p = np.asarray(pvalues, float)
  order = np.argsort(p, kind="stable")
  adj = np.maximum.accumulate(np.minimum(1.0, p[order] * (len(p) - np.arange(len(p)))))
  out = np.empty_like(adj)
  out[order] = adj
  return [float(v) for v in out]


def hold_time(time_s, eta, eta_target: float, tol: float, count: int, after_s: float = -np.inf):
  """Per subject: the time of the action update that completes the first run of `count`
  consecutive updates with |η̄ − η_t| <= tol among the updates at or after `after_s` (the
  stopping rule's test, applied to recorded updates); NaN where none. Arrays (subject, update)."""
  time_s, eta = np.asarray(time_s, float), np.asarray(eta, float)
  after = np.broadcast_to(np.asarray(after_s, float).reshape(-1, 1) if np.ndim(after_s) else after_s,
                          time_s.shape)
  ok = (np.abs(eta - eta_target) <= tol) & (time_s >= after) & np.isfinite(time_s)
  # Length of the run of consecutive ok updates ending at each update (vectorized over subjects).
  c = np.cumsum(ok, 1)
  run = c - np.maximum.accumulate(np.where(ok, 0, c), 1)
  hit = run >= count
  first = np.argmax(hit, 1)
  return np.where(hit.any(1), time_s[np.arange(len(first)), first], np.nan)


def sweep_plot(sweep, path, title: str = ""):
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
