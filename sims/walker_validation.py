"""The walker against walking data (docs/walker.md's validation table), for one body:

    python sims/walker_validation.py --out results/walker_validation.json [--from x.npy]

Walks the body `--seconds` at zero torque and assisted at the paper's timing (25, 35) %, on the left
hip as the paper's device and on both hips as the devices of the metabolic studies it is compared
with (Young et al. 2017, Kim et al. 2019, Ding et al. 2018), with the
shipped gains of its class (or a tuning checkpoint, `--from`), keeps the 1 kHz traces of the second
half, cuts them at the left leg's heel strikes (stance onsets) and reports, each beside its source:
hip and knee angle over the cycle against Winter's (2009, App. A) normative curves and the ankle
against OpenSim's tutorial normal gait (`physics.gait`: correlation and RMS error), stride time and
length, the vertical ground force's two peaks (body weights), the muscles' metabolic power, when in
the cycle GLU, HFL, SOL and TA are most active, and what the assistance changes (metabolic power,
gluteus RMS, the exo's peak positive power, hip range, stride).
"""

import argparse
import json
import pathlib
import sys

import numpy as np

N_PHASE = 100  # samples of the normalized cycle


def cycles(trace, strikes, n=N_PHASE):
  """The trace (T, ...) cut at `strikes` (indices) and resampled to n phases: (cycles, n, ...)."""
  out = []
  for a, b in zip(strikes[:-1], strikes[1:]):
    t = np.linspace(a, b, n, endpoint=False)
    out.append(np.stack([np.interp(t, np.arange(len(trace)), trace[:, k]) for k in range(trace.shape[1])], -1))
  return np.asarray(out)


def heel_strikes(stance, swing_min):
  """Stance onsets of one leg after at least `swing_min` steps off the ground (contact chatter at
  touch-down, a heel that bounces, does not count as a stride)."""
  on = np.flatnonzero(stance[1:] & ~stance[:-1]) + 1
  off = np.concatenate([[0], np.cumsum(~stance)])  # swing steps before each index
  return np.asarray([i for i in on if i >= swing_min and off[i] - off[i - swing_min] == swing_min])


def walk(args, mode, sides):
  import jax
  import jax.numpy as jnp
  from hipexo_jax.experiment import walker_tune as T
  from hipexo_jax.physics import sim as tracked
  from hipexo_jax.physics.walker import build, tuned
  from hipexo_jax.physics.walker import sim as W
  body = (args.mass, args.height, args.speed)
  if args.x0:
    rp, start = T.decode(jnp.asarray(np.load(args.x0)), jnp.asarray(T.base_vector()))
  else:
    rp, start = tuned.for_body(*body)
  p = build.walker_params(*body, rp, start)
  m = build.single(args.mass, args.height)
  n = int(round(args.seconds / 1e-3))
  inputs = tracked.inputs(mode, (25.0, 35.0), sides)
  state, out = jax.jit(lambda k: W.rollout(m, p, inputs, k, n))(jax.random.PRNGKey(args.seed))
  keep = slice(n // 2, n)
  tr = {k: np.asarray(v)[keep] for k, v in (("qpos", out.qpos), ("grf", out.grf_n), ("a", out.activation),
                                           ("stance", out.stance), ("met", out.metabolic_w))}
  cyc = {k: np.asarray(getattr(out.cycle, k))[keep, 0] for k in ("complete", "eta", "peak_power_w", "duration_s")}
  return bool(state.fall.fallen), float(state.fall.time_s), tr, cyc, float(p.body.mass_kg)


def summarize(tr, cyc, mass, speed):
  from hipexo_jax.physics import gait
  from hipexo_jax.physics.walker import body as B
  from hipexo_jax.physics.walker import mtu
  strikes = heel_strikes(tr["stance"][:, 0], 150)
  deg = np.rad2deg
  joints = cycles(np.stack([tr["qpos"][:, B.HIP[0]], tr["qpos"][:, B.KNEE[0]], tr["qpos"][:, B.ANKLE[0]]], -1), strikes)
  grf = cycles(tr["grf"][:, 0, 1:2] / (mass * 9.81), strikes)[..., 0]
  act = cycles(tr["a"][:, 0], strikes)
  mean_j = deg(joints.mean(0))
  ph = np.arange(N_PHASE) / N_PHASE
  ref = {"hip": np.interp(ph, np.arange(20) / 20, gait.HIP_DEG, period=1.0),
         "knee": np.interp(ph, np.arange(20) / 20, gait.KNEE_DEG, period=1.0),
         "ankle": np.interp(ph, np.arange(50) / 50, gait.ANKLE_DEG, period=1.0)}
  kin = {}
  for j, name in enumerate(("hip", "knee", "ankle")):  # Winter's hip and knee; OpenSim's normal ankle
    kin[name] = {"r": float(np.corrcoef(mean_j[:, j], ref[name])[0, 1]),
                 "rms_deg": float(np.sqrt(np.mean((mean_j[:, j] - ref[name]) ** 2))),
                 "range_deg": float(np.ptp(mean_j[:, j])), "reference_range_deg": float(np.ptp(ref[name])),
                 "min_deg": float(mean_j[:, j].min()), "max_deg": float(mean_j[:, j].max())}
  g = grf.mean(0)
  stance_end = int(np.argmax(g < 0.05)) if (g < 0.05).any() else N_PHASE
  first = g[: max(stance_end // 2, 1)]
  second = g[stance_end // 2: stance_end] if stance_end > 1 else g[:1]
  stride = np.diff(strikes) * 1e-3
  peaks = {m: float(ph[np.argmax(act[:, :, i].mean(0))]) for m, i in (("GLU", mtu.GLU), ("HFL", mtu.HFL),
                                                                        ("SOL", mtu.SOL), ("TA", mtu.TA))}
  done = cyc["complete"].astype(bool)
  return {"cycles": int(len(strikes) - 1), "stride_s": float(stride.mean()),
          "stride_cv": float(stride.std() / stride.mean()),
          "stride_length_m": float(stride.mean() * speed), "stance_fraction": float(stance_end / N_PHASE),
          "kinematics": kin,
          "mean_cycle_deg": {"hip": mean_j[:, 0].round(1).tolist(), "knee": mean_j[:, 1].round(1).tolist(),
                             "ankle": mean_j[:, 2].round(1).tolist()},
          "grf_first_peak_bw": float(first.max()), "grf_second_peak_bw": float(second.max()),
          "grf_mean_cycle_bw": g.round(3).tolist(),
          "metabolic_w_kg": float(tr["met"].mean() / mass), "activation_peak_phase": peaks,
          "gluteus_rms": float(np.sqrt(np.mean(tr["a"][:, 0, mtu.GLU] ** 2))),
          "hip_range_deg": kin["hip"]["range_deg"],
          "eta": float(np.nanmean(cyc["eta"][done])) if done.any() else None,
          "peak_positive_power_w": float(np.nanmean(cyc["peak_power_w"][done])) if done.any() else None}


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--mass", type=float, default=80.0)
  ap.add_argument("--height", type=float, default=1.72)
  ap.add_argument("--speed", type=float, default=1.3)
  ap.add_argument("--seconds", type=float, default=60.0)
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--from", dest="x0", help="a tuning checkpoint instead of the shipped gains")
  ap.add_argument("--out")
  args = ap.parse_args(argv)
  import hipexo_jax  # noqa: F401
  res = {}
  from hipexo_jax.core import limits
  conditions = {"zero-torque": ("zero-torque", limits.SIDES["left"]), "assist": ("assist", limits.SIDES["left"]),
                "assist_both": ("assist", limits.SIDES["both"])}
  for name, (mode, sides) in conditions.items():
    fell, t_fall, tr, cyc, mass = walk(args, mode, sides)
    res[name] = {"fell": fell, "fall_time_s": t_fall if fell else None}
    if not fell:
      res[name].update(summarize(tr, cyc, mass, args.speed))
  zt = res["zero-torque"]
  for name, key in (("assist", "response"), ("assist_both", "response_both")):
    asst = res[name]
    if not zt["fell"] and not asst["fell"]:
      res[key] = {"metabolic_change": asst["metabolic_w_kg"] / zt["metabolic_w_kg"] - 1,
                  "gluteus_rms_change": asst["gluteus_rms"] / zt["gluteus_rms"] - 1,
                  "hip_range_change_deg": asst["hip_range_deg"] - zt["hip_range_deg"],
                  "stride_change_s": asst["stride_s"] - zt["stride_s"]}
  from hipexo_jax.core import runtime
  res["provenance"] = {**runtime.provenance(sys.argv), "body": [args.mass, args.height, args.speed],
                       "seconds": args.seconds, "gains": args.x0 or "shipped"}
  text = json.dumps(res, indent=1)
  if args.out:
    pathlib.Path(args.out).write_text(text + "\n")
  brief = {k: {kk: vv for kk, vv in v.items() if kk not in ("mean_cycle_deg", "grf_mean_cycle_bw")}
           if isinstance(v, dict) else v for k, v in res.items()}
  print(json.dumps(brief, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
