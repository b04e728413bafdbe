"""Gaussian-process Bayesian optimization of the assist timing, one subject, pure and seeded.

Human-in-the-loop optimization in the manner of Ding et al. (2018, Sci Robot 3:eaar5438): each
candidate timing is walked for one measurement window and scored by the cost
c = ((η̄ − η_t) / tol)² (1 at the edge of the stopping tolerance), modelled as y = log(1 + c):
the same minimizer, without the heavy tail far from the target that a stationary GP fits badly. A small GP of our own (no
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
"""

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
from jax.scipy.stats import norm

from hipexo_jax.pytrees import pytree
from hipexo_jax.personalizer import Personalizer, Problem, StaticConfig, Window, only_if
from hipexo_jax.validation import Integer, Range, field

GRID = 21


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


def expected_improvement(mu, sd, best):
  z = (best - mu) / sd
  return (best - mu) * norm.cdf(z) + sd * norm.pdf(z)


def tell_ask(s: BOState, bounds, min_gap, timing, cost, in_tol, key, init_points: int,
             length_scale, noise):
  """Adds (timing, cost) of the window just walked; returns (state, next timing in %)."""
  i = s.n % s.x.shape[0]
  s = BOState(x=s.x.at[i].set(normalize(bounds, timing)), y=s.y.at[i].set(jnp.log1p(cost)),
              valid=s.valid.at[i].set(True), n=s.n + 1)
  u, ok = grid(bounds, min_gap)
  # Random initial design: uniform over the valid grid.
  pick = jax.random.categorical(key, jnp.where(ok, 0.0, -jnp.inf))
  mu_all, sd_all = posterior(s, jnp.concatenate([u, s.x]), length_scale, noise)  # one factorization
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

  name: ClassVar[str] = "bayesopt"

  def make(self) -> Personalizer:
    n0, m, ls, noise = self.init_points, self.max_points, self.length_scale, self.noise

    def init_fn(params, problem: Problem, timing0, key):
      return init(m), timing0

    def tell_ask_fn(params, problem: Problem, s: BOState, w: Window, key):
      return only_if(w.do, lambda: tell_ask(s, problem.bounds, problem.min_gap_pct, w.timing, w.cost,
                                             w.in_tol, key, n0, ls, noise), (s, w.timing))

    return Personalizer(self.name, init_fn, tell_ask_fn, lambda s: {"observations": s.n})
