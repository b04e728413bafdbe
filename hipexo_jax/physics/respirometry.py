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

from hipexo_jax.core import first_order
from hipexo_jax.core.first_order import (BREATH_S, TAU_S, TWO_MIN_SD, first_order_fit,  # noqa: F401  (re-exported)
                                         first_order_fit_sd, fit_masked, mean_masked)
from hipexo_jax.core.validation import Range, check_fields, field


@dataclasses.dataclass(frozen=True)
class RespirometryParams:
  """The measurement's parameters, each with its allowed range."""
  tau_s: float = field(TAU_S, Range(1.0, 300.0))  # the first-order lag, s
  breath_s: float = field(BREATH_S, Range(0.5, 20.0))  # the interval between breaths, s (an assumption)
  two_min_sd: float = field(TWO_MIN_SD, Range(0.0, 0.5))  # SD of a 2-min mean at steady state, relative
  window_s: float = field(120.0, Range(10.0, 1800.0))  # `steady_state_mean`'s window, s

  def __post_init__(self):
    check_fields(self)

  @property
  def breath_sd(self) -> float:
    """A breath's relative noise σ_b that gives `two_min_sd` to the mean of 2 min of breaths."""
    return first_order.breath_sd(self.two_min_sd, self.breath_s)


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


# The same measurement online, inside the compiled protocol (`experiment.protocol`): the lag
# advanced once per block of steps on the last complete cycle's metabolic power, one reading per
# breath into a ring of the last `ring_size` breaths, and the two estimators on that ring (masked,
# fixed shapes), so a personalizer can estimate the cost of the timing it walks as a lab does.

RING_S = 420.0  # the breath ring covers the last 7 min: longer than any condition a method may walk


def ring_size(params: RespirometryParams) -> int:
  """Breaths kept in the ring: `RING_S` of breaths at `breath_s`."""
  return int(math.ceil(RING_S / params.breath_s))


def lag_step(y, x, dt_s, tau_s):
  """y after `dt_s` of power x held (the exact first-order step of `response`); y NaN (nothing
  measured yet) starts at x: the subject walked at that rate before the trial began."""
  y = jnp.where(jnp.isnan(y), x, y)
  return x + (y - x) * jnp.exp(-dt_s / tau_s)


