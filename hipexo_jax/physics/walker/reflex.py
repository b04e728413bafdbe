"""The walker's motor control: the reflex controller of Geyer & Herr (2010, IEEE TNSRE 18:263,
Sec. II.B and Table I), in the form SCONE implements and ships it (Geijtenbeek 2019, JOSS 4:1421;
`scenarios/Tutorials/data/ControllerGH2010.scone`, whose initial values are the paper's), for one
subject; every gain in one pytree (`ReflexParams`), so a population of controllers is a batch.

Each leg is in stance while its ground load exceeds `stance_load` body weights, else in swing; a
stance leg is in *liftoff* (the trailing leg of double support) while the other leg is loaded too
and lies ahead. With F̃ = F / F0 (tendon force), l̃ = l_M / l_opt, θ the trunk's forward lean and
θ̇ its rate, and signals delayed by 20 ms (SOL, GAS, TA), 10 ms (VAS) or 5 ms (HAM, GLU, HFL, the
trunk), the excitations are (S₀ = `prestim`, [x]⁺ = max(x, 0)):

- every state: TA = S₀ + G_TA [l̃_TA − l_off,TA]⁺ − G_SOL,TA F̃_SOL (dorsiflexion and its
  inhibition by the soleus);
- stance and liftoff: SOL += G_SOL F̃_SOL, GAS += G_GAS F̃_GAS (positive force feedback);
- stance: VAS += S₀,VAS + G_VAS F̃_VAS while the knee is flexed past `vas_knee_min` (no knee
  hyperextension); trunk balance by the hip muscles, GLU, HAM += S₀,bal + k_p (θ − θ_ref) + k_d θ̇
  and HFL += S₀,bal − k_p (θ − θ_ref) − k_d θ̇;
- liftoff: HFL += ΔS, GLU −= ΔS (swing initiation);
- swing: HFL += G_HFL [l̃_HFL − l_off,HFL]⁺ − G_HAM,HFL [l̃_HAM − l_off,HAM]⁺ + k_lean (θ − θ_ref) +
  k_lean,d θ̇; GLU += G_GLU F̃_GLU; HAM += G_HAM F̃_HAM (late-swing retraction, and the stretched
  hamstrings stopping the swing).

Excitations are clipped to [0.01, 1]. Where this follows SCONE rather than the paper: the trunk
terms are not rectified and not scaled by the leg's load, and the swing lean term is continuous
(the paper takes θ at take-off) with a rate term; the vasti's knee condition replaces the paper's
knee-overextension inhibition.

Ours, for treadmill walking (neither paper has it): the lean target θ_ref moves with the walker's
drift on the belt, θ_ref + k_x x + k_v ẋ (x, ẋ the hip's position and velocity in the lab; a person
stays on a treadmill by looking), clipped to ± `drift_max` rad; Song & Geyer (2015, J Physiol
593:3493) control speed through foot placement instead.
"""

import jax
import jax.numpy as jnp

from hipexo_jax.core.pytrees import pytree
from hipexo_jax.physics.walker.mtu import GAS, GLU, HAM, HFL, N, SOL, TA, VAS

DELAY_LONG, DELAY_MID, DELAY_SHORT = 20, 10, 5  # steps of 1 ms
RING = DELAY_LONG + 1
# per muscle: which delay its own feedback takes
MUSCLE_DELAY = (DELAY_SHORT, DELAY_SHORT, DELAY_SHORT, DELAY_MID, DELAY_LONG, DELAY_LONG, DELAY_LONG)


@pytree
class ReflexParams:
  """The controller's gains (Geyer & Herr 2010, Table I, as SCONE's GH2010 controller starts them);
  scalars, one set for both legs."""
  prestim: jax.Array  # S₀ of every muscle
  stance_load: jax.Array  # body weights
  g_sol: jax.Array
  g_gas: jax.Array
  g_ta: jax.Array
  loff_ta: jax.Array
  g_sol_ta: jax.Array
  g_vas: jax.Array
  s0_vas: jax.Array
  vas_knee_min: jax.Array  # rad of knee flexion
  kp_trunk: jax.Array  # per rad
  kd_trunk: jax.Array  # per rad/s
  theta_ref: jax.Array  # rad, forward lean
  s0_bal: jax.Array
  delta_s: jax.Array
  g_hfl: jax.Array
  loff_hfl: jax.Array
  g_ham_hfl: jax.Array
  loff_ham: jax.Array
  k_lean: jax.Array
  kd_lean: jax.Array
  g_ham: jax.Array
  g_glu: jax.Array
  k_x: jax.Array  # rad per m of drift (ours)
  k_v: jax.Array  # rad per m/s of drift (ours)
  drift_max: jax.Array  # rad


FIELDS = tuple(f for f in ReflexParams.__dataclass_fields__)
# Geyer & Herr 2010 Table I / SCONE ControllerGH2010.scone initial values; the drift gains ours.
PUBLISHED = dict(prestim=0.01, stance_load=0.1, g_sol=1.2, g_gas=1.1, g_ta=1.1, loff_ta=0.71, g_sol_ta=0.3,
                 g_vas=1.15, s0_vas=0.09, vas_knee_min=0.175, kp_trunk=1.91, kd_trunk=0.25, theta_ref=0.105,
                 s0_bal=0.05, delta_s=0.25, g_hfl=0.35, loff_hfl=0.6, g_ham_hfl=4.0, loff_ham=0.85, k_lean=1.15,
                 kd_lean=0.25, g_ham=0.65, g_glu=0.4, k_x=0.0, k_v=0.0, drift_max=0.1)


def published() -> ReflexParams:
  return ReflexParams(**{k: jnp.float32(v) for k, v in PUBLISHED.items()})


def from_vector(v) -> ReflexParams:
  """A `ReflexParams` from a vector in `FIELDS` order (what a tuner searches)."""
  return ReflexParams(**{k: v[i] for i, k in enumerate(FIELDS)})


def to_vector(p: ReflexParams):
  return jnp.stack([jnp.asarray(getattr(p, k), jnp.float32) for k in FIELDS])


@pytree
class Signals:
  """What the spinal circuits sense at a step (the ring buffer's row)."""
  force: jax.Array  # (2 legs, 7) F / F0
  length: jax.Array  # (2 legs, 7) l_M / l_opt
  knee: jax.Array  # (2,) knee flexion, rad
  trunk: jax.Array  # (2,) θ (forward lean), θ̇


@pytree
class ReflexState:
  ring: Signals  # each leaf with a leading (RING,) axis
  head: jax.Array  # int: the ring's row of the current step


def init(now: Signals) -> ReflexState:
  """A ring filled with the current signals (the walker starts as if it had been in this state)."""
  return ReflexState(ring=jax.tree.map(lambda x: jnp.broadcast_to(x, (RING,) + x.shape), now),
                     head=jnp.zeros((), jnp.int32))


def push(state: ReflexState, now: Signals) -> ReflexState:
  head = jnp.mod(state.head + 1, RING)
  return ReflexState(ring=jax.tree.map(lambda r, x: r.at[head].set(x), state.ring, now), head=head)


def delayed(state: ReflexState, steps: int) -> Signals:
  return jax.tree.map(lambda r: r[jnp.mod(state.head - steps, RING)], state.ring)


def gait_states(p: ReflexParams, load_bw, ankle_x):
  """(stance, liftoff), each (2,) bool, from each leg's ground load (body weights) and its ankle's
  forward position."""
  stance = load_bw > p.stance_load
  contra = stance[::-1]
  behind = ankle_x < ankle_x[::-1]
  return stance, stance & contra & behind


def excitations(p: ReflexParams, state: ReflexState, stance, liftoff, drift_x, drift_v):
  """Excitations (2 legs, 7) of the circuits of the module docstring."""
  s_long, s_mid, s_short = (delayed(state, d) for d in (DELAY_LONG, DELAY_MID, DELAY_SHORT))
  lean_ref = p.theta_ref + jnp.clip(p.k_x * drift_x + p.k_v * drift_v, -p.drift_max, p.drift_max)
  theta, theta_d = s_short.trunk[0], s_short.trunk[1]
  bal = p.kp_trunk * (theta - lean_ref) + p.kd_trunk * theta_d

  def leg(i):
    st, lo = stance[i], liftoff[i]
    early = st & ~lo
    sw = ~st
    fl, ll, fm, fs, ls = s_long.force[i], s_long.length[i], s_mid.force[i], s_short.force[i], s_short.length[i]
    u = jnp.full((N,), p.prestim)
    u = u.at[TA].add(p.g_ta * jnp.maximum(ll[TA] - p.loff_ta, 0.0) - p.g_sol_ta * fl[SOL])
    u = u.at[SOL].add(jnp.where(st, p.g_sol * fl[SOL], 0.0))
    u = u.at[GAS].add(jnp.where(st, p.g_gas * fl[GAS], 0.0))
    vas_on = early & (s_mid.knee[i] > p.vas_knee_min)
    u = u.at[VAS].add(jnp.where(vas_on, p.s0_vas + p.g_vas * fm[VAS], 0.0))
    u = u.at[GLU].add(jnp.where(early, p.s0_bal + bal, 0.0) + jnp.where(lo, -p.delta_s, 0.0)
                      + jnp.where(sw, p.g_glu * fs[GLU], 0.0))
    u = u.at[HAM].add(jnp.where(early, p.s0_bal + bal, 0.0) + jnp.where(sw, p.g_ham * fs[HAM], 0.0))
    swing_hfl = (p.g_hfl * jnp.maximum(ls[HFL] - p.loff_hfl, 0.0) - p.g_ham_hfl * jnp.maximum(ls[HAM] - p.loff_ham, 0.0)
                 + p.k_lean * (theta - lean_ref) + p.kd_lean * theta_d)
    u = u.at[HFL].add(jnp.where(early, p.s0_bal - bal, 0.0) + jnp.where(lo, p.delta_s, 0.0)
                      + jnp.where(sw, swing_hfl, 0.0))
    return jnp.clip(u, 0.01, 1.0)

  return jnp.stack([leg(0), leg(1)])
