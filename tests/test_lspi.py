"""LSPI against closed forms: the discounted LQR gain (DARE) and the exact Q of a linear policy."""

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from hipexo_jax import lspi

A = 1.0  # x' = A x + B u: an integrator, like timing changes moving eta
B = np.array([0.5, -0.3])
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
      init_gain_low=jnp.array([-0.5, 0.2], jnp.float32), init_gain_high=jnp.array([-0.5, 0.2], jnp.float32))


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
