"""One walker wearing the exoskeleton, stepped by MJX at 1 kHz; written for one subject.

`step(m, params, state, inputs, key) -> (state, outputs)`: the reflexes read their delayed signals
and set the excitations; the muscles (activation, compliant fibres) move on and give the joint
moments; the ground pushes on the feet (`contact`); the exo's sensors and controller act exactly
as on the tracked human (`physics.sim`: same `SimInputs`, `ExoParams`, controller, η); then MJX
integrates. Nothing prescribes the motion: a walker that does not keep itself up falls, and a
fall is recorded (`Fall`), never hidden.

Human adaptation on the walker (`AdaptParams`, `AdaptState`; the tracked human's three models,
`human.adapt_update`, acting on what the walker controls). Each leg carries a feed-forward
correction c = x_f + x_s added to its gluteus (hip extensor) excitation in stance. What the walker
senses is its gait: at each leg's lift-off, the stride's error is e = G (h − h₀), h the hip angle
averaged over that stance (flexion +, rad) and h₀ its average over the zero-torque strides (the
walker's own gait before assistance), G = `ADAPT_GAIN` excitation per rad. The person adapts to the
assistance: c moves only while assisted. `none`: c = 0 (the walker's reflexes alone, bit for bit);
`error_based` (Smith et al. 2006, two states): an exo that extends the hip (e < 0) is answered by
less gluteus drive, learned fast then slowly, until the stance hip is back at h₀; `error_effort`
(Emken et al. 2007): the same error term plus the retention f < 1 applied to the total drive
u_nom + c (u_nom: the reflexes' gluteus excitation averaged over the stance), so the walker gives
up extensor drive until the error it causes balances the effort it saves.
"""

import jax
import jax.numpy as jnp
import numpy as np

from hipexo_jax.core.pytrees import pytree, static
from hipexo_jax.physics import controller, human, metabolics, sensors
from hipexo_jax.physics import sim as tracked
from hipexo_jax.physics.model import mjx
from hipexo_jax.physics.muscles import MuscleParams
from hipexo_jax.physics.walker import body as B
from hipexo_jax.physics.walker import contact, mtu, reflex

FREE, ZERO_TORQUE, ASSIST = tracked.FREE, tracked.ZERO_TORQUE, tracked.ASSIST
# Falls: the hip below this fraction of the standing leg length, the trunk past this lean, or the hip
# this far from the treadmill's centre (off its belt, a 1.5 m deck).
FALL_HIP_FRACTION = 0.6
FALL_PITCH_RAD = 1.0
FALL_DRIFT_M = 0.75
FALL_KINDS = ("none", "collapse", "trunk", "off_back", "off_front")
# Soft joint limits: a spring-damper past each range (rad; knee flexion, ankle dorsiflexion +)
# standing for the ligaments and bony stops; our values, as stiff as the 1 ms step allows for a
# foot's inertia.
KNEE_RANGE = (0.0, 2.4)
ANKLE_RANGE = (-0.75, 0.5)
HIP_RANGE = (-0.6, 1.6)
LIMIT_NM_RAD_KG = 4.0  # per kg of body mass
LIMIT_NMS_RAD_KG = 0.05
START = ("pitch", "hip_l", "knee_l", "ankle_l", "hip_r", "knee_r", "ankle_r")
# G of the adaptation's error (module docstring), gluteus excitation per rad of the stance-mean hip
# angle: our choice, set so that G times the walker's measured sensitivity of that angle to a
# stance gluteus offset is about 1 (docs/walker.md), as the two-state model's B is a share of the
# error corrected per stride.
ADAPT_GAIN = 1.0


@pytree
class AdaptParams:
  model: jax.Array  # int32: index of `human.ADAPTATION_MODELS`
  two_state: jax.Array  # (4,) A_f, B_f, A_s, B_s (error_based)
  effort_fg: jax.Array  # (2,) f, g (error_effort)
  gain: jax.Array  # G, excitation per rad


def adapt_params(model: str = "none", two_state=None, effort_fg=None, gain: float = ADAPT_GAIN) -> AdaptParams:
  """A subject's adaptation on the walker: its model and rates (a `people.subjects.Subject`'s
  `adaptation`, `two_state`, `effort_fg`, which hold their defaults); no rates for `none`."""
  if model != "none" and (two_state is None or effort_fg is None):
    raise ValueError(f"adaptation={model!r} needs its two_state and effort_fg (a Subject's)")
  return AdaptParams(model=np.int32(human.ADAPTATION_MODELS.index(model)),
                     two_state=np.asarray(two_state if two_state is not None else (0.0,) * 4, np.float32),
                     effort_fg=np.asarray(effort_fg if effort_fg is not None else (0.0, 0.0), np.float32),
                     gain=np.float32(gain))


@pytree
class AdaptState:
  x_fast: jax.Array  # (2 legs,) gluteus excitation correction in stance, fast (or single) state
  x_slow: jax.Array  # (2,) slow state
  base_rad: jax.Array  # (2,) h₀: the zero-torque strides' stance-mean hip angle, rad
  n_base: jax.Array  # (2,) zero-torque stances averaged into it
  acc: jax.Array  # (2, 3) over the leg's current stance: ∫ hip dt, ∫ u_GLU dt, ∫ dt
  was_stance: jax.Array  # (2,) bool


@pytree
class WalkerParams:
  body: B.WalkerBody
  contact: contact.ContactParams
  muscles: MuscleParams  # the seven of `mtu.MUSCLES`
  reflex: reflex.ReflexParams
  exo: tracked.ExoParams
  ctrl: controller.ControllerParams
  belt_mps: jax.Array  # the treadmill's speed, the subject's walking speed
  start: jax.Array  # (7,) offsets of the start posture (`START`), rad: tuned with the reflexes
  adapt: AdaptParams
  dt: float = static(0.001)


@pytree
class Fall:
  fallen: jax.Array  # bool
  kind: jax.Array  # int, index of FALL_KINDS
  time_s: jax.Array  # when (inf: never)


@pytree
class CycleSums:
  """What the muscles did over the current cycle of each side (the exo's detected cycles), (2,)
  each: integrals over the cycle (the side's leg, or both legs where named), its running peak."""
  metabolic_j: jax.Array  # ∫ metabolic power of both legs' muscles dt, J
  glut_sq: jax.Array  # ∫ a_GLU² dt of the side's leg, s
  glut_peak: jax.Array
  activation_sq: jax.Array  # ∫ Σ a² dt over both legs, s
  flexor_sq: jax.Array  # ∫ max(τ_hip, 0)² dt of the side's leg (the muscles' hip moment), N²m²s
  extensor_sq: jax.Array  # ∫ max(−τ_hip, 0)² dt of the side's leg, N²m²s
  t: jax.Array  # ∫ dt


@pytree
class WalkerState:
  d: mjx.Data
  muscle: mtu.MuscleState
  reflex: reflex.ReflexState
  anchor: jax.Array  # (2 legs, 2 points) the contact's stuck points, m
  ctrl: controller.ControllerState  # batched over the two sides
  sums: CycleSums
  fall: Fall
  time_s: jax.Array
  adapt: AdaptState


@pytree
class WalkerOutputs:
  """A step's outputs; `cycle`, `effort_rms_nm` and `muscle` are the tracked human's
  (`physics.sim.StepOutputs`), so the protocol reads either the same way."""
  cycle: controller.CycleRecord  # (2,) per side
  effort_rms_nm: jax.Array  # (2,) RMS of the side's muscles' hip extensor moment over the cycle that closes
  muscle: tracked.MuscleCycle  # (2,) each: the muscles over that cycle (reserve_rms_nm 0: the walker has none)
  metabolic_w: jax.Array  # metabolic power of the 14 muscles, W (Umberger 2010, `metabolics`)
  activation: jax.Array  # (2 legs, 7)
  grf_n: jax.Array  # (2 legs, 2): each foot's ground force (x, z), N
  tau_int_nm: jax.Array  # (2,) true interaction torque
  tau_motor_nm: jax.Array  # (2,)
  muscle_torque_nm: jax.Array  # (2 legs, 3): hip, knee, ankle moments of the muscles
  qpos: jax.Array
  qvel: jax.Array
  stance: jax.Array  # (2,) bool
  slip_w: jax.Array  # power the feet's friction dissipates, W (`contact.ContactOut.slip_w`)
  fall: Fall
  glu_correction: jax.Array  # (2,) the adaptation's c, gluteus excitation added in stance


def signals(p: WalkerParams, qpos, qvel, legs: mtu.LegForces) -> reflex.Signals:
  return reflex.Signals(force=legs.force_n / p.muscles.max_force_n, length=legs.length_norm,
                        knee=qpos[jnp.array(B.KNEE)], trunk=jnp.stack([qpos[B.PITCH], qvel[B.PITCH]]))


def _leg_angles(x):
  return jnp.stack([x[jnp.array(j)] for j in B.LEG_JOINTS])  # (2 legs, 3)


def _limits(p: WalkerParams, qpos, qvel):
  """Soft joint-limit moments (nq,), flexion/dorsiflexion +."""
  k, b = LIMIT_NM_RAD_KG * p.body.mass_kg, LIMIT_NMS_RAD_KG * p.body.mass_kg
  out = jnp.zeros_like(qpos)
  for joints, (lo, hi) in ((B.HIP, HIP_RANGE), (B.KNEE, KNEE_RANGE), (B.ANKLE, ANKLE_RANGE)):
    j = jnp.array(joints)
    q, qd = qpos[j], qvel[j]
    under, over = jnp.minimum(q - lo, 0.0), jnp.maximum(q - hi, 0.0)
    tau = -k * (under + over) - b * qd * ((under < 0) | (over > 0))
    out = out.at[j].set(tau)
  return out


def initial_qpos(p: WalkerParams, speed_scale=1.0):
  """A walking posture to start from: SCONE's InitStateGait10 (its 1 m/s gait: right leg in stance,
  left in swing; coordinates converted to this model's signs) plus the subject's `start` offsets,
  the hip set so the lowest foot point touches the ground, and its velocities scaled by
  `speed_scale` (the walking speed / 1 m/s)."""
  q = jnp.zeros(B.NQ).at[B.PITCH].set(0.0336)
  q = q.at[jnp.array(B.LEG_JOINTS[1])].set(jnp.array([0.165239, 0.0888009, 0.0197104]))
  q = q.at[jnp.array(B.LEG_JOINTS[0])].set(jnp.array([0.232604, 1.22703, -0.167279]))
  q = q.at[jnp.array((B.PITCH,) + B.LEG_JOINTS[0] + B.LEG_JOINTS[1])].add(p.start)
  v = jnp.zeros(B.NQ).at[B.PITCH].set(0.572135).at[B.ROOT_Z].set(0.0545873)
  v = v.at[jnp.array(B.LEG_JOINTS[1])].set(jnp.array([-0.576377, -0.175894, 0.988937]))
  v = v.at[jnp.array(B.LEG_JOINTS[0])].set(jnp.array([4.90666, 3.59786, 0.633253]))
  pts = B.contact_points(p.body, q)
  q = q.at[B.ROOT_Z].set(-jnp.min(pts[..., 1]) - 0.002)
  q = q.at[jnp.array(B.EXO)].set(q[jnp.array(B.HIP)])
  v = v * speed_scale
  v = v.at[jnp.array(B.EXO)].set(v[jnp.array(B.HIP)])
  return q, v


# SCONE's InitStateGait10 activations, in `mtu.MUSCLES` order (left leg: swing; right: stance).
INIT_ACTIVATION = np.array([[0.0404854, 0.398868, 0.0103383, 0.0101409, 0.063329, 0.0336481, 0.128048],
                            [0.01, 0.0101668, 0.0459652, 0.0702039, 0.0178569, 0.0141444, 0.0703571]], np.float32)


def init(m: mjx.Model, p: WalkerParams, inputs: tracked.SimInputs, key) -> WalkerState:
  qpos, qvel = initial_qpos(p, p.belt_mps / 1.0)
  d = mjx.make_data(m).replace(qpos=qpos, qvel=qvel)
  a = jnp.asarray(INIT_ACTIVATION)
  angles = _leg_angles(qpos)
  fiber = jax.vmap(lambda q, a_: mtu.equilibrium_fiber(p.muscles, q, a_))(angles, a)
  legs = jax.vmap(lambda a_, f, q, qd: mtu.leg_forces(p.muscles, a_, f, q, qd))(a, fiber, angles, _leg_angles(qvel))
  pts = B.contact_points(p.body, qpos)
  worn = inputs.mode != FREE
  m_exo = tracked.with_exo(m, p.exo, worn, B.EXO)
  sens = sensors.read(m_exo, d, jnp.zeros(()), p.exo.angle_noise_rad, p.exo.torque_noise_nm,
                      jax.random.normal(key, (4,)), worn=worn, exo=B.EXO, hip=B.HIP)
  ctrl = jax.vmap(lambda an, t: controller.init(p.ctrl, an, t, 0.0))(sens.angle_rad, sens.torque_nm)
  z = jnp.zeros(2)
  return WalkerState(d=d, muscle=mtu.MuscleState(activation=a, fiber_m=fiber),
                     reflex=reflex.init(signals(p, qpos, qvel, legs)), anchor=pts[..., 0], ctrl=ctrl,
                     sums=CycleSums(z, z, z, z, z, z, z),
                     fall=Fall(fallen=jnp.zeros((), bool), kind=jnp.zeros((), jnp.int32), time_s=jnp.full((), jnp.inf)),
                     time_s=jnp.zeros(()),
                     adapt=AdaptState(x_fast=z, x_slow=z, base_rad=z, n_base=z, acc=jnp.zeros((2, 3)),
                                      was_stance=jnp.zeros(2, bool)))


def _fall(p: WalkerParams, state: WalkerState, qpos) -> Fall:
  hip_z, pitch, x = qpos[B.ROOT_Z], qpos[B.PITCH], qpos[B.ROOT_X]
  kinds = jnp.array([hip_z < FALL_HIP_FRACTION * p.body.leg_m, jnp.abs(pitch) > FALL_PITCH_RAD,
                     x < -FALL_DRIFT_M, x > FALL_DRIFT_M])
  now = jnp.any(kinds)
  new = now & ~state.fall.fallen
  return Fall(fallen=state.fall.fallen | now, kind=jnp.where(new, 1 + jnp.argmax(kinds), state.fall.kind),
              time_s=jnp.where(new, state.time_s, state.fall.time_s))


def _cycles(p: WalkerParams, sums: CycleSums, a, hip_nm, metabolic_w, event):
  """Each side's cycle that closes at its `event` (`tracked.MuscleCycle`, and the extensor RMS),
  and the sums with this step added (reset where a cycle closed)."""
  t = jnp.maximum(sums.t, 1e-6)
  cycle = tracked.MuscleCycle(metabolic_w=sums.metabolic_j / t, gluteus_rms=jnp.sqrt(sums.glut_sq / t),
                              gluteus_peak=sums.glut_peak, activation_sq=sums.activation_sq / t,
                              flexor_rms_nm=jnp.sqrt(sums.flexor_sq / t), reserve_rms_nm=jnp.zeros(2))
  extensor = jnp.sqrt(sums.extensor_sq / t)
  dt = p.dt
  keep = lambda acc, x: jnp.where(event, 0.0, acc) + x
  glut = a[:, mtu.GLU]
  new = CycleSums(metabolic_j=keep(sums.metabolic_j, metabolic_w * dt), glut_sq=keep(sums.glut_sq, glut ** 2 * dt),
                  glut_peak=jnp.maximum(jnp.where(event, 0.0, sums.glut_peak), glut),
                  activation_sq=keep(sums.activation_sq, jnp.sum(a * a) * dt),
                  flexor_sq=keep(sums.flexor_sq, jnp.maximum(hip_nm, 0.0) ** 2 * dt),
                  extensor_sq=keep(sums.extensor_sq, jnp.maximum(-hip_nm, 0.0) ** 2 * dt), t=keep(sums.t, dt))
  return new, cycle, extensor


def _adapt(p: WalkerParams, s: AdaptState, u, stance, qpos, mode):
  """The excitations with the adaptation's gluteus correction in stance, and the adaptation's next
  state (module docstring): a leg's lift-off closes its stance's averages."""
  c = s.x_fast + s.x_slow
  u_glu = u[:, mtu.GLU]
  u = u.at[:, mtu.GLU].set(jnp.clip(u_glu + jnp.where(stance, c, 0.0), 0.01, 1.0))
  hip = qpos[jnp.array(B.HIP)]
  acc = jnp.where(stance[:, None], s.acc + jnp.stack([hip, u_glu, jnp.ones(2)], -1) * p.dt, s.acc)
  end = s.was_stance & ~stance
  t = jnp.maximum(acc[:, 2], p.dt)
  mean_hip, u_nom = acc[:, 0] / t, acc[:, 1] / t
  zt = end & (mode == ZERO_TORQUE)
  n_base = s.n_base + zt
  base = jnp.where(zt, s.base_rad + (mean_hip - s.base_rad) / jnp.maximum(n_base, 1.0), s.base_rad)
  a = p.adapt
  xf, xs = human.adapt_update(a.model, a.two_state, a.effort_fg, s.x_fast, s.x_slow,
                              a.gain * (mean_hip - s.base_rad), u_nom)
  learn = end & (mode == ASSIST) & (s.n_base > 0)
  new = AdaptState(x_fast=jnp.where(learn, xf, s.x_fast), x_slow=jnp.where(learn, xs, s.x_slow), base_rad=base,
                   n_base=n_base, acc=jnp.where(end[:, None], 0.0, acc), was_stance=stance)
  return u, new, c


def step(m: mjx.Model, p: WalkerParams, state: WalkerState, inputs: tracked.SimInputs, key):
  """One 1 kHz step of one walker under the caller's `inputs`. Returns (state, WalkerOutputs)."""
  noise = jax.random.normal(key, (4,))
  worn = inputs.mode != FREE
  m = tracked.with_exo(m, p.exo, worn, B.EXO)
  d = state.d
  qpos, qvel = d.qpos, d.qvel

  # The exo's controller: sees only its sensors (as on the tracked human).
  sens = sensors.read(m, d, state.time_s, p.exo.angle_noise_rad, p.exo.torque_noise_nm, noise, worn=worn,
                      exo=B.EXO, hip=B.HIP)
  assist_on = (inputs.mode == ASSIST) & inputs.assist_sides
  ctrl, tau_motor, cycle = jax.vmap(
      lambda s, an, t, on, tp: controller.step(
          p.ctrl, s, an, t, sens.time_s,
          controller.Command(assist_on=on, timing_pct=tp, ramp_cycles=inputs.ramp_cycles), p.dt))(
      state.ctrl, sens.angle_rad, sens.torque_nm, assist_on, inputs.timing_pct)
  tau_motor = jnp.where(worn, tau_motor, 0.0)
  tau_int = sensors.cuff_torque(m, qpos, qvel, B.EXO, B.HIP)

  # Ground, gait states, reflexes, muscles.
  ground = contact.forces(p.contact, p.body, qpos, qvel, state.anchor, p.belt_mps, p.dt)
  load = jnp.sum(ground.force[..., 1], -1) / (p.body.mass_kg * contact.GRAVITY)
  pts = B.contact_points(p.body, qpos)
  stance, liftoff = reflex.gait_states(p.reflex, load, pts[:, 0, 0])
  u = reflex.excitations(p.reflex, state.reflex, stance, liftoff, qpos[B.ROOT_X], qvel[B.ROOT_X])
  u, adapt, glu_c = _adapt(p, state.adapt, u, stance, qpos, inputs.mode)
  a, fiber, legs = jax.vmap(lambda a_, f, u_, q, qd: mtu.step_leg(p.muscles, a_, f, u_, q, qd, p.dt))(
      state.muscle.activation, state.muscle.fiber_m, u, _leg_angles(qpos), _leg_angles(qvel))
  # Umberger (2003): A = u where u > a, else (u + a) / 2
  big_a = jnp.where(u > a, u, 0.5 * (u + a))
  heat, work = jax.vmap(lambda A, lg: metabolics.rates(p.muscles, A, lg.length_norm, lg.velocity_m_s,
                                                       lg.fiber_force_n))(big_a, legs)
  metabolic = jnp.sum((heat + work) * p.muscles.mass_kg)

  qfrc = ground.qfrc + _limits(p, qpos, qvel)
  for leg, joints in enumerate(B.LEG_JOINTS):
    qfrc = qfrc.at[jnp.array(joints)].add(legs.torque_nm[leg])
  ex = jnp.array(B.EXO)
  qfrc = qfrc.at[ex].add(-p.exo.coulomb_friction_nm * jnp.tanh(qvel[ex] / p.exo.friction_eps_rad_s))
  d = mjx.step(m, d.replace(ctrl=tau_motor, qfrc_applied=qfrc))

  sums, muscle_cycle, extensor = _cycles(p, state.sums, a, legs.torque_nm[:, 0], metabolic, cycle.event)
  new = WalkerState(d=d, muscle=mtu.MuscleState(activation=a, fiber_m=fiber),
                    reflex=reflex.push(state.reflex, signals(p, qpos, qvel, legs)), anchor=ground.anchor,
                    ctrl=ctrl, sums=sums, fall=_fall(p, state, qpos), time_s=state.time_s + p.dt, adapt=adapt)
  out = WalkerOutputs(cycle=cycle, effort_rms_nm=extensor, muscle=muscle_cycle, metabolic_w=metabolic, activation=a,
                      grf_n=jnp.sum(ground.force, 1),
                      tau_int_nm=tau_int, tau_motor_nm=tau_motor, muscle_torque_nm=legs.torque_nm, qpos=qpos,
                      qvel=qvel, stance=stance, slip_w=ground.slip_w, fall=new.fall, glu_correction=glu_c)
  return new, out


def rollout(m: mjx.Model, p: WalkerParams, inputs: tracked.SimInputs, key, n_steps: int):
  """1 kHz outputs of one walker over `n_steps` (plots, tests, a few subjects)."""
  key, k0 = jax.random.split(key)
  state = init(m, p, inputs, k0)
  return jax.lax.scan(lambda s, k: step(m, p, s, inputs, k), state, jax.random.split(key, n_steps))
