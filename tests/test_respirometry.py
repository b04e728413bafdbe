"""The lab's metabolic measurement (`physics.respirometry`) against its closed forms and synthetic
signals with known answers."""

import math

import jax
import numpy as np
import pytest

from hipexo_jax.physics import respirometry as resp


def test_the_lag_is_the_closed_form_step_response():
  """A step from 300 W to 500 W at t = 0: y(t) = 500 − 200 e^{−t/42} at every sample (float32),
  63.2 % of the step after one time constant (Selinger & Donelan 2014's first-order model)."""
  dt = 0.1
  y = np.asarray(resp.response(np.full(3000, 500.0), dt, resp.TAU_S, 300.0))
  t = (np.arange(3000) + 1) * dt
  np.testing.assert_allclose(y, 500.0 - 200.0 * np.exp(-t / resp.TAU_S), rtol=2e-6)
  assert (y[419] - 300.0) / 200.0 == pytest.approx(1 - math.exp(-1), abs=1e-4)


def test_a_breath_s_noise_gives_the_cited_two_minute_sd():
  """Independent breaths every 3 s, σ_b = 4.6 % √40: the mean of 2 min of breaths at steady state
  has a relative SD of 4.6 % (Kutulakos & Slade 2024), measured over 2,000 draws within 5 %."""
  p = resp.RespirometryParams()
  assert p.breath_sd == pytest.approx(0.046 * math.sqrt(40))
  keys = jax.random.split(jax.random.key(0), 2000)
  power = np.full(1200, 400.0)  # 2 min at 0.1 s, already at steady state
  t = np.asarray(resp.breaths(keys[0], power, 0.1, p, 400.0)[0])
  ys = np.asarray(jax.vmap(lambda k: resp.breaths(k, power, 0.1, p, 400.0)[1])(keys))
  means = np.array([resp.steady_state_mean(t, y) for y in ys])
  assert np.std(means) / 400.0 == pytest.approx(0.046, rel=0.05)
  assert np.mean(means) == pytest.approx(400.0, rel=0.005)


def test_the_first_order_fit_recovers_the_steady_state_from_a_short_window():
  """A step to 500 W from 300 W, 60 s of breaths (1.4 τ): the fit's x̂ is unbiased and its spread
  over 2,000 draws is its stated error (`first_order_fit_sd`) within 10 %; the 60-s mean of the same
  breaths is biased by ~ a third of the step (it has not settled)."""
  p = resp.RespirometryParams()
  power = np.full(600, 500.0)
  keys = jax.random.split(jax.random.key(1), 2000)
  t = np.asarray(resp.breaths(keys[0], power, 0.1, p, 300.0)[0])
  ys = np.asarray(jax.vmap(lambda k: resp.breaths(k, power, 0.1, p, 300.0)[1])(keys))
  fits = [resp.first_order_fit(t, y)[0] for y in ys]
  means = [float(np.mean(y)) for y in ys]
  stated = resp.first_order_fit_sd(np.asarray(t), resp.TAU_S, p.breath_sd, 500.0, 300.0)
  assert np.mean(fits) == pytest.approx(500.0, abs=3 * stated / math.sqrt(len(fits)) + 0.5)
  assert np.std(fits) == pytest.approx(stated, rel=0.1)
  assert 500.0 - np.mean(means) > 50.0  # the plain mean of an unsettled window is far off


def test_without_noise_the_fit_is_exact():
  t = np.arange(1, 21) * 3.0
  y = 450.0 + (250.0 - 450.0) * np.exp(-t / 42.0)
  x, y0 = resp.first_order_fit(t, y, 42.0)
  assert x == pytest.approx(450.0, rel=1e-10) and y0 == pytest.approx(250.0, rel=1e-10)


@pytest.mark.parametrize("field,value", [("tau_s", 0.0), ("breath_s", 30.0), ("two_min_sd", -0.1), ("window_s", 5.0)])
def test_bad_values_are_one_line_naming_the_field(field, value):
  with pytest.raises(ValueError, match=f"^{field}="):
    resp.RespirometryParams(**{field: value})


@pytest.mark.parametrize("tau", [1.0, resp.TAU_S, 300.0])  # the accepted range's ends and the cited value
def test_the_lag_and_the_fit_hold_over_the_accepted_time_constants(tau):
  """At τ = 1 s, 42 s and 300 s: the update is the closed-form step response at every sample, and
  the noise-free fit over 60 s of 3-s breaths returns the step's ends (for τ = 300 s the window is
  a fifth of τ: the fit extrapolates, exactly, since the model is the data's)."""
  dt = 0.5
  y = np.asarray(resp.response(np.full(400, 120.0), dt, tau, 80.0))
  t = (np.arange(400) + 1) * dt
  # float32 recursion: the rounding of each step's e^{-Δt/τ} and update adds up over 400 steps
  # (≤ 400 × 2⁻²⁴ ≈ 2.4e-5 of the level at worst)
  np.testing.assert_allclose(y, 120.0 - 40.0 * np.exp(-t / tau), rtol=2.4e-5)
  tb = np.arange(1, 21) * 3.0
  x, y0 = resp.first_order_fit(tb, 120.0 - 40.0 * np.exp(-tb / tau), tau)
  assert x == pytest.approx(120.0, rel=1e-8) and y0 == pytest.approx(80.0, rel=1e-8)
