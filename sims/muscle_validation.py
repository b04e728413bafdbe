"""The muscle and metabolic model against its sources and the literature (issue 36; docs/muscles.md).

1. Moment arms: the fitted polynomial's r = −∂L/∂q against the source's paths (gait10dof18musc's
   points, `muscles.path_lengths`, central differences) at several hip and knee angles.
2. Zero-torque walking of the paper's subject (80 kg, 1.72 m, 1.3 m/s), 12 s after a 4 s start:
   when in the gait cycle (heel strike = 0 %, from the simulator's true phase) gluteus maximus and
   iliopsoas are active (activation above half its cycle peak; the mean cycle of the left leg),
   each muscle's share of the metabolic power, fibre lengths, the reserve.
3. Assistance at the paper's personalized timings (its three trials' mean, (19.6, 39.8) %) and at
   the bounds' corner (15, 55) %, on the assisted leg only (the paper) and on both legs (Ding et
   al. 2018; Luo et al. 2024), for each adaptation model after WARMUP cycles of walking at the
   timing: the gluteus maximus activation RMS and the metabolic power against zero torque.

  python sims/muscle_validation.py --out results/muscle_validation.json
"""

import argparse
import sys

import jax
import numpy as np

from hipexo_jax.core import storage
from hipexo_jax.experiment import evaluate
from hipexo_jax.people.subjects import Subject
from hipexo_jax.physics import metabolics, model, muscles

ANGLES_DEG = ((-20, 0), (0, 0), (30, 0), (0, 30), (0, 60), (30, 60), (-10, 15))
PAPER_TIMING = (round((22.67 + 15.27 + 20.78) / 3, 2), round((38.86 + 39.39 + 41.28) / 3, 2))  # its Sec. IV
CORNER = (15.0, 55.0)


def moment_arms() -> list:
  rows = []
  for hd, kd in ANGLES_DEG:
    q = np.deg2rad([hd, kd])
    p = muscles.params(muscles.GENERIC_MASS_KG, muscles.GENERIC_HEIGHT_M)
    _, _, r = muscles.geometry(p, jax.numpy.asarray(q, jax.numpy.float32), jax.numpy.zeros(2))
    h = 1e-4
    fd = np.stack([-(muscles.path_lengths(q[0] + h, q[1]) - muscles.path_lengths(q[0] - h, q[1])) / (2 * h),
                   -(muscles.path_lengths(q[0], q[1] + h) - muscles.path_lengths(q[0], q[1] - h)) / (2 * h)])
    for j, joint in enumerate(("hip", "knee")):
      for m, name in enumerate(muscles.MUSCLES):
        if abs(fd[j, m]) > 1e-6 or abs(float(r[j, m])) > 1e-6:
          rows.append({"hip_deg": hd, "knee_deg": kd, "joint": joint, "muscle": name,
                       "model_cm": 100 * float(r[j, m]), "source_cm": 100 * float(fd[j, m])})
  return rows


def zero_torque_walk(seconds: float = 16.0, start_s: float = 4.0) -> dict:
  s = Subject()
  tr = evaluate.trace([s], "zero-torque", seconds=seconds)
  i0 = int(start_s / 0.001)
  qpos, qvel = tr["qpos"][0][i0:], tr["qvel"][0][i0:]
  q = np.stack([qpos[:, list(model.HIP)], qpos[:, list(model.KNEE)]], -1)  # (T, leg, joint)
  qd = np.stack([qvel[:, list(model.HIP)], qvel[:, list(model.KNEE)]], -1)
  tau = np.stack([tr["tau_human_hip_nm"][0, i0:], tr["tau_human_knee_nm"][0, i0:]], -1)
  p = muscles.params(s.body_mass_kg, s.height_m)
  leg = jax.jit(jax.vmap(lambda q_, qd_, t_: muscles.resolve(p, q_, qd_, t_)))
  one = leg(q[:, 0].astype(np.float32), qd[:, 0].astype(np.float32), tau[:, 0].astype(np.float32))  # left leg
  heat, work = jax.vmap(lambda m: metabolics.heat_and_work(p, m))(one)
  per_muscle = np.asarray(heat + work) * np.asarray(p.mass_kg)  # (T, 6) W
  phase = tr["gait_phase"][0, i0:, 0] * 100.0
  bins = np.clip((phase // 2).astype(int), 0, 49)
  act = np.asarray(one.activation)
  mean_cycle = np.stack([np.bincount(bins, act[:, m], 50) / np.maximum(np.bincount(bins, minlength=50), 1)
                         for m in range(muscles.N_MUSCLES)], -1)  # (50 phase bins of 2 %, 6)
  out = {"subject": vars(s) | {"event_time_s": "inf"}, "phase_bins_pct": (np.arange(50) * 2 + 1).tolist(),
         "mean_activation": {m: mean_cycle[:, i].tolist() for i, m in enumerate(muscles.MUSCLES)},
         "active_bins_pct": {}, "peak_pct": {}}
  for i, m in enumerate(muscles.MUSCLES):
    on = mean_cycle[:, i] >= 0.5 * mean_cycle[:, i].max()
    out["active_bins_pct"][m] = (np.arange(50)[on] * 2 + 1).tolist()
    out["peak_pct"][m] = float(np.argmax(mean_cycle[:, i]) * 2 + 1)
  total_left = per_muscle.sum(-1).mean()
  out["left_leg_metabolic_w"] = float(total_left)
  out["metabolic_share"] = {m: float(per_muscle[:, i].mean() / total_left) for i, m in enumerate(muscles.MUSCLES)}
  out["fiber_length_norm_range"] = {
    m: [float(np.percentile(np.asarray(one.fibers.length_norm)[:, i], q)) for q in (1, 99)]
    for i, m in enumerate(muscles.MUSCLES)
  }
  out["peak_activation"] = {m: float(act[:, i].max()) for i, m in enumerate(muscles.MUSCLES)}
  out["hip_moment_nm_range"] = [float(tau[:, 0, 0].min()), float(tau[:, 0, 0].max())]
  out["reserve_rms_nm"] = float(np.sqrt(np.mean(np.asarray(one.reserve_nm) ** 2)))
  return out


def assistance(warmup: int, cycles: int) -> dict:
  out = {}
  for sides, label in (((True, False), "assisted_leg"), ((True, True), "both_legs")):
    subs, modes, timings = [], [], []
    for model_name in ("none", "error_based", "error_effort"):
      for mode, t in (("zero-torque", PAPER_TIMING), ("assist", PAPER_TIMING), ("assist", CORNER)):
        subs.append(Subject(adaptation=model_name))
        modes.append(mode)
        timings.append(t)
    r = evaluate.simulate(subs, modes, timing_pct=np.array(timings), n_cycles=cycles, warmup_cycles=warmup, seed=0,
                          assist_sides=sides, subject_ids=[0] * len(subs))
    res = {}
    for k, model_name in enumerate(("none", "error_based", "error_effort")):
      z, a, c = 3 * k, 3 * k + 1, 3 * k + 2
      mean = lambda key, j: float(np.nanmean(r[key][j, 0]))
      res[model_name] = {
          "zero_metabolic_w": mean("metabolic_w", z), "zero_gluteus_rms": mean("gluteus_rms", z),
          **{f"{name}_{what}": (1 - mean(key, j) / mean(key, z))
             for name, j in (("paper_timing", a), ("corner", c))
             for what, key in (("metabolic_reduction", "metabolic_w"), ("gluteus_reduction", "gluteus_rms"),
                               ("extensor_reduction", "effort_rms_nm"), ("activation_sq_reduction", "activation_sq"))}}
    out[label] = res
  return out


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--out", default="out/muscle_validation.json")
  ap.add_argument("--warmup", type=int, default=150, help="cycles walked at each timing before measuring")
  ap.add_argument("--cycles", type=int, default=20, help="cycles measured")
  args = ap.parse_args(argv)
  result = {"moment_arms": moment_arms(), "zero_torque": zero_torque_walk(),
            "assistance": assistance(args.warmup, args.cycles), "paper_timing_pct": PAPER_TIMING,
            "corner_pct": CORNER, "warmup_cycles": args.warmup, "cycles": args.cycles,
            "git_commit": __import__("hipexo_jax.core.runtime", fromlist=["x"]).git_commit()}
  storage.write_json(args.out, result)
  print(f"{'angle (hip, knee) deg':22s} {'joint':5s} {'muscle':11s} {'model cm':>9s} {'source cm':>9s}")
  for row in result["moment_arms"]:
    print(f"({row['hip_deg']:4d}, {row['knee_deg']:3d}){'':12s} {row['joint']:5s} {row['muscle']:11s} "
          f"{row['model_cm']:9.2f} {row['source_cm']:9.2f}")
  z = result["zero_torque"]
  print(f"zero torque: left-leg muscles {z['left_leg_metabolic_w']:.1f} W; peaks (% from heel strike) "
        + ", ".join(f"{m} {v:.0f}" for m, v in z["peak_pct"].items()))
  for m in ("glut_max", "iliopsoas"):
    print(f"  {m} active (>= half its peak) in bins {z['active_bins_pct'][m]}")
  print("  metabolic shares: " + ", ".join(f"{m} {v:.0%}" for m, v in z["metabolic_share"].items()))
  for label, res in result["assistance"].items():
    for model_name, v in res.items():
      print(f"{label:12s} {model_name:12s} zero {v['zero_metabolic_w']:.1f} W; paper timing: metabolic "
            f"{-v['paper_timing_metabolic_reduction']:+.1%}, gluteus {-v['paper_timing_gluteus_reduction']:+.1%}; "
            f"corner: metabolic {-v['corner_metabolic_reduction']:+.1%}, gluteus {-v['corner_gluteus_reduction']:+.1%}")
  print(f"wrote {args.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
