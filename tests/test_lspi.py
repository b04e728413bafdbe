"""LSPI against closed forms: the discounted LQR gain (DARE) and the exact Q of a linear policy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from hipexo_jax.personalize import lspi
from hipexo_jax.experiment import protocol
from hipexo_jax.personalize.base import apply_action
from hipexo_jax.experiment.protocol import ProtocolConfig

A = 1.0  # x' = A x + B u: an integrator, like timing changes moving eta
B = np.array([0.5, -0.3])

pytestmark = pytest.mark.usefixtures("strict_dtypes")
R_X = 1.0
R_U = np.diag([0.2, 0.1])
GAMMA = 0.95
GAIN_TOL_EXACT = 1e-3  # float32 policy iteration on noise-free samples
GAIN_TOL_NOISY = 0.03  # relative; 0.01 state noise biases the constant-free quadratic basis slightly
WEIGHT_TOL = 1e-3


def params():
  return lspi.LSPIParams(
      gamma=jnp.float32(GAMMA), r_x=jnp.float32(R_X), r_u=jnp.asarray(R_U, jnp.float32),
      ridge=jnp.float32(1e-6), explore_std_pct=jnp.full(2, 0.5, jnp.float32),
      init_gain_low=jnp.array([-0.5, 0.2], jnp.float32), init_gain_high=jnp.array([-0.5, 0.2], jnp.float32),
      check_stability=jnp.asarray(True), fallback_after=jnp.asarray(2, jnp.int32),
      update_period=jnp.asarray(15, jnp.int32), window_samples=jnp.asarray(False), clip=jnp.asarray(False),
      explore_floor=jnp.float32(1.0), explore_x_ref=jnp.float32(0.14), forget=jnp.float32(1.0),
      init_timing=jnp.full(2, jnp.nan, jnp.float32))


def dare_gain():
  # Discounted LQR = undiscounted on (sqrt(γ) A, sqrt(γ) B).
  a, b = np.sqrt(GAMMA) * np.array([[A]]), np.sqrt(GAMMA) * B[None, :]
  p = scipy.linalg.solve_discrete_are(a, b, np.array([[R_X]]), R_U)
  return -np.linalg.solve(R_U + b.T @ p @ b, b.T @ p @ a).ravel()


def policy_iteration(key, noise, iterations=10, batch=60, window=False):
  p = params()
  state = lspi.init(p, key=key)

  @jax.jit
  def one_round(state, key):
    kx, ku, kn = jax.random.split(key, 3)
    x = jax.random.uniform(kx, (batch,), minval=-1.0, maxval=1.0)
    u = jax.vmap(lambda xi, k: lspi.act(p, state, xi, k))(x, jax.random.split(ku, batch))
    x_next = A * x + u @ jnp.asarray(B, jnp.float32) + noise * jax.random.normal(kn, (batch,))
    def add(s, smp):
      return lspi.add_sample(p, s, *smp), None
    state, _ = jax.lax.scan(add, state, (x, u, x_next))
    return lspi.policy_update(p, state, window=window)

  for k in jax.random.split(key, iterations):
    state, ok = one_round(state, k)
    assert bool(ok)
  return np.asarray(state.gain)


def test_converges_to_dare_gain_noise_free(getkey):
  np.testing.assert_allclose(policy_iteration(getkey(), 0.0, window=True), dare_gain(), atol=GAIN_TOL_EXACT)


def test_converges_to_dare_gain_noisy(getkey):
  k = dare_gain()
  np.testing.assert_allclose(policy_iteration(getkey(), 0.01, iterations=12), k, rtol=GAIN_TOL_NOISY)


def test_lstdq_recovers_exact_quadratic_q(getkey):
  # Q^K(x, u) = U(x, u) + γ P (A x + B u)², with P = (R_x + Kᵀ R_u K) / (1 − γ (A + B K)²).
  gain = np.array([-0.6, 0.4])
  closed = A + B @ gain
  p_val = (R_X + gain @ R_U @ gain) / (1 - GAMMA * closed ** 2)
  h = np.zeros((3, 3))
  h[0, 0] = R_X
  h[1:, 1:] = R_U
  ab = np.concatenate([[A], B])
  h += GAMMA * p_val * np.outer(ab, ab)
  w_true = np.array([h[0, 0], 2 * h[0, 1], 2 * h[0, 2], h[1, 1], 2 * h[1, 2], h[2, 2]])
  x = np.asarray(jax.random.uniform(getkey(), (30,), minval=-1, maxval=1))
  u = np.asarray(jax.random.normal(getkey(), (30, 2)))
  x_next = A * x + u @ B
  cost = R_X * x ** 2 + np.einsum("ni,ij,nj->n", u, R_U, u)
  w = lspi.lstdq(jnp.asarray(x), jnp.asarray(u), jnp.asarray(cost), jnp.asarray(x_next),
                 jnp.ones(30, bool), jnp.asarray(gain, jnp.float32), GAMMA, 0.0)
  np.testing.assert_allclose(np.asarray(w), w_true, rtol=WEIGHT_TOL, atol=WEIGHT_TOL)
  k, ok = lspi.greedy_gain(jnp.asarray(w_true, jnp.float32))
  assert bool(ok)
  # The learner's running sums give the same weights as the array form.
  st = lspi.empty_stats()
  for i in range(30):
    st = lspi.accumulate(st, jnp.float32(x[i]), jnp.asarray(u[i], jnp.float32), jnp.float32(cost[i]),
                         jnp.float32(x_next[i]))
  w_sums = lspi.solve(st, jnp.asarray(gain, jnp.float32), GAMMA, 0.0)
  np.testing.assert_allclose(np.asarray(w_sums), w_true, rtol=WEIGHT_TOL, atol=WEIGHT_TOL)


def test_greedy_gain_closed_form():
  w = jnp.array([1.0, 0.4, -0.2, 2.0, 0.6, 1.5])
  h = np.asarray(lspi.q_matrix(w))
  k, ok = lspi.greedy_gain(w)
  np.testing.assert_allclose(np.asarray(k), -np.linalg.solve(h[1:, 1:], h[1:, 0]), rtol=1e-6)


def test_indefinite_huu_keeps_old_policy():
  p = params()
  s = lspi.init(p, jax.random.key(0))
  # Negative costs make the fitted H_uu negative definite.
  for i in range(4):
    s = lspi.add_sample(p.replace(r_u=-jnp.eye(2), r_x=jnp.float32(-1.0)), s, jnp.float32(0.1 * i + 0.1),
                        jnp.array([1.0, -0.5]) * (i + 1), jnp.float32(0.0))
  s2, ok = lspi.policy_update(p, s)
  assert not bool(ok)
  np.testing.assert_array_equal(np.asarray(s2.gain), np.asarray(s.gain))
  assert int(s2.n_rejected) == 1 and int(s2.n_policy_updates) == 0


# A system on which the naive learner freezes, built like the protocol: timings I inside the
# paper's bounds (an out-of-bound proposal keeps the old timing and records u = 0,
# `personalizer.apply_action`), η linear in I with the calibrated landscape's slopes (≈ −0.002 per %
# of t_peak, −0.003 per % of t_offset), x = α(η − η_t) plus the window noise measured in MJX
# (σ_η = 0.0025), the protocol's LSPI settings, and a learner that starts from a destabilizing
# gain K0 (closed loop 1 + α gᵀK0 = 3.1). The naive learner keeps rejecting (H_uu indefinite)
# and stays on K0; the guarded one falls back to K = 0 and learns a stabilizing gain.
SLOPE = np.array([-0.002, -0.003])
K_BAD = np.array([-60.0, -60.0])
FREEZE_SEEDS = 8


def freeze_params(guarded: bool):
  return lspi.LSPIConfig(stability_check=guarded, fallback_after=2 if guarded else 0).traced()


@jax.jit
def freeze_run(p, key):
  """10 windows of 15 samples, a policy update after each; returns the final state, whether
  each update was accepted and the true closed-loop factor 1 + α gᵀK after it."""
  cfg = ProtocolConfig()
  pp = cfg.traced()
  k0, k1 = jax.random.split(key)
  s = lspi.init(p, k0).replace(gain=jnp.asarray(K_BAD, jnp.float32))
  g, alpha = jnp.asarray(SLOPE, jnp.float32), cfg.alpha
  x_of = lambda t: alpha * g @ (t - jnp.array([25.0, 40.0]))  # η_t at (25, 40) %
  def window(c, k):
    def sample(c, kk):
      s, t, x = c
      ka, kn = jax.random.split(kk)
      t_new, u = apply_action(protocol.problem(pp), t, lspi.act(p, s, x, ka), False)
      x_new = x_of(t_new) + alpha * 0.0025 * jax.random.normal(kn)
      return (lspi.add_sample(p, s, x, u, x_new), t_new, x_new), None
    (s, t, x), _ = jax.lax.scan(sample, c, jax.random.split(k, 15))
    s, ok = lspi.policy_update(p, s)
    return (s, t, x), (ok, 1.0 + alpha * g @ s.gain)
  t0 = jnp.array([35.0, 50.0])
  (s, _, _), (ok, loop) = jax.lax.scan(window, (s, t0, x_of(t0)), jax.random.split(k1, 10))
  return s, ok, loop


@pytest.mark.slow  # 7 s; the guards' own tests (indefinite H_uu, unstable gain) stay in the default run
def test_naive_learner_freezes_and_guarded_one_recovers():
  keys = jax.random.split(jax.random.key(7), FREEZE_SEEDS)
  run = jax.vmap(freeze_run, in_axes=(None, 0))
  naive, ok_n, loop_n = run(freeze_params(False), keys)
  # The naive learner, every seed: never accepts an update, keeps the destabilizing gain.
  assert not np.asarray(ok_n).any()
  np.testing.assert_allclose(np.asarray(loop_n), 1.0 + 7.0 * SLOPE @ K_BAD, rtol=1e-5)
  assert np.all(np.asarray(naive.n_rejected) == 10) and not np.asarray(naive.n_fallbacks).any()
  guarded, ok_g, loop_g = run(freeze_params(True), keys)
  ok_g, loop_g = np.asarray(ok_g), np.asarray(loop_g)
  # The guarded one, every seed: falls back (counted), then accepts updates to the end with a
  # stabilizing gain for the true system.
  assert np.all(np.asarray(guarded.n_fallbacks) >= 1)
  assert ok_g[:, -5:].all() and np.all(np.abs(loop_g[:, -5:]) < 1.0)
  # Every accepted gain is stabilizing, and every update is counted once.
  assert np.all(np.abs(loop_g[ok_g]) < 1.0)
  counted = guarded.n_policy_updates + guarded.n_rejected + guarded.n_unstable
  assert np.all(np.asarray(counted) == 10)


def test_closed_loop_fit_and_unstable_gain_rejected(getkey):
  """x′ = a x + bᵀu: the fitted closed loop matches a + bᵀK; a gain whose greedy successor is
  destabilizing is rejected and counted (`n_unstable`) by the guarded update only."""
  a, b = 1.0, np.array([0.5, -0.3])
  x = np.asarray(jax.random.uniform(getkey(), (40,), minval=-1, maxval=1))
  u = np.asarray(jax.random.normal(getkey(), (40, 2)))
  x_next = a * x + u @ b + 0.01 * np.asarray(jax.random.normal(getkey(), (40,)))
  p = params()
  s = lspi.init(p, getkey())
  for xi, ui, xn in zip(x, u, x_next):
    s = lspi.add_sample(p, s, jnp.float32(xi), jnp.asarray(ui, jnp.float32), jnp.float32(xn))
  for gain in ([0.0, 0.0], [-0.6, 0.4], [3.0, -3.0]):
    est = float(lspi.closed_loop(s.all, jnp.asarray(gain, jnp.float32), p.ridge))
    np.testing.assert_allclose(est, a + b @ np.array(gain), atol=0.02)
  # Make the closed-loop test fail on purpose: pretend the samples came from x′ = 3x + bᵀu.
  fake = s.all.replace(zx=s.all.zx + 2.0 * s.all.zz[:, 0])
  bad = s.replace(all=fake)
  for guarded in (False, True):
    pg = p.replace(check_stability=jnp.asarray(guarded))
    s2, ok = lspi.policy_update(pg, bad)
    k = np.asarray(lspi.greedy_gain(lspi.solve(fake, bad.gain, p.gamma, p.ridge))[0])
    assert abs(float(lspi.closed_loop(fake, jnp.asarray(k), p.ridge))) >= 1.0
    assert bool(ok) == (not guarded) and int(s2.n_unstable) == int(guarded)


# --- Variants (issue 17): forgetting and shrinking exploration.

def test_forgetting_weights_the_sums_exponentially(getkey):
  """Running sums with λ against the explicit Σ λ^(n−1−k) φ_k φ_kᵀ (NumPy, float64), an invalid
  sample leaving them untouched; λ = 1 gives the unweighted sums."""
  lam, n = 0.9, 30
  rng = np.random.default_rng(1)
  x, u, c, xn = rng.normal(size=n), rng.normal(size=(n, 2)), rng.uniform(size=n), rng.normal(size=n)
  st = lspi.empty_stats()
  for k in range(n):
    st = lspi.accumulate(st, jnp.float32(x[k]), jnp.asarray(u[k], jnp.float32), jnp.float32(c[k]),
                         jnp.float32(xn[k]), True, jnp.float32(lam))
  skipped = lspi.accumulate(st, jnp.float32(5.0), jnp.ones(2), jnp.float32(1.0), jnp.float32(1.0), False,
                            jnp.float32(lam))
  w = lam ** np.arange(n - 1, -1, -1)
  phi = np.stack([x * x, x * u[:, 0], x * u[:, 1], u[:, 0] ** 2, u[:, 0] * u[:, 1], u[:, 1] ** 2], 1)
  z = np.concatenate([x[:, None], u], 1)
  np.testing.assert_allclose(st.phiphi, (phi * w[:, None]).T @ phi, rtol=2e-5, atol=1e-5)
  np.testing.assert_allclose(st.phix2, (phi * w[:, None]).T @ xn ** 2, rtol=2e-5, atol=1e-5)
  np.testing.assert_allclose(st.phic, (phi * w[:, None]).T @ c, rtol=2e-5, atol=1e-5)
  np.testing.assert_allclose(st.zz, (z * w[:, None]).T @ z, rtol=2e-5, atol=1e-5)
  np.testing.assert_allclose(st.zx, (z * w[:, None]).T @ xn, rtol=2e-5, atol=1e-5)
  for a, b in zip(jax.tree.leaves(skipped), jax.tree.leaves(st)):
    np.testing.assert_array_equal(a, b)


def test_forgetting_follows_a_changed_plant():
  """60 noise-free samples of x′ = 0.8 x + bᵀu, then 60 of x′ = 0.2 x + bᵀu (the human changed):
  the one-step model fitted with λ = 0.8 has forgotten the first plant (a within 1e-3 of 0.2:
  0.8⁶⁰ ≈ 1.5e-6 of weight left), the unweighted one sits in between."""
  rng = np.random.default_rng(2)
  b = np.array([-0.01, -0.005])
  def fit(lam):
    st = lspi.empty_stats()
    for a in (0.8, 0.2):
      for _ in range(60):
        x, u = rng.normal(), rng.normal(size=2) * 5
        st = lspi.accumulate(st, jnp.float32(x), jnp.asarray(u, jnp.float32), jnp.float32(0.0),
                             jnp.float32(a * x + b @ u), True, jnp.float32(lam))
    return float(lspi.closed_loop(st, jnp.zeros(2), 1e-6))
  assert abs(fit(0.8) - 0.2) < 1e-3
  assert 0.3 < fit(1.0) < 0.7


def test_exploration_shrinks_near_the_target(getkey):
  """The exploration's factor is the floor at x = 0, 1 from |x| = x_ref on, linear between; the
  paper's floor of 1 gives exactly 1; the sampled std of u at x = 0 with K = 0 is floor·σ (4000
  draws: the std's standard error is ~1.1 %, tolerance 5 %)."""
  p = params().replace(explore_floor=jnp.float32(0.25), explore_x_ref=jnp.float32(0.2))
  xs = jnp.array([0.0, 0.05, -0.1, 0.2, -0.5])
  np.testing.assert_allclose(jax.vmap(lambda x: lspi.explore_scale(p, x))(xs),
                             [0.25, 0.25 + 0.75 * 0.25, 0.25 + 0.75 * 0.5, 1.0, 1.0], rtol=1e-6)
  assert np.all(np.asarray(jax.vmap(lambda x: lspi.explore_scale(params(), x))(xs)) == 1.0)
  s = lspi.init(p, getkey()).replace(gain=jnp.zeros(2))
  u = jax.vmap(lambda k: lspi.act(p, s, jnp.float32(0.0), k))(jax.random.split(getkey(), 4000))
  np.testing.assert_allclose(np.std(np.asarray(u), 0), 0.25 * np.asarray(p.explore_std_pct), rtol=0.05)
