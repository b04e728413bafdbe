"""The human: a motor controller that tracks a normative gait, with stride-to-stride variability.

Hip and knee torques (flexion +), one leg:

    tau_h = tau_ff(phi) + K_p (q_ref(phi) - q) + K_d (qdot_ref - qdot)

`q_ref` is the normative Fourier reference (`gait`), scaled per stride by an amplitude factor and
played at the stride's own rate. `tau_ff` is the inverse dynamics of the subject's own free leg
along the reference, computed once per subject by native MuJoCo (`mj_inverse`) and split into a
gravity part (independent of rate) and an inertial part (scales with rate²), plus the stance-phase
hip extensor moment of `gait.stance_hip_moment` that balances the external stance load. The
right leg runs half a cycle behind the left.

Stride variability: at each heel strike the next stride's duration is drawn as
T_nom (1 + cv_T ε) and its amplitude as 1 + cv_A ε, ε ~ N(0, 1) clipped at ±3.
"""

import copy

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from hipexo_jax import gait, model
from hipexo_jax._pytree import pytree

ID_SAMPLES = 100
FF_HARMONICS = 8


@pytree
class HumanParams:
  """Per-subject human parameters (array leaves; vmapped over subjects)."""
  mass_kg: jax.Array
  stride_s: jax.Array  # nominal stride duration, s
  stride_cv: jax.Array  # coefficient of variation of stride duration
  amp_cv: jax.Array  # coefficient of variation of stride amplitude
  kp: jax.Array  # (2,) hip, knee stiffness, N·m/rad
  kd: jax.Array  # (2,) hip, knee damping, N·m·s/rad
  ff_gravity: jax.Array  # (2, 2F+1) Fourier coefficients of gravity torque, N·m
  ff_inertial: jax.Array  # (2, 2F+1) Fourier coefficients of inertial torque at the nominal rate
  load_scale: jax.Array  # stance-load gain (1 = normative); 0 disables the stance load


@pytree
class HumanState:
  phi: jax.Array  # phase of the left leg, cycles since heel strike, in [0, 1)
  rate: jax.Array  # 1 / current stride duration, 1/s
  amp: jax.Array  # amplitude factor of the current stride
  strides: jax.Array  # completed strides (int)


def _ref(phi, amp, rate, harm=None):
  """Reference (q, qdot) for hip and knee of one leg at phase phi, shapes (2,)."""
  coef = jnp.stack([jnp.asarray(gait.HIP_COEF), jnp.asarray(gait.KNEE_COEF)])
  c, s = harm if harm is not None else gait.harmonics(phi, gait.HARMONICS)
  val, d1, _ = gait.fourier_from(coef, c, s)
  mean = coef[:, 0]
  return mean + amp * (val - mean), amp * d1 * rate


def feedforward_coefficients(mj_model: mujoco.MjModel, stride_s: float) -> tuple[np.ndarray, np.ndarray]:
  """Inverse dynamics of the free left leg along the reference, as Fourier coefficients.

  Returns (gravity, inertial) arrays of shape (2, 2F+1) for (hip, knee): torque = gravity(phi) +
  inertial(phi) · (rate · stride_s)². The cuff is cut so the exoskeleton does not load the leg.
  """
  m = copy.copy(mj_model)
  m.tendon_stiffness[:] = 0.0
  m.tendon_damping[:] = 0.0
  d = mujoco.MjData(m)
  rate = 1.0 / stride_s
  phi = np.arange(ID_SAMPLES) / ID_SAMPLES
  coef = np.stack([gait.HIP_COEF, gait.KNEE_COEF])
  grav, total = np.zeros((ID_SAMPLES, 2)), np.zeros((ID_SAMPLES, 2))
  idx = [model.HIP[0], model.KNEE[0]]
  q, d1, d2 = (np.asarray(x) for x in gait.fourier(coef, phi[:, None, None]))  # (N, 2)
  for j in range(ID_SAMPLES):
    for target, scale in ((grav, 0.0), (total, 1.0)):
      d.qpos[:] = 0.0
      d.qvel[:] = 0.0
      d.qacc[:] = 0.0
      d.qpos[idx] = q[j]
      d.qvel[idx] = scale * d1[j] * rate
      d.qacc[idx] = scale * d2[j] * rate ** 2
      mujoco.mj_inverse(m, d)
      target[j] = d.qfrc_inverse[idx]
  return (np.stack([gait.fourier_fit(grav[:, i], FF_HARMONICS) for i in range(2)]),
          np.stack([gait.fourier_fit(total[:, i] - grav[:, i], FF_HARMONICS) for i in range(2)]))


def init(params: HumanParams, key) -> HumanState:
  k1, k2 = jax.random.split(key)
  return HumanState(
      phi=jax.random.uniform(k1, (), minval=0.0, maxval=0.02),
      rate=1.0 / params.stride_s,
      amp=jnp.ones(()),
      strides=jnp.zeros((), jnp.int32))


def _next_stride(params: HumanParams, noise):
  """Next stride's rate and amplitude from two standard normal draws."""
  e = jnp.clip(noise, -3.0, 3.0)
  return 1.0 / (params.stride_s * (1 + params.stride_cv * e[0])), 1 + params.amp_cv * e[1]


def torques(params: HumanParams, state: HumanState, qpos, qvel):
  """Human hip/knee torques of both legs, shape (2 legs, 2 joints), and the stance load (2,).

  Returns (tau_human, tau_load): tau_load is the external hip torque of the stance load
  (flexion +) that the feed-forward's stance term balances.
  """
  legs_phi = jnp.mod(state.phi + jnp.array([0.0, 0.5]), 1.0)
  q = jnp.stack([qpos[jnp.array(model.HIP)], qpos[jnp.array(model.KNEE)]], -1)
  qd = jnp.stack([qvel[jnp.array(model.HIP)], qvel[jnp.array(model.KNEE)]], -1)
  scale = (state.rate * params.stride_s) ** 2

  def one_leg(phi):
    harm = gait.harmonics(phi, max(gait.HARMONICS, FF_HARMONICS))
    q_ref, qd_ref = _ref(phi, state.amp, state.rate, harm)
    g, _, _ = gait.fourier_from(params.ff_gravity, *harm)
    dyn, _, _ = gait.fourier_from(params.ff_inertial, *harm)
    moment = params.load_scale * params.mass_kg * gait.stance_hip_moment(phi)
    ff = g + dyn * scale - jnp.array([1.0, 0.0]) * moment
    return q_ref, qd_ref, ff, moment

  q_ref, qd_ref, ff, moment = jax.vmap(one_leg)(legs_phi)
  tau = ff + params.kp * (q_ref - q) + params.kd * (qd_ref - qd)
  return tau, moment


def advance(params: HumanParams, state: HumanState, dt: float, noise) -> HumanState:
  """Moves the phase on by one time step; a heel strike draws the next stride from `noise`
  (two standard normals)."""
  phi = state.phi + state.rate * dt
  wrap = phi >= 1.0
  rate, amp = _next_stride(params, noise)
  return HumanState(
      phi=jnp.where(wrap, phi - 1.0, phi),
      rate=jnp.where(wrap, rate, state.rate),
      amp=jnp.where(wrap, amp, state.amp),
      strides=state.strides + wrap.astype(jnp.int32))
