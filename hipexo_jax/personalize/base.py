"""The personalizer interface: what every timing-personalization method is to the protocol.

In the style of optax's `GradientTransformation`, a `Personalizer` is a named pair of pure
functions, written for one subject and chosen once, outside any loop:

    init(params, problem, timing0, key) -> (state, first timing)
    tell_ask(params, problem, state, window, key) -> (state, next timing)

plus `report(state) -> {name: array}`, the method's own per-subject diagnostics (e.g. LSPI's
policy-update counts) for the study's dataset, and optionally `stop(state) -> bool`: a method
with a stopping rule of its own (the metabolic methods', `metabolic.py`) says when it has
converged; without one the protocol's rule on η̄ applies. `params` are the method's traced parameters
(sweepable as lanes of one compiled loop); everything static is closed over when the method's
config builds its `Personalizer` (`config.make()`). `problem` is the timing box every method
must stay in; `window` is what every method sees at the end of a measurement window: the same
η̄ at the timing just walked and, where the protocol runs the lab's respirometry
(`physics.respirometry`; a config that sets `measures_metabolic`), the breaths measured so far
and when the walked timing began. The protocol (`protocol.py`) owns the stopping rule, the records
and the timing, and knows no method by name.

A method that is expensive per window runs its update under `only_if(window.do, ...)`, so that
under vmap only the subjects that closed a window compute it.
"""

from typing import ClassVar, NamedTuple
from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap

from hipexo_jax.core.pytrees import pytree
from hipexo_jax.core.validation import check_fields


@pytree
class Problem:
  """The timing box, per subject (traced)."""
  bounds: jax.Array  # (2, 2): [[t_peak lo, hi], [t_offset lo, hi]], % of the cycle
  min_gap_pct: jax.Array  # t_offset − t_peak >= this, %


@pytree
class Window:
  """What every personalizer sees when a measurement window closes (eq. 3 for x)."""
  do: jax.Array  # bool: a window closed (every update must be masked by it)
  eta_bar: jax.Array  # mean η of the window's cycles (eq. 4)
  x: jax.Array  # α(η̄ − η_t), the paper's state (eq. 3)
  cost: jax.Array  # ((η̄ − η_t) / tol)²: 1 at the edge of the stopping tolerance
  in_tol: jax.Array  # bool: |η̄ − η_t| <= tol
  timing: jax.Array  # (2,) the timing walked in this window, %
  time_s: jax.Array  # trial time at the window's close, s
  condition_t0: jax.Array  # trial time at which the walked timing began (its condition), s
  breath_t: jax.Array  # (B,) times of the last B breaths, s (NaN: none; B = 1 without respirometry)
  breath_y: jax.Array  # (B,) their metabolic-rate readings, W


class Personalizer(NamedTuple):
  name: str
  init: Callable  # (params, problem, timing0, key) -> (state, timing)
  tell_ask: Callable  # (params, problem, state, window, key) -> (state, timing)
  report: Callable  # (state) -> {name: per-subject array}
  stop: Callable | None = None  # (state) -> bool: the method's own convergence (None: the η̄ rule)
  recommend: Callable | None = None  # (state, problem, timing) -> the final timing at the cap (None: timing)


class MethodConfig:
  """The personalizer config interface: every method's config derives from it (a frozen
  dataclass of its settings) and declares what it needs of the loop here, as class fields, so
  that the layers above read capabilities, never probe for them.

  - `name`: the method's name (`registry.NAMES`); `TRACED`: the fields `traced()` carries into the
    loop as traced parameters (sweepable as lanes); `make()`: its `Personalizer`.
  - `measures_metabolic`: the loop runs the lab's respirometry for it (its windows carry breaths).
  - `one_cpu_device`: batched LAPACK solves that deadlock XLA:CPU on several CPU devices.
  - `gpu_only`: runs on a GPU only (`lanes.Lanes` of two `one_cpu_device` members).
  - `needs_landscape`: its traced parameters are each subject's measured landscape (the oracle's,
    measured by `experiment.oracle`).
  - `check_box(peak_bounds, offset_bounds, min_gap)`: raises ValueError (its field named) for a
    timing box its settings cannot live in; `subject_params`: None, or a hook
    (subjects, subject_ids, seed, cfg) -> per-subject traced parameters (a population prior's).
  """
  name: ClassVar[str]
  TRACED: ClassVar[tuple] = ()
  measures_metabolic: ClassVar[bool] = False
  one_cpu_device: ClassVar[bool] = False
  gpu_only: ClassVar[bool] = False
  needs_landscape: ClassVar[bool] = False

  def traced(self):
    return ()

  def make(self) -> Personalizer:
    raise NotImplementedError(f"{type(self).__name__}.make")

  def check_box(self, peak_bounds, offset_bounds, min_gap) -> None:
    """Every box is fine unless a method says otherwise."""

  @property
  def subject_params(self):
    return None


class StaticConfig(MethodConfig):
  """Base of a method's config whose fields are all static (closed over by `make()`): validates
  the fields' declared rules and has no traced parameters."""

  def __post_init__(self):
    check_fields(self)


def random_timing(problem: Problem, key):
  """Uniform initial timings inside the bounds with t_offset − t_peak >= min_gap."""
  bounds, min_gap = problem.bounds, problem.min_gap_pct
  k1, k2 = jax.random.split(key)
  peak = jax.random.uniform(k1, minval=bounds[0, 0], maxval=jnp.minimum(bounds[0, 1], bounds[1, 1] - min_gap))
  lo = jnp.maximum(bounds[1, 0], peak + min_gap)
  return jnp.stack([peak, jax.random.uniform(k2, minval=lo, maxval=bounds[1, 1])])


def start_timing(init_timing, timing0):
  """A personalizer's first timing: its own `init_timing` (e.g. a population prior's, `prior.py`)
  where it has one (not NaN), else the shared random initial timing."""
  return jnp.where(jnp.isnan(init_timing), timing0, init_timing)


def apply_action(problem: Problem, timing, u, clip):
  """(new timing, applied u) of an increment u: a proposal that leaves the box keeps the old
  timing (`clip` false, the paper's Trial 3) or is clipped into it (`clip` true; a bool, traced
  or not, so that both rules can run as lanes of one loop)."""
  lo, hi = problem.bounds[:, 0], problem.bounds[:, 1]
  prop = timing + u
  inside = jnp.all((prop >= lo) & (prop <= hi)) & (prop[1] - prop[0] >= problem.min_gap_pct)
  kept = jnp.where(inside, prop, timing)
  peak = jnp.clip(prop[0], lo[0], jnp.minimum(hi[0], hi[1] - problem.min_gap_pct))
  off = jnp.clip(prop[1], jnp.maximum(lo[1], peak + problem.min_gap_pct), hi[1])
  new = jnp.where(clip, jnp.stack([peak, off]), kept)
  return new, new - timing


def only_if(do, f, args, otherwise):
  """f(args) where `do`, else `otherwise`, computing f only for the subjects that need it.

  `f` may close over static values only; everything traced that it reads comes in `args` (a
  pytree). For one subject it is a while loop of at most one iteration. Under vmap, on one
  device, the batch is compacted (`_compacted`): the subjects whose `do` holds are gathered, at
  most `gather_width(n)` at a time, f runs on those rows only and the results are scattered
  back, so a block of a 256-lane batch in which 2 subjects close a window pays 4 of f, not 256.
  Bayesian optimization's GP (a 48-point factorization and 489 posterior points, and with the
  fit 20 Adam steps through it) was otherwise the whole batch's work in most 50-step blocks (an
  estimate, not counted: ~90 % at 256 lanes, each closing a window every ~110 blocks). Each subject's result is f of
  its own row: bit for bit the same whatever else is
  gathered and whatever the batch's size (`tests/test_personalizers.py::test_only_if_under_vmap`;
  against f compiled alone it can differ in the last bit, as any change of the compiled graph
  can; the protocol's results did not: `sims/identity_probe.py`). On several devices the gather would
  cross them, so there every subject computes f while any needs it (the masked while loop).
  """
  return _gate(f)(jnp.asarray(do, bool), args, otherwise)


def gather_width(n: int) -> int:
  """Subjects gathered per pass of `only_if` in a batch of n: n/64 (a GPU pays per pass, not per
  row) but at least 4 (on a CPU about 2 of 256 subjects close a window in a block)."""
  return min(n, max(4, -(-n // 64)))


def _gate(f):
  def masked(do, args, otherwise):
    body = lambda c: (jnp.zeros((), bool), f(args))
    return jax.lax.while_loop(lambda c: c[0], body, (do, otherwise))[1]

  gated = custom_vmap(masked)

  @gated.def_vmap
  def rule(n, in_batched, do, args, otherwise):
    full = lambda x, b: x if b else jnp.broadcast_to(x, (n,) + jnp.shape(x))
    do = full(do, in_batched[0])
    args = jax.tree.map(full, args, in_batched[1])
    otherwise = jax.tree.map(full, otherwise, in_batched[2])
    if jax.device_count() > 1:
      out = jax.vmap(masked)(do, args, otherwise)  # the masked while loop: no gather across devices
    else:
      out = _compacted(f, do, args, otherwise, gather_width(n))
    return out, jax.tree.map(lambda _: True, out)

  return gated


def _compacted(f, do, args, otherwise, k: int):
  """The batched `only_if` on one device: while a row still needs f, gather the first k such rows
  (padded with an out-of-range index, whose gathered row is a clipped copy and whose result is
  dropped), run vmap(f) on them and scatter the results back."""
  n = do.shape[0]

  def body(c):
    left, out = c
    idx = jnp.nonzero(left, size=k, fill_value=n)[0]
    rows = jax.tree.map(lambda x: x[jnp.minimum(idx, n - 1)], args)
    res = jax.vmap(f)(rows)
    out = jax.tree.map(lambda o, r: o.at[idx].set(r, mode="drop"), out, res)
    return left.at[idx].set(False, mode="drop"), out

  return jax.lax.while_loop(lambda c: jnp.any(c[0]), body, (do, otherwise))[1]
