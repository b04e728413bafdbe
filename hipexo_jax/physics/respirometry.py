"""Indirect calorimetry as a lab gets it: the metabolic power a stride costs, seen through the
breath-by-breath gas exchange's first-order lag and its breath noise, and the two estimators
human-in-the-loop optimization (HILO) uses on it.

- **The lag.** The measured rate follows the body's metabolic power as a first-order system with
  a time constant of ~42 s (Selinger & Donelan 2014, J Appl Physiol 117:1406, their eq. 1 and the
  42 s they fit across subjects): y' = (x − y) / τ. For a power held over each sample interval the
  exact update is y_{k+1} = x_k + (y_k − x_k) e^{−Δt/τ} (`response`).
- **The noise.** Each breath reads y at its time times (1 + ε), ε ~ N(0, σ_b²) independent. σ_b is
  set so that the mean of a 2-min steady state has the standard deviation Kutulakos & Slade (2024)
  report for a 2-min estimate, ≈ 4.6 %: σ_b = 0.046 √(120 s / breath interval). The breath interval,
  3 s (20 breaths/min), is our assumption, not a cited figure; with independent breaths only the
  2-min figure matters for the 2-min mean, but the first-order fit on a shorter window sees fewer
  breaths. Real breath noise is correlated over breaths and has its own drifts; that is left out.
- **The estimators.** `steady_state_mean`: the mean of the breaths in the last `window_s` (2 min)
  of a condition, which presumes the lag has settled (after 2 min of a 3-min condition, e^{−60/42}
  ≈ 24 % of the step is still unsettled at the window's start: the estimate is biased toward the
  previous condition). `first_order_fit` (Selinger & Donelan 2014): least squares of the breaths
  since the condition began on y(t) = x̂ + (y₀ − x̂) e^{−(t − t₀)/τ}, linear in (x̂, y₀), so x̂ comes
  from a window shorter than the lag's settling.

What the measurement sees: only the modelled muscles' metabolic power (`physics.metabolics`, the
hip's muscles of both legs); the rest of the body's cost (basal rate, the other joints' muscles,
the trunk and arms) is a constant offset in a real measurement, which a change of timing does not
move in this model, so it adds only to the denominator of a percent change. All times in s, powers
in W (or W/kg: the model is linear).
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from hipexo_jax.core.validation import Range, check_fields, field

TAU_S = 42.0  # Selinger & Donelan 2014: the fitted time constant of the measured rate's response
TWO_MIN_SD = 0.046  # Kutulakos & Slade 2024: the SD of a 2-min steady-state estimate, relative


@dataclasses.dataclass(frozen=True)
class RespirometryParams:
  """The measurement's parameters, each with its allowed range."""
  tau_s: float = field(TAU_S, Range(1.0, 300.0))  # the first-order lag, s
  breath_s: float = field(3.0, Range(0.5, 20.0))  # the interval between breaths, s (an assumption)
  two_min_sd: float = field(TWO_MIN_SD, Range(0.0, 0.5))  # SD of a 2-min mean at steady state, relative
  window_s: float = field(120.0, Range(10.0, 1800.0))  # `steady_state_mean`'s window, s

  def __post_init__(self):
    check_fields(self)

  @property
  def breath_sd(self) -> float:
    """A breath's relative noise σ_b that gives `two_min_sd` to the mean of 2 min of breaths."""
    return self.two_min_sd * math.sqrt(120.0 / self.breath_s)


def response(power, dt_s: float, tau_s: float, y0):
  """The measured rate (no noise) after each of the `power` samples (held over `dt_s` each),
  from `y0`: y_{k+1} = x_k + (y_k − x_k) e^{−Δt/τ}, the exact first-order step (Selinger &
  Donelan 2014, eq. 1). Returns an array like `power`."""
  a = math.exp(-dt_s / tau_s)

  def step(y, x):
    y = x + (y - x) * a
    return y, y
  _, ys = jax.lax.scan(step, jnp.asarray(y0, jnp.float32), jnp.asarray(power, jnp.float32))
  return ys


def breaths(key, power, dt_s: float, params: RespirometryParams, y0):
  """(times, readings): one reading per breath of the lagged rate, each with relative noise σ_b.
  `power`: the metabolic power at each sample of `dt_s`; breaths at every `breath_s` from the
  first breath interval on."""
  y = response(power, dt_s, params.tau_s, y0)
  n = int(len(power) * dt_s // params.breath_s)
  t = (jnp.arange(n) + 1) * params.breath_s
  idx = jnp.clip(jnp.round(t / dt_s).astype(jnp.int32) - 1, 0, len(power) - 1)
  eps = params.breath_sd * jax.random.normal(key, (n,))
  return t, y[idx] * (1.0 + eps)


def steady_state_mean(t, y, window_s: float = 120.0) -> float:
  """The mean of the readings in the last `window_s` of the condition (t: s from its start)."""
  t, y = np.asarray(t, float), np.asarray(y, float)
  keep = t > t[-1] - window_s
  return float(np.mean(y[keep]))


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
