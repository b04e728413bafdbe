"""Least-squares policy iteration (LSPI) for the timing personalization (paper Sec. II.B).

State x = α(η − η_t) (eq. 3), action u = ΔI = [Δt_peak, Δt_offset] in % of the cycle (eq. 2),
stage cost U(x, u) = x R_x x + uᵀ R_u u (eq. 7). The Q-function is quadratic in z = [x, u₁, u₂]:

    Q(x, u) = zᵀ H z,   φ(z) = [x², x u₁, x u₂, u₁², u₁ u₂, u₂²],   Q = wᵀ φ(z)   (6 weights)

so the greedy policy is linear in x:  u = K x,  K = −H_uu⁻¹ H_ux.

Policy evaluation is LSTD-Q (Lagoudakis & Parr 2003; online form: Buşoniu et al. 2010): for
samples (x, u, c, x′) and the policy K being evaluated, with u′ = K x′,

    A = Σ φ(z) (φ(z) − γ φ(z′))ᵀ + λ I,   b = Σ φ(z) c,   w = A⁻¹ b.

With u′ = K x′ the next features factor as φ(z′) = x′² ψ(K), ψ(K) = [1, K₁, K₂, K₁², K₁K₂, K₂²],
so A = Σ φφᵀ − γ (Σ φ x′²) ψ(K)ᵀ + λI. The learner therefore keeps three policy-independent
running sums (Σ φφᵀ, Σ φ x′², Σ φ c), updated elementwise as each sample arrives (recursive
LSTD-Q). That needs no sample buffer, costs O(1) per sample, and, unlike a batched reduction over
a buffer, gives bit-identical results whatever the batch size.

If H_uu of the new weights is not positive definite, the greedy step is undefined (Q not convex
in u): the old policy is kept and the event is counted.

Guarding against a destabilizing gain (our addition; the paper does not discuss it). A greedy
gain can be accepted that makes the closed loop unstable; the samples of that policy then give
an indefinite H_uu from then on (its discounted cost-to-go is unbounded once γ (a + bᵀK)² ≥ 1),
every later update is rejected, and the learner freezes on the bad gain. Two rules prevent it:

- the same samples fit a one-step model x′ ≈ a x + bᵀu (least squares, running sums Σ z zᵀ and
  Σ z x′ over z = [x, u₁, u₂], ridge λ), and a greedy gain whose estimated closed loop
  |a + bᵀK| is >= 1 is rejected (`check_stability`; counted in `n_unstable`);
- after `fallback_after` policy updates rejected in a row (for either reason), the learner falls
  back to the exploring policy K = 0 (u = exploration noise only), whose Q-function is bounded
  whenever γ a² < 1, so the next LSTD-Q pass can produce a usable gain (counted in `n_fallbacks`;
  0 disables the fallback).

All functions are pure and written for one subject.
"""

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from hipexo_jax.core.pytrees import pytree
from hipexo_jax.personalize import prior as prior_lib
from hipexo_jax.personalize.base import MethodConfig, Personalizer, Problem, Window, apply_action, start_timing
from hipexo_jax.core.validation import Flag, Integer, Numbers, OneOf, Range, SPDMatrix, check_fields, field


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
  check_stability: jax.Array  # bool: reject greedy gains whose estimated closed loop is unstable
  fallback_after: jax.Array  # int: rejections in a row before falling back to K = 0 (0: never)
  update_period: jax.Array  # int: samples (windows) per policy update
  window_samples: jax.Array  # bool: LSTD-Q on the samples since the last update (else all)
  clip: jax.Array  # bool: an out-of-bounds proposal is clipped into the box (else the timing is kept)
  explore_floor: jax.Array  # exploration std × (floor + (1 − floor) min(1, |x| / explore_x_ref))
  explore_x_ref: jax.Array  # |x| at and above which the exploration is full
  forget: jax.Array  # λ: the running sums are multiplied by λ before each new sample (1: no forgetting)
  init_timing: jax.Array  # (2,) the subject's initial timing, % (a prior's; NaN: the shared random one)


@pytree
class Stats:
  """Running LSTD-Q sums over a set of samples."""
  phiphi: jax.Array  # (6, 6) Σ φ(z) φ(z)ᵀ
  phix2: jax.Array  # (6,) Σ φ(z) x′²
  phic: jax.Array  # (6,) Σ φ(z) c
  zz: jax.Array  # (3, 3) Σ z zᵀ, z = [x, u₁, u₂] (one-step model fit)
  zx: jax.Array  # (3,) Σ z x′


@pytree
class LearnerState:
  gain: jax.Array  # (2,) K: u = K x
  weights: jax.Array  # (6,) last weights from LSTD-Q
  all: Stats  # every sample so far
  window: Stats  # samples since the last policy update
  n_samples: jax.Array  # int
  n_policy_updates: jax.Array  # int, accepted
  n_rejected: jax.Array  # int, kept the old policy (H_uu not positive definite)
  n_unstable: jax.Array  # int, kept the old policy (greedy gain destabilizes the fitted loop)
  n_fallbacks: jax.Array  # int, fell back to the exploring policy K = 0
  rejected_in_row: jax.Array  # int, policy updates rejected since the last accepted one


def features(x, u):
  """φ(z) for z = [x, u₁, u₂]: [x², x u₁, x u₂, u₁², u₁ u₂, u₂²]."""
  return jnp.stack([x * x, x * u[..., 0], x * u[..., 1], u[..., 0] ** 2, u[..., 0] * u[..., 1],
                    u[..., 1] ** 2], -1)


def psi(gain):
  """ψ(K) with φ(x′, K x′) = x′² ψ(K)."""
  return jnp.stack([jnp.ones_like(gain[0]), gain[0], gain[1], gain[0] ** 2, gain[0] * gain[1],
                    gain[1] ** 2])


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
  # Closed-form 2×2 solve.
  k = -jnp.stack([huu[1, 1] * hux[0] - huu[0, 1] * hux[1],
                  huu[0, 0] * hux[1] - huu[0, 1] * hux[0]]) / jnp.where(ok, det, 1.0)
  return k, ok


def stage_cost(params: LSPIParams, x, u):
  """U(x, u) = x R_x x + uᵀ R_u u (eq. 7)."""
  return params.r_x * x * x + jnp.einsum("...i,ij,...j->...", u, params.r_u, u)


def empty_stats() -> Stats:
  return Stats(jnp.zeros((6, 6)), jnp.zeros(6), jnp.zeros(6), jnp.zeros((3, 3)), jnp.zeros(3))


def accumulate(st: Stats, x, u, cost, x_next, valid=True, forget=1.0) -> Stats:
  """Adds one sample (x, u, c, x′) to the sums, when `valid`, after weighting the sums so far by
  `forget` (λ ∈ (0, 1]: exponentially weighted LSTD-Q, a sample k updates old carrying weight
  λᵏ, an effective memory of 1 / (1 − λ) samples; λ = 1 leaves the sums exactly as without it)."""
  v = jnp.asarray(valid, jnp.float32)
  # Weighted only where λ < 1 (a select, not a multiply by 1, which XLA may fuse with the add
  # into one differently rounded operation).
  weigh = jnp.asarray(valid, bool) & (forget < 1.0)
  st = jax.tree.map(lambda a: jnp.where(weigh, forget * a, a), st)
  phi = features(x, u) * v
  z = jnp.concatenate([jnp.reshape(x, (1,)), u]) * v
  return Stats(st.phiphi + phi[:, None] * phi[None, :], st.phix2 + phi * x_next ** 2,
               st.phic + phi * cost, st.zz + z[:, None] * z[None, :], st.zx + z * x_next)


def closed_loop(st: Stats, gain, ridge):
  """a + bᵀK of the one-step model x′ ≈ a x + bᵀu fitted to the samples (ridge λ): the
  estimated closed-loop factor of the policy u = K x (stable when its magnitude is < 1)."""
  theta = jnp.linalg.solve(st.zz + ridge * jnp.eye(3), st.zx)
  return theta[0] + theta[1:] @ gain


def solve(st: Stats, gain, gamma, ridge):
  """LSTD-Q weights of the policy u = gain · x from the sums."""
  a = st.phiphi - gamma * st.phix2[:, None] * psi(gain)[None, :] + ridge * jnp.eye(6)
  return jnp.linalg.solve(a, st.phic)


def lstdq(x, u, cost, x_next, mask, gain, gamma, ridge):
  """LSTD-Q weights from arrays of samples (reference form; the learner uses running sums)."""
  phi = features(x, u) * mask.astype(jnp.float32)[:, None]
  phi_next = features(x_next, x_next[:, None] * gain[None, :])
  a = phi.T @ (phi - gamma * phi_next) + ridge * jnp.eye(6)
  return jnp.linalg.solve(a, phi.T @ cost)


def init(params: LSPIParams, key) -> LearnerState:
  """Random initial policy K ~ U(low, high) per component; no samples."""
  gain = jax.random.uniform(key, (2,), minval=params.init_gain_low, maxval=params.init_gain_high)
  zi = jnp.zeros((), jnp.int32)
  return LearnerState(gain=gain, weights=jnp.zeros(6), all=empty_stats(), window=empty_stats(),
                      n_samples=zi, n_policy_updates=zi, n_rejected=zi, n_unstable=zi,
                      n_fallbacks=zi, rejected_in_row=zi)


def explore_scale(params: LSPIParams, x):
  """The exploration's factor at state x: floor + (1 − floor) min(1, |x| / x_ref). With a floor
  below 1 the exploration shrinks as η̄ nears η_t (so it no longer pushes in-tolerance windows out
  of the stopping rule's run) and grows back as it leaves; floor 1 (the paper) is exactly 1."""
  f = params.explore_floor
  return f + (1.0 - f) * jnp.minimum(1.0, jnp.abs(x) / params.explore_x_ref)


def act(params: LSPIParams, state: LearnerState, x, key):
  """Exploratory action u = K x + s(x) σ ε, % (s: `explore_scale`)."""
  return state.gain * x + explore_scale(params, x) * params.explore_std_pct * jax.random.normal(key, (2,))


def add_sample(params: LSPIParams, state: LearnerState, x, u, x_next, valid=True) -> LearnerState:
  """Adds the sample (x, u, U(x, u), x′) when `valid` (a mask)."""
  c = stage_cost(params, x, u)
  return state.replace(all=accumulate(state.all, x, u, c, x_next, valid, params.forget),
                       window=accumulate(state.window, x, u, c, x_next, valid, params.forget),
                       n_samples=state.n_samples + jnp.asarray(valid, jnp.int32))


def policy_update(params: LSPIParams, state: LearnerState, window=False,
                  iterations: int = 1, do=True) -> tuple[LearnerState, jax.Array]:
  """LSTD-Q + greedy improvement, `iterations` times on the same samples, when `do` (a mask).

  `window` (a bool, traced or not) uses only the samples since the last policy update, else every
  sample so far. The
  window sums restart after an update. A greedy gain is rejected (old policy kept) where H_uu
  is not positive definite, or, with `check_stability`, where the fitted closed loop is unstable
  (module docstring); after `fallback_after` rejections in a row the gain falls back to 0.
  Returns (state, accepted).
  """
  st = jax.tree.map(lambda a, b: jnp.where(window, a, b), state.window, state.all)
  gain, w = state.gain, state.weights
  pd_all, stable_all = jnp.ones((), bool), jnp.ones((), bool)
  for _ in range(iterations):
    w = solve(st, gain, params.gamma, params.ridge)
    g_new, pd = greedy_gain(w)
    stable = ~params.check_stability | (jnp.abs(closed_loop(st, g_new, params.ridge)) < 1.0)
    ok = pd & stable
    gain = jnp.where(ok, g_new, gain)
    pd_all, stable_all = pd_all & pd, stable_all & (stable | ~pd)
  accepted = pd_all & stable_all
  in_row = jnp.where(accepted, 0, state.rejected_in_row + 1)
  fallback = ~accepted & (params.fallback_after > 0) & (in_row >= params.fallback_after)
  gain = jnp.where(fallback, 0.0, gain)
  in_row = jnp.where(fallback, 0, in_row)
  do = jnp.asarray(do, bool)
  keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(do, a, b), new, old)
  count = lambda flag: (do & flag).astype(jnp.int32)
  return state.replace(
      gain=keep(gain, state.gain), weights=keep(w, state.weights),
      window=keep(empty_stats(), state.window),
      n_policy_updates=state.n_policy_updates + count(accepted),
      n_rejected=state.n_rejected + count(~pd_all),
      n_unstable=state.n_unstable + count(pd_all & ~stable_all),
      n_fallbacks=state.n_fallbacks + count(fallback),
      rejected_in_row=keep(in_row, state.rejected_in_row)), do & accepted


# --- LSPI as a personalizer (`personalize/base.py`): the paper's learner on the protocol's windows.

@pytree
class PersonalizerState:
  learner: LearnerState
  have_prev: jax.Array  # bool: a previous window exists (its x, u pair with this window's x′)
  x_prev: jax.Array
  u_prev: jax.Array  # (2,) the action applied after the previous window, %
  n_windows: jax.Array  # int: windows seen (= action updates)
  initial_gain: jax.Array  # (2,)
  weights: jax.Array  # (P, 6) weights after each policy update
  weights_at: jax.Array  # (P,) action update (1-based) of that policy update; -1: none


@dataclasses.dataclass(frozen=True)
class LSPIConfig(MethodConfig):
  """The paper's LSPI (Sec. II.B). The paper does not give γ, R_x, R_u, exploration, the initial
  policies or the ridge: these are our choices, picked on the surrogate of sims/tune_lspi.py,
  where they gave the highest success rate of a 324-setting grid (0.88, median 63.5 action
  updates). Fields in `TRACED` are traced (sweepable as lanes of one compiled loop)."""
  gamma: float = field(0.5, Range(0.0, 1.0, lo_open=True))
  r_x: float = field(1.0, Range(0.0, 1e6, lo_open=True))
  r_u: tuple = field(((1e-3, 0.0), (0.0, 1e-3)), SPDMatrix(2))  # per %², so u of a few % costs like x of ~0.1
  ridge: float = field(1e-4, Range(0.0, 1e3))
  explore_std_pct: tuple = field((2.0, 2.0), Numbers(2, lo=0.0))  # excitation for LSTD-Q over window noise
  init_gain_low: tuple = field((-1.0, -1.0), Numbers(2))  # initial K ~ U(low, high), % per unit x:
  init_gain_high: tuple = field((1.0, 1.0), Numbers(2))  # mostly exploration until the first update
  # Guards against freezing on a destabilizing gain (module docstring; our addition).
  stability_check: bool = field(True, Flag())
  fallback_after: int = field(2, Integer(0))
  update_period: int = field(15, Integer(1))  # samples (windows) per policy update
  samples: str = field("all", OneOf(("all", "window")))  # LSTD-Q on all samples, or since the last update
  lstd_iterations: int = field(1, Integer(1))  # LSTD-Q/improvement passes per policy update (1: online)
  out_of_bounds: str = field("keep", OneOf(("keep", "clip")))  # "keep" (paper, Trial 3) or "clip"
  # Variants (issue 17; the defaults are the paper's learner, bit for bit).
  explore_floor: float = field(1.0, Range(0.0, 1.0))  # exploration shrinks to this fraction at x = 0 (1: constant)
  explore_x_ref: float = field(0.14, Range(0.0, 1e3, lo_open=True))  # |x| of full exploration (2 tolerances at α = 7)
  forget: float = field(1.0, Range(0.0, 1.0, lo_open=True))  # LSTD-Q forgetting factor λ per sample (1: none)
  # A population prior (`prior.py`): each subject's initial timing from its features, and the
  # initial gain (replacing init_gain_low/high). None: the paper's random start.
  prior: object = field(None, prior_lib.rule)
  max_policy_updates: int = field(18, Integer(1))  # weights recorded (15 min / 15 windows of 3.5 s)

  name: ClassVar[str] = "lspi"
  TRACED: ClassVar[tuple] = ("gamma", "r_x", "r_u", "ridge", "explore_std_pct", "init_gain_low",
                             "init_gain_high", "stability_check", "fallback_after", "update_period",
                             "samples", "out_of_bounds", "explore_floor", "explore_x_ref", "forget",
                             "prior")  # the prior reaches the loop only through traced() / subject_params

  def __post_init__(self):
    prior_lib.coerce(self)
    check_fields(self)
    if np.any(np.asarray(self.init_gain_low) > np.asarray(self.init_gain_high)):
      raise ValueError("init_gain_low is not allowed: must be <= init_gain_high")

  @property
  def subject_params(self):
    """With a prior, the per-subject parameters' hook (`trials.run`, the study runner); else None."""
    return prior_lib.hook(self)

  def traced(self) -> LSPIParams:
    f = lambda v: np.asarray(v, np.float32)
    low, high = (self.init_gain_low, self.init_gain_high) if self.prior is None else (self.prior.gain,) * 2
    return LSPIParams(gamma=f(self.gamma), r_x=f(self.r_x), r_u=f(self.r_u), ridge=f(self.ridge),
                      explore_std_pct=f(self.explore_std_pct), init_gain_low=f(low),
                      init_gain_high=f(high),
                      check_stability=np.asarray(self.stability_check, bool),
                      fallback_after=np.asarray(self.fallback_after, np.int32),
                      update_period=np.asarray(self.update_period, np.int32),
                      window_samples=np.asarray(self.samples == "window", bool),
                      clip=np.asarray(self.out_of_bounds == "clip", bool),
                      explore_floor=f(self.explore_floor), explore_x_ref=f(self.explore_x_ref),
                      forget=f(self.forget), init_timing=np.full(2, np.nan, np.float32))

  def make(self) -> Personalizer:
    """The Personalizer of this config's static fields (the traced ones come as `params`)."""
    iters, n_pol = self.lstd_iterations, self.max_policy_updates

    def init_fn(params: LSPIParams, problem: Problem, timing0, key):
      learner = init(params, key)
      z = jnp.zeros(())
      return PersonalizerState(
          learner=learner, have_prev=jnp.zeros((), bool), x_prev=z, u_prev=jnp.zeros(2),
          n_windows=jnp.zeros((), jnp.int32), initial_gain=learner.gain,
          weights=jnp.full((n_pol, 6), jnp.nan), weights_at=jnp.full((n_pol,), -1, jnp.int32)), \
          start_timing(params.init_timing, timing0)

    def tell_ask(params: LSPIParams, problem: Problem, s: PersonalizerState, w: Window, key):
      n_pol_before = s.learner.n_policy_updates + s.learner.n_rejected + s.learner.n_unstable
      learner = add_sample(params, s.learner, s.x_prev, s.u_prev, w.x, valid=w.do & s.have_prev)
      period_done = w.do & s.have_prev & (learner.n_samples % params.update_period == 0)
      learner, _ = policy_update(params, learner, params.window_samples, iters, do=period_done)
      u = act(params, learner, w.x, key)
      new_timing, applied = apply_action(problem, w.timing, u, params.clip)
      pi = jnp.clip(n_pol_before, 0, n_pol - 1)
      return s.replace(
          learner=learner, have_prev=jnp.ones((), bool), x_prev=w.x, u_prev=applied,
          n_windows=s.n_windows + 1,
          weights=s.weights.at[pi].set(jnp.where(period_done, learner.weights, s.weights[pi])),
          weights_at=s.weights_at.at[pi].set(jnp.where(period_done, s.n_windows + 1, s.weights_at[pi]))
      ), new_timing

    def report(s: PersonalizerState) -> dict:
      lr = s.learner
      return {"policy_updates": lr.n_policy_updates, "rejected_policy_updates": lr.n_rejected,
              "unstable_policy_updates": lr.n_unstable, "policy_fallbacks": lr.n_fallbacks,
              "initial_gain": s.initial_gain, "final_gain": lr.gain,
              "weights": s.weights, "weights_at": s.weights_at}

    return Personalizer(self.name, init_fn, tell_ask, report)
