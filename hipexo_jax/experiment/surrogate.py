"""A physics-free surrogate of the nominal subject for fast personalizer experiments and tests.

η over (t_peak, t_offset) is the calibrated landscape (`assets/calibration.json`, measured in
MJX by `sims/calibrate.py`), bilinearly interpolated, plus the window noise measured in MJX
(std 0.0025 for a 5-cycle window). `windows(cfg, ...)` drives the library's own
`protocol.on_window` on it, so a personalizer's whole decision logic runs without physics;
`trial(cfg, ...)` drives the whole protocol per block (`protocol.on_cycle`) with a metabolic
cost of the timing too, for the methods that measure it (respirometry, conditions, cap, hold).
"""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np

from hipexo_jax.physics import defaults, metrics
from hipexo_jax.experiment import protocol

WINDOW_NOISE = 0.0025  # std of a 5-cycle window's η̄ in MJX
WINDOW_S = 5 * 1.1  # walking time of a window for the nominal subject, s


def landscape():
  """(peaks, offsets, η grid) of the calibrated landscape, the unvisited offsets < peak filled."""
  land = json.loads(defaults.CALIBRATION.read_text())["landscape"]
  peaks, offsets = np.array(land["peak_pct"]), np.array(land["offset_pct"])
  eta = np.array([[np.nan if v is None else v for v in row] for row in land["eta"]])
  for i in range(len(peaks)):  # offsets below a peak are never visited: fill from the right
    for k in range(len(offsets) - 2, -1, -1):
      if np.isnan(eta[i, k]):
        eta[i, k] = eta[i, k + 1]
  return jnp.asarray(peaks), jnp.asarray(offsets), jnp.asarray(eta)


def eta_function():
  """η(timing) by bilinear interpolation of the calibrated landscape."""
  peaks, offsets, grid = landscape()
  def eta_of(timing):
    i = jnp.clip(jnp.searchsorted(peaks, timing[0]) - 1, 0, len(peaks) - 2)
    k = jnp.clip(jnp.searchsorted(offsets, timing[1]) - 1, 0, len(offsets) - 2)
    a = (timing[0] - peaks[i]) / (peaks[i + 1] - peaks[i])
    b = (timing[1] - offsets[k]) / (offsets[k + 1] - offsets[k])
    return ((1 - a) * (1 - b) * grid[i, k] + a * (1 - b) * grid[i + 1, k]
            + (1 - a) * b * grid[i, k + 1] + a * b * grid[i + 1, k + 1])
  return eta_of


def windows(cfg: protocol.ProtocolConfig, p: protocol.ProtocolParams, key, n_windows: int,
            eta_of=None, noise: float = WINDOW_NOISE):
  """One trial of `n_windows` windows on η = eta_of(timing) + noise (default: the calibrated
  landscape). Returns (final ProtocolState, (n_windows, 2) timings walked)."""
  eta_of = eta_of or eta_function()
  k0, key = jax.random.split(key)
  s = protocol.init(cfg, p, k0)
  s = s.replace(stage=s.stage.replace(phase=jnp.asarray(protocol.ASSIST)))
  def body(s, k):
    k1, k2 = jax.random.split(k)
    walked = s.learner.timing
    eta = eta_of(walked) + noise * jax.random.normal(k1)
    s = protocol.on_window(cfg, p, s, eta, s.learner.n_updates.astype(jnp.float32) * WINDOW_S, k2,
                           do=s.stage.phase != protocol.DONE)
    return s, walked
  return jax.lax.scan(body, s, jax.random.split(key, n_windows))


def trial(cfg: protocol.ProtocolConfig, p: protocol.ProtocolParams, key, duration_s: float,
          cost_of, zero_torque_w: float, eta_of=None, stride_s: float = 1.1, noise: float = WINDOW_NOISE):
  """The whole protocol (`protocol.on_cycle` at every 50-ms block, as `protocol.advance` calls it:
  the zero-torque phase, the windows, the respirometry, the cap and the final hold) on a subject
  without physics: a cycle completes every `stride_s` (rounded to whole blocks), with η = eta_of(timing) + noise and a
  metabolic power of cost_of(timing) W while assisted, `zero_torque_w` otherwise. Returns the
  final ProtocolState and, per block, the timing the protocol set."""
  eta_of = eta_of or eta_function()
  block_s = 0.05
  n = int(math.ceil(duration_s / block_s))
  every = max(int(round(stride_s / block_s)), 1)
  k0, key = jax.random.split(key)
  s = protocol.init(cfg, p, k0)
  nan = jnp.asarray(jnp.nan, jnp.float32)

  def body(s, xs):
    i, k = xs
    k1, k2 = jax.random.split(k)
    t = (i + 1).astype(jnp.float32) * block_s
    event = (i + 1) % every == 0  # in whole blocks: float floors of t / stride miss cycles under jit
    assisted = (s.stage.phase == protocol.ASSIST) | (s.stage.phase == protocol.HOLD)
    cycle = metrics.CycleMetrics(eta=jnp.where(assisted, eta_of(s.learner.timing) + noise * jax.random.normal(k1), 0.0),
                                 peak_positive_power_w=nan, human_effort_nm=nan,
                                 metabolic_w=jnp.where(assisted, cost_of(s.learner.timing), zero_torque_w),
                                 gluteus_rms=nan, gluteus_peak=nan, activation_sq=nan, flexor_rms_nm=nan,
                                 reserve_rms_nm=nan)
    s = protocol.on_cycle(cfg, p, s, event & (s.stage.phase != protocol.DONE), cycle, t, k2)
    return s, s.learner.timing
  return jax.lax.scan(body, s, (jnp.arange(n), jax.random.split(key, n)))
