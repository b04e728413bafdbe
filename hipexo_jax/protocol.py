"""The paper's experiment for one subject, as one compiled loop (Sec. III.A).

Timeline, per subject and asynchronous across subjects (each follows its own detected cycles):

1. zero-torque mode for `zero_torque_s` (paper: 2 min);
2. assisted mode from the next detected cycle start, the torque ramped in over `ramp_cycles`
   cycles (paper: 15 steps), then the learning loop: the state x = α(η̄ − η_t) (eq. 3) is measured
   over windows of `window_cycles` gait cycles (η̄ = mean of the cycles' η); every window is one
   sample (x, u, U, x′) and one action update (u = K x + exploration, I ← I + u); every
   `update_period` samples a policy update (LSPI, `lspi.py`); an action that leaves the timing
   bounds keeps the old timings (paper, Trial 3) or, with `out_of_bounds="clip"`, is clipped;
3. stop when |η̄ − η_t| <= `stop_tol` for `stop_count` consecutive action updates (converged), or
   after `max_assist_s` of assisted walking (not converged); then zero-torque mode, and the
   subject's simulation ends.

The learner runs between blocks of `sim.BLOCK_STEPS` 1 kHz steps, on the window that a detected
cycle start closed in that block (at most one per block: strides are ≫ 50 ms), so the LSTD-Q solve
is not repeated at 1 kHz; the action reaches the controller at most one block (50 ms) after the
window closes, like the paper's MATLAB-over-UDP learner.
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from hipexo_jax import bayesopt, cmaes, lspi, profile, sim
from hipexo_jax._pytree import pytree
from hipexo_jax.subjects import check_range

ZERO_TORQUE, ASSIST, DONE = 1, 2, 3
PERSONALIZERS = ("lspi", "bayesopt", "cmaes", "fixed")


@dataclasses.dataclass(frozen=True)
class ProtocolConfig:
  """The experiment's settings. Defaults are the paper's where it gives them; the unknowns
  (γ, R_x, R_u, exploration, initial policies, ridge) are our documented choices."""
  alpha: float = 7.0  # eq. 3
  eta_target: float = 0.16  # η_t, eq. 3
  window_cycles: int = 5  # cycles averaged per state / action update
  update_period: int = 15  # samples per policy update
  stop_tol: float = 0.01  # |η̄ − η_t| tolerance of the stopping rule
  stop_count: int = 10  # consecutive action updates inside the tolerance to stop
  max_assist_s: float = 900.0  # 15 min cap on assisted walking
  zero_torque_s: float = 120.0  # zero-torque walking before assistance (2 min)
  ramp_cycles: int = 15  # assist ramp, gait cycles
  out_of_bounds: str = "keep"  # "keep" (paper) or "clip"
  peak_bounds_pct: tuple = profile.PEAK_BOUNDS_PCT
  offset_bounds_pct: tuple = profile.OFFSET_BOUNDS_PCT
  min_gap_pct: float = 5.0  # t_offset − t_peak must stay at least this (keeps the fall defined)
  # LSPI (our choices, picked on the surrogate of sims/tune_lspi.py, where they gave the highest
  # success rate of a 324-setting grid: 0.88, median 63.5 action updates).
  gamma: float = 0.5
  r_x: float = 1.0
  r_u: tuple = ((1e-3, 0.0), (0.0, 1e-3))  # per %², so u of a few % costs like x of ~0.1
  ridge: float = 1e-4
  explore_std_pct: tuple = (2.0, 2.0)  # enough excitation for LSTD-Q over window noise
  init_gain_low: tuple = (-1.0, -1.0)  # initial K ~ U(low, high), % per unit x: mostly
  init_gain_high: tuple = (1.0, 1.0)  # exploration until the first policy update
  samples: str = "all"  # LSTD-Q uses "all" samples so far, or the "window" since the last update
  lstd_iterations: int = 1  # LSTD-Q/improvement passes per policy update (1 = online LSPI)
  # Guards against freezing on a destabilizing gain (`lspi.py`; our addition): reject greedy
  # gains whose closed loop, fitted from the samples, is unstable; fall back to the exploring
  # policy K = 0 after this many rejected policy updates in a row (0: never).
  stability_check: bool = True
  fallback_after: int = 2
  capacity: int = 256  # max action updates recorded per subject (≥ 15 min / 5 cycles of 0.7 s)
  assist_sides: tuple = (True, False)  # left assisted, right zero-torque (paper)
  metrics_cycles: int = 20  # cycles averaged for the power/effort/η summaries (paper: 20)
  # Which personalizer drives the timing (all see the same windows of η̄; see `on_window`):
  # "lspi" (the paper), "bayesopt" (`bayesopt.py`), "cmaes" (`cmaes.py`), "fixed" (no
  # personalization: `fixed_timing_pct` throughout, the floor).
  personalizer: str = "lspi"
  fixed_timing_pct: tuple = (25.0, 35.0)  # generic timing: the nominal subject's η ≈ η_t point
  bo_init_points: int = 4  # random initial design (the first is the shared initial timing)
  bo_max_points: int = 48  # sliding buffer of observations in the GP
  bo_length_scale: float = 0.2  # kernel length scale, normalized timing units
  bo_noise: float = 0.1  # observation noise variance, in units of tol² of cost
  cmaes_sigma0: float = 0.25  # initial step size, normalized timing units

  def __post_init__(self):
    check_range("gamma", self.gamma, 0.0, 1.0, lo_open=True)
    check_range("eta_target", self.eta_target, 0.0, 1.0, lo_open=True)
    if not self.eta_target < 1.0:
      raise ValueError(f"eta_target={self.eta_target!r} is not allowed: must be in (0, 1)")
    check_range("alpha", self.alpha, 0.0, 1e3, lo_open=True)
    check_range("stop_tol", self.stop_tol, 0.0, 1.0, lo_open=True)
    check_range("max_assist_s", self.max_assist_s, 0.0, 7200.0, lo_open=True)
    check_range("zero_torque_s", self.zero_torque_s, 0.0, 3600.0)
    check_range("ridge", self.ridge, 0.0, 1e3)
    check_range("min_gap_pct", self.min_gap_pct, 0.0, 25.0)
    for name in ("window_cycles", "update_period", "stop_count", "ramp_cycles", "lstd_iterations",
                 "capacity", "metrics_cycles", "fallback_after"):
      v = getattr(self, name)
      lo = 0 if name in ("ramp_cycles", "fallback_after") else 1
      if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < lo:
        raise ValueError(f"{name}={v!r} is not allowed: must be an integer >= {lo}")
    check_range("r_x", self.r_x, 0.0, 1e6, lo_open=True)
    r_u = np.asarray(self.r_u, float)
    if r_u.shape != (2, 2) or not np.all(np.isfinite(r_u)) or not np.allclose(r_u, r_u.T) \
        or np.linalg.eigvalsh(r_u).min() <= 0:
      raise ValueError(f"r_u={self.r_u!r} is not allowed: must be a symmetric positive definite 2x2 matrix")
    for name in ("explore_std_pct", "init_gain_low", "init_gain_high"):
      v = np.asarray(getattr(self, name), float)
      if v.shape != (2,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name}={getattr(self, name)!r} is not allowed: must be two finite numbers")
    if np.any(np.asarray(self.explore_std_pct) < 0):
      raise ValueError(f"explore_std_pct={self.explore_std_pct!r} is not allowed: must be >= 0")
    if np.any(np.asarray(self.init_gain_low) > np.asarray(self.init_gain_high)):
      raise ValueError("init_gain_low is not allowed: must be <= init_gain_high")
    for name in ("peak_bounds_pct", "offset_bounds_pct"):
      lo, hi = getattr(self, name)
      if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi < 100):
        raise ValueError(f"{name}={getattr(self, name)!r} is not allowed: must be (low, high) with 0 < low < high < 100")
    if self.offset_bounds_pct[1] - self.peak_bounds_pct[0] < self.min_gap_pct:
      raise ValueError("offset_bounds_pct is not allowed: no timing satisfies t_offset - t_peak >= "
                       f"min_gap_pct={self.min_gap_pct} inside the bounds (empty)")
    if not isinstance(self.stability_check, (bool, np.bool_)):
      raise ValueError(f"stability_check={self.stability_check!r} is not allowed: must be true or false")
    if self.out_of_bounds not in ("keep", "clip"):
      raise ValueError(f"out_of_bounds={self.out_of_bounds!r} is not allowed: must be 'keep' or 'clip'")
    if self.samples not in ("all", "window"):
      raise ValueError(f"samples={self.samples!r} is not allowed: must be 'all' or 'window'")
    if self.personalizer not in PERSONALIZERS:
      raise ValueError(f"personalizer={self.personalizer!r} is not allowed: must be one of {', '.join(PERSONALIZERS)}")
    ft = np.asarray(self.fixed_timing_pct, float)
    if ft.shape != (2,) or not (self.peak_bounds_pct[0] <= ft[0] <= self.peak_bounds_pct[1]
                                and self.offset_bounds_pct[0] <= ft[1] <= self.offset_bounds_pct[1]
                                and ft[1] - ft[0] >= self.min_gap_pct):
      raise ValueError(f"fixed_timing_pct={self.fixed_timing_pct!r} is not allowed: must be (t_peak, t_offset) "
                       "inside the bounds with t_offset - t_peak >= min_gap_pct")
    for name in ("bo_init_points", "bo_max_points"):
      v = getattr(self, name)
      if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
        raise ValueError(f"{name}={v!r} is not allowed: must be an integer >= 1")
    check_range("bo_length_scale", self.bo_length_scale, 0.0, 10.0, lo_open=True)
    check_range("bo_noise", self.bo_noise, 0.0, 1e3, lo_open=True)
    check_range("cmaes_sigma0", self.cmaes_sigma0, 0.0, 1.0, lo_open=True)
    if len(self.assist_sides) != 2 or not any(self.assist_sides):
      raise ValueError(f"assist_sides={self.assist_sides!r} is not allowed: (left, right) with at least one True")

  @property
  def learner_side(self) -> int:
    return 0 if self.assist_sides[0] else 1

  def lspi_params(self) -> lspi.LSPIParams:
    f = lambda v: np.asarray(v, np.float32)
    return lspi.LSPIParams(gamma=f(self.gamma), r_x=f(self.r_x), r_u=f(self.r_u), ridge=f(self.ridge),
                           explore_std_pct=f(self.explore_std_pct), init_gain_low=f(self.init_gain_low),
                           init_gain_high=f(self.init_gain_high),
                           check_stability=np.asarray(self.stability_check, bool),
                           fallback_after=np.asarray(self.fallback_after, np.int32))

  def static(self) -> "ProtocolConfig":
    """This config with its traced fields (`TRACED_FIELDS`, carried by `traced()`) at their
    defaults: the compile key, so sweeps over traced fields share one compiled loop."""
    base = ProtocolConfig()
    return dataclasses.replace(self, **{k: getattr(base, k) for k in TRACED_FIELDS})

  def traced(self) -> "ProtocolParams":
    f = lambda v: np.asarray(v, np.float32)
    return ProtocolParams(
        alpha=f(self.alpha), eta_target=f(self.eta_target), stop_tol=f(self.stop_tol),
        max_assist_s=f(self.max_assist_s), zero_torque_s=f(self.zero_torque_s),
        bounds=f([self.peak_bounds_pct, self.offset_bounds_pct]), min_gap_pct=f(self.min_gap_pct),
        lspi=self.lspi_params())


TRACED_FIELDS = ("alpha", "eta_target", "stop_tol", "max_assist_s", "zero_torque_s", "peak_bounds_pct",
                 "offset_bounds_pct", "min_gap_pct", "gamma", "r_x", "r_u", "ridge", "explore_std_pct",
                 "init_gain_low", "init_gain_high", "stability_check", "fallback_after")


@pytree
class ProtocolParams:
  """The traced (sweepable, per-subject) part of a ProtocolConfig."""
  alpha: jax.Array
  eta_target: jax.Array
  stop_tol: jax.Array
  max_assist_s: jax.Array
  zero_torque_s: jax.Array
  bounds: jax.Array  # (2, 2): [[peak lo, hi], [offset lo, hi]], %
  min_gap_pct: jax.Array
  lspi: lspi.LSPIParams


@pytree
class Records:
  """Per action update (capacity,) and per policy update (capacity // update_period + 1,)."""
  time_s: jax.Array
  eta: jax.Array
  x: jax.Array
  u: jax.Array  # (capacity, 2) applied action
  t_peak: jax.Array
  t_offset: jax.Array
  cost: jax.Array
  weights: jax.Array  # (P, 6) after each policy update
  weights_at: jax.Array  # (P,) action update index of that policy update


@pytree
class ProtocolState:
  phase: jax.Array
  t_assist_start: jax.Array
  t_stop: jax.Array
  cycles_in_phase: jax.Array
  window_sum: jax.Array
  window_n: jax.Array
  have_prev: jax.Array
  x_prev: jax.Array
  u_prev: jax.Array
  timing: jax.Array  # (2,) t_peak, t_offset, %
  in_tol: jax.Array  # consecutive action updates inside the tolerance
  n_updates: jax.Array
  converged: jax.Array
  last_eta: jax.Array
  learner: lspi.LearnerState
  records: Records
  opt: object  # the state of a non-LSPI personalizer (BOState, CMAState; () for lspi / fixed)
  ring_zt: jax.Array  # (metrics_cycles, 3): eta, peak power, effort of the last zero-torque cycles
  ring_as: jax.Array  # (metrics_cycles, 3): the same for assisted cycles
  n_zt: jax.Array
  n_as: jax.Array


def random_timing(bounds, min_gap, key):
  """Uniform initial timings inside the bounds with t_offset − t_peak >= min_gap."""
  k1, k2 = jax.random.split(key)
  peak = jax.random.uniform(k1, minval=bounds[0, 0], maxval=jnp.minimum(bounds[0, 1], bounds[1, 1] - min_gap))
  lo = jnp.maximum(bounds[1, 0], peak + min_gap)
  return jnp.stack([peak, jax.random.uniform(k2, minval=lo, maxval=bounds[1, 1])])


def init(cfg: ProtocolConfig, p: ProtocolParams, key) -> ProtocolState:
  k_t, k_l = jax.random.split(key)
  cap, n_pol, mc = cfg.capacity, cfg.capacity // cfg.update_period + 1, cfg.metrics_cycles
  nan = jnp.full((cap,), jnp.nan)
  z, zi = jnp.zeros(()), jnp.zeros((), jnp.int32)
  timing = random_timing(p.bounds, p.min_gap_pct, k_t)  # shared by lspi, bayesopt and cmaes
  opt = ()
  if cfg.personalizer == "fixed":
    timing = jnp.asarray(cfg.fixed_timing_pct, jnp.float32)
  elif cfg.personalizer == "bayesopt":
    opt = bayesopt.init(cfg.bo_max_points)
  elif cfg.personalizer == "cmaes":
    opt = cmaes.init(p.bounds, p.min_gap_pct, timing, cfg.cmaes_sigma0, jax.random.fold_in(k_l, 1))
  return ProtocolState(opt=opt,
      phase=jnp.asarray(ZERO_TORQUE), t_assist_start=z, t_stop=jnp.asarray(jnp.nan),
      cycles_in_phase=zi, window_sum=z, window_n=zi, have_prev=jnp.zeros((), bool), x_prev=z,
      u_prev=jnp.zeros(2), timing=timing, in_tol=zi,
      n_updates=zi, converged=jnp.zeros((), bool), last_eta=jnp.asarray(jnp.nan),
      learner=lspi.init(p.lspi, k_l),
      records=Records(nan, nan, nan, jnp.full((cap, 2), jnp.nan), nan, nan, nan,
                      jnp.full((n_pol, 6), jnp.nan), jnp.full((n_pol,), -1, jnp.int32)),
      ring_zt=jnp.full((mc, 3), jnp.nan), ring_as=jnp.full((mc, 3), jnp.nan), n_zt=zi, n_as=zi)


def apply_action(cfg: ProtocolConfig, p: ProtocolParams, timing, u):
  """(new timing, applied u): out-of-bound proposals keep the old timing, or are clipped."""
  lo, hi = p.bounds[:, 0], p.bounds[:, 1]
  prop = timing + u
  inside = jnp.all((prop >= lo) & (prop <= hi)) & (prop[1] - prop[0] >= p.min_gap_pct)
  if cfg.out_of_bounds == "keep":
    new = jnp.where(inside, prop, timing)
  else:
    peak = jnp.clip(prop[0], lo[0], jnp.minimum(hi[0], hi[1] - p.min_gap_pct))
    off = jnp.clip(prop[1], jnp.maximum(lo[1], peak + p.min_gap_pct), hi[1])
    new = jnp.stack([peak, off])
  return new, new - timing


def _only_if(do, f, otherwise):
  """f() where `do`, else `otherwise`, computing f only when some subject of the batch needs it.

  A `lax.cond` under vmap computes both branches for every subject; a while loop of at most one
  iteration runs, under vmap, while any subject's predicate holds, so a batch in which no
  window closes skips f. Bayesian optimization's GP (a 48-point factorization and 489 posterior
  points) would otherwise run every 50-step block for every subject, ~100 times per window.
  """
  def body(c):
    return jnp.zeros((), bool), f()
  return jax.lax.while_loop(lambda c: c[0], body, (jnp.asarray(do, bool), otherwise))[1]


def on_window(cfg: ProtocolConfig, p: ProtocolParams, s: ProtocolState, eta_bar, time_s, key,
              do=True) -> ProtocolState:
  """One action update at the end of a window with mean ratio `eta_bar` (masked by `do`).

  Every personalizer sees the same thing, the window's η̄ at the timing just walked, and sets
  the next window's timing; the stopping rule is the same for all. LSPI acts on x (eq. 3);
  Bayesian optimization and CMA-ES score the window by ((η̄ − η_t)/tol)² and propose their next
  candidate; `fixed` never moves.
  """
  do = jnp.asarray(do, bool)
  x = p.alpha * (eta_bar - p.eta_target)  # eq. 3
  n_pol_before = s.learner.n_policy_updates + s.learner.n_rejected + s.learner.n_unstable
  window_in_tol = jnp.abs(eta_bar - p.eta_target) <= p.stop_tol
  in_tol = jnp.where(window_in_tol, s.in_tol + 1, 0)
  stop = in_tol >= cfg.stop_count
  learner, opt, period_done = s.learner, s.opt, jnp.zeros((), bool)
  if cfg.personalizer == "lspi":
    learner = lspi.add_sample(p.lspi, s.learner, s.x_prev, s.u_prev, x, valid=do & s.have_prev)
    period_done = do & s.have_prev & (learner.n_samples % cfg.update_period == 0)
    learner, _ = lspi.policy_update(p.lspi, learner, cfg.samples == "window", cfg.lstd_iterations,
                                    do=period_done)
    u = lspi.act(p.lspi, learner, x, key)
    new_timing, applied = apply_action(cfg, p, s.timing, u)
  else:
    cost = ((eta_bar - p.eta_target) / p.stop_tol) ** 2
    if cfg.personalizer == "bayesopt":
      opt, new_timing = _only_if(do, lambda: bayesopt.tell_ask(
          s.opt, p.bounds, p.min_gap_pct, s.timing, cost, window_in_tol, key, cfg.bo_init_points,
          cfg.bo_length_scale, cfg.bo_noise), (s.opt, s.timing))
    elif cfg.personalizer == "cmaes":
      opt, new_timing = _only_if(do, lambda: cmaes.tell_ask(
          s.opt, p.bounds, p.min_gap_pct, s.timing, cost, window_in_tol, key), (s.opt, s.timing))
    else:
      new_timing = s.timing
    applied = new_timing - s.timing
  new_timing = jnp.where(stop, s.timing, new_timing)
  applied = jnp.where(stop, 0.0, applied)
  k = s.n_updates
  r = s.records
  kk = jnp.clip(k, 0, cfg.capacity - 1)
  put = lambda arr, v: arr.at[kk].set(jnp.where(do & (k < cfg.capacity), v, arr[kk]))
  pi = jnp.clip(n_pol_before, 0, r.weights.shape[0] - 1)
  records = Records(
      time_s=put(r.time_s, time_s), eta=put(r.eta, eta_bar), x=put(r.x, x), u=put(r.u, applied),
      t_peak=put(r.t_peak, new_timing[0]), t_offset=put(r.t_offset, new_timing[1]),
      cost=put(r.cost, lspi.stage_cost(p.lspi, x, applied)),
      weights=r.weights.at[pi].set(jnp.where(period_done, learner.weights, r.weights[pi])),
      weights_at=r.weights_at.at[pi].set(jnp.where(period_done, k + 1, r.weights_at[pi])))
  new = s.replace(
      have_prev=jnp.ones((), bool), x_prev=x, u_prev=applied, timing=new_timing, in_tol=in_tol,
      n_updates=k + 1, converged=stop, last_eta=eta_bar, learner=learner, records=records, opt=opt,
      phase=jnp.where(stop, DONE, s.phase), t_stop=jnp.where(stop, time_s, s.t_stop))
  return jax.tree.map(lambda a, b: jnp.where(do, a, b), new, s)


def _push(ring, n, row, do):
  i = n % ring.shape[0]
  return ring.at[i].set(jnp.where(do, row, ring[i])), n + do.astype(jnp.int32)


def on_cycle(cfg: ProtocolConfig, p: ProtocolParams, s: ProtocolState, event, eta, peak_power,
             effort, time_s, key) -> ProtocolState:
  """Bookkeeping at a detected, complete gait cycle of the learner side (masked by `event`)."""
  row = jnp.stack([eta, peak_power, effort])
  in_zt, in_as = event & (s.phase == ZERO_TORQUE), event & (s.phase == ASSIST)
  ring_zt, n_zt = _push(s.ring_zt, s.n_zt, row, in_zt)
  ring_as, n_as = _push(s.ring_as, s.n_as, row, in_as)
  s = s.replace(ring_zt=ring_zt, n_zt=n_zt, ring_as=ring_as, n_as=n_as,
                cycles_in_phase=s.cycles_in_phase + event.astype(jnp.int32))
  # Zero-torque → assisted at the first cycle start after zero_torque_s.
  start = in_zt & (time_s >= p.zero_torque_s)
  s = s.replace(phase=jnp.where(start, ASSIST, s.phase),
                t_assist_start=jnp.where(start, time_s, s.t_assist_start),
                cycles_in_phase=jnp.where(start, 0, s.cycles_in_phase))
  # Learning windows once the ramp is complete.
  learning = in_as & (s.cycles_in_phase > cfg.ramp_cycles)
  wsum = s.window_sum + jnp.where(learning, eta, 0.0)
  wn = s.window_n + learning.astype(jnp.int32)
  closes = learning & (wn >= cfg.window_cycles)
  s = s.replace(window_sum=jnp.where(closes, 0.0, wsum), window_n=jnp.where(closes, 0, wn))
  s = on_window(cfg, p, s, wsum / jnp.maximum(wn, 1), time_s, key, do=closes)
  # The cap on assisted walking.
  over = (s.phase == ASSIST) & (time_s - s.t_assist_start >= p.max_assist_s)
  return s.replace(phase=jnp.where(over, DONE, s.phase), t_stop=jnp.where(over, time_s, s.t_stop))


@pytree
class TrialResult:
  records: Records
  converged: jax.Array
  action_updates: jax.Array
  policy_updates: jax.Array
  rejected_policy_updates: jax.Array  # H_uu not positive definite
  unstable_policy_updates: jax.Array  # greedy gain rejected: fitted closed loop unstable
  policy_fallbacks: jax.Array  # fell back to the exploring policy K = 0
  assisted_time_s: jax.Array
  t_peak: jax.Array
  t_offset: jax.Array
  eta_final: jax.Array
  initial_timing: jax.Array  # (2,)
  initial_gain: jax.Array  # (2,)
  final_gain: jax.Array  # (2,)
  assisted: jax.Array  # (3,) mean eta, peak positive power W, effort N·m over the last cycles
  zero_torque: jax.Array  # (3,)
  sim_time_s: jax.Array


def run(cfg: ProtocolConfig, m, sim_params: sim.SimParams, p: ProtocolParams, key,
        max_time_s: float) -> TrialResult:
  """The whole protocol for one subject: one `lax.while_loop` over blocks of 1 kHz steps."""
  k_sim, k_proto, k_loop = jax.random.split(key, 3)
  ps = init(cfg, p, k_proto)
  ctrl_params = sim_params.ctrl.replace(ramp_cycles=jnp.asarray(cfg.ramp_cycles, jnp.float32))
  sim_params = sim_params.replace(ctrl=ctrl_params, assist_sides=jnp.asarray(cfg.assist_sides),
                                  timing_pct=ps.timing, mode=jnp.asarray(sim.ZERO_TORQUE))
  ss = sim.init(m, sim_params, k_sim)
  side = cfg.learner_side
  initial = ps.timing
  gain0 = ps.learner.gain
  max_blocks = int(math.ceil(max_time_s / (sim.BLOCK_STEPS * sim_params.dt)))

  def block(carry):
    ss, ps, i, key = carry
    key, k_steps, k_learn = jax.random.split(key, 3)
    mode = jnp.where(ps.phase == ASSIST, sim.ASSIST, sim.ZERO_TORQUE)
    sp = sim_params.replace(mode=mode)
    ss = ss.replace(ctrl=ss.ctrl.replace(timing_pct=jnp.broadcast_to(ps.timing, (2, 2))))
    def body(c, k):
      ss, ev = c
      ss, out = sim.step(m, sp, ss, k)
      cyc = out.cycle
      hit = cyc.complete[side]
      new_ev = (ev[0] | hit,
                jnp.where(hit, cyc.eta[side], ev[1]),
                jnp.where(hit, cyc.peak_power_w[side], ev[2]),
                jnp.where(hit, out.effort_rms_nm[side], ev[3]))
      return (ss, new_ev), None
    ev0 = (jnp.zeros((), bool), jnp.zeros(()), jnp.zeros(()), jnp.zeros(()))
    (ss, ev), _ = jax.lax.scan(body, (ss, ev0), jax.random.split(k_steps, sim.BLOCK_STEPS),
                               unroll=sim.scan_unroll())
    ps = on_cycle(cfg, p, ps, ev[0] & (ps.phase != DONE), ev[1], ev[2], ev[3], ss.time_s, k_learn)
    return ss, ps, i + 1, key

  def cond(carry):
    _, ps, i, _ = carry
    return (ps.phase != DONE) & (i < max_blocks)

  ss, ps, _, _ = jax.lax.while_loop(cond, block, (ss, ps, 0, k_loop))
  return TrialResult(
      records=ps.records, converged=ps.converged, action_updates=ps.n_updates,
      policy_updates=ps.learner.n_policy_updates, rejected_policy_updates=ps.learner.n_rejected,
      unstable_policy_updates=ps.learner.n_unstable, policy_fallbacks=ps.learner.n_fallbacks,
      assisted_time_s=jnp.where(ps.phase == DONE, ps.t_stop, ss.time_s) - ps.t_assist_start,
      t_peak=ps.timing[0], t_offset=ps.timing[1], eta_final=ps.last_eta,
      initial_timing=initial, initial_gain=gain0, final_gain=ps.learner.gain,
      assisted=jnp.nanmean(ps.ring_as, 0), zero_torque=jnp.nanmean(ps.ring_zt, 0),
      sim_time_s=ss.time_s)
