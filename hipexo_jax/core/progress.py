"""Progress of a study in subjects finished, with an ETA built from the subjects' own end times.

A study's loops run in segments (`segments.drive`); after each segment a bar learns every
subject's simulated time and whether it still walks. The bar counts subjects finished (of all of
the run), shows how many are walking, how many have stopped and the compile apart from the
running, and an ETA (`Eta`) that does not extrapolate a rate of chunks: it estimates each
subject's end from the end times of the subjects that have stopped (a Kaplan-Meier estimate in
simulated time, the loop's bound holding every subject not yet seen to stop), turns the run's
still-owed simulated time into wall time at the loop's measured rate at its current width, and
adds each remaining chunk's measured start-up. Where a loop compacts as its subjects stop
(`experiment.stream`), the `Schedule` it is given says how: the widths it will narrow to, a
loop-second's cost at each width relative to the current one (the measured step-cost table), and
one compile for each width not yet compiled; Monte Carlo over the end times gives the wall time
of that schedule (the draws' 0.75 quantile). A width that has not yet run 10 simulated seconds
takes the rate of the width measured longest, scaled by the table; a width's rate counts the host's
work between segments, not a compaction's. A fixed allowance for what follows the last chunk
(`finish_s`) is scaled by how much slower than the table's machine the loop runs. Chunks running
at once on a cluster's workers have one `ClusterBar`. `HIPEXO_ETA_TRACE` records a bar's calls for
`sims/eta_check.py --replay`. Written to stderr through tqdm, which is silent when stderr is not a
terminal; the command line turns it off with `--json` (and the study scripts with `--quiet`);
`HIPEXO_PROGRESS=1` shows it on a non-terminal too (a log), every 10 s at most. Results never
depend on it.
"""

import dataclasses
import os
import time

import numpy as np


@dataclasses.dataclass(frozen=True)
class Progress:
  """Where a batched run stands after a segment (what `trials.run` and `evaluate.simulate` pass to `progress`)."""
  subjects: int
  compile_s: float  # wall time of the first, empty segment: start and compilation (0 when cached)
  wall_s: float  # wall time since the compile
  sim_time_s: object  # (subjects,) each subject's simulated time so far, s
  running: object  # (subjects,) bool: not stopped (at the bound, the run ends anyway)
  max_time_s: float  # the bound of simulated time
  finished: bool = False
  width: int | None = None  # the loop's lanes now, where it may compact (a stream's); None: all the time `subjects`
  segment_wall_s: float | None = None  # the last segment's wall time and its simulated time (a stream's)
  segment_loop_s: float | None = None
  compactions: int = 0  # the loop's compactions so far and their wall time (gathers and new widths' compiles)
  compact_s: float = 0.0
  segment_width: int | None = None  # the width the last segment ran at (None: `width`)

  def as_progress(self) -> "Progress":
    """Itself: every progress record (this, a stream's `StreamProgress`) gives its `Progress`."""
    return self


class Bar:
  """What a run tells its progress bar: the one interface of the study's, the stream's and the
  cluster's bars, a cluster worker's remote bar and the trace around any of them. A chunked run
  calls `chunk_started(lanes)`, then the bar with a progress record (`Progress`, or a stream's
  `StreamProgress`; both give `as_progress()`) after each segment, then `chunk_done()`; a cluster's
  client calls `task_started(j, lanes)`, `task_progress(j, Progress)`, `task_done(j)`; every run
  ends with `close()`. A bar does nothing on the calls it has no use for (these defaults)."""

  def chunk_started(self, lanes: int) -> None:
    pass

  def __call__(self, p) -> None:
    pass

  def chunk_done(self) -> None:
    pass

  def task_started(self, j: int, lanes: int) -> None:
    pass

  def task_progress(self, j: int, p: "Progress") -> None:
    pass

  def task_done(self, j: int) -> None:
    pass

  def close(self) -> None:
    pass


class _Rate:
  """A loop's wall seconds per simulated second at a width: measured at that width once 10
  simulated seconds have run there; before, the rate of the width measured longest, scaled by the
  schedule's cost curve (`Schedule.relative_cost`). Each segment is counted at the width it ran at
  (a stream reports the segment before it compacts, with the width it continues on)."""

  def __init__(self, sched: "Schedule"):
    self.sched, self.by_width = sched, {}

  def update(self, width, seg_wall: float, seg_loop: float):
    acc = self.by_width.setdefault(width, [0.0, 0.0])
    acc[0] += max(seg_wall, 0.0)
    acc[1] += max(seg_loop, 0.0)

  def value(self, width) -> float:
    own = self.by_width.get(width)
    if own is not None and own[1] >= 10.0:
      return own[0] / own[1]
    measured = [(w, a) for w, a in self.by_width.items() if a[1] > 0]
    if not measured:
      return float("nan")
    w, (wall, loop) = max(measured, key=lambda x: x[1][1])
    rc = self.sched.relative_cost
    return wall / loop * (rc(width) / rc(w) if rc is not None else 1.0)


def _count_segment(rate: "_Rate", last: dict, p: "Progress", width: int, loop_t: float):
  """Adds the wall and simulated time since the last report (`last`: its wall, loop time and
  compaction time, updated) to `rate` at the width the segment ran at: the host's work between
  segments included (at a narrow width it is a tenth of the wall), a compaction's gathers and
  compile not (the schedule counts those)."""
  if p.segment_wall_s is not None:
    wall = (p.wall_s - last["wall"]) - (p.compact_s - last["compact"])
    rate.update(p.segment_width or width, max(wall, p.segment_wall_s), p.segment_loop_s)
  else:  # a loop that keeps its width
    rate.update(width, p.wall_s - last["wall"], loop_t - last["loop"])
  last.update(wall=p.wall_s, loop=loop_t, compact=p.compact_s)


class EndTimes:
  """The distribution of subjects' end times (simulated s from their start) seen so far: the
  Kaplan-Meier estimate from the subjects that stopped (events) and those still walking (censored
  at their time), with every subject's end at most `bound_s`, the mass past the last event at the
  bound. `prior`: end times measured on other subjects of the same protocol and personalizer
  (`study.eta_prior`), counted as `prior_weight` subjects in all, so that before anyone has
  stopped the estimate is theirs and the run's own subjects outweigh it as they stop. Without a
  prior and with no event yet every subject runs to the bound: the ETA errs long, not short."""

  def __init__(self, bound_s: float, prior=None, prior_weight: float = 16.0):
    self.bound_s = float(bound_s)
    self.events: list[float] = []
    prior = np.minimum(np.asarray(prior if prior is not None else [], float), self.bound_s)
    self.prior = np.sort(prior)
    self.prior_w = float(prior_weight) / len(prior) if len(prior) else 0.0
    self._cache = None

  def survival(self, censored):
    """(times, S(t) just after each) of the estimate, given the walking subjects' times."""
    ev = np.asarray(self.events, float)
    ce = np.asarray(censored, float)
    key = (len(ev), ce.tobytes())
    if self._cache is not None and self._cache[0] == key:
      return self._cache[1]
    pr, w = self.prior, self.prior_w
    t = np.unique(np.concatenate([ev, pr]))
    # at risk at u: the weight of every time >= u; ending at u: the weight of the events at u
    ev, ce = np.sort(ev), np.sort(ce)  # pr is sorted in __init__
    risk = lambda x, wt: wt * (len(x) - np.searchsorted(x, t, side="left"))
    count = lambda x, wt: wt * (np.searchsorted(x, t, side="right") - np.searchsorted(x, t, side="left"))
    at_risk = risk(ev, 1.0) + risk(ce, 1.0) + risk(pr, w)
    ending = count(ev, 1.0) + count(pr, w)
    s = np.cumprod(1.0 - ending / np.maximum(at_risk, 1e-12))
    self._cache = (key, (t, s))
    return t, s

  def sample(self, rng, n: int, above, censored) -> np.ndarray:
    """`n` end times drawn from the estimate, each above its `above` (an array, or 0)."""
    t, s = self.survival(censored)
    above = np.broadcast_to(np.asarray(above, float), (n,))
    grid = np.concatenate([t, [self.bound_s]])
    cdf = 1.0 - np.concatenate([s, [0.0]])  # F at each event; all mass is placed by the bound
    lo = np.searchsorted(grid, above, side="right")  # F(above): draw from the part of the estimate past it
    f_lo = np.where(lo > 0, cdf[np.maximum(lo - 1, 0)], 0.0)
    u = f_lo + rng.uniform(size=n) * (1.0 - f_lo)
    return np.maximum(grid[np.minimum(np.searchsorted(cdf, u, side="left"), len(grid) - 1)], above)


@dataclasses.dataclass(frozen=True)
class Schedule:
  """How a loop's speed changes as its subjects stop: where it compacts (`width_of(walking,
  width)`: the width it continues on, once nothing is queued and at most `threshold` of its lanes
  walk; None: never), what a loop-second costs at a width relative to another (`relative_cost`), and
  the wall time a width not yet compiled costs once (`compile_s`). Without one a loop keeps its
  speed to the end."""
  width_of: object = None
  relative_cost: object = None
  threshold: float | None = None
  compile_s: float = 0.0
  reference_rate: object = None  # width -> wall s per simulated s where the cost table was measured (None: no table)

  def finish_scale(self, rate: float, width: int) -> float:
    """How much slower than the table's machine this one runs now (the measured `rate` at `width`
    over the table's), within [0.5, 4]: what scales a fixed allowance measured there (the
    assembly after the last chunk); 1 without a table."""
    if self.reference_rate is None or not np.isfinite(rate):
      return 1.0
    return float(np.clip(rate / self.reference_rate(width), 0.5, 4.0))


def loop_wall(finish, width: int, rate: float, sched: Schedule, open_at: float, compiled: set) -> float:
  """Wall time of a loop of `width` lanes whose lanes finish at loop times `finish` (s from now),
  at `rate` wall s per loop s at `width`; past `open_at` (nothing queued) it compacts by `sched`."""
  finish = np.sort(np.asarray(finish, float))
  if not len(finish):
    return 0.0
  if sched.width_of is None or sched.threshold is None:
    return rate * float(finish[-1])
  wall, now, w, k = 0.0, 0.0, width, len(finish)
  base, costs = sched.relative_cost(width), {}
  for f in finish:
    if w not in costs:
      costs[w] = rate * sched.relative_cost(w) / base
    wall += (f - now) * costs[w]
    now, k = f, k - 1
    if now >= open_at and 0 < k <= sched.threshold * w:
      nw = sched.width_of(k, w)
      if nw < w:
        w = nw
        if w not in compiled:
          wall += sched.compile_s
          compiled = compiled | {w}
  return wall


def expected_remaining_s(ends: EndTimes, walking_t, queued: int, lanes: int, chunks_left: list,
                         chunked: bool, rate: float, width: int | None = None, sched: Schedule = Schedule(),
                         compiled: set = frozenset(), draws: int = 200, seed: int = 0, quantile: float = 0.75) -> float:
  """The wall time the run's loops still take (s; the `quantile` of the Monte Carlo draws): the
  current loop (its walking subjects at times `walking_t`, at `rate` wall s per simulated s with `width` lanes now;
  with `queued` more
  streamed through `lanes`) and, for a chunked run, one loop per remaining chunk (`chunks_left`:
  their sizes, each starting at `lanes` lanes). A chunk's loop runs until its last subject stops,
  a stream's until its last lane does; each compacts as `sched` says (`compiled`: the widths that
  cost no compile). Monte Carlo over `draws` draws of the end times; the `quantile` of the draws'
  wall times (0.75: a small chunk's end is one subject's, at the cap or not, and an ETA that errs
  should err long)."""
  rng = np.random.default_rng(seed)
  walking_t = np.asarray(walking_t, float)
  width = width or lanes
  full_rate = rate * (sched.relative_cost(lanes) / sched.relative_cost(width) if sched.relative_cost else 1.0)
  walls = []
  for _ in range(draws):
    res = ends.sample(rng, len(walking_t), walking_t, walking_t) - walking_t if len(walking_t) else np.zeros(0)
    if chunked:
      wall = loop_wall(res, width, rate, sched, 0.0, set(compiled))
      for size in chunks_left:
        wall += loop_wall(ends.sample(rng, size, 0.0, walking_t), lanes, full_rate, sched, 0.0, set(compiled))
    else:
      free = np.sort(np.concatenate([res, np.zeros(max(width - len(res), 0))]))[:max(width, 1)]
      open_at = 0.0
      for d in ends.sample(rng, queued, 0.0, walking_t) if queued else ():
        open_at = free[0]  # the last job is given a lane when the queue empties
        free[0] += d
        free.sort()
      wall = loop_wall(free[free > 0] if queued or len(res) else free, width, rate, sched, open_at, set(compiled))
    walls.append(wall)
  return float(np.quantile(walls, quantile))


def _forced() -> bool:
  return os.environ.get("HIPEXO_PROGRESS") == "1"


def _log_eta(eta_s: float):
  """Appends (wall clock, ETA) to $HIPEXO_ETA_LOG when it is set: how `sims/eta_check.py` measures
  the ETA against the time that actually remained."""
  path = os.environ.get("HIPEXO_ETA_LOG")
  if path:
    with open(path, "a") as f:
      f.write(f"{time.time():.3f} {eta_s:.3f}\n")


class _Trace(Bar):
  """Every call a bar gets, with its clock, pickled to $HIPEXO_ETA_TRACE at `close` when that is
  set: `sims/eta_check.py --replay` feeds them to a bar again (a fake clock), so that a change to
  the estimate is measured against a recorded run without running it again."""

  def __init__(self, bar: Bar, kind: str, init: dict):
    self.bar, self.events = bar, [(kind, init)]
    self.path = os.environ.get("HIPEXO_ETA_TRACE")

  def _record(self, name: str, call, *args):
    self.events.append((name, time.perf_counter(), time.time(), args))
    call(*args)

  def chunk_started(self, lanes):
    self._record("chunk_started", self.bar.chunk_started, lanes)

  def __call__(self, p):
    self._record("__call__", self.bar, p)

  def chunk_done(self):
    self._record("chunk_done", self.bar.chunk_done)

  def task_started(self, j, lanes):
    self._record("task_started", self.bar.task_started, j, lanes)

  def task_progress(self, j, p):
    self._record("task_progress", self.bar.task_progress, j, p)

  def task_done(self, j):
    self._record("task_done", self.bar.task_done, j)

  def close(self):
    self._record("close", self.bar.close)
    if self.path:
      import pickle
      with open(self.path, "wb") as f:
        pickle.dump(self.events, f)


def _traced(bar, kind: str, init: dict):
  return _Trace(bar, kind, init) if os.environ.get("HIPEXO_ETA_TRACE") else bar


def _subjects_bar(total: int, desc: str, initial: int = 0):
  """The tqdm bar every bar draws: subjects done of `total` (forced on, and slow to redraw, where
  `_forced`: a log, not a terminal)."""
  from tqdm import tqdm
  return tqdm(total=total, initial=initial, unit="subject", desc=desc, disable=False if _forced() else None,
              mininterval=10.0 if _forced() else 0.1,
              bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} subjects [{elapsed}{postfix}]")


def _fmt(s: float) -> str:
  s = max(0, int(round(s)))
  return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60:02d}:{s % 60:02d}"


def _compile_estimate(self, compile_s: float, compactions: int, compact_s: float):
  """A bar's estimate of what a new width costs once (`Schedule.compile_s`): the mean of the
  compactions measured so far, else the first compile (an upper bound: the first compile builds
  more than a narrower width's, which the persistent cache often holds)."""
  est = compact_s / compactions if compactions else (self.sched.compile_s or compile_s)
  if est != self.sched.compile_s:
    self.sched = dataclasses.replace(self.sched, compile_s=est)
    self.rate.sched = self.sched


class StudyBar(Bar):
  """A chunked run's bar: subjects finished of `subjects` (those of finished chunks counted from
  the start), the current chunk's walking and stopped subjects, the compile when there was one,
  and the ETA (module docstring). Fed by `chunk_started`, one `Progress` per segment, `chunk_done`."""

  _compile_estimate = _compile_estimate
  clock = staticmethod(time.perf_counter)  # a replay's fake clock replaces it

  def __init__(self, chunks: int, done: int = 0, desc: str = "study", subjects: int | None = None,
               chunk_size: int | None = None, sched: "Schedule | None" = None, prior=None, finish_s: float = 0.0):
    self.sched, self.prior, self.finish_s = sched or Schedule(), prior, float(finish_s)
    self.compiled: set = set()
    self.chunks, self.done, self.chunk_size = chunks, done, chunk_size
    self.subjects = subjects if subjects is not None else chunks
    self.finished = min(done * (chunk_size or 1), self.subjects)
    self.bar = _subjects_bar(self.subjects, desc, initial=self.finished)
    self.ends: EndTimes | None = None
    self.t_chunk = self.startup_s = None
    self.last_startup_s = 0.0
    self.in_chunk = 0

  def chunk_started(self, lanes: int):
    self.t_chunk = self.clock()
    self.startup_s = None
    self.rate = _Rate(self.sched)
    self.last = {"wall": 0.0, "loop": 0.0, "compact": 0.0}
    self.bar.set_postfix_str(f"building and compiling {lanes} lanes", refresh=True)

  def _chunks_left(self, real_now: int) -> list:
    size = self.chunk_size or real_now
    left = self.subjects - self.finished_before_chunk - real_now
    sizes = []
    while left > 0:
      sizes.append(min(size, left))
      left -= size
    return sizes

  def __call__(self, p: Progress):
    """A `Progress` after one segment of the current chunk."""
    now = self.clock()
    self._compile_estimate(p.compile_s, p.compactions, p.compact_s)
    if self.startup_s is None:  # the chunk's first report: what came before its running
      self.startup_s = max(0.0, (now - (self.t_chunk or now)) - p.wall_s)
      # a later chunk builds its subjects again but compiles nothing (the loop is in memory)
      self.build_s = max(0.0, self.startup_s - p.compile_s) if not self.last_startup_s else self.last_startup_s
      self.finished_before_chunk = self.finished
      if self.ends is None:
        self.ends = EndTimes(p.max_time_s, self.prior)
      self.seen = np.zeros(p.subjects, bool)
    t, running = np.asarray(p.sim_time_s, float), np.asarray(p.running, bool)
    stopped = ~running & ~self.seen
    self.ends.events.extend(t[stopped].tolist())
    self.seen |= ~running
    self.in_chunk = int(self.seen.sum()) if not p.finished else p.subjects
    self.bar.n = min(self.finished_before_chunk + self.in_chunk, self.subjects)
    loop_t = float(np.max(t)) if len(t) else 0.0
    width = p.width or p.subjects
    self.compiled.add(width)
    _count_segment(self.rate, self.last, p, width, loop_t)
    rate = self.rate.value(width)  # wall per simulated second of the loop at its width now
    eta = ""
    if np.isfinite(rate) and not p.finished:
      left = self._chunks_left(p.subjects)
      eta_s = (
        expected_remaining_s(self.ends, t[running], 0, p.subjects, left, True, rate, width, self.sched, self.compiled)
        + self.build_s * len(left)
        + self.finish_s * self.sched.finish_scale(rate, width)
      )
      _log_eta(eta_s)
      self.last_eta_s = eta_s
      eta = f", ETA {_fmt(eta_s)}"
    compiled = f"; start-up {self.startup_s:.0f} s incl. compile" if self.startup_s >= 1.0 else ""
    self.bar.set_postfix_str(f"{int(running.sum())} walking, {self.in_chunk} of {p.subjects} stopped in this chunk, "
                             f"loop at {loop_t:.0f}/{p.max_time_s:.0f} s simulated{compiled}{eta}", refresh=True)

  def chunk_done(self):
    self.done += 1
    self.finished = min(self.done * (self.chunk_size or 1), self.subjects) if self.chunk_size else self.bar.n
    self.last_startup_s = self.startup_s or 0.0
    self.bar.n = self.finished
    self.bar.refresh()

  def close(self):
    self.bar.close()


def study_bar(enabled: bool, chunks: int, done: int = 0, desc: str = "study", subjects: int | None = None,
              chunk_size: int | None = None, sched: Schedule | None = None, prior=None, finish_s: float = 0.0):
  """A `StudyBar`, or None when progress is off (`prior`: `EndTimes`'; `finish_s`: the wall time
  of what follows the last chunk, added to every ETA)."""
  if not enabled:
    return None
  init = dict(chunks=chunks, done=done, desc=desc, subjects=subjects, chunk_size=chunk_size,
              threshold=(sched or Schedule()).threshold, prior=prior, finish_s=finish_s)
  return _traced(StudyBar(chunks, done, desc, subjects, chunk_size, sched, prior, finish_s), "study", init)


class StreamBar(Bar):
  """A streamed run's bar: subject runs finished of all, lanes walking, lane occupancy, the ETA
  (module docstring: the queue streamed through the lanes, in Monte Carlo)."""

  _compile_estimate = _compile_estimate

  def __init__(self, jobs: int, desc: str, sched: Schedule | None = None, prior=None):
    self.sched, self.prior = sched or Schedule(), prior
    self.rate = _Rate(self.sched)
    self.compiled: set = set()
    self.bar = _subjects_bar(jobs, desc)
    self.bar.set_postfix_str("building and compiling", refresh=True)
    self.ends: EndTimes | None = None
    self.last = {"wall": 0.0, "loop": 0.0, "compact": 0.0}

  def __call__(self, p):
    """A `stream.StreamProgress` after one segment."""
    if self.ends is None:
      self.ends = EndTimes(p.bound_s, self.prior)
    self._compile_estimate(p.compile_s, p.compactions, p.compact_s)
    self.ends.events.extend(list(p.ended_s))
    self.bar.n = p.finished
    eta = ""
    width = p.width or p.lanes
    self.compiled.add(width)
    _count_segment(self.rate, self.last, p.as_progress(), width, p.loop_s)
    rate = self.rate.value(width)
    if np.isfinite(rate) and p.finished < p.jobs:
      eta_s = expected_remaining_s(self.ends, p.walking_s, p.queued, p.lanes, [], False, rate, width, self.sched,
                                   self.compiled)
      _log_eta(eta_s)
      self.last_eta_s = eta_s
      eta = f", ETA {_fmt(eta_s)}"
    compiled = f"; start-up {p.compile_s:.0f} s incl. compile" if p.compile_s >= 1.0 else ""
    self.bar.set_postfix_str(f"{p.walking}/{p.lanes} lanes walking, {p.queued} queued, occupancy {p.occupancy:.2f}"
                             f"{compiled}{eta}", refresh=True)

  def close(self):
    self.bar.close()


def stream_bar(enabled: bool, jobs: int, desc: str = "stream", sched: Schedule | None = None, prior=None):
  """A `StreamBar`, or None when progress is off (`prior`: `EndTimes`')."""
  if not enabled:
    return None
  init = dict(jobs=jobs, desc=desc, threshold=(sched or Schedule()).threshold, prior=prior)
  return _traced(StreamBar(jobs, desc, sched, prior), "stream", init)


class ClusterBar(Bar):
  """The bar of tasks running at once on `workers` workers (`study.cluster`): subjects finished of
  all the tasks' (`sizes`), how many tasks run and wait, and the ETA: each running task's own
  estimate (its subjects' end times from the run's `EndTimes`, its loop's rate at its width, its
  compactions, as `StudyBar`'s for one chunk), and the waiting tasks given in turn to the worker
  that frees first, each costing a whole chunk at the running tasks' rate plus a warm worker's
  start-up; the last worker's end, plus `finish_s`, is the ETA. Fed by `task_started`,
  `task_progress` (a `Progress` per segment), `task_done`."""

  _compile_estimate = _compile_estimate
  clock = staticmethod(time.perf_counter)

  def __init__(self, sizes: list, desc: str, workers: int, sched: Schedule | None = None, prior=None,
               finish_s: float = 0.0):
    self.sizes, self.workers = [int(x) for x in sizes], max(int(workers), 1)
    self.sched, self.prior, self.finish_s = sched or Schedule(), prior, float(finish_s)
    self.rate = _Rate(self.sched)  # `_compile_estimate`'s; each task has its own rate
    self.tasks: dict = {}
    self.done: set = set()
    self.ends: EndTimes | None = None
    self.startups: list = []
    self.last_eta_s, self._eta_at = None, -np.inf
    self.bar = _subjects_bar(sum(self.sizes), desc)
    self.bar.set_postfix_str(f"starting {self.workers} workers", refresh=True)

  def task_started(self, j: int, lanes: int):
    self.tasks[j] = {"t0": self.clock(), "lanes": int(lanes), "rate": _Rate(self.sched), "p": None,
                     "seen": None, "last": {"wall": 0.0, "loop": 0.0, "compact": 0.0}, "compiled": set()}

  def task_progress(self, j: int, p: Progress):
    now = self.clock()
    task = self.tasks.get(j)
    if task is None or j in self.done:
      return
    self._compile_estimate(p.compile_s, p.compactions, p.compact_s)
    if self.ends is None:
      self.ends = EndTimes(p.max_time_s, self.prior)
    if task["p"] is None:
      self.startups.append(max(0.0, now - task["t0"] - p.wall_s))
      task["seen"] = np.zeros(p.subjects, bool)
    t, running = np.asarray(p.sim_time_s, float), np.asarray(p.running, bool)
    self.ends.events.extend(t[~running & ~task["seen"]].tolist())
    task["seen"] |= ~running
    width = p.width or p.subjects
    task["compiled"].add(width)
    loop_t = float(np.max(t)) if len(t) else 0.0
    _count_segment(task["rate"], task["last"], p, width, loop_t)
    task["p"] = p
    self._show()

  def task_done(self, j: int):
    self.done.add(j)
    self.tasks.pop(j, None)
    self._show()

  def eta_s(self) -> float | None:
    """The ETA (s), None until a task has a measured rate."""
    live = [
      (j, x)
      for j, x in self.tasks.items()
      if x["p"] is not None and np.isfinite(x["rate"].value(x["p"].width or x["lanes"]))
    ]
    if not live or self.ends is None:
      return None
    free, full_rates, scale = [], [], []
    for _, x in live:
      p = x["p"]
      width = p.width or p.subjects
      t, running = np.asarray(p.sim_time_s, float), np.asarray(p.running, bool)
      free.append(expected_remaining_s(self.ends, t[running], 0, p.subjects, [], True, x["rate"].value(width), width,
                                       self.sched, x["compiled"]))
      full_rates.append(x["rate"].value(p.subjects))
      scale.append(self.sched.finish_scale(x["rate"].value(width), width))
    rate = float(np.median(full_rates))
    warm = min(self.startups) if self.startups else 0.0
    now = self.clock()
    whole = {}  # a whole chunk's wall time by its size: the same draws for every chunk of a size

    def chunk_s(size):
      if size not in whole:
        whole[size] = expected_remaining_s(self.ends, [], 0, size, [size], True, rate, None, self.sched, {size})
      return whole[size]

    waiting = [
      j for j in range(len(self.sizes)) if j not in self.done and (j not in self.tasks or self.tasks[j]["p"] is None)
    ]
    for j in waiting:  # a task compiling now: its start-up is as long as the longest measured, less what has passed
      if j in self.tasks:
        free.append(max(max(self.startups) - (now - self.tasks[j]["t0"]), 0.0) + chunk_s(self.sizes[j]))
    free = sorted(free + [0.0] * max(self.workers - len(free), 0))
    for j in waiting:
      if j not in self.tasks:
        free[0] += warm + chunk_s(self.sizes[j])
        free.sort()
    return max(free) + self.finish_s * float(np.median(scale))

  ETA_EVERY_S = 2.0  # an estimate at most this often: each costs a Monte Carlo per running chunk

  def _show(self):
    stopped = sum(int(x["seen"].sum()) for x in self.tasks.values() if x["seen"] is not None)
    self.bar.n = min(sum(self.sizes[j] for j in self.done) + stopped, self.bar.total)
    now = self.clock()
    if len(self.done) < len(self.sizes) and now - self._eta_at >= self.ETA_EVERY_S:
      eta_s = self.eta_s()
      if eta_s is not None:
        _log_eta(eta_s)
        self.last_eta_s, self._eta_at = eta_s, now
    left = len(self.done) < len(self.sizes) and self.last_eta_s is not None
    eta = f", ETA {_fmt(self.last_eta_s - (now - self._eta_at))}" if left else ""
    walking = sum(int(np.sum(x["p"].running)) for x in self.tasks.values() if x["p"] is not None)
    waiting = len(self.sizes) - len(self.done) - len(self.tasks)
    self.bar.set_postfix_str(f"{len(self.tasks)} chunks running on {self.workers} workers, {waiting} waiting, "
                             f"{walking} subjects walking{eta}", refresh=True)

  def close(self):
    self.bar.close()


def cluster_bar(enabled: bool, sizes: list, desc: str, workers: int, sched: Schedule | None = None, prior=None,
                finish_s: float = 0.0):
  """A `ClusterBar`, or None when progress is off."""
  if not enabled:
    return None
  init = dict(sizes=list(sizes), desc=desc, workers=workers, threshold=(sched or Schedule()).threshold,
              prior=prior, finish_s=finish_s)
  return _traced(ClusterBar(list(sizes), desc, workers, sched, prior, finish_s), "cluster", init)
