"""Least-squares policy iteration (LSPI) for the timing personalization (paper Sec. II.B).

State x = α(η − η_t) (eq. 3), action u = ΔI = [Δt_peak, Δt_offset] in % of the cycle (eq. 2),
stage cost U(x, u) = x R_x x + uᵀ R_u u (eq. 7). The Q-function is quadratic in z = [x, u₁, u₂]:

    Q(x, u) = zᵀ H z,   φ(z) = [x², x u₁, x u₂, u₁², u₁ u₂, u₂²],   Q = wᵀ φ(z)   (6 weights)

so the greedy policy is linear in x:  u = K x,  K = −H_uu⁻¹ H_ux.

Policy evaluation is LSTD-Q (Lagoudakis & Parr 2003; online form: Buşoniu et al. 2010): for
samples (x, u, c, x′) and the policy K being evaluated, with u′ = K x′,

    A = Σ φ(z) (φ(z) − γ φ(z′))ᵀ + λ I,   b = Σ φ(z) c,   w = A⁻¹ b.

If H_uu of the new weights is not positive definite, the greedy step is undefined (Q not convex
in u): the old policy is kept and the event is counted. All functions are pure and written for
one subject; the buffer has a fixed capacity and a validity mask, so they vmap.
"""

import jax
import jax.numpy as jnp

from hipexo_jax._pytree import pytree


@pytree
class LSPIParams:
  """Traced LSPI parameters (sweepable across a vmapped batch)."""
  gamma: jax.Array  # discount factor, (0, 1]
  r_x: jax.Array  # R_x, scalar > 0
  r_u: jax.Array  # R_u, (2, 2) positive definite, per %²
  ridge: jax.Array  # λ of LSTD-Q
  explore_std_pct: jax.Array  # (2,) std of Gaussian exploration noise on u, %
  init_gain_low: jax.Array  # (2,) initial gain K ~ U(low, high), % per unit of x
  init_gain_high: jax.Array


@pytree
class LearnerState:
  gain: jax.Array  # (2,) K: u = K x
  weights: jax.Array  # (6,) last weights from LSTD-Q
  x: jax.Array  # (cap,) sample buffer: state
  u: jax.Array  # (cap, 2) applied action
  cost: jax.Array  # (cap,) stage cost U(x, u)
  x_next: jax.Array  # (cap,)
  n_samples: jax.Array  # int
  n_policy_updates: jax.Array  # int, accepted
  n_rejected: jax.Array  # int, kept the old policy (H_uu not positive definite)


def features(x, u):
  """φ(z) for z = [x, u₁, u₂]: [x², x u₁, x u₂, u₁², u₁ u₂, u₂²]."""
  return jnp.stack([x * x, x * u[..., 0], x * u[..., 1], u[..., 0] ** 2, u[..., 0] * u[..., 1],
                    u[..., 1] ** 2], -1)


def q_matrix(w):
  """Symmetric H (3×3) with zᵀ H z = wᵀ φ(z)."""
  return jnp.array([[w[0], w[1] / 2, w[2] / 2],
                    [w[1] / 2, w[3], w[4] / 2],
                    [w[2] / 2, w[4] / 2, w[5]]])


def greedy_gain(w):
  """(K, ok): K = −H_uu⁻¹ H_ux, and whether H_uu is positive definite."""
  h = q_matrix(w)
  huu, hux = h[1:, 1:], h[1:, 0]
  det = huu[0, 0] * huu[1, 1] - huu[0, 1] ** 2
  ok = (huu[0, 0] > 0) & (det > 0)
  safe = jnp.where(ok, huu, jnp.eye(2))
  return -jnp.linalg.solve(safe, hux), ok


def stage_cost(params: LSPIParams, x, u):
  """U(x, u) = x R_x x + uᵀ R_u u (eq. 7)."""
  return params.r_x * x * x + jnp.einsum("...i,ij,...j->...", u, params.r_u, u)


def lstdq(x, u, cost, x_next, mask, gain, gamma, ridge):
  """LSTD-Q weights of the policy u = gain · x from the masked samples."""
  phi = features(x, u)
  phi_next = features(x_next, x_next[:, None] * gain[None, :])
  m = mask.astype(phi.dtype)[:, None]
  a = (phi * m).T @ (phi - gamma * phi_next) + ridge * jnp.eye(6)
  b = (phi * m).T @ cost
  return jnp.linalg.solve(a, b)


def init(params: LSPIParams, capacity: int, key) -> LearnerState:
  """Random initial policy K ~ U(low, high) per component; empty buffer."""
  gain = jax.random.uniform(key, (2,), minval=params.init_gain_low, maxval=params.init_gain_high)
  z = jnp.zeros(capacity)
  return LearnerState(gain=gain, weights=jnp.zeros(6), x=z, u=jnp.zeros((capacity, 2)), cost=z,
                      x_next=z, n_samples=jnp.zeros((), jnp.int32),
                      n_policy_updates=jnp.zeros((), jnp.int32), n_rejected=jnp.zeros((), jnp.int32))


def act(params: LSPIParams, state: LearnerState, x, key):
  """Exploratory action u = K x + σ ε, %."""
  return state.gain * x + params.explore_std_pct * jax.random.normal(key, (2,))


def add_sample(params: LSPIParams, state: LearnerState, x, u, x_next, valid=True) -> LearnerState:
  """Appends (x, u, U(x, u), x′) when `valid` (a mask); a full buffer overwrites the oldest."""
  cap = state.x.shape[0]
  i = state.n_samples % cap
  put = lambda buf, v: buf.at[i].set(jnp.where(valid, v, buf[i]))
  return state.replace(
      x=put(state.x, x), u=put(state.u, u), cost=put(state.cost, stage_cost(params, x, u)),
      x_next=put(state.x_next, x_next), n_samples=state.n_samples + jnp.asarray(valid, jnp.int32))


def policy_update(params: LSPIParams, state: LearnerState, latest: int, iterations: int = 1,
                  do=True) -> tuple[LearnerState, jax.Array]:
  """LSTD-Q + greedy improvement, `iterations` times on the same samples, when `do` (a mask).

  `latest` > 0 uses only the latest that many samples; 0 uses every sample so far. Returns
  (state, accepted): accepted is False where H_uu was not positive definite (old policy kept).
  """
  cap = state.x.shape[0]
  age = (state.n_samples - 1 - jnp.arange(cap)) % cap  # 0 = newest
  mask = jnp.arange(cap) < jnp.minimum(state.n_samples, cap)
  if latest:
    mask = mask & (age < latest)
  gain, w, ok_all = state.gain, state.weights, jnp.ones((), bool)
  for _ in range(iterations):
    w_new = lstdq(state.x, state.u, state.cost, state.x_next, mask, gain, params.gamma, params.ridge)
    g_new, ok = greedy_gain(w_new)
    gain = jnp.where(ok, g_new, gain)
    w = w_new
    ok_all = ok_all & ok
  do = jnp.asarray(do, bool)
  return state.replace(
      gain=jnp.where(do, gain, state.gain), weights=jnp.where(do, w, state.weights),
      n_policy_updates=state.n_policy_updates + (do & ok_all).astype(jnp.int32),
      n_rejected=state.n_rejected + (do & ~ok_all).astype(jnp.int32)), do & ok_all
