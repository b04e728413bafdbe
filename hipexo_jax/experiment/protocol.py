"""The paper's experiment for one subject, as one compiled loop (Sec. III.A).

Timeline, per subject and asynchronous across subjects (each follows its own detected cycles):

1. zero-torque mode for `zero_torque_s` (paper: 2 min);
2. assisted mode from the next detected cycle start, the torque ramped in over `ramp_cycles`
   cycles (paper: 15 steps), then the learning loop: the state x = α(η̄ − η_t) (eq. 3) is measured
   over windows of `window_cycles` gait cycles (η̄ = mean of the cycles' η); every window is one
   sample (x, u, U, x′) and one action update (u = K x + exploration, I ← I + u); every
   `update_period` samples a policy update (LSPI, `lspi.py`); an action that leaves the timing
   bounds keeps the old timings (paper, Trial 3) or, with `out_of_bounds="clip"`, is clipped.
   The personalizer is pluggable (`personalize/base.py`): at every window it gets the same η̄ and
   sets the next timing; LSPI is the paper's;
3. stop when |η̄ − η_t| <= `stop_tol` for `stop_count` consecutive action updates (converged; a
   personalizer with a stopping rule of its own, `Personalizer.stop`, decides instead), or
   after `max_assist_s` of assisted walking (not converged); then, with `final_hold_s` > 0, the
   final timing is walked that long (no more learning: the `assisted_*` cycle means and
   `hold_metabolic_w` then measure what the chosen timing costs the wearer), then zero-torque
   mode, and the subject's simulation ends. `stop_after_s` (default 0: the paper's rule) counts only updates at
   or after that trial time: a speed- or load-change run sets the change's time, so it walks on
   through a hold before the change and stops once it re-holds after it.

The learner runs between blocks of `sim.BLOCK_STEPS` 1 kHz steps, on the window that a detected
cycle start closed in that block (at most one per block: strides are ≫ 50 ms), so the LSTD-Q solve
is not repeated at 1 kHz; the action reaches the controller at most one block (50 ms) after the
window closes, like the paper's MATLAB-over-UDP learner.

With a personalizer that `measures_metabolic` (`personalize.metabolic`), the lab's respirometry
runs too (`physics.respirometry`, its parameters `respirometry`): once per block the measured
rate's first-order lag advances on the last complete cycle's metabolic power of the modelled
muscles, one noisy reading per breath goes into a ring of the last breaths, and every window hands
the method that ring and the time its walked timing began; without such a method none of this is
compiled.
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from hipexo_jax.personalize import lspi, registry as personalizers
from hipexo_jax.physics import metrics, profile, respirometry, sim
from hipexo_jax.physics.walker import sim as walker_sim
from hipexo_jax.core.pytrees import pytree
from hipexo_jax.personalize.base import MethodConfig, Problem, Window, random_timing
from hipexo_jax.core import limits
from hipexo_jax.core.validation import Bounds, Integer, OneOf, Range, check_fields, field

ZERO_TORQUE, ASSIST, DONE, HOLD = 1, 2, 3, 4


def _sides(name, value):
  if len(value) != 2 or not any(value) or not all(isinstance(v, (bool, np.bool_)) for v in value):
    raise ValueError(f"{name}={value!r} is not allowed: (left, right) booleans with at least one true")


def _respirometry(name, value):
  if not isinstance(value, respirometry.RespirometryParams):
    raise ValueError(f"{name}={value!r} is not allowed: must be a respirometry.RespirometryParams "
                     "(a [protocol.respirometry] table)")


def _method(name, value):
  """A personalizer config: a `personalize.base.MethodConfig` (the package's methods are
  `personalizers.NAMES`)."""
  if not isinstance(value, MethodConfig):
    raise ValueError(f"{name}={value!r} is not allowed: must be a personalizer config "
                     f"(one of {', '.join(personalizers.NAMES)}, or a personalize.base.MethodConfig)")


@dataclasses.dataclass(frozen=True)
class ProtocolConfig:
  """The experiment's settings, each with its allowed range. Defaults are the paper's where it
  gives them. The personalizer (default: the paper's LSPI) is a config of its own
  (`personalize/registry.py`), with its own settings."""
  alpha: float = field(7.0, Range(0.0, 1e3, lo_open=True))  # eq. 3
  eta_target: float = field(0.16, Range(0.0, 1.0, lo_open=True, hi_open=True))  # η_t, eq. 3
  window_cycles: int = field(5, Integer(1))  # cycles averaged per state / action update
  stop_tol: float = field(0.01, Range(0.0, 1.0, lo_open=True))  # |η̄ − η_t| tolerance of the stopping rule
  stop_count: int = field(10, Integer(1))  # consecutive action updates inside the tolerance to stop
  stop_after_s: float = field(0.0, Range(0.0, 10800.0))  # the stopping rule counts updates from this trial time (s) on
  max_assist_s: float = field(900.0, Range(0.0, 7200.0, lo_open=True))  # 15 min cap on assisted walking
  zero_torque_s: float = field(120.0, Range(0.0, 3600.0))  # zero-torque walking before assistance (2 min)
  ramp_cycles: int = field(15, Integer(0))  # assist ramp, detected gait cycles
  peak_bounds_pct: tuple = field(profile.PEAK_BOUNDS_PCT, Bounds(0.0, 100.0))
  offset_bounds_pct: tuple = field(profile.OFFSET_BOUNDS_PCT, Bounds(0.0, 100.0))
  min_gap_pct: float = field(5.0, Range(0.0, 25.0))  # t_offset − t_peak must stay at least this
  capacity: int = field(256, Integer(1))  # max action updates recorded per subject (≥ 15 min / 5 cycles of 0.7 s)
  assist_sides: tuple = field((True, False), _sides)  # left assisted, right zero-torque (paper)
  metrics_cycles: int = field(20, Integer(1))  # cycles averaged for the power/effort/η summaries (paper: 20)
  personalizer: object = field(lspi.LSPIConfig(), _method)  # what drives the timing
  final_hold_s: float = field(0.0, Range(0.0, 600.0))  # after the stop, the final timing walked this long, s
  respirometry: object = field(respirometry.RespirometryParams(), _respirometry)  # the lab's metabolic measurement
  # the wearer: torque-tracked legs, or the reflex walker (can fall)
  human: str = field("tracked", OneOf(limits.HUMANS))
  # the walker's reflex gains: its class's, or checked on the subject before its protocol (each
  # class's walked 10 s in the tuning's four conditions, the first that walks them all kept;
  # `walker_tune.select_gains`)
  walker_gains: str = field("class", OneOf(("class", "checked")))

  def __post_init__(self):
    if isinstance(self.personalizer, str):  # a method's name: its default config
      object.__setattr__(self, "personalizer", personalizers.config(self.personalizer))
    check_fields(self)
    if self.offset_bounds_pct[1] - self.peak_bounds_pct[0] < self.min_gap_pct:
      raise ValueError("offset_bounds_pct is not allowed: no timing satisfies t_offset - t_peak >= "
                       f"min_gap_pct={self.min_gap_pct} inside the bounds (empty)")
    if self.walker_gains != "class" and self.human != "walker":
      raise ValueError(f"walker_gains={self.walker_gains!r} is not allowed with human={self.human!r}: "
                       "it chooses the walker's gains (human = \"walker\")")
    try:
      self.personalizer.check_box(self.peak_bounds_pct, self.offset_bounds_pct, self.min_gap_pct)
    except ValueError as e:
      raise ValueError(f"personalizer.{e}") from None

  @property
  def measures_metabolic(self) -> bool:
    """Whether the loop runs the respirometry (its personalizer asks for it)."""
    return bool(self.personalizer.measures_metabolic)

  @property
  def learner_side(self) -> int:
    return 0 if self.assist_sides[0] else 1

  def replace(self, **changes) -> "ProtocolConfig":
    """This config with `changes`; fields of the personalizer's config may be given by name."""
    pz = {k: changes.pop(k) for k in list(changes) if k not in FIELDS}
    if isinstance(changes.get("personalizer"), str):
      changes["personalizer"] = personalizers.config(changes["personalizer"])
    if pz:
      target = changes.get("personalizer", self.personalizer)
      own = {f.name for f in dataclasses.fields(target)} if dataclasses.is_dataclass(target) else set()
      for k in pz:
        if k not in own:
          raise ValueError(f"{k} is not allowed: not a field of the protocol or of the "
                           f"{target.name!r} personalizer")
      changes["personalizer"] = dataclasses.replace(target, **pz)
    return dataclasses.replace(self, **changes)

  def static(self) -> "ProtocolConfig":
    """This config with its traced fields (`TRACED_FIELDS` and the personalizer's `TRACED`,
    carried by `traced()`) at their defaults: the compile key, so sweeps over traced fields share
    one compiled loop."""
    base, pz = ProtocolConfig(), self.personalizer
    if pz.TRACED:
      pz_base = type(pz)()
      pz = dataclasses.replace(pz, **{k: getattr(pz_base, k) for k in pz.TRACED})
    return dataclasses.replace(self, personalizer=pz, **{k: getattr(base, k) for k in TRACED_FIELDS})

  def traced(self) -> "ProtocolParams":
    f = lambda v: np.asarray(v, np.float32)
    return ProtocolParams(
        alpha=f(self.alpha), eta_target=f(self.eta_target),
        window_cycles=np.asarray(self.window_cycles, np.int32), stop_tol=f(self.stop_tol),
        stop_count=np.asarray(self.stop_count, np.int32),
        stop_after_s=f(self.stop_after_s),
        max_assist_s=f(self.max_assist_s), zero_torque_s=f(self.zero_torque_s),
        bounds=f([self.peak_bounds_pct, self.offset_bounds_pct]), min_gap_pct=f(self.min_gap_pct),
        personalizer=self.personalizer.traced())

  def as_dict(self) -> dict:
    """Plain nested tables (TOML, manifests): the personalizer as {"method": name, ...}."""
    d = {f: getattr(self, f) for f in FIELDS if f != "personalizer"}
    # A field added after studies were written appears only when set, so that their manifests and
    # chunk fingerprints (which hold this table) stay valid.
    d = {k: v for k, v in d.items() if not (k in _LATER_FIELDS and v == _LATER_FIELDS[k])}
    if "respirometry" in d:
      d["respirometry"] = dataclasses.asdict(d["respirometry"])
    return {**d, "personalizer": personalizers.as_dict(self.personalizer)}


FIELDS = tuple(f.name for f in dataclasses.fields(ProtocolConfig))
_LATER_FIELDS = {"stop_after_s": 0.0, "final_hold_s": 0.0, "respirometry": respirometry.RespirometryParams(),
                 "human": "tracked", "walker_gains": "class"}  # field: its default (see `as_dict`)
TRACED_FIELDS = (
  "alpha",
  "eta_target",
  "window_cycles",
  "stop_tol",
  "stop_count",
  "stop_after_s",
  "max_assist_s",
  "zero_torque_s",
  "peak_bounds_pct",
  "offset_bounds_pct",
  "min_gap_pct",
)


@pytree
class ProtocolParams:
  """The traced (sweepable, per-subject) part of a ProtocolConfig."""
  alpha: jax.Array
  eta_target: jax.Array
  window_cycles: jax.Array  # int: cycles averaged per window
  stop_tol: jax.Array
  stop_count: jax.Array  # int: consecutive windows in tolerance to stop
  stop_after_s: jax.Array  # s of trial time from which those windows count
  max_assist_s: jax.Array
  zero_torque_s: jax.Array
  bounds: jax.Array  # (2, 2): [[peak lo, hi], [offset lo, hi]], %
  min_gap_pct: jax.Array
  personalizer: object  # the personalizer's traced parameters


@pytree
class Records:
  """Per action update (capacity,)."""
  time_s: jax.Array
  eta: jax.Array
  x: jax.Array
  u: jax.Array  # (capacity, 2) applied action
  t_peak: jax.Array
  t_offset: jax.Array
  metabolic_w: jax.Array  # the window's mean metabolic power of the modelled muscles, W
  gluteus_rms: jax.Array  # the window's mean gluteus maximus activation RMS


@pytree
class Stage:
  """Where a subject's protocol stands: its phase (`ZERO_TORQUE`, `ASSIST`, `HOLD`, `DONE`), the
  detected cycles in it, when assistance began and the learning stopped (NaN: not yet), and when
  the timing now walked began, s of trial time."""
  phase: jax.Array
  cycles: jax.Array
  t_assist_start: jax.Array
  t_stop: jax.Array
  condition_t0: jax.Array


@pytree
class Learner:
  """The timing the protocol walks (its only owner: (2,) t_peak, t_offset, %) and the stopping
  rule's count: consecutive action updates inside the tolerance, updates so far, whether it
  stopped, the last window's η̄."""
  timing: jax.Array
  in_tol: jax.Array
  n_updates: jax.Array
  converged: jax.Array
  last_eta: jax.Array


@pytree
class WindowSums:
  """The learning window's running sums over its cycles: η, the cycle count, metabolic power (W)
  and gluteus RMS (the last two for the records only)."""
  eta: jax.Array
  n: jax.Array
  metabolic: jax.Array
  gluteus: jax.Array


@pytree
class Rings:
  """The last `metrics_cycles` zero-torque and assisted cycles' metrics (rings) and their counts."""
  zero_torque: metrics.CycleMetrics
  assisted: metrics.CycleMetrics
  n_zero_torque: jax.Array
  n_assisted: jax.Array


@pytree
class Hold:
  """The final hold: when it ends (trial time, s), the sum and count of its cycles' metabolic power."""
  until: jax.Array
  metabolic: jax.Array
  n: jax.Array


@pytree
class ProtocolState:
  """A subject's protocol state: each part its own pytree."""
  stage: Stage
  learner: Learner
  window: WindowSums
  records: Records
  personalizer: object  # the personalizer's state
  rings: Rings
  hold: Hold
  resp: "Breathing"  # the respirometry (a ring of one, unused, without it)


@pytree
class Breathing:
  """The lab's respirometry in the loop (`physics.respirometry`): the lagged rate and its input,
  the time of its last update and of the next breath, and the ring of the last breaths."""
  y: jax.Array  # the measured rate's noise-free level, W (NaN until the first cycle)
  x: jax.Array  # the last complete cycle's metabolic power, W
  t: jax.Array  # trial time of the last update, s
  next_breath: jax.Array  # trial time of the next breath, s
  breath_t: jax.Array  # (B,) times of the readings, s (NaN: empty)
  breath_y: jax.Array  # (B,) the readings, W
  n: jax.Array  # breaths so far


def problem(p: ProtocolParams) -> Problem:
  return Problem(bounds=p.bounds, min_gap_pct=p.min_gap_pct)


def init(cfg: ProtocolConfig, p: ProtocolParams, key) -> ProtocolState:
  k_t, k_l = jax.random.split(key)
  cap, mc = cfg.capacity, cfg.metrics_cycles
  nan = jnp.full((cap,), jnp.nan)
  z, zi = jnp.zeros(()), jnp.zeros((), jnp.int32)
  pz_state, timing = cfg.personalizer.make().init(
      p.personalizer, problem(p), random_timing(problem(p), k_t), k_l)  # the initial timing is shared
  n_fields = len(dataclasses.fields(metrics.CycleMetrics))
  ring = lambda: metrics.CycleMetrics(*(jnp.full((mc,), jnp.nan) for _ in range(n_fields)))
  ring_b = respirometry.ring_size(cfg.respirometry) if cfg.measures_metabolic else 1
  nan0 = jnp.asarray(jnp.nan, jnp.float32)
  resp = Breathing(y=nan0, x=nan0, t=z, next_breath=jnp.asarray(cfg.respirometry.breath_s, jnp.float32),
                   breath_t=jnp.full((ring_b,), jnp.nan), breath_y=jnp.full((ring_b,), jnp.nan), n=zi)
  return ProtocolState(
      stage=Stage(phase=jnp.asarray(ZERO_TORQUE), cycles=zi, t_assist_start=z, t_stop=jnp.asarray(jnp.nan, jnp.float32),
                  condition_t0=z),
      learner=Learner(timing=timing, in_tol=zi, n_updates=zi, converged=jnp.zeros((), bool),
                      last_eta=jnp.asarray(jnp.nan, jnp.float32)),
      window=WindowSums(eta=z, n=zi, metabolic=z, gluteus=z),
      records=Records(nan, nan, nan, jnp.full((cap, 2), jnp.nan), nan, nan, nan, nan), personalizer=pz_state,
      rings=Rings(zero_torque=ring(), assisted=ring(), n_zero_torque=zi, n_assisted=zi),
      hold=Hold(until=nan0, metabolic=z, n=zi), resp=resp)


def on_window(cfg: ProtocolConfig, p: ProtocolParams, s: ProtocolState, eta_bar, time_s, key,
              do=True, effort=(jnp.nan, jnp.nan)) -> ProtocolState:
  """One action update at the end of a window with mean ratio `eta_bar` (masked by `do`);
  `effort`: the window's mean metabolic power and gluteus RMS, for the records only.

  Every personalizer sees the same `Window`, the window's η̄ at the timing just walked, and sets
  the next window's timing; the stopping rule is the same for all.
  """
  do = jnp.asarray(do, bool)
  x = p.alpha * (eta_bar - p.eta_target)  # eq. 3
  window_in_tol = jnp.abs(eta_bar - p.eta_target) <= p.stop_tol
  # The stopping rule's count: only updates at or after `stop_after_s` (0: all, the paper's rule; a
  # change run sets the event's time, so it stops once it re-holds: `report.hold_time`'s test).
  ln, st = s.learner, s.stage
  in_tol = jnp.where(window_in_tol & (time_s >= p.stop_after_s), ln.in_tol + 1, 0)
  window = Window(do=do, eta_bar=eta_bar, x=x, cost=((eta_bar - p.eta_target) / p.stop_tol) ** 2,
                  in_tol=window_in_tol, timing=ln.timing, time_s=jnp.asarray(time_s, jnp.float32),
                  condition_t0=st.condition_t0, breath_t=s.resp.breath_t, breath_y=s.resp.breath_y)
  pz = cfg.personalizer.make()
  pz_state, new_timing = pz.tell_ask(p.personalizer, problem(p), s.personalizer, window, key)
  stop = in_tol >= p.stop_count if pz.stop is None else pz.stop(pz_state)
  applied = new_timing - ln.timing
  if pz.stop is None:  # the η̄ rule stops at the timing that held; a method's own rule at its answer
    new_timing = jnp.where(stop, ln.timing, new_timing)
    applied = jnp.where(stop, 0.0, applied)
  k = ln.n_updates
  r = s.records
  kk = jnp.clip(k, 0, cfg.capacity - 1)
  put = lambda arr, v: arr.at[kk].set(jnp.where(do & (k < cfg.capacity), v, arr[kk]))
  records = Records(
      time_s=put(r.time_s, time_s), eta=put(r.eta, eta_bar), x=put(r.x, x), u=put(r.u, applied),
      t_peak=put(r.t_peak, new_timing[0]), t_offset=put(r.t_offset, new_timing[1]),
      metabolic_w=put(r.metabolic_w, effort[0]), gluteus_rms=put(r.gluteus_rms, effort[1]))
  new = s.replace(
      learner=Learner(timing=new_timing, in_tol=in_tol, n_updates=k + 1, converged=stop, last_eta=eta_bar),
      records=records, personalizer=pz_state,
      stage=st.replace(t_stop=jnp.where(stop, time_s, st.t_stop),
                       condition_t0=jnp.where(jnp.any(new_timing != ln.timing), time_s, st.condition_t0)))
  new = _end(cfg, new, stop, time_s)
  return jax.tree.map(lambda a, b: jnp.where(do, a, b), new, s)


def _end(cfg: ProtocolConfig, s: ProtocolState, end, time_s) -> ProtocolState:
  """The learning's end where `end`: the final hold (`final_hold_s` > 0) or done."""
  if cfg.final_hold_s > 0:
    return s.replace(stage=s.stage.replace(phase=jnp.where(end, HOLD, s.stage.phase)),
                     hold=s.hold.replace(until=jnp.where(end, time_s + cfg.final_hold_s, s.hold.until)))
  return s.replace(stage=s.stage.replace(phase=jnp.where(end, DONE, s.stage.phase)))


def _breathe(cfg: ProtocolConfig, r: Breathing, event, cycle_metabolic_w, time_s, key) -> Breathing:
  """The respirometry's block: the lag advanced over the time since its last update on the last
  complete cycle's power, and a reading (relative noise σ_b) into the ring if a breath fell due."""
  rp = cfg.respirometry
  x = jnp.where(event & jnp.isfinite(cycle_metabolic_w), cycle_metabolic_w, r.x)
  y = jnp.where(jnp.isnan(x), r.y, respirometry.lag_step(r.y, x, time_s - r.t, rp.tau_s))
  due = time_s >= r.next_breath
  take = due & jnp.isfinite(y)
  reading = y * (1.0 + rp.breath_sd * jax.random.normal(key))
  i = r.n % r.breath_t.shape[0]
  return Breathing(y=y, x=x, t=jnp.asarray(time_s, jnp.float32),
                   next_breath=jnp.where(due, r.next_breath + rp.breath_s, r.next_breath),
                   breath_t=r.breath_t.at[i].set(jnp.where(take, time_s, r.breath_t[i])),
                   breath_y=r.breath_y.at[i].set(jnp.where(take, reading, r.breath_y[i])),
                   n=r.n + take.astype(jnp.int32))


def _push(ring: metrics.CycleMetrics, n, row: metrics.CycleMetrics, do):
  i = n % ring.eta.shape[0]
  ring = jax.tree.map(lambda r, v: r.at[i].set(jnp.where(do, v, r[i])), ring, row)
  return ring, n + do.astype(jnp.int32)


def on_cycle(cfg: ProtocolConfig, p: ProtocolParams, s: ProtocolState, event, cycle: metrics.CycleMetrics,
             time_s, key) -> ProtocolState:
  """Bookkeeping at a detected, complete gait cycle of the learner side (masked by `event`): the
  respirometry, the rings and the hold, the phase's start, the learning window, the cap."""
  in_zt, in_as = event & (s.stage.phase == ZERO_TORQUE), event & (s.stage.phase == ASSIST)
  if cfg.measures_metabolic:
    s = s.replace(resp=_breathe(cfg, s.resp, event, cycle.metabolic_w, time_s, jax.random.fold_in(key, 1)))
  s = _count_cycle(cfg, s, event, in_zt, in_as, cycle)
  s = _start_assistance(p, s, in_zt, time_s)
  s = _learn(cfg, p, s, in_as, cycle, time_s, key)
  return _cap(cfg, p, s, time_s)


def _count_cycle(cfg: ProtocolConfig, s: ProtocolState, event, in_zt, in_as, cycle) -> ProtocolState:
  """The cycle into its ring (the hold's cycles are assisted cycles too; its cost is summed apart)
  and the phase's cycle count."""
  r = s.rings
  ring_zt, n_zt = _push(r.zero_torque, r.n_zero_torque, cycle, in_zt)
  if cfg.final_hold_s > 0:
    in_hold = event & (s.stage.phase == HOLD)
    ring_as, n_as = _push(r.assisted, r.n_assisted, cycle, in_as | in_hold)
    s = s.replace(hold=s.hold.replace(metabolic=s.hold.metabolic + jnp.where(in_hold, cycle.metabolic_w, 0.0),
                                      n=s.hold.n + in_hold.astype(jnp.int32)))
  else:
    ring_as, n_as = _push(r.assisted, r.n_assisted, cycle, in_as)
  return s.replace(rings=Rings(zero_torque=ring_zt, assisted=ring_as, n_zero_torque=n_zt, n_assisted=n_as),
                   stage=s.stage.replace(cycles=s.stage.cycles + event.astype(jnp.int32)))


def _start_assistance(p: ProtocolParams, s: ProtocolState, in_zt, time_s) -> ProtocolState:
  """Zero torque → assisted at the first cycle start after `zero_torque_s`."""
  start = in_zt & (time_s >= p.zero_torque_s)
  st = s.stage
  return s.replace(stage=st.replace(phase=jnp.where(start, ASSIST, st.phase),
                                    t_assist_start=jnp.where(start, time_s, st.t_assist_start),
                                    cycles=jnp.where(start, 0, st.cycles),
                                    condition_t0=jnp.where(start, time_s, st.condition_t0)))


def _learn(cfg: ProtocolConfig, p: ProtocolParams, s: ProtocolState, in_as, cycle, time_s, key) -> ProtocolState:
  """The learning window (once the ramp is complete): the cycle summed in, and where the window
  closes, its action update (`on_window`) and the sums reset."""
  w = s.window
  learning = in_as & (s.stage.cycles > cfg.ramp_cycles)
  wsum = w.eta + jnp.where(learning, cycle.eta, 0.0)
  wn = w.n + learning.astype(jnp.int32)
  wmet = w.metabolic + jnp.where(learning, cycle.metabolic_w, 0.0)
  wglu = w.gluteus + jnp.where(learning, cycle.gluteus_rms, 0.0)
  closes = learning & (wn >= p.window_cycles)
  s = s.replace(window=WindowSums(eta=jnp.where(closes, 0.0, wsum), n=jnp.where(closes, 0, wn),
                                  metabolic=jnp.where(closes, 0.0, wmet), gluteus=jnp.where(closes, 0.0, wglu)))
  wnf = jnp.maximum(wn, 1)
  return on_window(cfg, p, s, wsum / wnf, time_s, key, do=closes, effort=(wmet / wnf, wglu / wnf))


def _cap(cfg: ProtocolConfig, p: ProtocolParams, s: ProtocolState, time_s) -> ProtocolState:
  """The cap on assisted walking (the method's answer, not its last candidate, walked after it),
  and the final hold's end."""
  over = (s.stage.phase == ASSIST) & (time_s - s.stage.t_assist_start >= p.max_assist_s)
  recommend = cfg.personalizer.make().recommend
  if recommend is not None:
    timing = s.learner.timing
    s = s.replace(learner=s.learner.replace(timing=jnp.where(over, recommend(s.personalizer, problem(p), timing),
                                                             timing)))
  s = _end(cfg, s.replace(stage=s.stage.replace(t_stop=jnp.where(over, time_s, s.stage.t_stop))), over, time_s)
  if cfg.final_hold_s > 0:
    phase = s.stage.phase
    s = s.replace(stage=s.stage.replace(phase=jnp.where((phase == HOLD) & (time_s >= s.hold.until), DONE, phase)))
  return s


@pytree
class TrialResult:
  records: Records
  converged: jax.Array
  action_updates: jax.Array
  assisted_time_s: jax.Array
  t_peak: jax.Array
  t_offset: jax.Array
  eta_final: jax.Array
  initial_timing: jax.Array  # (2,)
  assisted: metrics.CycleMetrics  # means over the last `metrics_cycles` assisted cycles
  zero_torque: metrics.CycleMetrics  # the same for zero-torque cycles
  sim_time_s: jax.Array
  hold_metabolic_w: jax.Array  # mean metabolic power of the final hold's cycles, W (NaN: no hold)
  t_assist_start_s: jax.Array  # trial time at which assisted walking began, s
  personalizer: dict  # the personalizer's own diagnostics (`Personalizer.report`)
  human: dict  # the wearer model's own outputs (`_human_report`; empty for the tracked human)


def inputs(cfg: ProtocolConfig, s: ProtocolState) -> sim.SimInputs:
  """What the protocol sets for the next block of steps: the mode of its phase, the timing it owns,
  its sides and ramp."""
  phase = s.stage.phase
  return sim.SimInputs(mode=jnp.where((phase == ASSIST) | (phase == HOLD), sim.ASSIST, sim.ZERO_TORQUE),
                       assist_sides=jnp.asarray(cfg.assist_sides),
                       timing_pct=jnp.broadcast_to(s.learner.timing, (2, 2)),
                       ramp_cycles=jnp.asarray(cfg.ramp_cycles, jnp.float32))


@pytree
class CycleEvent:
  """What a block of steps carries for the protocol: whether a learner-side cycle completed in it,
  and the last completed cycle's metrics (`on_cycle`'s input)."""
  seen: jax.Array
  cycle: metrics.CycleMetrics


@pytree
class Loop:
  """A subject's protocol between two calls of `advance`: the simulation's and the protocol's
  state, the blocks run so far, the loop's key and the timing it started from."""
  ss: sim.SimState
  ps: ProtocolState
  blocks: jax.Array
  key: jax.Array
  initial: jax.Array  # (2,) the starting timing, % of cycle


def plant(cfg: ProtocolConfig):
  """The simulation the protocol steps: the tracked human's (`physics.sim`) or the walker's
  (`physics.walker.sim`); both have `init(m, params, inputs, key)` and `step(...) -> (state,
  outputs)` with the outputs' `cycle`, `effort_rms_nm` and `muscle` alike."""
  return walker_sim if cfg.human == "walker" else sim


def _fallen(cfg: ProtocolConfig, ss) -> jax.Array:
  return ss.fall.fallen if cfg.human == "walker" else jnp.zeros((), bool)


def max_blocks(max_time_s: float, dt: float) -> int:
  """The protocol's bound in blocks of `sim.BLOCK_STEPS` steps of `dt` s."""
  return int(math.ceil(max_time_s / (sim.BLOCK_STEPS * dt)))


def start(cfg: ProtocolConfig, m, sim_params: sim.SimParams, p: ProtocolParams, key) -> Loop:
  """A subject's protocol at its first step."""
  k_sim, k_proto, k_loop = jax.random.split(key, 3)
  ps = init(cfg, p, k_proto)
  ss = plant(cfg).init(m, sim_params, inputs(cfg, ps), k_sim)
  return Loop(ss=ss, ps=ps, blocks=jnp.zeros((), jnp.int32), key=k_loop, initial=ps.learner.timing)


def advance(cfg: ProtocolConfig, m, sim_params: sim.SimParams, p: ProtocolParams, loop: Loop,
            until_blocks) -> Loop:
  """Runs the protocol's blocks of 1 kHz steps (one `lax.while_loop`) until it is done or has run
  `until_blocks` blocks in all. Splitting a run into several calls gives the same result as one
  call (each block is the same computation on the same carry): the host can report progress and
  take a Ctrl-C between calls."""
  side = cfg.learner_side
  step = plant(cfg).step

  def block(carry):
    ss, ps, i, key = carry
    key, k_steps, k_learn = jax.random.split(key, 3)
    # The block's inputs ride in the scan's carry, unchanged, instead of being closed over: closed
    # over, XLA sees both sides' timings as one broadcast value and fuses the profile's arithmetic
    # differently, which moves the last bit of the torque (measured against the results of the
    # earlier layout, where the timing was carried in the controller's state).
    def body(c, k):
      ss, ev, u = c
      ss, out = step(m, sim_params, ss, u, k)
      cyc = out.cycle
      hit = cyc.complete[side]
      now = metrics.CycleMetrics(cyc.eta[side], cyc.peak_power_w[side], out.effort_rms_nm[side],
                                 *(getattr(out.muscle, f)[side] for f in metrics.MUSCLE_FIELDS))
      ev = CycleEvent(seen=ev.seen | hit, cycle=jax.tree.map(lambda v, old: jnp.where(hit, v, old), now, ev.cycle))
      return (ss, ev, u), None
    n_fields = len(dataclasses.fields(metrics.CycleMetrics))
    ev0 = CycleEvent(seen=jnp.zeros((), bool), cycle=metrics.CycleMetrics(*(jnp.zeros(()) for _ in range(n_fields))))
    (ss, ev, _), _ = jax.lax.scan(body, (ss, ev0, inputs(cfg, ps)), jax.random.split(k_steps, sim.BLOCK_STEPS),
                                  unroll=sim.scan_unroll())
    ps = on_cycle(cfg, p, ps, ev.seen & (ps.stage.phase != DONE), ev.cycle, ss.time_s, k_learn)
    if cfg.human == "walker":  # a walker that fell ends its protocol there (its fall is in the results)
      st = ps.stage
      fell = _fallen(cfg, ss) & (st.phase != DONE)
      ps = ps.replace(stage=st.replace(phase=jnp.where(fell, DONE, st.phase),
                                       t_stop=jnp.where(fell, ss.time_s, st.t_stop)))
    return ss, ps, i + 1, key

  def cond(carry):
    _, ps, i, _ = carry
    return (ps.stage.phase != DONE) & (i < until_blocks)

  ss, ps, i, key = jax.lax.while_loop(cond, block, (loop.ss, loop.ps, loop.blocks, loop.key))
  return Loop(ss=ss, ps=ps, blocks=i, key=key, initial=loop.initial)


def running(loop: Loop) -> jax.Array:
  """Whether the subject's protocol has not stopped (it goes on in the next `advance`, if any)."""
  return loop.ps.stage.phase != DONE


def run(cfg: ProtocolConfig, m, sim_params: sim.SimParams, p: ProtocolParams, key,
        max_time_s: float) -> TrialResult:
  """The whole protocol for one subject in one call: `start`, `advance` to the bound, `finish`."""
  loop = start(cfg, m, sim_params, p, key)
  return finish(cfg, advance(cfg, m, sim_params, p, loop, max_blocks(max_time_s, sim_params.dt)))


def finish(cfg: ProtocolConfig, loop: Loop) -> TrialResult:
  """A subject's results from its protocol's last state."""
  ss, ps, initial = loop.ss, loop.ps, loop.initial
  pz = cfg.personalizer.make()
  mean = lambda ring: jax.tree.map(lambda r: jnp.nanmean(r, 0), ring)
  st, ln, hold = ps.stage, ps.learner, ps.hold
  return TrialResult(
      records=ps.records, converged=ln.converged, action_updates=ln.n_updates,
      assisted_time_s=jnp.where((st.phase == DONE) | (st.phase == HOLD), st.t_stop, ss.time_s) - st.t_assist_start,
      t_peak=ln.timing[0], t_offset=ln.timing[1], eta_final=ln.last_eta, initial_timing=initial,
      assisted=mean(ps.rings.assisted), zero_torque=mean(ps.rings.zero_torque), sim_time_s=ss.time_s,
      hold_metabolic_w=jnp.where(hold.n > 0, hold.metabolic / jnp.maximum(hold.n, 1), jnp.nan),
      t_assist_start_s=st.t_assist_start,
      personalizer=pz.report(ps.personalizer), human=_human_report(cfg, ss))


def _human_report(cfg: ProtocolConfig, ss) -> dict:
  """What the wearer model adds to a subject's results: the walker's fall (whether, which kind,
  when; `walker.sim.FALL_KINDS`); nothing for the tracked human."""
  if cfg.human != "walker":
    return {}
  return {"fell": ss.fall.fallen, "fall_kind": ss.fall.kind, "fall_time_s": ss.fall.time_s}
