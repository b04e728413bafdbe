"""LSPI against Bayesian optimization, CMA-ES and a fixed timing, on the same subjects.

Every method runs the same population (same subjects, adaptation models, PRNG streams and shared
initial timing) through the same protocol: the same windows of η̄, the same bounds, the same
stopping rule (|η̄ − η_t| <= tol for `stop_count` consecutive windows) and the same 15-min cap;
only `ProtocolConfig.personalizer` differs (the base config's own where it is that method, else the
method's default config, `personalizers.config`). Why this is fair to each method:

- one window (5 cycles) per decision for all: LSPI's sample and action update, one BO candidate,
  one CMA-ES candidate (Ding et al. 2018 walked 2 min per candidate, but their metabolic cost
  needed it; η is measured per cycle, so a window is the same measurement budget for all);
- BO and CMA-ES optimize ((η̄ − η_t)/tol)², whose minimizer is the set LSPI drives to, and may
  hold a timing that measured inside the tolerance (`bayesopt.py`, `cmaes.py`);
- `fixed` walks its `timing_pct` (the nominal subject's η ≈ η_t timing) and never adapts.

Each method is a resumable study in OUT/<method>/ (`study.run_sweep`); `compare.json` holds per
method: success rate, median walking time to reach and hold the tolerance (assisted time at the
stop, converged subjects), median effort reduction against zero-torque walking, and the same per
adaptation model.
"""

import dataclasses
import json
import pathlib

import numpy as np

from hipexo_jax import personalizers, protocol, report, study

METHODS = personalizers.NAMES


def method_summary(ds) -> dict:
  s = report.summarize(ds)
  pick = lambda d: {"subjects": d["subjects"], "success_rate": d["success_rate"],
                    "median_time_to_converge_s": d["median_assisted_time_s"],
                    "median_action_updates": d["median_action_updates"],
                    "effort_reduction": d["median_effort_reduction"]}
  out = pick(s)
  out["by_adaptation_model"] = {m: pick(v) for m, v in s["by_adaptation_model"].items()}
  if "failure_classes" in s:
    out["failure_classes"] = s["failure_classes"]
  return out


def run(base: study.StudySpec, out_dir, methods=METHODS, progress: bool = True, lanes: int | None = None) -> dict:
  """Runs (or resumes) every method on `base`'s population; returns {method: summary}."""
  for m in methods:
    if m not in METHODS:
      raise ValueError(f"methods={m!r} is not allowed: must be among {', '.join(METHODS)}")
  own = base.protocol.personalizer
  settings = [(m, dataclasses.replace(base, protocol=base.protocol.replace(
      personalizer=own if own.name == m else personalizers.config(m)))) for m in methods]
  _, studies = study.run_sweep(settings, out_dir, progress=progress, lanes=lanes)
  plots(studies, pathlib.Path(out_dir), base.protocol)
  return {m: method_summary(ds) for m, ds in studies.items()}


def plots(studies: dict, out: pathlib.Path, cfg: protocol.ProtocolConfig):
  """Time-to-converge distributions per method, and |η̄ − η_t| over assisted time with bands."""
  plt = report.pyplot()
  if plt is None:
    return
  fig, ax = plt.subplots(1, 3, figsize=(18, 4))
  names = list(studies)
  times = [ds["assisted_time_s"].values[ds["converged"].values.astype(bool)] for ds in studies.values()]
  ax[0].boxplot([t if len(t) else [np.nan] for t in times])
  many = dict(rotation=35, ha="right", fontsize=8) if len(names) > 5 else {}
  ax[0].set_xticks(range(1, len(names) + 1),
                   [f"{n}\n{np.mean(ds['converged'].values):.2f} conv." for n, ds in studies.items()], **many)
  ax[0].set_ylabel("assisted time to reach and hold (s), converged")
  edges = np.arange(0.0, cfg.max_assist_s + 1, 30.0)
  for name, ds in studies.items():
    rel = ds["time_s"].values - cfg.zero_torque_s
    err = np.abs(ds["eta"].values - cfg.eta_target)
    idx = np.digitize(rel, edges) - 1
    q = np.full((len(edges) - 1, 3), np.nan)
    for b in range(len(edges) - 1):
      v = err[idx == b]
      v = v[np.isfinite(v)]
      if len(v) >= 3:
        q[b] = np.percentile(v, (10, 50, 90))
    mid = edges[:-1] + 15
    ax[1].fill_between(mid, q[:, 0], q[:, 2], alpha=0.15)
    ax[1].plot(mid, q[:, 1], label=name)
  ax[1].axhline(cfg.stop_tol, color="k", lw=0.8, ls="--", label=f"stopping tolerance {cfg.stop_tol:g}")
  ax[1].set_yscale("log")
  ax[1].set_xlabel("time since the end of zero-torque walking (s)")
  ax[1].set_ylabel("|η̄ − η_t| of subjects still learning\n(median, 10-90 %)")
  ax[1].legend()
  # Why the others did not converge (`failures.py`): stacked shares per method.
  from hipexo_jax import failures
  bottom = np.zeros(len(names))
  for c in failures.CLASSES:
    share = np.array([np.mean(ds["failure_class"].values == c) if "failure_class" in ds else np.nan
                      for ds in studies.values()])
    ax[2].bar(names, share, bottom=bottom, label=c.replace("_", " "))
    bottom += np.nan_to_num(share)
  if many:
    ax[2].tick_params(axis="x", labelrotation=35, labelsize=8)
  ax[2].set_ylabel("share of subjects")
  ax[2].set_title("outcome: converged, or why not")
  ax[2].legend(fontsize=7, loc="upper right")
  first = next(iter(studies.values()))
  cfg0 = json.loads(first.attrs["config"])
  fig.suptitle(f"Personalizers on the same {first.sizes['subject']} subjects ({cfg0['preset']}, seed {cfg0['seed']}); "
               "boxes: quartiles of the converged, whiskers 1.5 IQR", fontsize=10)
  report.save(fig, out / "compare.png")
