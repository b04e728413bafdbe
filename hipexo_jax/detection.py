"""Gait-cycle start (maximum hip flexion) from the encoder angle, and the phase estimate.

The angle passes a critically damped second-order low-pass filter (cut-off `cutoff_hz`), whose
state also gives a smooth velocity. A cycle starts where that velocity turns from flexion
(> `arm_velocity_rad_s`, which arms the detector) to extension (<= 0), at least `refractory`
of the estimated stride after the previous start. The filter delays a peak by 2/ω_c, so the
start is dated back by that lag. The phase is the time since the start over the mean of the
last `HISTORY` detected cycle durations.
"""

import jax
import jax.numpy as jnp

from hipexo_jax._pytree import pytree

HISTORY = 3


@pytree
class DetectorParams:
  cutoff_hz: jax.Array
  arm_velocity_rad_s: jax.Array
  refractory: jax.Array  # fraction of the estimated stride
  init_stride_s: jax.Array  # stride estimate before any cycle was seen


@pytree
class DetectorState:
  y: jax.Array  # filtered angle, rad
  yd: jax.Array  # filtered velocity, rad/s
  armed: jax.Array  # bool
  t_start: jax.Array  # start time of the current cycle, s
  durations: jax.Array  # (HISTORY,) last cycle durations, s (most recent first)
  n_events: jax.Array  # int, cycle starts seen


DEFAULTS = dict(cutoff_hz=8.0, arm_velocity_rad_s=0.3, refractory=0.6, init_stride_s=1.1)


def default_params(**kw) -> DetectorParams:
  base = {**DEFAULTS, **kw}
  return DetectorParams(**{k: jnp.asarray(v, jnp.float32) for k, v in base.items()})


def init(params: DetectorParams, angle, time_s) -> DetectorState:
  return DetectorState(
      y=jnp.asarray(angle, jnp.float32), yd=jnp.zeros(()), armed=jnp.zeros((), bool),
      t_start=jnp.asarray(time_s, jnp.float32),
      durations=jnp.full((HISTORY,), params.init_stride_s), n_events=jnp.zeros((), jnp.int32))


def stride_estimate(state: DetectorState) -> jax.Array:
  """Mean of the cycle durations seen so far (at most HISTORY), s."""
  seen = jnp.clip(state.n_events - 1, 0, HISTORY)
  mask = jnp.arange(HISTORY) < seen
  mean_seen = jnp.sum(jnp.where(mask, state.durations, 0.0)) / jnp.maximum(seen, 1)
  return jnp.where(seen > 0, mean_seen, state.durations[0])


def phase_pct(state: DetectorState, time_s) -> jax.Array:
  """Estimated phase of the current cycle, percent (>= 0; may pass 100 on a late cycle)."""
  return 100.0 * jnp.maximum(time_s - state.t_start, 0.0) / stride_estimate(state)


def update(params: DetectorParams, state: DetectorState, angle, time_s, dt):
  """One sample. Returns (state, event, duration_s): event marks a detected cycle start and
  duration_s the length of the cycle it closes (meaningful when the event is not the first)."""
  w = 2 * jnp.pi * params.cutoff_hz
  ydd = w * w * (angle - state.y) - 2 * w * state.yd
  yd = state.yd + dt * ydd
  y = state.y + dt * yd
  t_est = time_s - 2.0 / w
  armed = state.armed | (yd > params.arm_velocity_rad_s)
  since = t_est - state.t_start
  event = armed & (yd <= 0.0) & (since >= params.refractory * stride_estimate(state))
  closes_cycle = event & (state.n_events >= 1)
  durations = jnp.where(closes_cycle, jnp.roll(state.durations, 1).at[0].set(since),
                        state.durations)
  new = DetectorState(
      y=y, yd=yd, armed=armed & ~event,
      t_start=jnp.where(event, t_est, state.t_start),
      durations=durations,
      n_events=state.n_events + event.astype(jnp.int32))
  return new, event, since
