"""Tuning the walker's reflex controller by batched CMA-ES, and the walk check.

A candidate is a vector of the reflex gains (`SEARCH`, every field of `reflex.ReflexParams` but the
drift clip) and the start posture's offsets (`sim.START`), in units scaled per entry (`SCALE`), so
one step size fits all. Each candidate walks every body of a class at once (one vmapped, compiled
loop over candidates × bodies), and scores (`walk_cost`)

    J = [fell] (10 + 100 (1 − t_fall / T)) + CoT + 5 ((v̄ − v) / v)² + 2 x_T² + 2 mean θ²

averaged over the bodies: any fall costs more than any walk; then the cost of transport of the
modelled muscles (metabolic energy / (m g · distance), the belt's distance), the speed error over
the second half (v̄ the walking speed relative to the belt), the drift on the treadmill at the end
(m), and the trunk's lean (rad). SCONE's gait measure (Geijtenbeek 2019) has the same parts. The
search is Hansen's CMA-ES (`cma`, pycma; Hansen 2016, arXiv:1604.00772).
"""

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from hipexo_jax.core.pytrees import pytree
from hipexo_jax.physics import sim as tracked
from hipexo_jax.physics.walker import build, contact, reflex
from hipexo_jax.physics.walker import sim as W

SEARCH = tuple(f for f in reflex.FIELDS if f != "drift_max") + tuple(f"start_{s}" for s in W.START)
BLOCK = 100  # steps per scan block of the walk loop


def _scale(name: str, value: float) -> float:
  """The search's unit for one entry: a tenth of its published value, at least 0.02 (0.05 rad for
  the start posture)."""
  if name.startswith("start_"):
    return 0.05
  return max(0.1 * abs(value), 0.02)


def base_vector(p: reflex.ReflexParams | None = None, start=None) -> np.ndarray:
  p = reflex.published() if p is None else p
  start = np.zeros(len(W.START)) if start is None else np.asarray(start)
  return np.concatenate([[float(getattr(p, f)) for f in SEARCH if not f.startswith("start_")], start]).astype(np.float32)


SCALE = np.array([_scale(n, v) for n, v in zip(SEARCH, base_vector())], np.float32)


def decode(x, base) -> tuple[reflex.ReflexParams, jax.Array]:
  """(ReflexParams, start offsets) of a search vector `x` (scaled units around `base`)."""
  v = jnp.asarray(base) + jnp.asarray(SCALE) * x
  n = len(SEARCH) - len(W.START)
  fields = {f: v[i] for i, f in enumerate(SEARCH[:n])}
  fields["drift_max"] = jnp.float32(reflex.PUBLISHED["drift_max"])
  return reflex.ReflexParams(**fields), v[n:]


@pytree
class WalkScore:
  fallen: jax.Array
  fall_kind: jax.Array
  fall_time_s: jax.Array
  metabolic_w: jax.Array  # mean over the walk (second half)
  cot: jax.Array
  speed_error: jax.Array  # (v̄ − v) / v, second half
  drift_m: jax.Array  # the hip's position on the treadmill at the end
  lean_rad: jax.Array  # RMS trunk lean
  cost: jax.Array


def walk(m, p: W.WalkerParams, inputs: tracked.SimInputs, key, n_steps: int) -> WalkScore:
  """One walker for `n_steps` (static) or until it falls; its score. For one subject (vmap it)."""
  half = n_steps // 2
  key, k0 = jax.random.split(key)
  state = W.init(m, p, inputs, k0)
  acc = jnp.zeros(3)  # ∫ metabolic, ∫ ẋ, over the second half; ∫ θ² over all

  def block(carry):
    state, acc, i, key = carry
    key, sub = jax.random.split(key)
    def body(c, k):
      s, a, j = c
      s, out = W.step(m, p, s, inputs, k)
      late = (j >= half).astype(jnp.float32)
      live = (~s.fall.fallen).astype(jnp.float32)
      a = a + jnp.stack([late * live * out.metabolic_w, late * live * out.qvel[0], live * out.qpos[2] ** 2])
      return (s, a, j + 1), None
    (state, acc, i), _ = jax.lax.scan(body, (state, acc, i), jax.random.split(sub, BLOCK))
    return state, acc, i, key

  def cond(carry):
    state, _, i, _ = carry
    return (i < n_steps) & ~state.fall.fallen

  state, acc, i, _ = jax.lax.while_loop(cond, block, (state, acc, jnp.zeros((), jnp.int32), key))
  t_end = n_steps * p.dt
  late_s = jnp.maximum((jnp.minimum(i, n_steps) - half) * p.dt, p.dt)
  met = acc[0] / (late_s / p.dt)
  speed_err = acc[1] / (late_s / p.dt) / p.belt_mps  # the hip's mean lab velocity is the walker's error
  cot = met / (p.body.mass_kg * contact.GRAVITY * p.belt_mps)
  lean = jnp.sqrt(acc[2] / jnp.maximum(i, 1))
  drift = state.d.qpos[0]
  fallen = state.fall.fallen
  fall_cost = jnp.where(fallen, 10.0 + 100.0 * (1.0 - jnp.minimum(state.fall.time_s, t_end) / t_end), 0.0)
  walk_cost = jnp.where(fallen, 0.0, cot + 5.0 * speed_err ** 2 + 2.0 * drift ** 2 + 2.0 * lean ** 2)
  return WalkScore(fallen=fallen, fall_kind=state.fall.kind, fall_time_s=state.fall.time_s, metabolic_w=met,
                   cot=cot, speed_error=speed_err, drift_m=drift, lean_rad=lean, cost=fall_cost + walk_cost)


def make_evaluator(bodies, n_steps: int, mode: str = "zero-torque", timing_pct=(25.0, 35.0)):
  """f(xs (pop, dim), base (dim,), key) -> WalkScore (pop, n_bodies): every candidate on every body
  (mass kg, height m, speed m/s), one compiled call."""
  m, axes, p = build.batch(bodies)
  inputs = tracked.inputs(mode, timing_pct)
  n_b = len(bodies)

  def one(x, base, pb, mb, key):
    rp, start = decode(x, base)
    return walk(mb, pb.replace(reflex=rp, start=start), inputs, key, n_steps)

  per_body = jax.vmap(one, in_axes=(None, None, 0, axes, 0))

  @jax.jit
  def evaluate(xs, base, key):
    keys = jax.random.split(key, n_b)
    return jax.vmap(lambda x: per_body(x, base, p, m, keys))(xs)

  return evaluate


@dataclasses.dataclass
class TuneResult:
  x: np.ndarray  # the best search vector (scaled units around `base`)
  base: np.ndarray
  cost: float
  history: list  # per generation: (evaluations, best cost, median cost, share of walks without a fall, seconds)


def tune(bodies, seconds: float, generations: int, popsize: int = 32, sigma: float = 1.0, seed: int = 0,
         base=None, x0=None, mode: str = "zero-torque", log=print, on_best=None) -> TuneResult:
  """CMA-ES over `SEARCH` for the bodies of one class: each generation `popsize` candidates, each
  walking every body for `seconds` at its speed. `on_best(x, cost)` is called at each improvement
  (a checkpoint)."""
  import cma  # deferred: only the tuning needs it
  base = base_vector() if base is None else np.asarray(base, np.float32)
  evaluate = make_evaluator(bodies, int(round(seconds / 1e-3)), mode)
  es = cma.CMAEvolutionStrategy(np.zeros(len(SEARCH)) if x0 is None else x0, sigma,
                                {"popsize": popsize, "seed": seed + 1, "verbose": -9})
  key = jax.random.PRNGKey(seed)
  best, best_cost, history = None, np.inf, []
  t0 = time.time()
  for g in range(generations):
    xs = np.asarray(es.ask(), np.float32)
    key, sub = jax.random.split(key)
    score = evaluate(jnp.asarray(xs), jnp.asarray(base), sub)
    cost = np.asarray(score.cost).mean(1)
    es.tell(list(xs.astype(float)), list(cost.astype(float)))
    i = int(np.argmin(cost))
    if cost[i] < best_cost:
      best, best_cost = xs[i].copy(), float(cost[i])
      if on_best is not None:
        on_best(best, best_cost)
    walked = float(np.mean(~np.asarray(score.fallen)))
    history.append((int((g + 1) * popsize), best_cost, float(np.median(cost)), walked, time.time() - t0))
    log(f"gen {g + 1}: best {best_cost:.3f} median {np.median(cost):.3f} walked {walked:.2f} "
        f"fall t {np.asarray(score.fall_time_s)[i].round(2)} cot {np.asarray(score.cot)[i].round(3)} "
        f"({time.time() - t0:.0f} s)")
  return TuneResult(x=best, base=base, cost=best_cost, history=history)
