"""The paper's experiment on its nominal subject (Sec. III-IV), and its report.

N trials of the nominal subject (80 kg, 1.72 m, 1.3 m/s), each from random initial timings and a
random initial policy, run as one batch through `protocol.run`; a side-by-side table with the
paper's results; `summary.json`; one Fig. 5-style PNG per trial.
"""

import pathlib

import numpy as np

from hipexo_jax.core import progress as progress_lib
from hipexo_jax.core import runtime, storage
from hipexo_jax.core.runtime import git_commit
from hipexo_jax.experiment import trials as trials_lib
from hipexo_jax.experiment.protocol import ProtocolConfig
from hipexo_jax.people.subjects import Subject
from hipexo_jax.personalize import lspi
from hipexo_jax.report import plots

# Paper, Sec. IV (three successful trials of four).
PAPER = {
    "success_rate": 0.75,
    "action_updates": (65, 67, 66),
    "policy_updates": (3, 3, 3),
    "assisted_time_s": (347, 369, 358),
    "t_peak": (22.67, 15.27, 20.78),
    "t_offset": (38.86, 39.39, 41.28),
    "eta_final": (0.1593, 0.1621, 0.1602),
    "zero_torque_eta": 0.3396,
    "zero_torque_peak_positive_power_w": 31.12,
    "assisted_peak_positive_power_w": (101.2, 101.1, 98.51),
    "effort_reduction_emg": 1 - np.mean([0.130, 0.132, 0.125]) / 0.211,
}


def run(n_trials: int = 4, seed: int = 0, cfg: ProtocolConfig | None = None, progress: bool = False) -> dict:
  """`n_trials` trials of the nominal subject, one batch (`progress`: a bar in simulated time)."""
  if n_trials < 1:
    raise ValueError(f"trials={n_trials!r} is not allowed: must be an integer >= 1")
  cfg = cfg or ProtocolConfig()
  bar = progress_lib.study_bar(progress, 1, desc="paper", subjects=n_trials, chunk_size=n_trials)
  if bar is not None:
    bar.chunk_started(n_trials)
  try:
    return trials_lib.run([Subject()] * n_trials, cfg, seed=seed, progress=bar)
  finally:
    if bar is not None:
      bar.close()


METRICS = ("eta", "peak_positive_power_w", "human_effort_nm")


def summarize(r: dict, seed: int, cfg: ProtocolConfig) -> dict:
  """The paper-style summary of `run`'s trials (LSPI's counts where the personalizer reports them)."""
  conv = r["converged"].astype(bool)
  sel = conv if conv.any() else np.ones_like(conv)
  effort_red = 1 - r["assisted_human_effort_nm"] / r["zero_torque_human_effort_nm"]
  f = lambda v: float(v)
  counts = [k for k in ("policy_updates", "rejected_policy_updates", "unstable_policy_updates",
                        "policy_fallbacks") if k in r]
  trials = [{"converged": bool(conv[i]), "action_updates": int(r["action_updates"][i]),
             **{k: int(r[k][i]) for k in counts},
             "assisted_time_s": f(r["assisted_time_s"][i]), "t_peak": f(r["t_peak"][i]),
             "t_offset": f(r["t_offset"][i]), "eta_final": f(r["eta_final"][i]),
             "initial_t_peak": f(r["initial_timing"][i, 0]), "initial_t_offset": f(r["initial_timing"][i, 1])}
            for i in range(len(conv))]
  med = lambda k: f(np.median(r[k][conv])) if conv.any() else None
  return {
      "trials": trials,
      "success_rate": f(conv.mean()),
      "median_action_updates": med("action_updates"),
      "median_assisted_time_s": med("assisted_time_s"),
      "zero_torque": {k: f(np.mean(r[f"zero_torque_{k}"])) for k in METRICS},
      "assisted": {**{k: f(np.mean(r[f"assisted_{k}"][sel])) for k in METRICS},
                   "effort_reduction": f(np.mean(effort_red[sel])),
                   "over": "converged trials" if conv.any() else "all trials"},
      "seed": seed, "config": cfg.as_dict(),
      "version": runtime.VERSION, "git_commit": git_commit(),
  }


def table(summary: dict) -> str:
  conv = [t for t in summary["trials"] if t["converged"]]
  rng = lambda xs, fmt: "-" if not xs else (format(min(xs), fmt) + "–" + format(max(xs), fmt))
  paper = lambda k: ", ".join(f"{v:g}" for v in np.atleast_1d(PAPER[k]))
  rows = [
    (
      "success rate",
      f"3 of 4 ({PAPER['success_rate']:.2f})",
      f"{sum(t['converged'] for t in summary['trials'])} of {len(summary['trials'])} ({summary['success_rate']:.2f})",
    ),
    (
      "action updates to stop",
      paper("action_updates"),
      rng([t["action_updates"] for t in conv], "d") + f" (median {summary['median_action_updates']})",
    ),
    ("policy updates", paper("policy_updates"), rng([t.get("policy_updates", 0) for t in conv], "d")),
    (
      "assisted time to stop (s)",
      paper("assisted_time_s"),
      rng([t["assisted_time_s"] for t in conv], ".0f")
      + (f" (median {summary['median_assisted_time_s']:.0f})" if conv else ""),
    ),
    ("final t_peak (%)", paper("t_peak"), rng([t["t_peak"] for t in conv], ".2f")),
    ("final t_offset (%)", paper("t_offset"), rng([t["t_offset"] for t in conv], ".2f")),
    ("final eta", paper("eta_final"), rng([t["eta_final"] for t in conv], ".4f")),
    ("zero-torque eta", paper("zero_torque_eta"), f"{summary['zero_torque']['eta']:.4f}"),
    (
      "zero-torque peak positive power (W)",
      paper("zero_torque_peak_positive_power_w"),
      f"{summary['zero_torque']['peak_positive_power_w']:.1f}",
    ),
    (
      "assisted peak positive power (W)",
      paper("assisted_peak_positive_power_w"),
      f"{summary['assisted']['peak_positive_power_w']:.1f}",
    ),
    (
      "effort reduction vs zero-torque",
      f"{PAPER['effort_reduction_emg']:.0%} (RMS EMG)",
      f"{summary['assisted']['effort_reduction']:.0%} (RMS extensor torque)",
    ),
  ]
  w = max(len(r[0]) for r in rows)
  w2 = max(len(r[1]) for r in rows)
  lines = [f"{'':{w}}  {'paper':{w2}}  hipexo_jax", "-" * (w + w2 + 30)]
  lines += [f"{a:{w}}  {b:{w2}}  {c}" for a, b, c in rows]
  return "\n".join(lines)


def stage_costs(r: dict, cfg: ProtocolConfig) -> np.ndarray:
  """(trial, update) stage cost U = R_x x² + uᵀ R_u u (eq. 7) of the recorded x and applied u,
  with the LSPI config's weights (the paper's cost; NaN where nothing was recorded)."""
  pz = cfg.personalizer if isinstance(cfg.personalizer, lspi.LSPIConfig) else lspi.LSPIConfig()
  x, u, r_u = r["rec_x"], r["rec_u"], np.asarray(pz.r_u)
  return pz.r_x * x ** 2 + np.einsum("tui,ij,tuj->tu", u, r_u, u)


def plot_trials(r: dict, out_dir: pathlib.Path, cfg: ProtocolConfig | None = None) -> list[pathlib.Path]:
  """Fig. 5-style PNG per trial: peak timing, offset timing, state and stage cost per update."""
  plt = plots.pyplot()
  if plt is None:
    return []
  r = {**r, "stage_cost": stage_costs(r, cfg or ProtocolConfig())}
  paths = []
  for i in range(r["converged"].shape[0]):
    n = int(min(r["action_updates"][i], r["rec_t_peak"].shape[1]))
    k = np.arange(1, n + 1)
    fig, ax = plt.subplots(4, 1, figsize=(6, 7), sharex=True)
    series = (("rec_t_peak", "peak timing (%)"), ("rec_t_offset", "offset timing (%)"),
              ("rec_x", "state x"), ("stage_cost", "stage cost U"))
    for a, (key, label) in zip(ax, series):
      a.plot(k, r[key][i, :n], lw=1.2)
      a.set_ylabel(label)
      for j in r.get("weights_at", np.zeros((len(r["converged"]), 0), int))[i]:
        if 0 < j <= n:
          a.axvline(j, color="0.7", lw=0.8, ls="--")
    ax[2].axhspan(-0.07, 0.07, color="g", alpha=0.1)
    ax[-1].set_xlabel("action update (dashed: policy updates)")
    status = "converged" if r["converged"][i] else "not converged (cap)"
    ax[0].set_title(f"trial {i + 1}: {status}, {n} updates, {r['assisted_time_s'][i]:.0f} s assisted")
    paths.append(plots.save(fig, out_dir / f"trial_{i + 1:02d}.png"))
  return paths


def write(summary: dict, r: dict, out_dir, cfg: ProtocolConfig | None = None) -> list[pathlib.Path]:
  """Writes summary.json (atomically) and the per-trial PNGs into out_dir."""
  out_dir = pathlib.Path(out_dir)
  out_dir.mkdir(parents=True, exist_ok=True)
  return [storage.write_json(out_dir / "summary.json", summary)] + plot_trials(r, out_dir, cfg)
