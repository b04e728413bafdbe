"""Batched protocol runs: many subjects (or many trials of one) through `protocol.run` at once."""

import dataclasses
import functools
import math
from typing import Sequence

import jax
import jax.numpy as jnp

from hipexo_jax import batch as batch_lib, metrics, protocol, runtime, sharding, sim
from hipexo_jax.progress import Progress
from hipexo_jax.protocol import ProtocolConfig
from hipexo_jax.subjects import Subject


@functools.partial(runtime.jit, static_argnames=("cfg", "max_time_s"))
def run_batch(b: batch_lib.SubjectBatch, *, cfg: ProtocolConfig, max_time_s: float) -> protocol.TrialResult:
  """`protocol.run` vmapped over a `SubjectBatch` that carries protocol parameters; `cfg` must be
  a config's `static()` part (its traced fields come from the batch)."""
  return jax.vmap(lambda b: protocol.run(cfg, b.model, b.sim, b.protocol, b.key(), max_time_s),
                  in_axes=(b.in_axes(),))(b)


@functools.partial(runtime.jit, static_argnames=("cfg",))
def start_batch(b: batch_lib.SubjectBatch, *, cfg: ProtocolConfig) -> protocol.Loop:
  """`protocol.start` vmapped over the batch."""
  return sharding.constrain(jax.vmap(lambda b: protocol.start(cfg, b.model, b.sim, b.protocol, b.key()), in_axes=(b.in_axes(),))(b))


@functools.partial(runtime.jit, static_argnames=("cfg",))
def advance_batch(b: batch_lib.SubjectBatch, loop: protocol.Loop, until_blocks, *, cfg: ProtocolConfig):
  """`protocol.advance` vmapped over the batch, each lane to its own `until_blocks` (a traced
  (lanes,) bound: every segment of a run is one compile); with each lane's blocks so far, its
  simulated time and whether it has not stopped."""
  loop = sharding.constrain(jax.vmap(lambda b, l, u: protocol.advance(cfg, b.model, b.sim, b.protocol, l, u),
                                    in_axes=(b.in_axes(), 0, 0))(b, loop, until_blocks))
  return loop, loop.blocks, loop.ss.time_s, protocol.running(loop)


@functools.partial(runtime.jit, static_argnames=("cfg",))
def finish_batch(loop: protocol.Loop, *, cfg: ProtocolConfig) -> protocol.TrialResult:
  return jax.vmap(lambda l: protocol.finish(cfg, l))(loop)


FIRST_SEGMENT_S = 10.0  # simulated seconds in the first segment after the compile (an ETA early)
SEGMENT_WALL_S = 4.0  # later segments are sized for about this many wall seconds,
SEGMENT_MAX_FRACTION = 1 / 40  # and at most this fraction of the simulated-time bound: a streamed
# lane whose subject stops mid-segment idles for the rest of it (occupancy ~ D / (D + segment / 2)
# for subjects of D s)


def first_step(block_s: float, total_blocks: int) -> int:
  """Blocks in the first segment after the compile: FIRST_SEGMENT_S of simulated time (blocks of
  `block_s` s), within `next_step`'s cap."""
  return min(max(1, int(FIRST_SEGMENT_S / block_s)), next_step(0.0, total_blocks))


def next_step(per_block_s: float, total_blocks: int) -> int:
  """Blocks in the next segment: about SEGMENT_WALL_S of wall time (at `per_block_s` s per block),
  at most SEGMENT_MAX_FRACTION of the bound."""
  cap = max(1, int(total_blocks * SEGMENT_MAX_FRACTION))
  return int(min(cap, max(1, SEGMENT_WALL_S / max(per_block_s, 1e-6))))


def run_segments(b: batch_lib.SubjectBatch, cfg: ProtocolConfig, max_time_s: float, n: int,
                 progress=None) -> protocol.TrialResult:
  """The protocol for the batch as a series of `advance_batch` calls (segments) up to
  `max_time_s`: the same results as one call (`protocol.advance`), with `progress(Progress)`
  called after each segment and a Ctrl-C taken between segments (within a few seconds)."""
  import time
  import numpy as np
  cfg = cfg.static()
  dt = b.sim.dt
  total = protocol.max_blocks(max_time_s, dt)
  block_s = sim.BLOCK_STEPS * dt
  t0 = time.perf_counter()
  lanes = b.size
  bound = lambda k: jnp.full((lanes,), k, jnp.int32)
  with runtime.Deferred() as intr:  # a Ctrl-C is taken between segments
    loop = start_batch(b, cfg=cfg)
    loop, _, t, alive = advance_batch(b, loop, bound(0), cfg=cfg)  # no block runs: this call is the compile
    jax.block_until_ready(alive)
    intr.check()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    until, step = 0, first_step(block_s, total)
    while True:
      until = min(total, until + step)
      ts = time.perf_counter()
      loop, _, t, alive = advance_batch(b, loop, bound(until), cfg=cfg)
      alive = np.asarray(alive)[:n]
      intr.check()
      going = bool(alive.any()) and until < total
      if progress is not None:
        progress(Progress(n, compile_s, time.perf_counter() - t0, np.asarray(t)[:n], alive, max_time_s, not going))
      if not going:
        break
      step = next_step((time.perf_counter() - ts) / step, total)
    return jax.block_until_ready(finish_batch(loop, cfg=cfg))


@runtime.jit
def _put_lanes(b: batch_lib.SubjectBatch, loop: protocol.Loop, new_b: batch_lib.SubjectBatch,
               new_loop: protocol.Loop, lanes):
  """`b` and `loop` with lanes `lanes` replaced by the new subjects' (an index equal to the lane
  count is dropped: a padding entry). Shared model leaves (vmap axis None) stay."""
  put = lambda x, y: sharding.constrain(x.at[lanes].set(y, mode="drop"))  # laid out as `b` was
  leaves, treedef = jax.tree.flatten(b.model)
  m = treedef.unflatten([x if ax is None else put(x, y)
                         for x, y, ax in zip(leaves, jax.tree.leaves(new_b.model), b.axes)])
  rest = jax.tree.map(put, (b.sim, b.keys, b.protocol), (new_b.sim, new_b.keys, new_b.protocol))
  b = dataclasses.replace(b, model=m, sim=rest[0], keys=rest[1], protocol=rest[2])
  return b, jax.tree.map(put, loop, new_loop)


@dataclasses.dataclass(frozen=True)
class StreamStats:
  """What a streamed run did: lanes, segments, and the lane occupancy (lane-blocks spent on a
  subject still walking, of all lane-blocks while subjects were queued or walking)."""
  lanes: int
  segments: int
  compile_s: float
  wall_s: float
  occupancy: float
  occupancy_while_queued: float


def stream(jobs, cfg: ProtocolConfig, lanes: int, seed: int = 0, on_done=None, progress=None,
           refill: int | None = None):
  """Streams `jobs` through `lanes` lanes of one compiled loop: when a lane's subject stops, the
  lane takes the next job between segments, with no recompilation. A job is (subject, subject_id,
  traced ProtocolParams or None); each job's result is the one `run` gives it alone (its stream
  and parameters are its own, and nothing in a subject's computation reads another lane).

  `on_done(job_indices, results)`: called with each group of finished jobs (flat NumPy arrays,
  `flatten`'s names, one row per job). `refill`: lanes replaced per call (default lanes // 4, one
  compile). Returns `StreamStats`."""
  import time
  import numpy as np
  jobs = list(jobs)
  if not jobs:
    raise ValueError("jobs: need at least one")
  lanes = int(min(lanes, len(jobs)))
  refill = int(max(1, min(refill or max(1, lanes // 4), lanes)))
  static = cfg.static()
  pp = lambda js: [j[2] if j[2] is not None else cfg.traced() for j in js]
  build = lambda js: prepare([j[0] for j in js], cfg, seed, protocol_params=pp(js),
                             subject_ids=[j[1] for j in js])
  bound_s = max_time_s(cfg, [j[0] for j in jobs], pp(jobs))
  t0 = time.perf_counter()
  b = build(jobs[:lanes])
  total = protocol.max_blocks(bound_s, b.sim.dt)
  block_s = sim.BLOCK_STEPS * b.sim.dt
  width = b.size  # lanes plus device padding
  job_of = np.full(width, -1)
  job_of[:lanes] = np.arange(lanes)
  queued = lanes
  with runtime.Deferred() as intr:  # a Ctrl-C is taken between segments
    loop = start_batch(b, cfg=static)
    loop, blocks, t, alive = advance_batch(b, loop, jnp.zeros((width,), jnp.int32), cfg=static)
    jax.block_until_ready(alive)
    intr.check()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    blocks = np.zeros(width, np.int64)
    step = first_step(block_s, total)
    segments, busy, spent, busy_q, spent_q = 0, 0, 0, 0, 0
    finished = 0
    while True:
      active = job_of >= 0
      until = np.where(active, np.minimum(blocks + step, total), blocks)
      ts = time.perf_counter()
      loop, blk, t, alive = advance_batch(b, loop, jnp.asarray(until, jnp.int32), cfg=static)
      blk, alive = np.asarray(blk).astype(np.int64), np.asarray(alive)
      segments += 1
      ran = blk - blocks
      busy += int(ran[active].sum())
      spent += int(step * width)
      if queued < len(jobs):
        busy_q, spent_q = busy_q + int(ran[active].sum()), spent_q + int(step * width)
      blocks = blk
      done = active & (~alive | (blocks >= total))
      if done.any():
        r = flatten(finish_batch(loop, cfg=static), width)
        idx = np.flatnonzero(done)
        if on_done is not None:
          on_done(job_of[idx].copy(), {k: v[idx] for k, v in r.items()})
        finished += len(idx)
        job_of[idx] = -1
      intr.check()  # after the finished subjects are handed over, before the refill's dispatch
      free = list(np.flatnonzero(done))
      while free and queued < len(jobs):  # refill, `refill` lanes per call (one compiled shape)
        take, free = free[:refill], free[refill:]
        take = take[:len(jobs) - queued]
        new = jobs[queued:queued + len(take)]
        nb = build(batch_lib.pad(new, refill))  # one jit signature: see model.stack_models
        nl = start_batch(nb, cfg=static)
        dest = np.full(nb.size, width)  # padding entries: dropped
        dest[:len(take)] = take
        b, loop = _put_lanes(b, loop, nb, nl, jnp.asarray(dest))
        job_of[take] = np.arange(queued, queued + len(take))
        blocks[take] = 0
        queued += len(take)
      if progress is not None:
        progress(StreamProgress(len(jobs), finished, int((job_of >= 0).sum()), lanes, compile_s, time.perf_counter() - t0,
                                busy / max(spent, 1)))
      if finished == len(jobs):
        break
      step = next_step((time.perf_counter() - ts) / step, total)
    return StreamStats(lanes, segments, compile_s, time.perf_counter() - t0, busy / max(spent, 1),
                       busy_q / spent_q if spent_q else float("nan"))


@dataclasses.dataclass(frozen=True)
class StreamProgress:
  """Where a streamed run stands after a segment."""
  jobs: int
  finished: int
  walking: int
  lanes: int
  compile_s: float
  wall_s: float
  occupancy: float


def max_time_s(cfg: ProtocolConfig, subjects: Sequence[Subject], protocol_params=None) -> float:
  """Simulated-time bound: zero-torque phase, ramp, the cap, and one window of slack, rounded up
  to 60 s so that nearby populations share a compile."""
  stride = max(max(s.stride_s, s.stride_after_event_s) for s in subjects) * 1.3
  pp = protocol_params or [cfg.traced()]
  zt = max(float(p.zero_torque_s) for p in pp)
  cap = max(float(p.max_assist_s) for p in pp)
  wc = max(int(p.window_cycles) for p in pp)
  t = zt + (cfg.ramp_cycles + 2 * wc + 2) * stride + cap
  return float(60.0 * math.ceil(t / 60.0))


def check_devices(cfg: ProtocolConfig) -> None:
  """Raises ValueError (one line, before anything compiles) for a personalizer that cannot run on
  the devices JAX has: one marked `one_cpu_device` (Bayesian optimization) on several CPU devices,
  and methods as lanes of one loop marked `gpu_only` (`personalizers.Lanes`) on a CPU."""
  p = cfg.personalizer
  if getattr(p, "gpu_only", False) and jax.default_backend() == "cpu":
    raise ValueError(f"protocol.personalizer: {', '.join(m.name for m in p.members)} as lanes of one loop "
                     "run on a GPU only (two methods' batched LAPACK solves at once hang XLA:CPU); "
                     "on a CPU run them one after another (study.compute without methods=True)")
  if getattr(p, "one_cpu_device", False) and jax.default_backend() == "cpu" and jax.device_count() > 1:
    raise ValueError(f"protocol.personalizer: {p.name} runs on one CPU device only, not {jax.device_count()} "
                     f"(jaxlib's batched LAPACK solves deadlock XLA:CPU's thread pool); "
                     f"set {runtime.HOST_DEVICES_ENV}=1, use a GPU or another personalizer "
                     f"(e.g. [protocol] personalizer = \"lspi\"; {p.name} is hipexo run's default)")


def prepare(subjects, cfg: ProtocolConfig, seed: int = 0, exo=None, ctrl=None,
            protocol_params=None, built=None, subject_ids=None) -> batch_lib.SubjectBatch:
  """The `SubjectBatch` for `run_batch`: per subject `protocol_params` (default: `cfg.traced()`
  for all)."""
  check_devices(cfg)
  pp = list(protocol_params or [cfg.traced()] * len(subjects))
  return batch_lib.build(subjects, seed, exo, ctrl, subject_ids, protocol=pp, built=built)


_NESTED = ("records", "assisted", "zero_torque", "personalizer")


def flatten_fields() -> tuple:
  """The names `flatten` gives the protocol's own outputs (the personalizer's come on top)."""
  names = [f"rec_{f.name}" for f in dataclasses.fields(protocol.Records)]
  names += [f"{part}_{f.name}" for part in ("assisted", "zero_torque") for f in dataclasses.fields(metrics.CycleMetrics)]
  return tuple(names + [f.name for f in dataclasses.fields(protocol.TrialResult) if f.name not in _NESTED])


def flatten(out: protocol.TrialResult, n: int) -> dict:
  """A TrialResult as flat NumPy arrays of the first `n` lanes: records as `rec_<field>`, the
  cycle metrics as `assisted_<field>` / `zero_torque_<field>`, the personalizer's own by name."""
  flat = {f"rec_{k}": v for k, v in vars(out.records).items()}
  for part in ("assisted", "zero_torque"):
    flat.update({f"{part}_{k}": v for k, v in vars(getattr(out, part)).items()})
  flat.update({k: v for k, v in vars(out).items() if k not in _NESTED})
  clash = set(flat) & set(out.personalizer)
  if clash:
    raise ValueError(f"personalizer report: names {sorted(clash)} are the protocol's own")
  flat.update(out.personalizer)
  return {k: sharding.to_host(v)[:n] for k, v in flat.items()}


def run(subjects: Sequence[Subject], cfg: ProtocolConfig | None = None, seed: int = 0,
        exo=None, ctrl=None, protocol_params: Sequence[protocol.ProtocolParams] | None = None,
        built=None, subject_ids=None, progress=None) -> dict:
  """Runs the protocol for every subject; subject i uses stream fold_in(key(seed), subject_ids[i])
  (default ids 0..N-1). In segments (`run_segments`), with `progress(Progress)` after each.

  A personalizer whose parameters are per subject (`subject_params`, e.g. the oracle's landscape)
  gets them here unless `protocol_params` are given. Returns NumPy arrays with a leading subject
  axis (`flatten`; records are (subject, action update)).
  """
  cfg = cfg or ProtocolConfig()
  per_subject = getattr(cfg.personalizer, "subject_params", None)
  if protocol_params is None and per_subject is not None:  # e.g. the oracle's measured landscapes
    ids = list(range(len(subjects))) if subject_ids is None else [int(i) for i in subject_ids]
    protocol_params = [cfg.traced().replace(personalizer=q) for q in per_subject(subjects, ids, seed, cfg)]
  b = prepare(subjects, cfg, seed, exo, ctrl, protocol_params, built, subject_ids)
  out = run_segments(b, cfg, max_time_s(cfg, subjects, protocol_params), len(subjects), progress)
  return flatten(out, len(subjects))
