"""Gait-cycle detection on noisy synthetic encoder signals with known cycle durations."""

import jax
import jax.numpy as jnp
import numpy as np

from hipexo_jax import detection, gait

DT = 1e-3
DURATION_REL_TOL = 0.01  # the 1 %


def synthetic_angle(durations, noise_rad, key):
  """Normative hip angle played cycle by cycle at the given durations, plus white noise."""
  phi = np.concatenate([np.arange(int(round(T / DT))) * DT / T for T in durations])
  val, _, _ = gait.fourier(jnp.asarray(gait.HIP_COEF), jnp.asarray(phi)[:, None])
  return np.asarray(val) + noise_rad * np.asarray(jax.random.normal(key, phi.shape))


@jax.jit
def run_detector(angle):
  p = detection.default_params()
  s = detection.init(p, angle[0], 0.0)
  def body(s, x):
    a, t = x
    s, ev, dur = detection.update(p, s, a, t, DT)
    return s, (ev, dur)
  t = jnp.arange(angle.shape[0]) * DT
  _, (ev, dur) = jax.lax.scan(body, s, (angle, t))
  return ev, dur


def test_recovers_cycle_durations(getkey):
  rng = np.random.default_rng(0)
  durations = 1.1 * (1 + 0.03 * rng.standard_normal(40))
  angle = synthetic_angle(durations, noise_rad=np.deg2rad(0.5), key=getkey())
  ev, dur = run_detector(jnp.asarray(angle, jnp.float32))
  ev, dur = np.asarray(ev), np.asarray(dur)
  detected = dur[ev][1:]  # the first event closes no cycle
  # Every cycle was detected once (the signal starts mid-cycle 0, so cycles 1.. are closed).
  assert len(detected) == len(durations) - 1
  # A detected cycle runs from one maximum flexion to the next: compare with the true spacing
  # of the maxima (the curve's maximum sits at the same phase in every cycle).
  phi_max = 0.8659
  starts = np.concatenate([[0], np.cumsum(durations)])
  t_max = starts[:-1] + phi_max * durations
  true = np.diff(t_max)
  np.testing.assert_allclose(detected, true, rtol=DURATION_REL_TOL)


def test_no_false_events_in_noise_only(getkey):
  angle = np.deg2rad(0.5) * np.asarray(jax.random.normal(getkey(), (5000,)))
  ev, _ = run_detector(jnp.asarray(angle, jnp.float32))
  assert int(np.sum(np.asarray(ev))) == 0
