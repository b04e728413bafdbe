"""`oracle`: knows the subject's measured η landscape and walks straight to the η_t contour point
nearest its initial timing, then holds it: the ceiling of what the timing alone can do for that
subject (a human who adapts, or an event, moves the contour after it was measured).

This is the policy only, given the subject's contour as traced parameters (`OracleParams`); how
the contour is measured is physics, and lives above (`experiment.oracle`)."""

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from hipexo_jax.core.pytrees import pytree
from hipexo_jax.core.validation import Integer, check_fields, field
from hipexo_jax.personalize.base import MethodConfig, Personalizer, Problem, Window
from hipexo_jax.personalize.fixed import FixedConfig


@pytree
class OracleParams:
  """One subject's measured η_t contour (`experiment.oracle`)."""
  points: jax.Array  # (K, 2) contour timings, %; NaN rows: none
  closest: jax.Array  # (2,) the grid timing with η nearest η_t (used where the contour is empty)


@dataclasses.dataclass(frozen=True)
class OracleConfig(MethodConfig):
  """The landscape-knowing ceiling (module docstring). Its landscape is measured per subject
  (`experiment.oracle.subject_params`) over `experiment.landscapes.PEAKS_PCT × OFFSETS_PCT`,
  `n_cycles` cycles a cell, with the subject's own adaptation model on after `warmup_cycles` of walking at the cell (a
  slacking human raises η by ~0.02 at a
  timing: the landscape without adaptation would send the oracle to the wrong contour)."""
  n_cycles: int = field(20, Integer(10))
  warmup_cycles: int = field(60, Integer(3))

  name: ClassVar[str] = "oracle"
  TRACED: ClassVar[tuple] = ()
  needs_landscape: ClassVar[bool] = True  # experiment.oracle measures each subject's
  N_POINTS: ClassVar[int] = 72  # 2 × the grid's cells: every edge crossing fits

  def __post_init__(self):
    check_fields(self)

  def traced(self) -> OracleParams:
    """No landscape (every subject falls back to the generic timing); the subject's own comes from
    its measured landscape (`experiment.oracle.subject_params`)."""
    return OracleParams(points=np.full((self.N_POINTS, 2), np.nan, np.float32),
                        closest=np.asarray(FixedConfig().timing_pct, np.float32))

  def make(self) -> Personalizer:
    def init_fn(params: OracleParams, problem: Problem, timing0, key):
      pts, closest = jnp.asarray(params.points), jnp.asarray(params.closest)
      d = jnp.where(jnp.isnan(pts[:, 0]), jnp.inf, jnp.sum((pts - timing0) ** 2, -1))
      target = jnp.where(jnp.isfinite(jnp.min(d)), pts[jnp.argmin(d)], closest)
      return target, target

    def tell_ask_fn(params, problem: Problem, target, w: Window, key):
      return target, target

    return Personalizer(self.name, init_fn, tell_ask_fn,
                        lambda target: {"oracle_t_peak": target[0], "oracle_t_offset": target[1]})
