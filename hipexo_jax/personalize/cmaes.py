"""CMA-ES over the assist timing (2-D), one subject, pure and seeded: (μ/μ_w, λ)-CMA-ES with
the default strategy parameters of Hansen (2016, "The CMA Evolution Strategy: A Tutorial",
arXiv:1604.00772, Table 1 and eq. 9-47), as used for exoskeleton human-in-the-loop optimization
by Zhang et al. (2017, Science 356:1280).

Each candidate is walked for one measurement window and scored by the cost
((η̄ − η_t) / tol)². Search space: timings normalized to [0, 1]² over the bounds; the mean
starts at the shared initial timing with step size `sigma0`. Candidates outside the
bounds or the minimum gap are repaired (clipped) and the repaired point enters the update.
Holding: when the window just measured was inside the tolerance, the same timing is walked again
(not a new evaluation), so a found optimum can meet the stopping rule.
(evosax would give the same algorithm; a 2-D CMA-ES is short enough to own and test here.)
"""

import dataclasses
import math
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from hipexo_jax.personalize import prior as prior_lib
from hipexo_jax.core.pytrees import pytree
from hipexo_jax.personalize.base import Personalizer, Problem, StaticConfig, Window, only_if, start_timing
from hipexo_jax.core.validation import Range, field

N = 2
LAMBDA = 4 + int(3 * math.log(N))  # 6
MU = LAMBDA // 2
_W = [math.log(MU + 0.5) - math.log(i + 1) for i in range(MU)]
WEIGHTS = tuple(w / sum(_W) for w in _W)
MU_EFF = 1.0 / sum(w * w for w in WEIGHTS)
C_SIGMA = (MU_EFF + 2) / (N + MU_EFF + 5)
D_SIGMA = 1 + 2 * max(0.0, math.sqrt((MU_EFF - 1) / (N + 1)) - 1) + C_SIGMA
C_C = (4 + MU_EFF / N) / (N + 4 + 2 * MU_EFF / N)
C_1 = 2 / ((N + 1.3) ** 2 + MU_EFF)
C_MU = min(1 - C_1, 2 * (MU_EFF - 2 + 1 / MU_EFF) / ((N + 2) ** 2 + MU_EFF))
CHI_N = math.sqrt(N) * (1 - 1 / (4 * N) + 1 / (21 * N * N))


@pytree
class CMAState:
  mean: jax.Array  # (2,) normalized
  sigma: jax.Array
  cov: jax.Array  # (2, 2)
  p_sigma: jax.Array
  p_c: jax.Array
  cand: jax.Array  # (λ, 2) this generation's (repaired) candidates, normalized
  fit: jax.Array  # (λ,) their costs
  k: jax.Array  # index of the candidate being walked
  generation: jax.Array


def repair(bounds, min_gap, u):
  """Clips a normalized candidate into the bounds and the minimum gap."""
  lo, hi = bounds[:, 0], bounds[:, 1]
  t = lo + jnp.clip(u, 0.0, 1.0) * (hi - lo)
  peak = jnp.clip(t[0], lo[0], jnp.minimum(hi[0], hi[1] - min_gap))
  off = jnp.clip(t[1], jnp.maximum(lo[1], peak + min_gap), hi[1])
  return (jnp.stack([peak, off]) - lo) / (hi - lo)


def sample(bounds, min_gap, mean, sigma, cov, key):
  vals, vecs = jnp.linalg.eigh(cov)
  z = jax.random.normal(key, (LAMBDA, N))
  y = (z * jnp.sqrt(jnp.maximum(vals, 1e-12))) @ vecs.T
  return jax.vmap(lambda c: repair(bounds, min_gap, c))(mean + sigma * y)


def init(bounds, min_gap, timing0, sigma0, key) -> CMAState:
  mean = (timing0 - bounds[:, 0]) / (bounds[:, 1] - bounds[:, 0])
  cov = jnp.eye(N)
  cand = sample(bounds, min_gap, mean, sigma0, cov, key).at[0].set(mean)  # first walk: the start
  return CMAState(mean=mean, sigma=jnp.asarray(sigma0, jnp.float32), cov=cov, p_sigma=jnp.zeros(N),
                  p_c=jnp.zeros(N), cand=cand, fit=jnp.zeros(LAMBDA), k=jnp.zeros((), jnp.int32),
                  generation=jnp.zeros((), jnp.int32))


def update(s: CMAState) -> CMAState:
  """One generation's update of mean, paths, covariance and step size (Hansen 2016)."""
  order = jnp.argsort(s.fit)
  w = jnp.asarray(WEIGHTS)
  y = (s.cand[order[:MU]] - s.mean) / s.sigma  # (μ, 2)
  y_w = w @ y
  mean = s.mean + s.sigma * y_w
  vals, vecs = jnp.linalg.eigh(s.cov)
  inv_sqrt = vecs @ jnp.diag(1.0 / jnp.sqrt(jnp.maximum(vals, 1e-12))) @ vecs.T
  p_sigma = (1 - C_SIGMA) * s.p_sigma + math.sqrt(C_SIGMA * (2 - C_SIGMA) * MU_EFF) * inv_sqrt @ y_w
  norm_ps = jnp.linalg.norm(p_sigma)
  g = s.generation + 1
  h_sigma = (norm_ps / jnp.sqrt(1 - (1 - C_SIGMA) ** (2 * g).astype(jnp.float32)) < (1.4 + 2 / (N + 1)) * CHI_N).astype(
    jnp.float32
  )
  p_c = (1 - C_C) * s.p_c + h_sigma * math.sqrt(C_C * (2 - C_C) * MU_EFF) * y_w
  rank_mu = jnp.einsum("i,ij,ik->jk", w, y, y)
  delta = (1 - h_sigma) * C_C * (2 - C_C)
  cov = (1 - C_1 - C_MU) * s.cov + C_1 * (jnp.outer(p_c, p_c) + delta * s.cov) + C_MU * rank_mu
  sigma = s.sigma * jnp.exp((C_SIGMA / D_SIGMA) * (norm_ps / CHI_N - 1))
  return s.replace(mean=mean, sigma=jnp.clip(sigma, 1e-4, 1.0), cov=0.5 * (cov + cov.T),
                   p_sigma=p_sigma, p_c=p_c, generation=g)


def tell_ask(s: CMAState, bounds, min_gap, timing, cost, in_tol, key):
  """Scores the candidate just walked (unless it was a hold); returns (state, next timing %)."""
  lo, hi = bounds[:, 0], bounds[:, 1]
  fit = s.fit.at[s.k].set(cost)
  told = s.replace(fit=fit, k=s.k + 1)
  done = told.k >= LAMBDA
  upd = update(told)
  nxt = upd.replace(cand=sample(bounds, min_gap, upd.mean, upd.sigma, upd.cov, key), k=jnp.zeros((), jnp.int32))
  told = jax.tree.map(lambda a, b: jnp.where(done, a, b), nxt, told)
  s = jax.tree.map(lambda a, b: jnp.where(in_tol, a, b), s, told)  # a hold is not an evaluation
  proposal = lo + told.cand[told.k] * (hi - lo)
  return s, jnp.where(in_tol, timing, proposal)


@pytree
class CMAESParams:
  """Per-subject parameters: the initial mean (a prior's timing, %; NaN: the shared random one)."""
  init_timing: jax.Array  # (2,)


@dataclasses.dataclass(frozen=True)
class CMAESConfig(StaticConfig):
  """CMA-ES over the timing (module docstring); all fields static. With a population prior
  (`prior.py`) the search starts at each subject's predicted timing (the same start the LSPI
  variant gets); the prior's gain has no use here."""
  sigma0: float = field(0.25, Range(0.0, 1.0, lo_open=True))  # initial step size, normalized timing
  prior: object = field(None, prior_lib.rule)

  name: ClassVar[str] = "cmaes"
  TRACED: ClassVar[tuple] = ("prior",)  # it reaches the loop only through the per-subject init_timing

  def __post_init__(self):
    prior_lib.coerce(self)
    super().__post_init__()

  @property
  def subject_params(self):
    """With a prior, the per-subject parameters' hook (`trials.run`, the study runner); else None."""
    return prior_lib.hook(self)

  def traced(self) -> CMAESParams:
    return CMAESParams(init_timing=np.full(2, np.nan, np.float32))

  def make(self) -> Personalizer:
    sigma0 = self.sigma0

    def init_fn(params: CMAESParams, problem: Problem, timing0, key):
      t0 = start_timing(params.init_timing, timing0)
      return init(problem.bounds, problem.min_gap_pct, t0, sigma0, jax.random.fold_in(key, 1)), t0

    def update(a):
      s, problem, w, key = a
      return tell_ask(s, problem.bounds, problem.min_gap_pct, w.timing, w.cost, w.in_tol, key)

    def tell_ask_fn(params, problem: Problem, s: CMAState, w: Window, key):
      return only_if(w.do, update, (s, problem, w, key), (s, w.timing))

    return Personalizer(self.name, init_fn, tell_ask_fn,
                        lambda s: {"generations": s.generation, "final_sigma": s.sigma})
