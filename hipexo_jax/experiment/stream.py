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


# The wearers whose loop gives every lane the same bits at any width (docs/throughput.md: the
# tracked human's, since the YNNPACK fix). The walker's does not (a walk's last bits depend on the
# width it is compiled at, `walker_tune.checked_gains`), and a loop compacts at the end of a segment
# sized by wall time, so a compacting walker run did not repeat itself (8 adults run twice gave
# different assisted arrays; docs/walker.md): it compacts only in a process whose walker is width-
# invariant (`runtime.walker_width_invariant`: on a CPU without FMA).
WIDTH_INVARIANT_HUMANS = ("tracked",)


def width_invariant(human: str) -> bool:
  """Whether `human`'s loop gives every lane the same bits at any width in this process."""
  return human in WIDTH_INVARIANT_HUMANS or (human == "walker" and runtime.walker_width_invariant())


def compact_default(cfg: ProtocolConfig | None = None) -> float | None:
  """The compaction threshold: None for a protocol whose wearer's loop is not `width_invariant`;
  else $HIPEXO_COMPACT_AT if set (a fraction in (0, 1), or "off"), else the backend's
  (`COMPACT_AT`), None where it does not pay. For those wearers compaction never changes a result,
  only the wall time, so it is a setting of the machine, not of the study (no fingerprint holds it)."""
  if cfg is not None and not width_invariant(cfg.human):
    return None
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
# The GPU row: one H100, `hipexo bench --subjects N --seconds 1.0` (the full stack, 1,000 steps,
# best of 3; results/gpu_cost_h100/, docs/measurements.md), 4.1 × 10⁶, 1.9 × 10⁷ and 3.2 × 10⁷
# subject-steps/s at 1,024, 8,192 and 32,768 lanes: below 1,024 a step costs about what it costs
# there (`relative_cost` holds the first row's value below the table).
STEP_US = {"cpu": ((1, 83.0), (2, 100.7), (4, 147.9), (6, 174.0), (8, 234.7), (12, 234.0), (16, 378.4), (24, 486.0),
                   (32, 353.2), (48, 848.0), (64, 867.9)),
           "gpu": ((1024, 247.6), (8192, 421.1), (32768, 1023.3))}
STEPS_PER_S = round(1.0 / next(f.default for f in dataclasses.fields(sim.SimParams) if f.name == "dt"))  # 1 kHz


@functools.lru_cache(maxsize=4096)
def relative_cost(width: int) -> float:
  """A loop-second's wall time at `width` lanes relative to any other width's (log-log
  interpolation of `STEP_US` for the backend; the first row's below the table, proportional to the
  lanes past it, and 1 everywhere where the backend has none)."""
  table = STEP_US.get(jax.default_backend())
  if not table:
    return 1.0
  w, us = np.array(table, float).T
  x = float(np.clip(width, w[0], None))
  if x > w[-1]:
    return float(us[-1] * x / w[-1])
  return float(np.exp(np.interp(np.log(x), np.log(w), np.log(us))))


def modelled_wall_s(width: int, n: int, mean_s: float, longest_s: float) -> float:
  """Wall time (s) of `n` subjects streamed through `width` lanes on this backend, from the step
  cost (`relative_cost`, µs per step at that width; `STEP_US`) and the subjects' simulated times: while
  subjects are queued the lanes stay busy (measured 98-99 %; docs/throughput.md), so the stream
  walks n / width subjects' mean time `mean_s` per lane, then its tail, the longest subject's
  remainder (`longest_s` - `mean_s`), with most lanes idle; `width` >= n walks everyone at once, for
  the longest. A model for choosing a width, not a measurement."""
  if width >= n:
    return relative_cost(n) * 1e-6 * STEPS_PER_S * longest_s
  return relative_cost(width) * 1e-6 * STEPS_PER_S * (n / width * mean_s + max(longest_s - mean_s, 0.0))


def best_width(n: int, mean_s: float, longest_s: float) -> int | None:
  """The stream's width for `n` subjects on this backend that `modelled_wall_s` finds fastest, among
  the powers of two inside the backend's measured `STEP_US` widths and `n` itself (everyone at
  once, where that is inside them or below); None where the backend has no table."""
  table = STEP_US.get(jax.default_backend())
  if not table:
    return None
  lo, hi = table[0][0], table[-1][0]
  cands = [w for w in (2 ** k for k in range(31)) if lo <= w <= hi and w < n] + ([n] if n <= hi else [])
  if not cands:
    cands = [lo]
  return min(cands, key=lambda w: (modelled_wall_s(w, n, mean_s, longest_s), w))


def schedule(compile_s: float = 0.0, compact: float | None | str = "default",
             cfg: ProtocolConfig | None = None) -> progress_lib.Schedule:
  """The ETA's model of how `stream` compacts on this backend for `cfg`'s wearer (`core.progress.Schedule`)."""
  compact = compact_default(cfg) if compact == "default" else compact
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
  jobs, compact = list(jobs), _checked_compact(compact, cfg)
  if not jobs:
    raise ValueError("jobs: need at least one")
  if checkpoint is not None and (job_keys is None or len(job_keys) != len(jobs)):
    raise ValueError("job_keys: one per job is needed with a checkpoint")
  saved = inflight.load(checkpoint, job_keys) if checkpoint is not None else None
  jobs, order, on_done = _resumed_order(jobs, saved, job_keys, on_done)
  lanes = int(min(lanes, len(jobs)))
  refill = int(max(1, min(refill or max(1, lanes // 4), lanes)))
  static = cfg.static()
  pp = lambda js: [j[2] if j[2] is not None else cfg.traced() for j in js]
  build = lambda js: trials.prepare([j[0] for j in js], cfg, seed, protocol_params=pp(js),
                                    subject_ids=[j[1] for j in js])
  bound_s = trials.max_time_s(cfg, [j[0] for j in jobs], pp(jobs))
  t0 = time.perf_counter()
  st, restored = _restore(saved, jobs, lanes, build, static, bound_s)
  lanes = st.width if restored else lanes
  with interrupt.Deferred() as intr:  # a Ctrl-C is taken between segments
    _first_advance(st, static)  # compiled here; a restored loop's lanes run no block
    intr.check()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    idle = list(np.flatnonzero(st.job_of < 0)) if restored else []  # restored stopped lanes: refilled
    block_s = sim.BLOCK_STEPS * st.b.sim.dt
    step = segments.first_step(block_s, st.total)
    acc = _Account(widths=[st.width])
    job_t, job_running = np.zeros(len(jobs)), np.ones(len(jobs), bool)  # each job's simulated time; still walking
    try:
      while True:
        done, ended_s, seg_wall, seg_width = _segment(st, acc, step, static, len(jobs), job_t, job_running)
        if done.any():
          _hand_over(st, acc, done, on_done, static)
        intr.check()  # after the finished subjects are handed over, before the refill's dispatch
        free, idle = list(np.flatnonzero(done)) + idle, []
        _refill(st, free, jobs, refill, build, static)
        if compact is not None:
          _compact(st, acc, compact, len(jobs), static)
        walking = st.job_of >= 0
        if progress is not None:
          progress(StreamProgress(
              jobs=len(jobs), finished=acc.finished, walking=int(walking.sum()), lanes=lanes, compile_s=compile_s,
              wall_s=time.perf_counter() - t0, occupancy=acc.busy / max(acc.spent, 1), queued=len(jobs) - st.queued,
              loop_s=acc.loop_s, walking_s=st.t[walking & (st.blocks > 0)].tolist(), ended_s=ended_s,
              bound_s=bound_s, width=st.width, segment_wall_s=seg_wall, segment_loop_s=step * block_s,
              job_time_s=job_t.copy(), job_running=job_running.copy(), compactions=len(acc.widths) - 1,
              compact_s=acc.compact_s, segment_width=seg_width))
        if acc.finished == len(jobs):
          break
        step = segments.next_step(seg_wall / step, st.total)
    except KeyboardInterrupt:
      if checkpoint is not None and (st.job_of >= 0).any():
        inflight.save(checkpoint, static, st.loop, [job_keys[order[j]] if j >= 0 else "" for j in st.job_of],
                      st.blocks, st.total)
      raise
    if checkpoint is not None:
      inflight.remove(checkpoint)
    return acc.stats(lanes, compile_s, time.perf_counter() - t0)


def _resumed_order(jobs: list, saved, job_keys, on_done):
  """A resumed stream's jobs: the saved lanes' first, in lane order, the rest queued behind them;
  `order[i]` is this run's job i's index in the caller's list, and `on_done` is told the caller's
  indices. Without a checkpoint, all as given."""
  order = np.arange(len(jobs))
  if saved is None:
    return jobs, order, on_done
  at = {k: i for i, k in enumerate(job_keys)}
  held = [at[k] for k in saved["lane_keys"] if k]
  order = np.array(held + sorted(set(range(len(jobs))) - set(held)))
  caller_done = on_done
  return [jobs[i] for i in order], order, None if on_done is None else (lambda idx, r: caller_done(order[idx], r))


@dataclasses.dataclass
class _Lanes:
  """A stream's loop between segments: the batch `b` and loop state, the job each lane walks
  (`job_of`, -1: none), its blocks run and simulated time, the width (lanes plus device padding),
  the jobs given a lane so far (`queued`) and the loop's bound in blocks."""
  b: object
  loop: object
  job_of: np.ndarray
  blocks: np.ndarray
  t: np.ndarray
  width: int
  queued: int
  total: int


@dataclasses.dataclass
class _Account:
  """A stream's counts: segments, lane-blocks on a walking subject (`busy`) of those computed
  (`spent`), the same while jobs were queued, subjects finished, simulated loop time, widths run
  and the compactions' wall time."""
  widths: list
  segments: int = 0
  busy: int = 0
  spent: int = 0
  busy_q: int = 0
  spent_q: int = 0
  finished: int = 0
  loop_s: float = 0.0
  compact_s: float = 0.0

  def stats(self, lanes: int, compile_s: float, wall_s: float) -> StreamStats:
    return StreamStats(lanes, self.segments, compile_s, wall_s, self.busy / max(self.spent, 1),
                       self.busy_q / self.spent_q if self.spent_q else float("nan"), tuple(self.widths),
                       self.compact_s, self.spent)


def _checked_compact(compact, cfg: ProtocolConfig | None = None):
  """The compaction threshold: "default" `compact_default(cfg)`; a fraction in (0, 1) or None,
  else an error."""
  if compact == "default":
    compact = compact_default(cfg)
  if compact is not None and not (isinstance(compact, (int, float)) and 0 < compact < 1):
    raise ValueError(f"compact={compact!r} is not allowed: a fraction in (0, 1), or None for never")
  return compact


def _restore(saved, jobs, lanes: int, build, static, bound_s: float) -> tuple[_Lanes, bool]:
  """The loop's first lanes: a checkpoint's saved lanes (stopped ones padded with the first job,
  a wider loop than the saved one filled with queued jobs) where one is given and its batch
  fits, else the first `lanes` jobs. Returns (the lanes, whether restored)."""
  restored = lane_job = None
  if saved is not None:  # the held jobs are this run's first, in lane order
    n_held = sum(bool(k) for k in saved["lane_keys"])
    rank = np.cumsum([bool(k) for k in saved["lane_keys"]]) - 1
    held_lanes = [int(r) if k else -1 for r, k in zip(rank, saved["lane_keys"])]
    more = max(0, min(lanes, len(jobs)) - len(held_lanes))
    lane_job = held_lanes + list(range(n_held, n_held + more))
    b = build([jobs[j if j >= 0 else 0] for j in lane_job])
    if b.size == len(lane_job):
      restored = inflight.restore(saved, static, trials.start_batch(b, cfg=static))
  if restored is None:
    b = build(jobs[:lanes])
  total = protocol.max_blocks(bound_s, b.sim.dt)
  job_of, blocks = np.full(b.size, -1), np.zeros(b.size, np.int64)
  if restored is not None:
    job_of[:] = lane_job
    blocks[:len(saved["blocks"])] = saved["blocks"]
    return _Lanes(b, restored, job_of, blocks, np.zeros(b.size), b.size, n_held + more,
                  max(total, saved["total"])), True
  job_of[:lanes] = np.arange(lanes)
  return _Lanes(b, trials.start_batch(b, cfg=static), job_of, blocks, np.zeros(b.size), b.size, lanes, total), False


def _first_advance(st: _Lanes, static):
  """The loop advanced to where its lanes stand (no block run): its compile, and each lane's time."""
  st.loop, blocks, t, alive = trials.advance_batch(st.b, st.loop, jnp.asarray(st.blocks, jnp.int32), cfg=static)
  jax.block_until_ready(alive)
  st.blocks, st.t = np.asarray(blocks).astype(np.int64), np.asarray(t)


def _segment(st: _Lanes, acc: _Account, step: int, static, n_jobs: int, job_t, job_running):
  """One segment: every walking lane `step` blocks further (at most to the bound), counted, and
  each walking job's simulated time (`job_t`) and whether it still walks (`job_running`) updated.
  Returns (the lanes whose subject stopped in it, their end times, its wall time, its width)."""
  active = st.job_of >= 0
  until = np.where(active, np.minimum(st.blocks + step, st.total), st.blocks)
  ts = time.perf_counter()
  st.loop, blk, t, alive = trials.advance_batch(st.b, st.loop, jnp.asarray(until, jnp.int32), cfg=static)
  blk, alive, st.t = np.asarray(blk).astype(np.int64), np.asarray(alive), np.asarray(t)
  seg_wall = time.perf_counter() - ts
  acc.segments += 1
  acc.loop_s += step * sim.BLOCK_STEPS * st.b.sim.dt
  ran = int((blk - st.blocks)[active].sum())
  acc.busy += ran
  acc.spent += int(step * st.width)
  if st.queued < n_jobs:
    acc.busy_q, acc.spent_q = acc.busy_q + ran, acc.spent_q + int(step * st.width)
  st.blocks = blk
  done = active & (~alive | (st.blocks >= st.total))
  job_t[st.job_of[active]] = st.t[active]
  job_running[st.job_of[done]] = False
  return done, st.t[done].tolist(), seg_wall, st.width


def _hand_over(st: _Lanes, acc: _Account, done, on_done, static):
  """The stopped lanes' results to `on_done` (their jobs' indices, flat arrays); the lanes freed."""
  r = trials.flatten(trials.finish_batch(st.loop, cfg=static), st.width)
  idx = np.flatnonzero(done)
  if on_done is not None:
    on_done(st.job_of[idx].copy(), {k: v[idx] for k, v in r.items()})
  acc.finished += len(idx)
  st.job_of[idx] = -1


def _refill(st: _Lanes, free: list, jobs: list, refill: int, build, static):
  """Queued jobs into the `free` lanes, `refill` lanes per call (one compiled shape)."""
  while free and st.queued < len(jobs):
    take, free = free[:refill], free[refill:]
    take = take[:len(jobs) - st.queued]
    new = jobs[st.queued:st.queued + len(take)]
    nb = build(batch_lib.pad(new, refill))  # one jit signature: see model.stack_models
    nl = trials.start_batch(nb, cfg=static)
    dest = np.full(nb.size, st.width)  # padding entries: dropped
    dest[:len(take)] = take
    st.b, st.loop = _put_lanes(st.b, st.loop, nb, nl, jnp.asarray(dest))
    st.job_of[take] = np.arange(st.queued, st.queued + len(take))
    st.blocks[take] = 0
    st.queued += len(take)


def _compact(st: _Lanes, acc: _Account, compact: float, n_jobs: int, static):
  """Once nothing is queued and at most `compact` of the lanes walk: the walking lanes gathered
  into a narrower loop (`compacted_width`), padded with stopped ones (at their bound: idle), and
  the new width's loop compiled here (no lane runs a block), not in the next segment's time."""
  walking = st.job_of >= 0
  if not (st.queued == n_jobs and 0 < walking.sum() <= compact * st.width):
    return
  new_width = compacted_width(int(walking.sum()), st.width, jax.device_count())
  if new_width >= st.width:
    return
  tc = time.perf_counter()
  keep = np.concatenate([np.flatnonzero(walking), np.flatnonzero(~walking)])[:new_width]
  st.b, st.loop = _take_lanes(st.b, st.loop, jnp.asarray(keep))
  st.job_of, st.blocks, st.width, st.t = st.job_of[keep], st.blocks[keep], new_width, st.t[keep]
  st.loop, _, _, _ = trials.advance_batch(st.b, st.loop, jnp.asarray(st.blocks, jnp.int32), cfg=static)
  jax.block_until_ready(st.loop)
  acc.widths.append(st.width)
  acc.compact_s += time.perf_counter() - tc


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
