"""The first-order response's least squares (Selinger & Donelan 2014, J Appl Physiol 117:1406):
the estimators of a steady state from readings of a first-order lag, shared by the lab's
measurement (`physics.respirometry`) and by the methods that read it (`personalize.metabolic`).

Readings y at times t (s from the condition's start) of y(t) = x̂ (1 − e^{−t/τ}) + y₀ e^{−t/τ}: linear
in (x̂, y₀), so x̂ comes from a window shorter than the lag's settling. NumPy versions for analysis
and tests, masked fixed-shape JAX versions for the compiled loop.
"""

import math

import jax.numpy as jnp
import numpy as np

TAU_S = 42.0  # Selinger & Donelan 2014: the fitted time constant of the measured rate's response
TWO_MIN_SD = 0.046  # Kutulakos & Slade 2024: the SD of a 2-min steady-state estimate, relative
BREATH_S = 3.0  # the interval between breaths, s (20 breaths/min: our assumption, not a cited figure)


def breath_sd(two_min_sd: float = TWO_MIN_SD, breath_s: float = BREATH_S) -> float:
  """A breath's relative noise σ_b that gives `two_min_sd` to the mean of 2 min of independent breaths."""
  return two_min_sd * math.sqrt(120.0 / breath_s)


def first_order_fit(t, y, tau_s: float = TAU_S) -> tuple:
  """(steady state x̂, start y₀): least squares of y(t) = x̂ (1 − e^{−t/τ}) + y₀ e^{−t/τ} over the
  readings since the condition began (t: s from its start; Selinger & Donelan 2014)."""
  t, y = np.asarray(t, float), np.asarray(y, float)
  e = np.exp(-t / tau_s)
  basis = np.stack([1.0 - e, e], axis=1)
  (x_ss, y0), *_ = np.linalg.lstsq(basis, y, rcond=None)
  return float(x_ss), float(y0)


def first_order_fit_sd(t, tau_s: float, breath_sd: float, x_ss: float, y0: float) -> float:
  """The standard deviation of `first_order_fit`'s x̂ for readings at times `t` with independent
  relative noise `breath_sd` around the curve from `y0` to `x_ss` (each reading's SD is σ_b times
  its level; the least-squares sandwich (BᵀB)⁻¹ Bᵀ diag(σᵢ²) B (BᵀB)⁻¹): the fit's stated error,
  against which the tests check it."""
  e = np.exp(-np.asarray(t, float) / tau_s)
  basis = np.stack([1.0 - e, e], axis=1)
  sd = breath_sd * (x_ss * (1.0 - e) + y0 * e)
  inv = np.linalg.inv(basis.T @ basis)
  cov = inv @ (basis.T * sd ** 2) @ basis @ inv
  return float(np.sqrt(cov[0, 0]))


def fit_masked(t, y, valid, t0, tau_s):
  """`first_order_fit`'s x̂ over the readings (t, y) with `valid` and t >= t0 (t0: when the
  condition began), in fixed shapes; NaN where fewer than 3 readings count."""
  use = valid & (t >= t0)
  e = jnp.where(use, jnp.exp(-(t - t0) / tau_s), 0.0)
  b1, b2 = jnp.where(use, 1.0 - e, 0.0), e
  yy = jnp.where(use, y, 0.0)
  a11, a12, a22 = jnp.sum(b1 * b1), jnp.sum(b1 * b2), jnp.sum(b2 * b2)
  r1, r2 = jnp.sum(b1 * yy), jnp.sum(b2 * yy)
  det = a11 * a22 - a12 * a12
  x_ss = (a22 * r1 - a12 * r2) / jnp.where(det > 0, det, 1.0)
  return jnp.where((jnp.sum(use) >= 3) & (det > 0), x_ss, jnp.nan)


def mean_masked(t, y, valid, t_from):
  """`steady_state_mean` over the readings with `valid` and t >= t_from; NaN if none."""
  use = valid & (t >= t_from)
  n = jnp.sum(use)
  return jnp.where(n > 0, jnp.sum(jnp.where(use, y, 0.0)) / jnp.maximum(n, 1), jnp.nan)
