"""Normative walking: reference joint angles, cadence, and the stance-phase hip load.

Phase `phi` is in gait cycles (0 = heel strike, 1 = next heel strike of the same leg) for the
human; the controller's cycle (0 = maximum hip flexion) is a different, detected one.

Reference angles are sampled every 5 % of the cycle from the normative curves of D. A. Winter,
*Biomechanics and Motor Control of Human Movement*, 4th ed. (2009), Appendix A (natural cadence,
sagittal hip and knee angles; values read to ~1° and rounded), and fitted with a short Fourier
series (`HARMONICS` harmonics) so the reference is smooth and periodic.
"""

import numpy as np
import jax.numpy as jnp

HARMONICS = 5
# Hip flexion (+) and knee flexion (+), degrees, at 0, 5, ..., 95 % of the heel-strike cycle.
HIP_DEG = np.array([21, 21, 19, 16, 12, 8, 4, 0, -3, -6, -9, -9.5, -6, 2, 11, 18, 23, 25.5, 25, 23])
KNEE_DEG = np.array([4, 11, 17, 19, 17, 13, 9, 6, 5, 6, 10, 18, 30, 45, 57, 61, 55, 40, 20, 7])
# Ankle dorsiflexion (+), degrees, at 0, 2, ..., 98 % of the heel-strike cycle: the normal gait of
# OpenSim's "Intro to Musculoskeletal Modeling" tutorial (opensim-org/opensim-models,
# Tutorials/Intro_to_Musculoskeletal_Modeling/normal.mot, column ankle_angle_r; one averaged cycle,
# heel strike at 0). Used only to validate the walker (the tracked human has no ankle); a second
# source beside Winter's hip and knee, not the same subjects.
ANKLE_DEG = np.array([-1.7, -3.25, -4.68, -5.08, -4.17, -2.5, -0.83, 0.65, 1.92, 2.98, 3.88, 4.64, 5.25, 5.78,
                      6.28, 6.78, 7.3, 7.86, 8.44, 9.05, 9.63, 10.16, 10.56, 10.75, 10.54, 9.81, 8.26, 5.52,
                      1.11, -4.36, -9.73, -13.37, -14.07, -12.62, -10.16, -7.6, -5.28, -3.2, -1.34, 0.23,
                      1.44, 2.24, 2.58, 2.39, 1.83, 1.16, 0.54, 0.18, 0.07, -0.01])

# Stance-phase external hip load, N·m per kg of body mass, written as the net hip extensor moment
# that body-weight support and propulsion demand on top of the swinging leg's own dynamics:
# an extensor peak in loading response and a flexor peak in late stance (Winter 2009, App. A,
# hip moment of natural cadence, ~+0.6 and ~-0.6 N·m/kg). Raised-cosine bumps: (peak N·m/kg,
# centre phase, half-width phase).
STANCE_BUMPS = ((0.55, 0.08, 0.12), (-0.55, 0.50, 0.14))

# Step length ~0.415 x height at the reference speed (common anthropometric rule, e.g. Winter 2009
# Ch. 1), growing with the square root of speed (Grieve, Biomed. Eng. 3:119, 1968).
STEP_LENGTH_PER_HEIGHT = 0.415
REFERENCE_SPEED_MPS = 1.3


def _basis(phi: np.ndarray, harmonics: int) -> np.ndarray:
  """Host-side Fourier basis [1, cos 2πkφ, sin 2πkφ] (k = 1..harmonics), one row per phase."""
  k = np.arange(1, harmonics + 1)
  return np.concatenate(
      [np.ones((len(phi), 1)), np.cos(2 * np.pi * np.outer(phi, k)), np.sin(2 * np.pi * np.outer(phi, k))], 1)


def fourier_fit(samples: np.ndarray, harmonics: int = HARMONICS) -> np.ndarray:
  """Least-squares Fourier coefficients [a0, a1..aH, b1..bH] of samples equally spaced over a cycle."""
  n = len(samples)
  return np.linalg.lstsq(_basis(np.arange(n) / n, harmonics), samples, rcond=None)[0]


def fourier(coef, phi):
  """Value, d/dphi and d²/dphi² of a Fourier series [a0, a1..aH, b1..bH] at phase phi (cycles)."""
  h = (coef.shape[-1] - 1) // 2
  w = 2 * jnp.pi * jnp.arange(1, h + 1, dtype=jnp.float32)
  a, b = coef[..., 1:h + 1], coef[..., h + 1:]
  c, s = jnp.cos(w * phi), jnp.sin(w * phi)
  val = coef[..., 0] + jnp.sum(a * c + b * s, -1)
  d1 = jnp.sum(w * (-a * s + b * c), -1)
  d2 = jnp.sum(-(w ** 2) * (a * c + b * s), -1)
  return val, d1, d2


def harmonics(phi, n: int):
  """(cos 2πkφ, sin 2πkφ) for k = 1..n, shape (..., n), from one cos/sin and the angle-addition
  recurrence (2 transcendental evaluations instead of 2n)."""
  c1, s1 = jnp.cos(2 * jnp.pi * phi), jnp.sin(2 * jnp.pi * phi)
  cs, ss = [c1], [s1]
  for _ in range(n - 1):
    c, s = cs[-1], ss[-1]
    cs.append(c * c1 - s * s1)
    ss.append(s * c1 + c * s1)
  return jnp.stack(cs, -1), jnp.stack(ss, -1)


def fourier_from(coef, c, s):
  """Like `fourier`, from precomputed `harmonics` (c, s) with at least H entries."""
  h = (coef.shape[-1] - 1) // 2
  w = 2 * jnp.pi * jnp.arange(1, h + 1, dtype=jnp.float32)
  a, b = coef[..., 1:h + 1], coef[..., h + 1:]
  c, s = c[..., :h], s[..., :h]
  val = coef[..., 0] + jnp.sum(a * c + b * s, -1)
  d1 = jnp.sum(w * (-a * s + b * c), -1)
  d2 = jnp.sum(-(w ** 2) * (a * c + b * s), -1)
  return val, d1, d2


HIP_COEF = fourier_fit(np.deg2rad(HIP_DEG))
KNEE_COEF = fourier_fit(np.deg2rad(KNEE_DEG))


def stance_hip_moment(phi):
  """Net hip extensor moment (N·m/kg, extension +) of the stance load at heel-strike phase phi."""
  phi = jnp.mod(phi, 1.0)
  out = 0.0
  for peak, centre, half in STANCE_BUMPS:
    x = jnp.clip((phi - centre) / half, -1.0, 1.0)
    out = out + peak * 0.5 * (1 + jnp.cos(jnp.pi * x))
  return out


def stride_duration_s(height_m, speed_mps):
  """Nominal stride (two steps) duration for a height and treadmill speed."""
  height_m, speed_mps = np.asarray(height_m, float), np.asarray(speed_mps, float)
  stride_m = 2 * STEP_LENGTH_PER_HEIGHT * height_m * np.sqrt(speed_mps / REFERENCE_SPEED_MPS)
  return stride_m / speed_mps


def _max_flexion_phase() -> float:
  phi = np.arange(100000) / 100000  # on the host, so importing the module starts no JAX backend
  return float(phi[np.argmax(_basis(phi, HARMONICS) @ HIP_COEF)])


MAX_FLEXION_PHASE = _max_flexion_phase()  # heel-strike phase of the reference's maximum hip flexion
