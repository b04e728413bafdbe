"""Subjects streamed through the lanes of one compiled loop: when a lane's subject stops, the lane
takes the next one between segments, with no recompilation (`stream`); once none is queued and
most lanes have stopped, the walking ones continue on a narrower loop (compaction), so that lanes
that finished stop costing. Each subject's result is the one `trials.run` gives it alone."""

import dataclasses
import functools
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from hipexo_jax.core import interrupt, runtime, segments, sharding
from hipexo_jax.core import progress as progress_lib
from hipexo_jax.experiment import batch as batch_lib, inflight, protocol, trials
from hipexo_jax.experiment.protocol import ProtocolConfig
from hipexo_jax.physics import sim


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


@runtime.jit
def _take_lanes(b: batch_lib.SubjectBatch, loop: protocol.Loop, lanes):
  """`b` and `loop` of only the lanes `lanes` (in that order): the compacted batch. Shared model
  leaves (vmap axis None) stay."""
  take = lambda x: sharding.constrain(x[lanes])
  leaves, treedef = jax.tree.flatten(b.model)
  m = treedef.unflatten([x if ax is None else take(x) for x, ax in zip(leaves, b.axes)])
  rest = jax.tree.map(take, (b.sim, b.keys, b.protocol))
  return dataclasses.replace(b, model=m, sim=rest[0], keys=rest[1], protocol=rest[2]), jax.tree.map(take, loop)


# Compaction (module docstring of `stream`): the walking fraction of the lanes at or under which,
# with nothing queued, the loop continues on fewer lanes. Per backend: on the 2-core CPU a step's
# cost falls with the lanes (`STEP_US`), so the tail of a run is cheaper on fewer lanes, for one
# compile of each smaller width; on a GPU a step costs about the same at 3 or 1,024 lanes
# (docs/throughput.md), so there it would only add compiles.
COMPACT_AT = {"cpu": 0.5}
COMPACT_MIN_WIDTH = 8  # a loop narrower than this is not compacted: its compile would cost more than it saves


def compact_default() -> float | None:
  """The compaction threshold: $HIPEXO_COMPACT_AT if set (a fraction in (0, 1), or "off"), else
  the backend's (`COMPACT_AT`), None where it does not pay. Compaction never changes a result,
  only the wall time, so it is a setting of the machine, not of the study (no fingerprint holds it)."""
  text = os.environ.get("HIPEXO_COMPACT_AT")
  if text is None or text == "":
    return COMPACT_AT.get(jax.default_backend())
  if text.strip().lower() == "off":
    return None
  try:
    value = float(text)
  except ValueError:
    value = None
  if value is None or not 0 < value < 1:
    raise ValueError(f"HIPEXO_COMPACT_AT={text!r} is not allowed: a fraction in (0, 1), or off")
  return value


# A full-stack step's wall time against the loop's lanes on this project's 2-core CPU (µs per
# step of the whole loop; `hipexo bench --subjects N --seconds 1.0`, muscles included, the best of 3
# repeats; 1-4, 8, 16, 32, 64 lanes measured 2026-12-21 at e9e6573+, 6, 12, 24, 48 the same day in an
# earlier set; docs/throughput.md has 2026-12-20's table too, when the machine ran ~2× faster at
# 1-4 lanes and the curve had another shape): the ETA's cost of a loop-second at a width it has not
# run at yet, and why compaction pays here (a loop of 6 lanes costs a fifth of one of 48). The curve
# is XLA's: past 16 lanes it spreads a step over both cores, at some widths better than others.
STEP_US = {"cpu": ((1, 83.0), (2, 100.7), (4, 147.9), (6, 174.0), (8, 234.7), (12, 234.0), (16, 378.4), (24, 486.0),
                   (32, 353.2), (48, 848.0), (64, 867.9))}
STEPS_PER_S = round(1.0 / next(f.default for f in dataclasses.fields(sim.SimParams) if f.name == "dt"))  # 1 kHz


@functools.lru_cache(maxsize=4096)
def relative_cost(width: int) -> float:
  """A loop-second's wall time at `width` lanes relative to any other width's (log-log
  interpolation of `STEP_US` for the backend; proportional to the lanes past the table, and 1
  everywhere where the backend has none: a GPU's step costs about the same at any width)."""
  table = STEP_US.get(jax.default_backend())
  if not table:
    return 1.0
  w, us = np.array(table, float).T
  x = float(np.clip(width, w[0], None))
  if x > w[-1]:
    return float(us[-1] * x / w[-1])
  return float(np.exp(np.interp(np.log(x), np.log(w), np.log(us))))


def schedule(compile_s: float = 0.0, compact: float | None | str = "default") -> progress_lib.Schedule:
  """The ETA's model of how `stream` compacts on this backend (`core.progress.Schedule`)."""
  compact = compact_default() if compact == "default" else compact
  n = jax.device_count()
  reference = (lambda w: relative_cost(w) * STEPS_PER_S * 1e-6) if STEP_US.get(jax.default_backend()) else None
  return progress_lib.Schedule(width_of=lambda k, w: compacted_width(k, w, n), relative_cost=relative_cost,
                               threshold=compact, compile_s=compile_s, reference_rate=reference)


def compacted_width(walking: int, width: int, n_devices: int = 1) -> int:
  """The width a loop of `width` lanes with `walking` subjects continues on: the smallest of
  width / 2, width / 4, … (each rounded up to a multiple of the device count, halving only loops
  of at least `COMPACT_MIN_WIDTH` lanes) that holds them, so that a run compiles a handful of
  widths; `width` itself when none is smaller."""
  best, w = width, width
  while w >= COMPACT_MIN_WIDTH:
    w = w // 2
    cand = sharding.padded_size(max(w, 1), n_devices)
    if cand < best and cand >= walking:
      best = cand
    if cand < walking:
      break
  return best


@dataclasses.dataclass(frozen=True)
class StreamStats:
  """What a streamed run did: lanes, segments, and the lane occupancy (lane-blocks spent on a
  subject still walking, of all lane-blocks while subjects were queued or walking: the work
  efficiency); `widths`: the loop's widths in order (more than one where it compacted)."""
  lanes: int
  segments: int
  compile_s: float
  wall_s: float
  occupancy: float
  occupancy_while_queued: float
  widths: tuple = ()
  compact_s: float = 0.0  # wall time of the compactions (the gathers and each new width's compile)
  lane_blocks: int = 0  # lane-blocks computed (`occupancy` of them on a subject still walking)


def stream(jobs, cfg: ProtocolConfig, lanes: int, seed: int = 0, on_done=None, progress=None,
           refill: int | None = None, compact: float | None | str = "default", checkpoint=None, job_keys=None):
  """Streams `jobs` through `lanes` lanes of one compiled loop: when a lane's subject stops, the
  lane takes the next job between segments, with no recompilation. A job is (subject, subject_id,
  traced ProtocolParams or None); each job's result is the one `run` gives it alone (its stream
  and parameters are its own, and nothing in a subject's computation reads another lane).

  Compaction: once nothing is queued and at most a fraction `compact` of the lanes still walk,
  the walking lanes' state is gathered into a loop of fewer lanes (`compacted_width`: halvings,
  each width compiled once), so that the tail of a run stops paying for the lanes that are done;
  a subject's results stay its own, bit for bit (tests/test_stream.py). `compact`: the threshold
  in (0, 1), None for never, "default" for the backend's (`compact_default`).

  `on_done(job_indices, results)`: called with each group of finished jobs (flat NumPy arrays,
  `flatten`'s names, one row per job). `refill`: lanes replaced per call (default lanes // 4, one
  compile). Returns `StreamStats`.

  `checkpoint` (a path) with `job_keys` (one string per job, naming it across runs): when the run
  is interrupted (Ctrl-C, or `timeout -s INT`), the walking lanes' state is saved there
  (`inflight`) before the interrupt leaves; a later call with the same checkpoint takes those
  subjects up where they stood (in a loop of the saved width, or of `lanes` where that is wider,
  queued jobs filling the rest), each still with the result it gets alone, and removes the file
  once every job has finished."""
  jobs = list(jobs)
  if not jobs:
    raise ValueError("jobs: need at least one")
  if checkpoint is not None and (job_keys is None or len(job_keys) != len(jobs)):
    raise ValueError("job_keys: one per job is needed with a checkpoint")
  saved = inflight.load(checkpoint, job_keys) if checkpoint is not None else None
  order = np.arange(len(jobs))  # this run's job i is the caller's order[i]
  if saved is not None:  # the saved lanes' jobs first, in lane order; the rest queue behind them
    at = {k: i for i, k in enumerate(job_keys)}
    held = [at[k] for k in saved["lane_keys"] if k]
    order = np.array(held + sorted(set(range(len(jobs))) - set(held)))
    jobs = [jobs[i] for i in order]
    if on_done is not None:
      caller_done = on_done
      on_done = lambda idx, r: caller_done(order[idx], r)
  if compact == "default":
    compact = compact_default()
  if compact is not None and not (isinstance(compact, (int, float)) and 0 < compact < 1):
    raise ValueError(f"compact={compact!r} is not allowed: a fraction in (0, 1), or None for never")
  lanes = int(min(lanes, len(jobs)))
  refill = int(max(1, min(refill or max(1, lanes // 4), lanes)))
  static = cfg.static()
  pp = lambda js: [j[2] if j[2] is not None else cfg.traced() for j in js]
  build = lambda js: trials.prepare([j[0] for j in js], cfg, seed, protocol_params=pp(js),
                             subject_ids=[j[1] for j in js])
  bound_s = trials.max_time_s(cfg, [j[0] for j in jobs], pp(jobs))
  t0 = time.perf_counter()
  restored = None
  if saved is not None:  # the saved lanes first (stopped ones padded with the first job), then new ones
    n_held = len(held)  # the held jobs are this run's first, in lane order
    rank = np.cumsum([bool(k) for k in saved["lane_keys"]]) - 1
    held_lanes = [int(r) if k else -1 for r, k in zip(rank, saved["lane_keys"])]
    more = max(0, min(lanes, len(jobs)) - len(held_lanes))  # a wider loop than the saved one: queued jobs fill it
    lane_job = held_lanes + list(range(n_held, n_held + more))
    b = build([jobs[j if j >= 0 else 0] for j in lane_job])
    if b.size == len(lane_job):
      restored = inflight.restore(saved, static, trials.start_batch(b, cfg=static))
    if restored is None:
      b = build(jobs[:lanes])
  else:
    b = build(jobs[:lanes])
  total = protocol.max_blocks(bound_s, b.sim.dt)
  block_s = sim.BLOCK_STEPS * b.sim.dt
  width = b.size  # lanes plus device padding
  job_of = np.full(width, -1)
  if restored is not None:
    total = max(total, saved["total"])
    job_of[:] = lane_job
    lanes = width
    queued = n_held + more
  else:
    job_of[:lanes] = np.arange(lanes)
    queued = lanes
  with interrupt.Deferred() as intr:  # a Ctrl-C is taken between segments
    loop = restored if restored is not None else trials.start_batch(b, cfg=static)
    start_blocks = np.zeros(width, np.int64)
    if restored is not None:
      start_blocks[:len(saved["blocks"])] = saved["blocks"]
    loop, blocks, t, alive = trials.advance_batch(b, loop, jnp.asarray(start_blocks, jnp.int32), cfg=static)
    jax.block_until_ready(alive)  # compiled here; a restored loop's lanes run no block
    intr.check()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    blocks, t = np.asarray(blocks).astype(np.int64), np.asarray(t)
    idle = list(np.flatnonzero(job_of < 0)) if restored is not None else []  # restored stopped lanes: refilled
    step = segments.first_step(block_s, total)
    n_segments, busy, spent, busy_q, spent_q = 0, 0, 0, 0, 0
    finished, loop_s = 0, 0.0
    widths, compact_s = [width], 0.0
    job_t, job_running = np.zeros(len(jobs)), np.ones(len(jobs), bool)  # each job's simulated time; still walking
    try:
      while True:
        active = job_of >= 0
        until = np.where(active, np.minimum(blocks + step, total), blocks)
        ts = time.perf_counter()
        loop, blk, t, alive = trials.advance_batch(b, loop, jnp.asarray(until, jnp.int32), cfg=static)
        blk, alive, t = np.asarray(blk).astype(np.int64), np.asarray(alive), np.asarray(t)
        seg_wall, seg_width = time.perf_counter() - ts, width
        n_segments += 1
        loop_s += step * block_s
        ran = blk - blocks
        busy += int(ran[active].sum())
        spent += int(step * width)
        if queued < len(jobs):
          busy_q, spent_q = busy_q + int(ran[active].sum()), spent_q + int(step * width)
        blocks = blk
        done = active & (~alive | (blocks >= total))
        ended_s = t[done].tolist()
        job_t[job_of[active]] = t[active]
        job_running[job_of[done]] = False
        if done.any():
          r = trials.flatten(trials.finish_batch(loop, cfg=static), width)
          idx = np.flatnonzero(done)
          if on_done is not None:
            on_done(job_of[idx].copy(), {k: v[idx] for k, v in r.items()})
          finished += len(idx)
          job_of[idx] = -1
        intr.check()  # after the finished subjects are handed over, before the refill's dispatch
        free, idle = list(np.flatnonzero(done)) + idle, []
        while free and queued < len(jobs):  # refill, `refill` lanes per call (one compiled shape)
          take, free = free[:refill], free[refill:]
          take = take[:len(jobs) - queued]
          new = jobs[queued:queued + len(take)]
          nb = build(batch_lib.pad(new, refill))  # one jit signature: see model.stack_models
          nl = trials.start_batch(nb, cfg=static)
          dest = np.full(nb.size, width)  # padding entries: dropped
          dest[:len(take)] = take
          b, loop = _put_lanes(b, loop, nb, nl, jnp.asarray(dest))
          job_of[take] = np.arange(queued, queued + len(take))
          blocks[take] = 0
          queued += len(take)
        walking = job_of >= 0
        if compact is not None and queued == len(jobs) and 0 < walking.sum() <= compact * width:
          new_width = compacted_width(int(walking.sum()), width, jax.device_count())
          if new_width < width:  # gather the walking lanes, padded with stopped ones (at their bound: idle)
            tc = time.perf_counter()
            keep = np.concatenate([np.flatnonzero(walking), np.flatnonzero(~walking)])[:new_width]
            b, loop = _take_lanes(b, loop, jnp.asarray(keep))
            job_of, blocks, width = job_of[keep], blocks[keep], new_width
            # the new width's loop compiled here (no lane runs a block), not in the next segment's time
            loop, _, _, _ = trials.advance_batch(b, loop, jnp.asarray(blocks, jnp.int32), cfg=static)
            jax.block_until_ready(loop)
            t = t[keep]
            widths.append(width)
            walking = job_of >= 0
            compact_s += time.perf_counter() - tc
        if progress is not None:
          progress(StreamProgress(len(jobs), finished, int(walking.sum()), lanes, compile_s, time.perf_counter() - t0,
                                  busy / max(spent, 1), len(jobs) - queued, loop_s, t[walking & (blocks > 0)].tolist(),
                                  ended_s, bound_s, width, seg_wall, step * block_s, job_t.copy(), job_running.copy(),
                                  len(widths) - 1, compact_s, seg_width))
        if finished == len(jobs):
          break
        step = segments.next_step(seg_wall / step, total)
    except KeyboardInterrupt:
      if checkpoint is not None and (job_of >= 0).any():
        inflight.save(checkpoint, static, loop, [job_keys[order[j]] if j >= 0 else "" for j in job_of],
                      blocks, total)
      raise
    if checkpoint is not None:
      inflight.remove(checkpoint)
    return StreamStats(lanes, n_segments, compile_s, time.perf_counter() - t0, busy / max(spent, 1),
                       busy_q / spent_q if spent_q else float("nan"), tuple(widths), compact_s, spent)


@dataclasses.dataclass(frozen=True)
class StreamProgress:
  """Where a streamed run stands after a segment."""
  jobs: int
  finished: int
  walking: int
  lanes: int
  compile_s: float
  wall_s: float  # since the compile
  occupancy: float
  queued: int = 0  # jobs not yet given a lane
  loop_s: float = 0.0  # simulated time the loop has run (s): its segments' blocks
  walking_s: tuple = ()  # the walking lanes' subjects' simulated times, s
  ended_s: tuple = ()  # the end times of the subjects that stopped in this segment, s
  bound_s: float = 0.0  # the loop's bound of simulated time per subject, s
  width: int = 0  # the loop's lanes now (fewer than `lanes` once compacted)
  segment_wall_s: float = 0.0  # the last segment's wall time (its loop, not the host's work after it)
  segment_loop_s: float = 0.0  # and its simulated time
  job_time_s: tuple = ()  # every job's simulated time so far (0 while queued), s
  job_running: tuple = ()  # and whether it has not stopped
  compactions: int = 0  # compactions so far and their wall time (the gathers, each new width's compile)
  compact_s: float = 0.0
  segment_width: int = 0  # the width the last segment ran at (`width` is the one the loop continues on)

  def as_progress(self) -> progress_lib.Progress:
    """The same as a chunk's `core.progress.Progress` (every job a subject of one loop), for a
    `StudyBar`."""
    return progress_lib.Progress(self.jobs, self.compile_s, self.wall_s, np.asarray(self.job_time_s),
                                 np.asarray(self.job_running), self.bound_s, self.finished == self.jobs, self.width,
                                 self.segment_wall_s, self.segment_loop_s, self.compactions, self.compact_s,
                                 self.segment_width or None)
