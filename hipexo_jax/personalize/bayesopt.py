"""Gaussian-process Bayesian optimization of the assist timing, one subject, pure and seeded.

Human-in-the-loop optimization in the manner of Ding et al. (2018, Sci Robot 3:eaar5438): each
candidate timing is walked for one measurement window and scored by the cost
c = ((η̄ − η_t) / tol)² (1 at the edge of the stopping tolerance), modelled as y = log(1 + c):
the same minimizer, without the heavy tail far from the target that a stationary GP fits badly. A small GP of our own
(no
JAX GP library we could vet fits a masked, fixed-shape, vmapped loop):

- inputs: timings normalized to [0, 1]² over the bounds; squared-exponential kernel
  k(a, b) = s² exp(−|a − b|² / 2ℓ²) with ℓ = `length_scale` and s² the variance of the
  observed costs (at least 1), plus a noise variance `noise` (both in units of tol²);
  prior mean the mean observed cost;
- observations: the last `max_points` windows (a sliding buffer, which also lets the model
  follow a human who adapts);
- candidates: the first `init_points` are the shared initial timing then uniform random valid
  timings; afterwards the maximizer of expected improvement over the posterior-mean incumbent,
  on a 21 × 21 grid of valid timings (t_offset − t_peak >= min gap);
- holding: when the window just measured was inside the tolerance, the same timing is walked
  again, so a found optimum can meet the stopping rule (the rule the other methods face).

With `fit_hypers` (issue 17's standard BO), the kernel has one length scale per timing (ARD) and
they and the noise variance are fitted at every window by maximizing the GP's log marginal
likelihood (type-II maximum likelihood; Rasmussen & Williams 2006, eq. 5.8)

    log p(y | X, θ) = −½ (y − m)ᵀ K_θ⁻¹ (y − m) − ½ log |K_θ| − n/2 log 2π

over log ℓ and log σ_n², with `fit_steps` Adam steps (optax) warm-started from the last
window's values and kept inside [`FIT_BOUNDS`]; the signal variance and mean stay the empirical
ones. Written for one subject, so the fit is vmapped with the rest of the protocol.
"""

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.scipy.stats import norm

from hipexo_jax.core.pytrees import pytree
from hipexo_jax.personalize.base import Personalizer, Problem, StaticConfig, Window, only_if
from hipexo_jax.core.validation import Flag, Integer, Range, field

GRID = 21
# Bounds of the fitted hyperparameters: length scales (normalized timing), noise (cost units).
FIT_BOUNDS = {"length_scale": (0.03, 3.0), "noise": (1e-3, 10.0)}


@pytree
class BOState:
  x: jax.Array  # (M, 2) normalized timings of the observations
  y: jax.Array  # (M,) costs
  valid: jax.Array  # (M,) bool
  n: jax.Array  # observations so far (int)


def init(max_points: int) -> BOState:
  return BOState(x=jnp.zeros((max_points, 2)), y=jnp.zeros(max_points),
                 valid=jnp.zeros(max_points, bool), n=jnp.zeros((), jnp.int32))


def normalize(bounds, timing):
  return (timing - bounds[:, 0]) / (bounds[:, 1] - bounds[:, 0])


def denormalize(bounds, u):
  return bounds[:, 0] + u * (bounds[:, 1] - bounds[:, 0])


def grid(bounds, min_gap):
  """(GRID², 2) normalized candidates and a mask of the valid ones."""
  g = jnp.linspace(0.0, 1.0, GRID)
  u = jnp.stack(jnp.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
  t = denormalize(bounds, u)
  return u, t[:, 1] - t[:, 0] >= min_gap - 1e-6


def posterior(s: BOState, xq, length_scale, noise):
  """GP posterior mean and standard deviation of the cost at normalized points xq (Q, 2)."""
  m = s.valid.astype(jnp.float32)
  cnt = jnp.maximum(m.sum(), 1.0)
  mean = jnp.sum(s.y * m) / cnt
  var = jnp.maximum(jnp.sum(((s.y - mean) * m) ** 2) / cnt, 1.0)
  def k(a, b):
    d2 = jnp.sum((a[:, None, :] - b[None, :, :]) ** 2, -1)
    return var * jnp.exp(-0.5 * d2 / length_scale ** 2)
  kxx = k(s.x, s.x) * m[:, None] * m[None, :] + jnp.diag(noise + (1.0 - m) * 1e6)
  chol = jnp.linalg.cholesky(kxx)
  alpha = jax.scipy.linalg.cho_solve((chol, True), (s.y - mean) * m)
  kq = k(xq, s.x) * m[None, :]
  mu = mean + kq @ alpha
  v = jax.scipy.linalg.solve_triangular(chol, kq.T, lower=True)
  sd = jnp.sqrt(jnp.maximum(var - jnp.sum(v ** 2, 0), 1e-9))
  return mu, sd


@pytree
class Hypers:
  """Fitted kernel hyperparameters (their logarithms)."""
  log_length_scale: jax.Array  # (2,) one per normalized timing
  log_noise: jax.Array  # ()


def neg_log_marginal_likelihood(s: BOState, h: Hypers):
  """−log p(y | X, θ) of the valid observations (module docstring), with the empirical mean and
  signal variance of `posterior`; masked rows carry no data and add only a constant."""
  m = s.valid.astype(jnp.float32)
  cnt = jnp.maximum(m.sum(), 1.0)
  mean = jnp.sum(s.y * m) / cnt
  var = jnp.maximum(jnp.sum(((s.y - mean) * m) ** 2) / cnt, 1.0)
  x = s.x / jnp.exp(h.log_length_scale)
  d2 = jnp.sum((x[:, None, :] - x[None, :, :]) ** 2, -1)
  kxx = var * jnp.exp(-0.5 * d2) * m[:, None] * m[None, :] + jnp.diag(jnp.exp(h.log_noise) + (1.0 - m) * 1e6)
  chol = jnp.linalg.cholesky(kxx)
  yc = (s.y - mean) * m
  a = jax.scipy.linalg.cho_solve((chol, True), yc)
  return 0.5 * yc @ a + jnp.sum(m * jnp.log(jnp.diag(chol))) + 0.5 * cnt * jnp.log(2 * jnp.pi)


def fit(s: BOState, h: Hypers, steps: int, learning_rate: float) -> Hypers:
  """`steps` Adam steps (optax) on the negative log marginal likelihood from `h`, projected onto
  `FIT_BOUNDS` after each step."""
  lo = Hypers(
    jnp.full(2, np.log(FIT_BOUNDS["length_scale"][0]), jnp.float32), jnp.log(jnp.float32(FIT_BOUNDS["noise"][0]))
  )
  hi = Hypers(
    jnp.full(2, np.log(FIT_BOUNDS["length_scale"][1]), jnp.float32), jnp.log(jnp.float32(FIT_BOUNDS["noise"][1]))
  )
  opt = optax.adam(learning_rate)
  grad = jax.grad(lambda h: neg_log_marginal_likelihood(s, h))

  def step(c, _):
    h, o = c
    g = grad(h)
    with jax.numpy_dtype_promotion("standard"):  # optax's bias correction mixes its int count and floats
      upd, o = opt.update(g, o, h)
    h = jax.tree.map(jnp.clip, optax.apply_updates(h, upd), lo, hi)
    return (h, o), None

  with jax.numpy_dtype_promotion("standard"):
    o0 = opt.init(h)
  (h, _), _ = jax.lax.scan(step, (h, o0), None, length=steps)
  return h


def expected_improvement(mu, sd, best):
  z = (best - mu) / sd
  return (best - mu) * norm.cdf(z) + sd * norm.pdf(z)


def observe(s: BOState, bounds, timing, cost) -> BOState:
  """Adds (timing, cost) of the window just walked to the sliding buffer."""
  i = s.n % s.x.shape[0]
  return BOState(x=s.x.at[i].set(normalize(bounds, timing)), y=s.y.at[i].set(jnp.log1p(cost)),
                 valid=s.valid.at[i].set(True), n=s.n + 1)


def tell_ask(s: BOState, bounds, min_gap, timing, cost, in_tol, key, init_points: int,
             length_scale, noise, observed: bool = False):
  """Adds (timing, cost) of the window just walked (unless already `observed`); returns
  (state, next timing in %). `length_scale` is a scalar, or one per timing (ARD)."""
  if not observed:
    s = observe(s, bounds, timing, cost)
  u, ok = grid(bounds, min_gap)
  # Random initial design: uniform over the valid grid.
  pick = jax.random.categorical(key, jnp.where(ok, 0.0, -jnp.inf))
  if jnp.ndim(length_scale) == 0:
    mu_all, sd_all = posterior(s, jnp.concatenate([u, s.x]), length_scale, noise)  # one factorization
  else:  # ARD: the same kernel on inputs scaled per timing
    scaled = s.replace(x=s.x / length_scale)
    mu_all, sd_all = posterior(scaled, jnp.concatenate([u, s.x]) / length_scale, 1.0, noise)
  mu, sd, mu_obs = mu_all[:GRID ** 2], sd_all[:GRID ** 2], mu_all[GRID ** 2:]
  best = jnp.min(jnp.where(s.valid, mu_obs, jnp.inf))
  ei = jnp.where(ok, expected_improvement(mu, sd, best), -jnp.inf)
  nxt = jnp.where(s.n < init_points, pick, jnp.argmax(ei))
  proposal = denormalize(bounds, u[nxt])
  return s, jnp.where(in_tol, timing, proposal)


@dataclasses.dataclass(frozen=True)
class BOConfig(StaticConfig):
  """Bayesian optimization of the timing (module docstring); all fields static."""
  init_points: int = field(4, Integer(1))  # random initial design (the first is the shared initial timing)
  max_points: int = field(48, Integer(1))  # sliding buffer of observations in the GP
  length_scale: float = field(0.2, Range(0.0, 10.0, lo_open=True))  # kernel length scale, normalized timing
  noise: float = field(0.1, Range(0.0, 1e3, lo_open=True))  # observation noise variance, units of tol² of cost
  # Type-II maximum likelihood of per-timing length scales and the noise (module docstring); the
  # two above are then the starting values.
  fit_hypers: bool = field(False, Flag())
  fit_steps: int = field(20, Integer(1))  # Adam steps per window, warm-started
  fit_learning_rate: float = field(0.05, Range(0.0, 1.0, lo_open=True))  # on log ℓ, log σ_n²

  name: ClassVar[str] = "bayesopt"
  # jaxlib 0.10.2's batched LAPACK kernels (seen: the GP's triangular solves) wait for their
  # fan-out inside XLA:CPU's thread pool; with several CPU devices the loop deadlocks
  # (docs/throughput.md). `trials.check_devices` refuses that case before anything compiles.
  one_cpu_device: ClassVar[bool] = True

  def make(self) -> Personalizer:
    n0, m, ls, noise = self.init_points, self.max_points, self.length_scale, self.noise
    if not self.fit_hypers:
      def init_fn(params, problem: Problem, timing0, key):
        return init(m), timing0

      def update(a):
        s, problem, w, key = a
        return tell_ask(s, problem.bounds, problem.min_gap_pct, w.timing, w.cost, w.in_tol, key, n0, ls, noise)

      def tell_ask_fn(params, problem: Problem, s: BOState, w: Window, key):
        return only_if(w.do, update, (s, problem, w, key), (s, w.timing))

      return Personalizer(self.name, init_fn, tell_ask_fn, lambda s: {"observations": s.n})

    steps, lr = self.fit_steps, self.fit_learning_rate
    h0 = Hypers(jnp.full(2, np.log(ls), jnp.float32), jnp.log(jnp.float32(noise)))

    def init_fit(params, problem: Problem, timing0, key):
      return (init(m), h0), timing0

    def update_fit(a):
      (s, h), problem, w, key = a
      s = observe(s, problem.bounds, w.timing, w.cost)
      h = fit(s, h, steps, lr)
      s, nxt = tell_ask(s, problem.bounds, problem.min_gap_pct, w.timing, w.cost, w.in_tol, key, n0,
                        jnp.exp(h.log_length_scale), jnp.exp(h.log_noise), observed=True)
      return (s, h), nxt

    def tell_ask_fit(params, problem: Problem, state, w: Window, key):
      return only_if(w.do, update_fit, (state, problem, w, key), (state, w.timing))

    def report_fit(state):
      s, h = state
      return {"observations": s.n, "length_scale": jnp.exp(h.log_length_scale), "noise": jnp.exp(h.log_noise)}

    return Personalizer(self.name, init_fit, tell_ask_fit, report_fit)
