"""Tuning the walker's reflex controller by batched CMA-ES, and the walk check.

A candidate is a vector of the reflex gains (`SEARCH`, every field of `reflex.ReflexParams` but the
drift clip) and the start posture's offsets (`sim.START`), in units scaled per entry (`SCALE`), so
one step size fits all. Each candidate walks every body of a class at once (one vmapped, compiled
loop over candidates × bodies × conditions: zero torque and three assisted timings, `CONDITIONS`),
and scores

    J = [fell] (10 + 100 (1 − t_fall / T)) + [walked] (CoT + 5 ((v̄ − v) / v)² + 2 x_T² + 2 mean θ²
        + 0.5 [GRF_peak / BW − 1.5]⁺) + 5 slip + 10 [1 − strides / (MIN_STRIDE_HZ · t_w)]⁺²

averaged over the bodies and conditions: any fall costs more than any walk; for the walks that did not fall, the
cost of transport of the modelled muscles (metabolic energy / (m g · distance), the belt's
distance), the speed error over the second half (v̄ the walking speed relative to the belt), the
drift on the treadmill at the end (m), the trunk's lean (rad) and a heel strike's vertical force
past 1.5 body weights (walking's first peak is 1.1-1.3); for every walk, fallen or not,
over its time t_w from 1 s on, the feet's friction work per distance and weight (a foot that
slides instead of stepping: the searches found skating on one stance foot without it) and too few
strides of either leg (a heel strike is a stance onset). SCONE's gait measure (Geijtenbeek 2019)
has the same kind of parts. The search is Hansen's CMA-ES (`cma`, pycma; Hansen 2016,
arXiv:1604.00772).
"""

import dataclasses
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from hipexo_jax.core import runtime
from hipexo_jax.core.pytrees import pytree
from hipexo_jax.experiment import batch as batch_lib
from hipexo_jax.people import subjects as subjects_lib
from hipexo_jax.physics import model
from hipexo_jax.physics import sim as tracked
from hipexo_jax.physics.walker import body as B
from hipexo_jax.physics.walker import build, contact, mtu, reflex, tuned
from hipexo_jax.physics.walker import sim as W

SEARCH = tuple(f for f in reflex.FIELDS if f != "drift_max") + tuple(f"start_{s}" for s in W.START)
BLOCK = 100  # steps per scan block of the walk loop
MIN_STRIDE_HZ = 0.6  # strides per second below which a walk is penalized (people walk ~0.8-1 Hz)
SETTLE_STEPS = 1000  # the slip and the strides count from 1 s on (the start posture settles)
CPU_LANES = 256  # the widest walk loop run in one call on a CPU (`make_class_evaluator`)
GRF_MAX_BW = 1.5  # a vertical ground force peak above this many body weights costs (walking: 1.1-1.3)


def _scale(name: str, value: float) -> float:
  """The search's unit for one entry: a tenth of its published value, at least 0.02 (0.05 rad for
  the start posture)."""
  if name.startswith("start_"):
    return 0.05
  return max(0.1 * abs(value), 0.02)


def base_vector(p: reflex.ReflexParams | None = None, start=None) -> np.ndarray:
  p = reflex.published() if p is None else p
  start = np.zeros(len(W.START)) if start is None else np.asarray(start)
  gains = [float(getattr(p, f)) for f in SEARCH if not f.startswith("start_")]
  return np.concatenate([gains, start]).astype(np.float32)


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
  """One walk's summary; means over the walk's second half unless named (the first half settles
  the gait from its start posture)."""
  fallen: jax.Array
  fall_kind: jax.Array  # index of `sim.FALL_KINDS`
  fall_time_s: jax.Array  # inf: never
  walked_s: jax.Array  # simulated time until the end or the fall
  metabolic_w: jax.Array  # the 14 modelled muscles (Umberger 2010), W
  cot: jax.Array  # metabolic_w / (m g v)
  speed_error: jax.Array  # (v̄ − v) / v: the hip's mean velocity on the treadmill / belt speed
  drift_m: jax.Array  # the hip's position on the treadmill at the end
  lean_rad: jax.Array  # RMS trunk lean over the whole walk
  eta: jax.Array  # mean η of the left side's complete cycles (the exo's measurement, eq. 4)
  peak_power_w: jax.Array  # mean of the left side's per-cycle peak transferred power
  stride_s: jax.Array  # mean detected cycle duration, left side
  cycles: jax.Array  # complete left-side cycles counted
  gluteus_rms: jax.Array  # RMS left gluteus activation
  hip_range_rad: jax.Array  # left hip flexion range over the late half
  grf_peak_bw: jax.Array  # largest vertical ground force of either foot, body weights
  slip: jax.Array  # friction work of the feet / (m g · distance), from 1 s on
  strides: jax.Array  # heel strikes (stance onsets) of the leg with fewer, from 1 s on
  cost: jax.Array  # the tuning cost (module docstring)


def _jit(f):
  """`runtime.jit` (XLA:CPU's YNNPACK fusion off, as for every tracked-human program) in a process
  whose walker is width-invariant (`runtime.walker_width_invariant`), else plain `jax.jit`, which
  the walker's committed results were made with: YNNPACK takes a dot once the lanes make it large
  (`runtime.jit` says why), so the same walk at 2 and 64 lanes differed even without FMA."""
  return runtime.jit(f) if runtime.walker_width_invariant() else jax.jit(f)


def walk(m, p: W.WalkerParams, inputs: tracked.SimInputs, key, n_steps: int) -> WalkScore:
  """One walker for `n_steps` (static) or until it falls, and its summary. For one subject."""
  half = n_steps // 2
  key, k0 = jax.random.split(key)
  state = W.init(m, p, inputs, k0)
  # sums: metabolic, ẋ, glut a², η, peak power, stride, cycles (late); θ² (all); slip (late); heel
  # strikes of each leg (late); hip min, max, grf max; last step's stance of each leg
  acc = jnp.zeros(11)
  ext = jnp.array([jnp.inf, -jnp.inf, 0.0, 1.0, 1.0])

  def block(carry):
    state, acc, ext, i, key = carry
    key, sub = jax.random.split(key)
    def body(c, k):
      s, a, e, j = c
      s, out = W.step(m, p, s, inputs, k)
      settled = ((j >= SETTLE_STEPS) & ~s.fall.fallen).astype(jnp.float32)
      strike = (out.stance & (e[3:] < 0.5)).astype(jnp.float32) * settled
      late = (j >= half) & ~s.fall.fallen
      lf = late.astype(jnp.float32)
      cyc = out.cycle
      hit = (cyc.complete[0] & late).astype(jnp.float32)
      a = a + jnp.stack([lf * out.metabolic_w, lf * out.qvel[0], lf * out.activation[0, 0] ** 2,
                         hit * jnp.nan_to_num(cyc.eta[0]), hit * cyc.peak_power_w[0], hit * cyc.duration_s[0], hit,
                         (~s.fall.fallen).astype(jnp.float32) * out.qpos[2] ** 2, settled * out.slip_w,
                         strike[0], strike[1]])
      hip = out.qpos[B.HIP[0]]
      e = jnp.concatenate([jnp.stack([jnp.where(late, jnp.minimum(e[0], hip), e[0]),
                                      jnp.where(late, jnp.maximum(e[1], hip), e[1]),
                                      jnp.where(late, jnp.maximum(e[2], jnp.max(out.grf_n[:, 1])), e[2])]),
                           out.stance.astype(jnp.float32)])
      return (s, a, e, j + 1), None
    (state, acc, ext, i), _ = jax.lax.scan(body, (state, acc, ext, i), jax.random.split(sub, BLOCK))
    return state, acc, ext, i, key

  def cond(carry):
    state, _, _, i, _ = carry
    return (i < n_steps) & ~state.fall.fallen

  state, acc, ext, i, _ = jax.lax.while_loop(cond, block, (state, acc, ext, jnp.zeros((), jnp.int32), key))
  t_end = n_steps * p.dt
  n_late = jnp.maximum(jnp.minimum(i, n_steps) - half, 1)
  met = acc[0] / n_late
  speed_err = acc[1] / n_late / p.belt_mps
  cot = met / (p.body.mass_kg * contact.GRAVITY * p.belt_mps)
  lean = jnp.sqrt(acc[7] / jnp.maximum(i, 1))
  drift = state.d.qpos[0]
  cycles = acc[6]
  per = lambda x: jnp.where(cycles > 0, x / jnp.maximum(cycles, 1.0), jnp.nan)
  fallen = state.fall.fallen
  fall_cost = jnp.where(fallen, 10.0 + 100.0 * (1.0 - jnp.minimum(state.fall.time_s, t_end) / t_end), 0.0)
  weight_distance = p.body.mass_kg * contact.GRAVITY * p.belt_mps
  n_settled = jnp.maximum(jnp.minimum(i, n_steps) - SETTLE_STEPS, 1)
  slip = acc[8] / n_settled / weight_distance
  strides = jnp.minimum(acc[9], acc[10])
  few = jnp.maximum(1.0 - strides / (MIN_STRIDE_HZ * n_settled * p.dt), 0.0)
  grf_bw = ext[2] / (p.body.mass_kg * contact.GRAVITY)
  walk_cost = jnp.where(fallen, 0.0, cot + 5.0 * speed_err ** 2 + 2.0 * drift ** 2 + 2.0 * lean ** 2
                        + 0.5 * jnp.maximum(grf_bw - GRF_MAX_BW, 0.0))
  gait_cost = 5.0 * slip + 10.0 * few ** 2  # walked or fallen: stepping, not skating
  return WalkScore(fallen=fallen, fall_kind=state.fall.kind, fall_time_s=state.fall.time_s,
                   walked_s=jnp.minimum(i, n_steps) * p.dt, metabolic_w=met, cot=cot, speed_error=speed_err,
                   drift_m=drift, lean_rad=lean, eta=per(acc[3]), peak_power_w=per(acc[4]), stride_s=per(acc[5]),
                   cycles=cycles, gluteus_rms=jnp.sqrt(acc[2] / n_late), hip_range_rad=ext[1] - ext[0],
                   grf_peak_bw=grf_bw, slip=slip, strides=strides,
                   cost=fall_cost + walk_cost + gait_cost)


# The conditions a candidate walks: zero torque, and assistance at the paper's timing and at two
# corners of the timing box (the earliest and the latest profile), ramped in over 3 detected cycles.
CONDITIONS = (("zero-torque", (25.0, 35.0)), ("assist", (25.0, 35.0)), ("assist", (15.0, 30.0)),
              ("assist", (40.0, 55.0)))


def make_evaluator(bodies, n_steps: int, conditions=CONDITIONS):
  """f(xs (pop, dim), base (dim,), key) -> WalkScore (pop, n_bodies · n_conditions): every candidate
  on every body (mass kg, height m, speed m/s) in every condition (mode, (t_peak, t_offset)), one
  compiled call."""
  pairs = [(b, c) for b in bodies for c in conditions]
  m, axes, p = build.batch([b for b, _ in pairs])
  inputs = jax.tree.map(lambda *x: jnp.stack(x), *[tracked.inputs(mode, t) for _, (mode, t) in pairs])
  n = len(pairs)

  def one(x, base, pb, mb, u, key):
    rp, start = decode(x, base)
    return walk(mb, pb.replace(reflex=rp, start=start), u, key, n_steps)

  per_lane = jax.vmap(one, in_axes=(None, None, 0, axes, 0, 0))

  @_jit
  def evaluate(xs, base, key):
    keys = jax.random.split(key, n)
    return jax.vmap(lambda x: per_lane(x, base, p, m, inputs, keys))(xs)

  return evaluate


def _lane_inputs(lane_conditions, assist_sides=(True, False)) -> tracked.SimInputs:
  """SimInputs with a leading lane axis for lanes' (mode, (t_peak, t_offset)): one per distinct
  condition, stacked on the host and gathered to the lanes (thousands of lanes, a few conditions)."""
  return build.gathered(list(lane_conditions), tuple, lambda u: tracked.inputs(u[0], u[1], assist_sides))


def make_class_evaluator(class_bodies, popsize: int, n_steps: int, conditions=CONDITIONS,
                         lane_batch: int | None = None):
  """Many classes in one compiled call: f(xs (K, pop, dim), bases (K, dim), key) -> (WalkScore per
  lane, lane's class, lane's candidate). Class k's candidates walk only its own bodies
  (`class_bodies[k]`, any number each) in every condition; its lanes take the keys
  `split(fold_in(key, k), n_pairs_k)`, as `make_evaluator` with `fold_in(key, k)` does, so one class
  alone scores as there. A generation of every class fills one batch (the GPU's width);
  `lane_batch` walks it in calls of that many lanes instead (one compiled width, the last group
  padded): on this 2-core CPU (jaxlib 0.10), XLA's runtime stalls, idle and never returning, on one
  walk loop of 512 lanes (distinct bodies) or 704 (one body), while 300 and 448 return, and so do
  1,280 lanes in calls of 176 (measured; a GPU ran 4,096 in one)."""
  lane_body, lane_input, lane_class, lane_cand, lane_pair = [], [], [], [], []
  for k, bodies in enumerate(class_bodies):
    pairs = [(b, c) for b in bodies for c in conditions]
    for j in range(popsize):
      for q, (b, (mode, t)) in enumerate(pairs):
        lane_body.append(tuple(b))
        lane_input.append((mode, tuple(t)))
        lane_class.append(k)
        lane_cand.append(j)
        lane_pair.append(q)
  m, axes, p = build.batch(lane_body)
  inputs = _lane_inputs(lane_input)
  lane_class, lane_cand, lane_pair = (np.asarray(a, np.int32) for a in (lane_class, lane_cand, lane_pair))
  n_pairs = max(len(b) for b in class_bodies) * len(conditions)

  def one(x, base, pb, mb, u, key):
    rp, start = decode(x, base)
    return walk(mb, pb.replace(reflex=rp, start=start), u, key, n_steps)

  run_lanes = _jit(jax.vmap(one, in_axes=(0, 0, 0, axes, 0, 0)))
  n_lanes = len(lane_body)
  width = n_lanes if lane_batch is None else min(lane_batch, n_lanes)
  m_axes = jax.tree.leaves(axes, is_leaf=lambda a: a is None)
  m_leaves, m_def = jax.tree.flatten(m)

  picks = [np.minimum(np.arange(i, i + width), n_lanes - 1) for i in range(0, n_lanes, width)]  # last one padded

  def lanes_of(tree, pick, tree_axes=None):
    if tree_axes is None:
      return jax.tree.map(lambda a: a[pick], tree)
    return jax.tree.unflatten(m_def, [leaf[pick] if ax is not None else leaf for leaf, ax in zip(m_leaves, tree_axes)])

  groups = [(lanes_of(p, pick), lanes_of(m, pick, m_axes), lanes_of(inputs, pick)) for pick in picks]

  @jax.jit
  def lane_inputs(xs, bases, key):
    keys = jax.vmap(lambda k: jax.random.split(jax.random.fold_in(key, k), n_pairs))(jnp.arange(len(class_bodies)))
    return xs[lane_class, lane_cand], bases[lane_class], keys[lane_class, lane_pair]

  def evaluate(xs, bases, key):
    x, base, keys = lane_inputs(xs, bases, key)
    out = []
    for pick, (pg, mg, ug) in zip(picks, groups):
      out.append(run_lanes(x[pick], base[pick], pg, mg, ug, keys[pick]))
    return jax.tree.map(lambda *a: np.concatenate([np.asarray(v) for v in a])[:n_lanes], *out)

  return evaluate, lane_class, lane_cand


def lane_means(values, lane_class, lane_cand, shape) -> np.ndarray:
  """The mean of per-lane `values` over each (class, candidate): (K, pop)."""
  flat = lane_class * shape[1] + lane_cand
  n = np.bincount(flat, minlength=shape[0] * shape[1])
  return (np.bincount(flat, np.asarray(values, float), minlength=shape[0] * shape[1]) / n).reshape(shape)


def tune_classes(class_bodies, seconds: float, generations: int, popsize: int = 32, sigma: float = 0.5,
                 seed: int = 0, x0s=None, strategies=None, conditions=CONDITIONS, log=print, on_generation=None,
                 budget_s: float | None = None, lane_batch: int | None = None):
  """One CMA-ES per class (`tune`'s search and cost), every class's generation walked in one batch
  (`make_class_evaluator`). `x0s` (K, dim): each class's start (default: the published gains),
  walked as one of the first generation's candidates; `strategies`: pycma objects to continue (a
  resumed run). `on_generation(g, strategies, bests, best_costs, walked)` after each generation (a
  checkpoint). Returns (strategies, bests (K, dim), best costs (K,), history: per generation
  (seconds, best costs, share walked per class))."""
  import cma
  K, dim = len(class_bodies), len(SEARCH)
  base = base_vector()
  evaluate, lc, lj = make_class_evaluator(class_bodies, popsize, int(round(seconds / 1e-3)), conditions, lane_batch)
  if strategies is None:
    x0s = np.zeros((K, dim)) if x0s is None else np.asarray(x0s)
    strategies = [cma.CMAEvolutionStrategy(x0s[k], sigma, {"popsize": popsize, "seed": seed + 1 + k, "verbose": -9})
                  for k in range(K)]
    # The start itself is walked in the first generation (one of its candidates), so a class's
    # best is never worse than the gains it started from under this run's bodies and walks.
    for k, es in enumerate(strategies):
      es.inject([x0s[k]], force=True)
  bests = np.array([np.asarray(es.result.xbest if es.result.xbest is not None else es.mean) for es in strategies],
                   np.float32)
  best_costs = np.array([es.result.fbest if es.result.fbest is not None else np.inf for es in strategies])
  key = jax.random.PRNGKey(seed + sum(es.countiter for es in strategies))
  history, t0 = [], time.time()
  bases = jnp.asarray(np.tile(base, (K, 1)))
  for g in range(generations):
    xs = np.stack([np.asarray(es.ask(), np.float32) for es in strategies])
    key, sub = jax.random.split(key)
    score = evaluate(jnp.asarray(xs), bases, sub)
    cost = lane_means(score.cost, lc, lj, (K, popsize))
    walked = lane_means(~np.asarray(score.fallen), lc, lj, (K, popsize))
    for k, es in enumerate(strategies):
      es.tell(list(xs[k].astype(float)), list(cost[k]))
      i = int(np.argmin(cost[k]))
      if cost[k, i] < best_costs[k]:
        bests[k], best_costs[k] = xs[k, i], cost[k, i]
    best_walked = walked[np.arange(K), np.argmin(cost, 1)]
    history.append((time.time() - t0, best_costs.tolist(), best_walked.tolist()))
    log(f"gen {g + 1}: best {np.round(best_costs, 3).tolist()} walked {np.round(best_walked, 2).tolist()} "
        f"({time.time() - t0:.0f} s)")
    if on_generation is not None:
      on_generation(g, strategies, bests, best_costs, best_walked)
    if budget_s is not None and time.time() - t0 > budget_s:
      break
  return strategies, bests, best_costs, history


@dataclasses.dataclass
class TuneResult:
  x: np.ndarray  # the best search vector (scaled units around `base`)
  base: np.ndarray
  cost: float
  history: list  # per generation: (evaluations, best cost, median cost, share of walks without a fall, seconds)


def tune(bodies, seconds: float, generations: int, popsize: int = 32, sigma: float = 1.0, seed: int = 0,
         base=None, x0=None, conditions=CONDITIONS, log=print, on_best=None,
         budget_s: float | None = None) -> TuneResult:
  """CMA-ES over `SEARCH` for the bodies of one class: each generation `popsize` candidates, each
  walking every body in every condition (`CONDITIONS`: zero torque and three assisted timings) for
  `seconds` at its speed; a candidate's cost is the mean over them. `on_best(x, cost)` is called at
  each improvement (a checkpoint). `budget_s`: stop after the generation that passes this much wall
  time."""
  import cma  # deferred: only the tuning needs it
  base = base_vector() if base is None else np.asarray(base, np.float32)
  evaluate = make_evaluator(bodies, int(round(seconds / 1e-3)), conditions)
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
    if budget_s is not None and time.time() - t0 > budget_s:
      break
  return TuneResult(x=best, base=base, cost=best_cost, history=history)


@functools.lru_cache(maxsize=16)
def _walk_lanes(n_steps: int, axes_leaves: tuple, axes_def, per_lane_inputs: bool):
  """The compiled walk of a batch (lanes of bodies; one SimInputs for all, or one per lane): one
  per walk length and batch layout, so checks and population chunks of one width share a compile
  (the mode and timing are traced)."""
  axes = jax.tree.unflatten(axes_def, axes_leaves)
  u_axis = 0 if per_lane_inputs else None
  return _jit(jax.vmap(lambda mb, pb, u, k: walk(mb, pb, u, k, n_steps), in_axes=(axes, 0, u_axis, 0)))


def encode(rp: reflex.ReflexParams, start) -> np.ndarray:
  """The search vector (scaled units around the published gains) of gains and start offsets:
  `decode`'s inverse."""
  return (base_vector(rp, start) - base_vector()) / SCALE


def simulate(bodies, mode="zero-torque", timing_pct=(25.0, 35.0), seconds: float = 60.0, seed: int = 0,
             assist_sides=(True, False), params=None, first: int = 0, ids=None) -> WalkScore:
  """Walkers of bodies (mass kg, height m, speed m/s) for `seconds` each (one compiled loop; each
  stops where it falls), in one fixed `mode` with one `timing_pct` (t_peak, t_offset %), or one of
  each per body (a list of modes, an (n, 2) array), with the shipped reflex gains of each body's
  class (`tuned.for_body`), or `params` = (ReflexParams, start) for all, or a list of them, one per
  body. Body i walks with the key fold_in(PRNGKey(seed), ids[i]) (default first + i). Returns the
  WalkScore arrays, one entry per body. On a CPU, in calls of at most `CPU_LANES` bodies
  (`make_class_evaluator` says why)."""
  n_b = len(bodies)
  per_lane = not isinstance(mode, str)
  modes = list(mode) if per_lane else [mode] * n_b
  timings = np.broadcast_to(np.asarray(timing_pct, np.float32), (n_b, 2)) if per_lane else timing_pct
  ids = np.arange(first, first + n_b) if ids is None else np.asarray(ids)
  per_body = isinstance(params, list)
  if (per_body and len(params) != n_b) or len(modes) != n_b or len(ids) != n_b:
    raise ValueError(f"params, mode, ids: one entry per body ({n_b}), or one for all")
  if n_b == 1 and runtime.walker_width_invariant():  # a 1-lane loop rounds otherwise (`runtime`)
    r = simulate(list(bodies) * 2, modes * 2 if per_lane else mode, np.concatenate([timings] * 2) if per_lane
                 else timing_pct, seconds, seed, assist_sides, list(params) * 2 if per_body else params,
                 ids=np.concatenate([ids, ids]))
    return jax.tree.map(lambda a: a[:1], r)
  if jax.default_backend() == "cpu" and n_b > CPU_LANES:
    cut = lambda x, i: x[i:i + CPU_LANES]
    parts = [simulate(bodies[i:i + CPU_LANES], cut(modes, i) if per_lane else mode,
                      cut(timings, i) if per_lane else timing_pct, seconds, seed, assist_sides,
                      cut(params, i) if per_body else params, ids=cut(ids, i))
             for i in range(0, n_b, CPU_LANES)]
    return jax.tree.map(lambda *a: np.concatenate(a), *parts)
  classes = ([tuned.for_body(*b) for b in bodies] if params is None else params if per_body
             else [params] * n_b)
  # The distinct gain sets stacked once and gathered per body (a check walks thousands of lanes on a
  # handful of classes' gains).
  as_f32 = lambda c: jax.tree.map(lambda v: np.asarray(v, np.float32), c)
  rp, start = build.gathered(classes, lambda c: tuple(v.tobytes() for v in jax.tree.leaves(as_f32(c))), as_f32)
  m, axes, p = build.batch(bodies, rp, start)
  if per_lane:
    inputs = _lane_inputs([(mo, tuple(float(v) for v in t)) for mo, t in zip(modes, timings)], assist_sides)
  else:
    inputs = tracked.inputs(mode, timing_pct, assist_sides)
  keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(seed), i))(jnp.asarray(ids))
  leaves, treedef = jax.tree.flatten(axes, is_leaf=lambda a: a is None)
  f = _walk_lanes(int(round(seconds / 1e-3)), tuple(leaves), treedef, per_lane)
  return jax.tree.map(np.asarray, f(m, p, inputs, keys))


# The check's walks: the tuning's four conditions (zero torque, the paper's timing, the box's earliest
# and latest profiles). With the first two only, 94.5 % of 256 adults walked 60 s at the paper's
# timing, but 21 of 48 fell in the main job, most once BO had moved to the latest timing (40, 55).
SELECT_CONDITIONS = CONDITIONS


def select_gains(bodies, seconds: float = 10.0, seed: int = 0, conditions=SELECT_CONDITIONS,
                 candidates: int | None = None, ids=None, early_stop: bool | None = None
                 ) -> tuple[list, np.ndarray, np.ndarray]:
  """Each body's gains checked on the body itself: every shipped class's gains (the body's own
  first, then by distance; the nearest `candidates` of them, default all) walk the body for
  `seconds` in each of `conditions` (`SELECT_CONDITIONS`); the body takes the first in that order
  that walks every condition, else (none walks them all) the one it walked longest on, summed over
  the conditions (the first such in its order: its own class where none stood longer). So a body
  its class carries keeps its class, and one it drops is walked by a neighbour's gains where one
  does (a fitting step per subject before its protocol, as the issue's "per class, with a check
  that each subject walks"; body i's walks take the key fold_in(seed, ids[i]), default ids[i] = i).

  The candidates walk rank by rank, one batch a rank (every body's own class, then every body's
  second nearest, ...): a walk of a body on one class never shares a batch with its walks on
  another, so a class added to the asset changes no walk of the ranks before it in a body's order
  (a body its own class walks keeps its walks and its choice). `early_stop` (default: for one body,
  or where the walker is width-invariant, `runtime.walker_width_invariant`): a rank's batch holds
  only the bodies no earlier rank walked (most keep their own class, so the check costs ~one rank);
  else every body at every rank, so each rank's batch has one width whatever the others walked (a
  walk's last bits depend on the width it is compiled at, and a chaotic walk can turn on them).

  Returns (the chosen class per body, its index in the body's ranking (0: its own class), and
  whether any candidate walked (n,) bool)."""
  ranks = [tuned.ranked(*b) for b in bodies]
  k = min(len(r) for r in ranks) if candidates is None else candidates
  ids = np.arange(len(bodies)) if ids is None else np.asarray(ids)
  stop = (len(bodies) == 1 or runtime.walker_width_invariant()) if early_stop is None else early_stop

  def walks(which, j):
    """(ok, walked s) (len(which),): body which[i]'s candidate of rank j walks every condition, and
    the seconds it walked, summed over them."""
    lanes, params, modes, timings, lane_ids = [], [], [], [], []
    for i in which:
      g = tuned.gains(ranks[i][j])
      for mode, t in conditions:
        lanes.append(tuple(bodies[i])), params.append(g), modes.append(mode), timings.append(t)
        lane_ids.append(ids[i])
    w = simulate(lanes, modes, np.asarray(timings, np.float32), seconds, seed, params=params, ids=lane_ids)
    fell = np.asarray(w.fallen, bool)
    t = np.where(fell, np.minimum(np.asarray(w.fall_time_s, np.float64), seconds), seconds)
    shape = (len(which), len(conditions))
    return (~fell).reshape(shape).all(1), t.reshape(shape).sum(1)

  ok = np.zeros((len(bodies), k), bool)
  walked = np.full((len(bodies), k), -1.0)  # a rank not walked (early_stop after a walking one): never chosen
  todo = np.arange(len(bodies))
  for j in range(k):
    if not len(todo):
      break
    ok[todo, j], walked[todo, j] = walks(todo, j)
    if stop:
      todo = todo[~ok[todo, j]]
  rank = np.where(ok.any(1), np.argmax(ok, 1), np.argmax(walked, 1))
  return [r[j] for r, j in zip(ranks, rank)], rank, ok.any(1)


@functools.lru_cache(maxsize=4096)
def checked_gains(body: tuple, subject_id: int, seed: int, seconds: float = 10.0):
  """One subject's checked gains (`select_gains`), the subject walked alone, one rank at a time: one
  batch width (its walks in the conditions) for every subject and class, so a subject's choice is
  the same in any chunk, stream or refill and whatever classes follow its choice in its order (a
  walk's last bits depend on the width it is compiled at, and a chaotic walk can turn on them).
  (ReflexParams, start offsets); cached per (body, id, seed, seconds) in the process."""
  cs, _, _ = select_gains([tuple(body)], seconds, seed, ids=[subject_id])
  return tuned.gains(cs[0])


def adaptation_walk(body, model: str, zero_torque_s: float = 30.0, assist_s: float = 60.0, timing_pct=(25.0, 35.0),
                    measure_s: float = 20.0, seed: int = 0) -> dict:
  """One body walking `zero_torque_s` at zero torque, then `assist_s` assisted at `timing_pct` on its
  left side, with its class's gains and adaptation `model` (the `people.subjects` default rates):
  the muscles' metabolic power and the left gluteus's activation RMS over the last `measure_s` of
  each phase, the adaptation's final gluteus corrections, and whether it fell (W.sim's module
  docstring says what the models do on the walker)."""
  rp, start = tuned.for_body(*body)
  m = build.single(*body[:2])
  ad = dict(model=model, two_state=subjects_lib.TWO_STATE_SMITH_2006, effort_fg=subjects_lib.EFFORT_FG_DEFAULT)
  p = build.walker_params(*body, reflex_params=rp, start=start, adapt=ad)
  zt, on = tracked.inputs("zero-torque", timing_pct), tracked.inputs("assist", timing_pct)
  key = jax.random.PRNGKey(seed)
  n_zt, n_on, n_m = (int(round(t / 1e-3)) for t in (zero_torque_s, assist_s, measure_s))

  def phase(s, u, n, k):
    def one(s, kk):
      s, o = W.step(m, p, s, u, kk)
      return s, (o.metabolic_w, o.activation[0, mtu.GLU], o.glu_correction, o.fall.fallen)
    return jax.lax.scan(one, s, jax.random.split(k, n))

  @_jit
  def walk():
    s = W.init(m, p, zt, key)
    s, a = phase(s, zt, n_zt, key)
    _, b = phase(s, on, n_on, jax.random.fold_in(key, 1))
    return a, b
  a, b = jax.tree.map(np.asarray, walk())
  rms = lambda x: float(np.sqrt(np.mean(x[-n_m:] ** 2)))
  met_zt, met_on = float(a[0][-n_m:].mean()), float(b[0][-n_m:].mean())
  return {"model": model, "fell": bool(b[3][-1]), "metabolic_w_kg_zero_torque": met_zt / body[0],
          "metabolic_w_kg_assisted": met_on / body[0], "metabolic_change": met_on / met_zt - 1.0,
          "gluteus_rms_zero_torque": rms(a[1]), "gluteus_rms_assisted": rms(b[1]),
          "gluteus_rms_change": rms(b[1]) / rms(a[1]) - 1.0, "glu_correction_end": b[2][-1].tolist()}


def summary(r: WalkScore, body_mass_kg: float, worn: bool = True) -> dict:
  """Plain numbers of a batch of walks (means over the walkers that did not fall, the falls
  counted and named): what `hipexo simulate --human walker` reports."""
  fell = np.asarray(r.fallen, bool)
  ok = ~fell
  mean = lambda x: float(np.nanmean(np.asarray(x, float)[ok])) if ok.any() else float("nan")
  kinds = [W.FALL_KINDS[int(k)] for k in np.asarray(r.fall_kind)[fell]]
  return {
      "fell": bool(fell.any()), "falls": int(fell.sum()),
      "fall_kinds": {k: kinds.count(k) for k in sorted(set(kinds))},
      "fall_time_s": [float(t) for t in np.asarray(r.fall_time_s)[fell]],
      "metabolic_w_kg": mean(r.metabolic_w) / body_mass_kg,
      "metabolic_w": mean(r.metabolic_w), "cost_of_transport": mean(r.cot),
      "eta_mean": mean(r.eta) if worn else None,
      "peak_positive_power_w": mean(r.peak_power_w) if worn else None,
      "stride_s": mean(r.stride_s), "cycles": mean(r.cycles), "gluteus_rms": mean(r.gluteus_rms),
      "hip_range_deg": float(np.rad2deg(mean(r.hip_range_rad))), "grf_peak_bw": mean(r.grf_peak_bw),
      "speed_error": mean(r.speed_error), "drift_m": mean(r.drift_m), "lean_rms_rad": mean(r.lean_rad),
      "slip": mean(r.slip), "strides": mean(r.strides),
      "units": ("metabolic: the walker's 14 muscles (Umberger 2010), second half of the walk; eta, power, stride: "
                "the exo's left side (its detected cycles); gluteus: left gluteus maximus activation RMS"),
  }


def bench_steps(lanes: int, seconds: float = 2.0, repeats: int = 2, tracked_too: bool = True) -> dict:
  """Subject-steps per second of the walker's 1 kHz step beside the tracked human's, both in
  zero-torque mode over `lanes` bodies (a spread of the accepted box) in one vmapped scan of
  `seconds`; compile apart (the ahead-of-time compile's wall time), the best of `repeats` calls."""
  k = np.arange(lanes)
  bodies = [(55 + 50 * ((i * 0.618) % 1), 1.55 + 0.4 * ((i * 0.382) % 1), 1.1 + 0.4 * ((i * 0.7548) % 1)) for i in k]
  n = int(round(seconds / 1e-3))
  inputs = tracked.inputs("zero-torque", (25.0, 35.0))
  keys = jax.random.split(jax.random.PRNGKey(0), lanes)
  m, axes, p = build.batch(bodies)

  def walker_run(m, p, keys):
    def one(mb, pb, key):
      s = W.init(mb, pb, inputs, key)
      s, _ = jax.lax.scan(lambda s, kk: (W.step(mb, pb, s, inputs, kk)[0], None), s, jax.random.split(key, n))
      return s.d.qpos
    return jax.vmap(one, in_axes=(axes, 0, 0))(m, p, keys)

  subj = [subjects_lib.Subject(body_mass_kg=b[0], height_m=b[1], speed_mps=b[2]) for b in bodies]
  tb = batch_lib.build(subj) if tracked_too else None

  def tracked_run(m, p, keys):
    def one(mb, pb, key):
      s = tracked.init(mb, pb, inputs, key)
      s, _ = jax.lax.scan(lambda s, kk: (tracked.step(mb, pb, s, inputs, kk)[0], None), s, jax.random.split(key, n))
      return s.d.qpos
    return jax.vmap(one, in_axes=(model.unflatten_axes(tb.model, tb.axes), 0, 0))(m, p, keys[:tb.size])

  out = {"lanes": lanes, "seconds": seconds, "backend": jax.default_backend()}
  runs = [("walker", walker_run, (m, p, keys))]
  if tracked_too:
    runs.append(("tracked", tracked_run, (tb.model, tb.sim, keys[:tb.size])))
  for name, fn, args in runs:
    t0 = time.time()
    compiled = jax.jit(fn).lower(*args).compile()
    out[f"{name}_compile_s"] = time.time() - t0
    best = np.inf
    for _ in range(repeats):
      t0 = time.time()
      jax.block_until_ready(compiled(*args))
      best = min(best, time.time() - t0)
    out[f"{name}_steps_per_s"] = lanes * n / best
  if tracked_too:
    out["walker_over_tracked"] = out["walker_steps_per_s"] / out["tracked_steps_per_s"]
  return out
