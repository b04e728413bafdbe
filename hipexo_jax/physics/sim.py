"""One subject wearing the exoskeleton, stepped by MJX at 1 kHz; written for one subject.

`step(m, params, state, inputs, key) -> (state, outputs)` advances the human, the sensors, both sides'
controllers and the physics by one time step. `run_cycles` is a whole trial as one compiled loop
(a `lax.while_loop` over fixed blocks of `lax.scan`), ending when the requested number of gait
cycles has been recorded. Callers vmap both over subjects with the model's `in_axes`.

Modes: `free` cuts the cuff (the human walks without the exo, motors off); `zero-torque` runs the
admittance loop with no assistance; `assist` assists the sides in `assist_sides`.
"""

import os

import jax
import jax.numpy as jnp

from hipexo_jax.physics import controller, human, metabolics, metrics, model, muscles, sensors
from hipexo_jax.core import limits
from hipexo_jax.physics.model import mjx
from hipexo_jax.core.pytrees import pytree, static

MODES = limits.MODES
FREE, ZERO_TORQUE, ASSIST = range(3)
BLOCK_STEPS = 50  # steps per scan block inside the trial loop


def scan_unroll() -> int:
  """Steps unrolled per scan iteration: on accelerators each loop iteration costs a predicate
  round trip, so unroll; on CPU that only grows compile time. $HIPEXO_UNROLL overrides."""
  env = os.environ.get("HIPEXO_UNROLL")
  if env:
    return max(1, int(env))
  return 1 if jax.default_backend() == "cpu" else 10


@pytree
class ExoParams:
  """Mechanics of the exoskeleton and its sensors (one set per subject)."""
  cuff_stiffness_nm_rad: jax.Array
  cuff_damping_nms_rad: jax.Array
  armature_kgm2: jax.Array  # rotor inertia × 100² (harmonic drive), reflected to the joint
  joint_damping_nms_rad: jax.Array
  coulomb_friction_nm: jax.Array
  friction_eps_rad_s: jax.Array  # smoothing velocity of the Coulomb friction, tanh(ω/ε)
  angle_noise_rad: jax.Array
  torque_noise_nm: jax.Array


@pytree
class SimParams:
  """The subject and the device: fixed for a trial."""
  human: human.HumanParams
  exo: ExoParams
  ctrl: controller.ControllerParams
  muscles: muscles.MuscleParams  # the subject's muscles, for the effort and metabolic cost (scoring only)
  dt: float = static(0.001)


@pytree
class SimInputs:
  """What the experimenter (the protocol, or a fixed-mode evaluation) sets; their only owner is
  the caller, who may change them between steps."""
  mode: jax.Array  # int, one of FREE, ZERO_TORQUE, ASSIST
  assist_sides: jax.Array  # (2,) bool, left, right
  timing_pct: jax.Array  # (2 sides, 2): each side's t_peak, t_offset, %
  ramp_cycles: jax.Array  # detected cycles over which the assist ramps in


def inputs(mode, timing_pct, assist_sides=(True, False), ramp_cycles=3.0) -> SimInputs:
  """SimInputs of one subject from Python values (`mode` an index or one of `MODES`; `timing_pct`
  one (t_peak, t_offset) for both sides, or one per side)."""
  mode = MODES.index(mode) if isinstance(mode, str) else mode
  return SimInputs(mode=jnp.asarray(mode, jnp.int32), assist_sides=jnp.asarray(assist_sides, bool),
                   timing_pct=jnp.broadcast_to(jnp.asarray(timing_pct, jnp.float32), (2, 2)),
                   ramp_cycles=jnp.asarray(ramp_cycles, jnp.float32))


@pytree
class MuscleSums:
  """What the muscles did over the current cycle of each side, (2,) each (the side's leg, or both
  legs where a field says so): integrals over the cycle, its running peak."""
  metabolic_j: jax.Array  # ∫ metabolic power of all the modelled muscles (both legs) dt, J
  glut_sq: jax.Array  # ∫ gluteus maximus activation² dt of the side's leg, s
  glut_peak: jax.Array  # its peak activation so far
  activation_sq: jax.Array  # ∫ Σ aᵢ² dt over both legs' muscles, s
  flexor_sq: jax.Array  # ∫ max(τ_hip, 0)² dt of the side's leg (the human's hip flexor torque), N²m²s
  reserve_sq: jax.Array  # ∫ Σ ρ² dt over both legs' hips and knees (what the muscles could not produce), N²m²s
  dual: jax.Array  # (2 legs, 2) the static optimization's multipliers of the last step (its next start; 0
  # at init: every muscle off, from which the first steps converge within a few ms, in the first cycle)


@pytree
class MuscleCycle:
  """The cycle that closes at an event, per side (2,): means over the cycle (RMS where named);
  the fields of `metrics.MUSCLE_FIELDS`."""
  metabolic_w: jax.Array  # metabolic power of the modelled muscles, both legs, W
  gluteus_rms: jax.Array  # gluteus maximus activation, RMS over the cycle (the paper's EMG analogue)
  gluteus_peak: jax.Array  # its peak
  activation_sq: jax.Array  # mean Σ aᵢ² (both legs): the static optimization's effort
  flexor_rms_nm: jax.Array  # RMS of the human's hip flexor torque, N·m
  reserve_rms_nm: jax.Array  # RMS of the reserves (Σ over both legs' joints), N·m


@pytree
class SimState:
  d: mjx.Data
  human: human.HumanState
  ctrl: controller.ControllerState  # batched over the two sides
  effort_sq: jax.Array  # (2,) ∫ extensor torque² dt over the current cycle of each side
  effort_t: jax.Array  # (2,) ∫ dt over that cycle
  muscle: MuscleSums
  time_s: jax.Array


@pytree
class StepOutputs:
  cycle: controller.CycleRecord  # (2,) per side
  effort_rms_nm: jax.Array  # (2,) extensor RMS of the cycle that closes at an event
  muscle: MuscleCycle  # (2,) each: the muscles over that cycle
  power_true_w: jax.Array  # (2,) true τ_int × true exo ω, W (scoring only; see run_cycles)
  tau_int_nm: jax.Array  # (2,) true interaction torque
  tau_motor_nm: jax.Array  # (2,)
  tau_human_hip_nm: jax.Array  # (2,)
  tau_human_knee_nm: jax.Array  # (2,)
  qpos: jax.Array
  qvel: jax.Array
  gait_phase: jax.Array  # (2,) true phase of each leg, cycles since heel strike (scoring only)


def with_exo(m: mjx.Model, exo: ExoParams, coupled, joints=model.EXO) -> mjx.Model:
  """The subject's model with the exo's mechanics; an uncoupled cuff (free walking) has k = b = 0.
  `joints`: the exo joints' dof indices (the tracked model's by default)."""
  c = jnp.asarray(coupled, jnp.float32)
  ex = jnp.array(joints)
  return m.replace(
      tendon_stiffness=jnp.full((2,), exo.cuff_stiffness_nm_rad * c),
      tendon_damping=jnp.full((2,), exo.cuff_damping_nms_rad * c),
      dof_armature=m.dof_armature.at[ex].set(exo.armature_kgm2),
      dof_damping=m.dof_damping.at[ex].set(exo.joint_damping_nms_rad))


def _initial_qpos(state: human.HumanState):
  phis = jnp.mod(state.phi + jnp.array([0.0, 0.5]), 1.0)
  q_ref, qd_ref = jax.vmap(lambda p: human.reference(p, state.amp, state.rate))(phis)  # (2 legs, 2)
  qpos = jnp.zeros(6).at[jnp.array(model.HIP)].set(q_ref[:, 0]).at[jnp.array(model.KNEE)].set(q_ref[:, 1])
  qvel = jnp.zeros(6).at[jnp.array(model.HIP)].set(qd_ref[:, 0]).at[jnp.array(model.KNEE)].set(qd_ref[:, 1])
  ex, hp = jnp.array(model.EXO), jnp.array(model.HIP)
  return qpos.at[ex].set(qpos[hp]), qvel.at[ex].set(qvel[hp])


def init(m: mjx.Model, params: SimParams, inputs: SimInputs, key) -> SimState:
  k_h, k_s = jax.random.split(key)
  hs = human.init(params.human, k_h)
  qpos, qvel = _initial_qpos(hs)
  d = model.blank_data(m).replace(qpos=qpos, qvel=qvel)
  sens = sensors.read(with_exo(m, params.exo, inputs.mode != FREE), d, jnp.zeros(()),
                      params.exo.angle_noise_rad, params.exo.torque_noise_nm,
                      jax.random.normal(k_s, (4,)), worn=inputs.mode != FREE)
  ctrl = jax.vmap(lambda a, t: controller.init(params.ctrl, a, t, 0.0))(sens.angle_rad, sens.torque_nm)
  z = jnp.zeros(2)
  return SimState(
    d=d,
    human=hs,
    ctrl=ctrl,
    effort_sq=z,
    effort_t=z,
    muscle=MuscleSums(z, z, z, z, z, z, jnp.zeros((2, 2))),
    time_s=jnp.zeros(()),
  )


def step(m: mjx.Model, params: SimParams, state: SimState, inputs: SimInputs, key):
  """One 1 kHz step of one subject under the caller's `inputs`. Returns (state, StepOutputs)."""
  noise = jax.random.normal(key, (6,))  # 4 for the sensors, 2 for the next stride's draws
  coupled = inputs.mode != FREE
  m = with_exo(m, params.exo, coupled)
  d = state.d

  # Controller: sees only the sensors.
  sens = sensors.read(m, d, state.time_s, params.exo.angle_noise_rad, params.exo.torque_noise_nm,
                      noise[:4], worn=coupled)
  assist_on = (inputs.mode == ASSIST) & inputs.assist_sides
  ctrl, tau_motor, cycle = jax.vmap(
      lambda s, a, t, on, tp: controller.step(
          params.ctrl, s, a, t, sens.time_s,
          controller.Command(assist_on=on, timing_pct=tp, ramp_cycles=inputs.ramp_cycles),
          params.dt))(state.ctrl, sens.angle_rad, sens.torque_nm, assist_on, inputs.timing_pct)
  tau_motor = jnp.where(coupled, tau_motor, 0.0)

  # Human: tracking torques and the stance load; exo joint friction.
  tau_h, load, adapt_in = human.torques(params.human, state.human, d.qpos, d.qvel)
  ex = jnp.array(model.EXO)
  friction = -params.exo.coulomb_friction_nm * jnp.tanh(d.qvel[ex] / params.exo.friction_eps_rad_s)
  ctrl_vec = jnp.concatenate([tau_motor, tau_h.reshape(-1)])  # exo_l, exo_r, hip_l, knee_l, hip_r, knee_r
  qfrc = jnp.zeros(6).at[jnp.array(model.HIP)].set(load).at[ex].set(friction)
  tau_int = sensors.cuff_torque(m, d.qpos, d.qvel)
  d_prev_qvel_exo = d.qvel[ex]
  d = mjx.step(m, model.unbatch_shared(d.replace(ctrl=ctrl_vec, qfrc_applied=qfrc)))

  # Scoring (simulator truth): the human's extensor effort per detected cycle of each side.
  ext_sq = metrics.extensor_torque(tau_h[:, 0]) ** 2 * params.dt
  ev = cycle.event
  effort_rms = jnp.sqrt(state.effort_sq / jnp.maximum(state.effort_t, 1e-6))
  muscle_sums, muscle_cycle = _muscles(params, state, tau_h, ev)
  new = SimState(
      d=d, human=human.advance(params.human, state.human, params.dt, noise[4:], adapt_in), ctrl=ctrl,
      effort_sq=jnp.where(ev, 0.0, state.effort_sq) + ext_sq,
      effort_t=jnp.where(ev, 0.0, state.effort_t) + params.dt, muscle=muscle_sums,
      time_s=state.time_s + params.dt)
  # The power from the true torque and velocity: the reference for η (eq. 4) against which the
  # controller's filtered-velocity measurement is biased. Accumulated only where it is scored
  # (run_cycles), so the protocol loop does not compute it.
  out = StepOutputs(cycle=cycle, effort_rms_nm=effort_rms, muscle=muscle_cycle, power_true_w=tau_int * d_prev_qvel_exo,
                    tau_int_nm=tau_int,
                    tau_motor_nm=tau_motor, tau_human_hip_nm=tau_h[:, 0], tau_human_knee_nm=tau_h[:, 1],
                    qpos=state.d.qpos, qvel=state.d.qvel,
                    gait_phase=jnp.mod(state.human.phi + jnp.array([0.0, 0.5]), 1.0))
  return new, out


def _muscles(params: SimParams, state: SimState, tau_h, ev):
  """The step's muscles (`muscles.resolve`, each leg: the human's hip and knee moments at its
  joint angles and velocities) and their metabolic power (`metabolics`), added to each side's
  cycle sums; at a side's event, that cycle's means (`MuscleCycle`) and fresh sums. Nothing here
  feeds back into the motion. The inputs pass an optimization barrier, so that XLA compiles the
  motion's own arithmetic as it did before the muscles were added."""
  d = state.d
  q = jnp.stack([d.qpos[jnp.array(model.HIP)], d.qpos[jnp.array(model.KNEE)]], -1)  # (2 legs, hip/knee)
  qd = jnp.stack([d.qvel[jnp.array(model.HIP)], d.qvel[jnp.array(model.KNEE)]], -1)
  q, qd, tau = jax.lax.optimization_barrier((q, qd, tau_h))
  legs = jax.vmap(lambda q_, qd_, t_, mu: muscles.resolve(params.muscles, q_, qd_, t_, mu))(
    q, qd, tau, state.muscle.dual
  )
  power = jax.vmap(lambda leg: metabolics.power_w(params.muscles, leg))(legs)  # (2 legs,) W
  dt = params.dt
  a = legs.activation
  step = MuscleSums(
      metabolic_j=jnp.full((2,), jnp.sum(power) * dt), glut_sq=a[:, muscles.GLUT_MAX] ** 2 * dt,
      glut_peak=a[:, muscles.GLUT_MAX], activation_sq=jnp.full((2,), jnp.sum(a * a) * dt),
      flexor_sq=jnp.maximum(tau[:, 0], 0.0) ** 2 * dt, reserve_sq=jnp.full((2,), jnp.sum(legs.reserve_nm ** 2) * dt),
      dual=legs.dual)
  s = state.muscle
  t = jnp.maximum(state.effort_t, 1e-6)
  cycle = MuscleCycle(metabolic_w=s.metabolic_j / t, gluteus_rms=jnp.sqrt(s.glut_sq / t), gluteus_peak=s.glut_peak,
                      activation_sq=s.activation_sq / t, flexor_rms_nm=jnp.sqrt(s.flexor_sq / t),
                      reserve_rms_nm=jnp.sqrt(s.reserve_sq / t))
  keep = lambda acc, x: jnp.where(ev, 0.0, acc) + x
  sums = MuscleSums(
    metabolic_j=keep(s.metabolic_j, step.metabolic_j),
    glut_sq=keep(s.glut_sq, step.glut_sq),
    glut_peak=jnp.maximum(jnp.where(ev, 0.0, s.glut_peak), step.glut_peak),
    activation_sq=keep(s.activation_sq, step.activation_sq),
    flexor_sq=keep(s.flexor_sq, step.flexor_sq),
    reserve_sq=keep(s.reserve_sq, step.reserve_sq),
    dual=legs.dual,
  )
  return sums, cycle


@pytree
class CycleTable:
  """Recorded whole cycles per side, arrays (2 sides, n_cycles); NaN where not recorded."""
  duration_s: jax.Array
  eta: jax.Array
  w_pos_j: jax.Array
  w_neg_j: jax.Array
  peak_power_w: jax.Array
  effort_rms_nm: jax.Array
  eta_true: jax.Array  # η from the true torque × velocity (scoring only)
  recorded: jax.Array  # (2,) int
  muscle: MuscleCycle  # each (2, n_cycles): the muscles over each recorded cycle


def start_cycles(m: mjx.Model, params: SimParams, inputs: SimInputs, key, n_cycles: int):
  """`run_cycles`' loop carry at its first step: (state, table, completed cycles, true work, steps, key)."""
  key, k0 = jax.random.split(key)
  state = init(m, params, inputs, k0)
  nan = jnp.full((2, n_cycles), jnp.nan)
  table = CycleTable(
    nan, nan, nan, nan, nan, nan, nan, jnp.zeros(2, jnp.int32), MuscleCycle(nan, nan, nan, nan, nan, nan)
  )
  return (state, table, jnp.zeros(2, jnp.int32), jnp.zeros((2, 2)), 0, key)


def advance_cycles(m: mjx.Model, params: SimParams, inputs: SimInputs, carry, n_cycles: int,
                   warmup_cycles: int, until_steps, true_power: bool = False):
  """Runs `run_cycles`' loop from `carry` until its cycles are recorded or it has run
  `until_steps` steps in all (a traced bound: a run split into several calls gives the one-call
  result). Returns the carry."""

  def record(carry, out: StepOutputs):
    table, complete, true_w = carry
    c = out.cycle
    eta_true = metrics.eta(true_w[:, 0], true_w[:, 1])
    p = out.power_true_w if true_power else jnp.full((2,), jnp.nan)
    true_w = jnp.where(c.event[:, None], 0.0, true_w) + params.dt * jnp.stack(
        [jnp.maximum(p, 0.0), jnp.minimum(p, 0.0)], -1)
    idx = complete - warmup_cycles
    write = c.complete & (idx >= 0) & (idx < n_cycles)
    col = jnp.clip(idx, 0, n_cycles - 1)
    def put(arr, val):
      return arr.at[jnp.arange(2), col].set(jnp.where(write, val, arr[jnp.arange(2), col]))
    table = CycleTable(
        duration_s=put(table.duration_s, c.duration_s), eta=put(table.eta, c.eta),
        w_pos_j=put(table.w_pos_j, c.w_pos_j), w_neg_j=put(table.w_neg_j, c.w_neg_j),
        peak_power_w=put(table.peak_power_w, c.peak_power_w),
        effort_rms_nm=put(table.effort_rms_nm, out.effort_rms_nm),
        eta_true=put(table.eta_true, eta_true),
        recorded=table.recorded + write.astype(jnp.int32),
        muscle=jax.tree.map(put, table.muscle, out.muscle))
    return table, complete + c.complete.astype(jnp.int32), true_w

  def block(carry):
    state, table, complete, true_w, i, key = carry
    key, sub = jax.random.split(key)
    def body(c, k):
      state, table, complete, true_w = c
      state, out = step(m, params, state, inputs, k)
      table, complete, true_w = record((table, complete, true_w), out)
      return (state, table, complete, true_w), None
    (state, table, complete, true_w), _ = jax.lax.scan(
        body, (state, table, complete, true_w), jax.random.split(sub, BLOCK_STEPS), unroll=scan_unroll())
    return state, table, complete, true_w, i + BLOCK_STEPS, key

  def cond(carry):
    _, table, _, _, i, _ = carry
    return jnp.any(table.recorded < n_cycles) & (i < until_steps)

  return jax.lax.while_loop(cond, block, carry)


def run_cycles(m: mjx.Model, params: SimParams, inputs: SimInputs, key, n_cycles: int,
               warmup_cycles: int, max_steps: int, true_power: bool = False) -> CycleTable:
  """Simulates one subject until `n_cycles` whole cycles past `warmup_cycles` are recorded on
  both sides, or `max_steps`. One compiled loop; `n_cycles`, `warmup_cycles` static, `max_steps`
  may be traced (`start_cycles`, then `advance_cycles` to `max_steps`).

  `true_power` (static) also scores each cycle's η from the true torque and velocity
  (`eta_true`, else NaN). It is off by default because it changes how XLA fuses the measured
  torque's arithmetic, and with it the last bits of the measured η."""
  carry = start_cycles(m, params, inputs, key, n_cycles)
  return advance_cycles(m, params, inputs, carry, n_cycles, warmup_cycles, max_steps, true_power)[1]


def rollout(m: mjx.Model, params: SimParams, inputs: SimInputs, key, n_steps: int) -> StepOutputs:
  """1 kHz outputs of one subject over `n_steps` (for plots and tests of a few subjects only)."""
  key, k0 = jax.random.split(key)
  state = init(m, params, inputs, k0)
  def body(s, k):
    return step(m, params, s, inputs, k)
  _, outs = jax.lax.scan(body, state, jax.random.split(key, n_steps))
  return outs
