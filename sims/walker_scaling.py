"""Why the lightest short body falls: the walker's dynamics against body mass, and the device's share.

    python sims/walker_scaling.py --out results/walker_scaling.json

At one height the walker's mechanics scale with body mass except in two places: the muscles'
strength (F0 ∝ the lower-limb muscle volume over height, whose regression V = 47.05 m h + 1289.6
cm³ (Handsfield et al. 2014, J Biomech 47:631, Fig. 5) has an intercept, so a light body is
relatively stronger: F0 · arm / (m g h) ∝ V / (m h)) and the exoskeleton (the paper's device: fixed
link masses and reflected rotor inertia, a fixed cuff and fixed admittance gains). Every other
term is proportional to mass: segments (Winter's fractions), contact stiffness and friction springs,
joint limits, the assist peak. So a light body whose strength is matched to a heavy one's and whose
device is scaled by the mass ratio (every mass, inertia, stiffness, damping, friction, torque gain,
limit and noise of the device and its controller) is the heavy body scaled, and walks as it does.

Walks at 1.2 m, 1.3 m/s, 30 and 200 kg, all on one gain set (the shipped `corner_200kg_1.2m_1.3mps`
class, which walks the 200-kg body), zero torque, `--seconds` each, one compiled walk for all:

- as shipped (each body its own strength, the paper's device);
- free (the device's cuff open), the 30-kg body's strength matched to the 200-kg body's: the
  mass invariance without the device;
- the 200-kg body with the device scaled by 200/30: the device as heavy, relative to that body, as
  the paper's device is on the 30-kg body;
- the 30-kg body, strength matched and the device scaled by 30/200: the 200-kg body's walk scaled;
- the 30-kg body, its own strength, the device scaled by 30/200: a device sized to the body alone.

Prints and writes (JSON) each walk's fall (kind, time) and, for every worn walk, the RMS interaction
torque and its ratio to the RMS hip muscle moment, left side, from 0.1 to 0.7 s (the start's first
0.1 s left out).
"""

import argparse
import json
import pathlib
import sys

import numpy as np

HEIGHT_M, SPEED_MPS, LIGHT_KG, HEAVY_KG = 1.2, 1.3, 30.0, 200.0
GAINS = "corner_200kg_1.2m_1.3mps"
# Per device: the fields scaled with the mass ratio (mass, inertia, stiffness, damping, torque).
EXO_FIELDS = ("cuff_stiffness_nm_rad", "cuff_damping_nms_rad", "armature_kgm2", "joint_damping_nms_rad",
              "coulomb_friction_nm", "torque_noise_nm")
CTRL_FIELDS = ("virtual_inertia_kgm2", "virtual_damping_nms", "kp_motor_nm_rad", "kd_motor_nms_rad",
               "friction_comp_nm", "torque_limit_nm", "peak_nm")


def relative_strength(mass_kg: float, height_m: float) -> float:
  """F0 · moment arm / (m g h) up to a constant: V / (m h), V from `muscles.muscle_volume_cm3`."""
  from hipexo_jax.physics import muscles
  return float(muscles.muscle_volume_cm3(mass_kg, height_m)) / (mass_kg * height_m)


def exo_bodies(mass_kg: float, height_m: float):
  """The walker model's exo link body ids (left, right), as a JAX index array."""
  import jax.numpy as jnp
  import mujoco
  from hipexo_jax.physics.walker import body as B
  mj = B.build_walker_model(mass_kg, height_m)
  return jnp.array([mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, s) for s in ("exo_l", "exo_r")])


def scaled(p, m, strength: float, device: float, exo_bodies):
  """The walker's (params, model) with its muscles' F0 × `strength` and its device × `device`."""
  e, c = p.exo, p.ctrl
  p = p.replace(
      muscles=p.muscles.replace(max_force_n=p.muscles.max_force_n * strength),
      exo=e.replace(**{f: getattr(e, f) * device for f in EXO_FIELDS}),
      ctrl=c.replace(**{f: getattr(c, f) * device for f in CTRL_FIELDS},
                     detector=c.detector.replace(
                         cuff_stiffness_est_nm_rad=c.detector.cuff_stiffness_est_nm_rad * device)))
  m = m.replace(body_mass=m.body_mass.at[exo_bodies].multiply(device),
                body_inertia=m.body_inertia.at[exo_bodies].multiply(device))
  return p, m


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--seconds", type=float, default=10.0, help="simulated seconds per walk (1-60)")
  ap.add_argument("--out", default=None, help="write the JSON here")
  args = ap.parse_args(argv)
  if not 1.0 <= args.seconds <= 60.0:
    ap.error(f"--seconds={args.seconds} is not allowed: 1-60")
  import jax
  import jax.numpy as jnp

  import hipexo_jax  # noqa: F401  (quiet mjx import)
  from hipexo_jax.core import runtime
  from hipexo_jax.physics import sim as tracked
  from hipexo_jax.physics.walker import build, tuned
  from hipexo_jax.physics.walker import sim as W

  gains = tuned.gains(next(c for c in tuned.classes() if c["name"] == GAINS))
  match = relative_strength(HEAVY_KG, HEIGHT_M) / relative_strength(LIGHT_KG, HEIGHT_M)
  ratio = HEAVY_KG / LIGHT_KG
  # (name, mass, mode, strength factor, device factor)
  walks = [("shipped_30kg", LIGHT_KG, "zero-torque", 1.0, 1.0),
           ("shipped_200kg", HEAVY_KG, "zero-torque", 1.0, 1.0),
           ("free_30kg_strength_matched", LIGHT_KG, "free", match, 1.0),
           ("free_200kg", HEAVY_KG, "free", 1.0, 1.0),
           ("200kg_device_x6.67", HEAVY_KG, "zero-torque", 1.0, ratio),
           ("30kg_strength_matched_device_x0.15", LIGHT_KG, "zero-torque", match, 1.0 / ratio),
           ("30kg_device_x0.15", LIGHT_KG, "zero-torque", 1.0, 1.0 / ratio)]
  n = int(round(args.seconds / 1e-3))
  exo = exo_bodies(LIGHT_KG, HEIGHT_M)
  rp, start = gains
  walk = jax.jit(lambda p, m, u: W.rollout(m, p, u, jax.random.PRNGKey(0), n)[1])  # one compile: same shapes
  results = {}
  for name, mass, mode, strength, device in walks:
    p = build.walker_params(mass, HEIGHT_M, SPEED_MPS, reflex_params=jax.tree.map(jnp.asarray, rp), start=start)
    p, m = scaled(p, build.single(mass, HEIGHT_M), strength, device, exo)
    o = walk(p, m, tracked.inputs(mode, (25.0, 35.0), (True, False)))
    fell = bool(o.fall.fallen[-1])
    r = {"mass_kg": mass, "mode": mode, "strength_factor": round(strength, 4), "device_factor": round(device, 4),
         "fell": fell, "fall_kind": W.FALL_KINDS[int(o.fall.kind[-1])] if fell else None,
         "fall_time_s": round(float(o.fall.time_s[-1]), 3) if fell else None}
    if mode != "free":
      k = min(700, n)
      ti, hm = np.asarray(o.tau_int_nm)[100:k, 0], np.asarray(o.muscle_torque_nm)[100:k, 0, 0]
      r["interaction_rms_nm"] = round(float(np.sqrt(np.mean(ti ** 2))), 2)
      r["interaction_over_hip_muscle_rms"] = round(float(np.sqrt(np.mean(ti ** 2) / np.mean(hm ** 2))), 3)
    results[name] = r
    print(name, json.dumps(r), flush=True)
  out = {"height_m": HEIGHT_M, "speed_mps": SPEED_MPS, "gains": GAINS, "seconds": args.seconds,
         "walks": results, "provenance": runtime.provenance(sys.argv)}
  if args.out:
    pathlib.Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
  return 0


if __name__ == "__main__":
  sys.exit(main())
