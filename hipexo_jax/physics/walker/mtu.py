"""The walker's muscles: the seven per leg of Geyer & Herr (2010, IEEE TNSRE 18:263, Fig. 1) as
Hill-type muscle-tendon units that move the skeleton.

Muscles (`MUSCLES`; Geyer & Herr's names in `GH`): gluteus maximus (GLU), iliopsoas (HFL),
hamstrings (HAM, biarticular), vasti (VAS), gastrocnemius (GAS, biarticular), soleus (SOL), tibialis
anterior (TA), with the parameters and paths of OpenSim's gait10dof18musc (`assets/gait10dof18musc.json`;
the three ankle muscles and the ankle added to it from the same file) and the body scaling of
`physics.muscles` (lengths ∝ height, F0 ∝ muscle volume / height, Handsfield et al. 2014).

Geometry. Each unit's length is fitted once (least squares, degree `muscles.FIT_DEGREE`) as a
polynomial of the two coordinates its path crosses: (hip, knee) for GLU, HFL, HAM, VAS, (knee,
ankle) for GAS, SOL, TA, over `HIP_BOX`, `KNEE_BOX`, `ANKLE_BOX`; moment
arms are r = −∂L/∂q of the same polynomial; outside the boxes the angles are clamped.

Dynamics, per muscle:

- excitation-activation, first order with an activation-dependent time constant (Thelen 2003, J
  Biomech Eng 125:70, eqs. 1-2, the model of the source's Millard2012EquilibriumMuscle): ȧ = (u − a)/τ,
  τ = τ_act (0.5 + 1.5 a) when u > a, else τ_deact / (0.5 + 1.5 a); τ_act 10 ms, τ_deact 40 ms, u and
  a at least 0.01 (the source's); integrated exactly over a step with τ held;
- rigid tendons for GLU, HFL, HAM, VAS and TA (their tendon slack lengths are at most ~2.6 times
  their fibres'), the fibre force F = (a F0 f_L f_V + F0 f_PE) cos α as in `physics.muscles`;
- compliant tendons for the plantarflexors GAS and SOL (tendons 5–6.5 times their fibres: here
  compliance changes the fibres' operating length and velocity, and with them the force and the
  metabolic cost most; Zajac 1989, Crit Rev Biomed Eng 17:359; Arnold et al. 2013, J Exp Biol
  216:2150): the fibre length is a state, the tendon force F_T = F0 f_T(l_T / l_ts) with De Groote et
  al.'s (2016, Ann Biomed Eng 44:2922, eq. S1) tendon curve (k_T = 35: 4.9 % strain at F0), the fibre
  velocity from the equilibrium F_T = (a F0 f_L f_V + F0 f_PE) cos α with f_V inverted in closed form,
  and the fibre length integrated by implicit Euler (Newton's method on the one-unknown residual),
  because at low activation the explicit step is unstable at 1 kHz (the fibre's time constant a F0
  f_V' / (v_max l_opt k_T) falls under a millisecond).

Curves (f_L, f_V, f_PE) are De Groote et al.'s, shared with `physics.muscles`.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from hipexo_jax.core.pytrees import pytree
from hipexo_jax.physics import muscles as M

MUSCLES = ("glut_max", "iliopsoas", "hamstrings", "vasti", "gastroc", "soleus", "tib_ant")
GH = ("GLU", "HFL", "HAM", "VAS", "GAS", "SOL", "TA")
GLU, HFL, HAM, VAS, GAS, SOL, TA = range(7)
N = len(MUSCLES)
HIP_KNEE = (GLU, HFL, HAM, VAS)
KNEE_ANKLE = (GAS, SOL, TA)
COMPLIANT = (GAS, SOL)
# rad: the fits' ranges of hip flexion, knee flexion, ankle dorsiflexion (wider than the tracked
# human's `muscles.FIT_BOX`: a walker's swing knee flexes past 1.35 rad)
HIP_BOX, KNEE_BOX, ANKLE_BOX = (-0.6, 1.2), (0.0, 2.0), (-0.7, 0.5)
TENDON = (0.2, 1.0, 0.2, 35.0)  # De Groote et al. 2016, eq. S1: c1, c2, c3, k_T
NEWTON_STEPS = 4
# excitation-activation (the source's)
TAU_ACT_S, TAU_DEACT_S, MIN_ACTIVATION = 0.01, 0.04, 0.01


def params(body_mass_kg: float, height_m: float) -> M.MuscleParams:
  """The seven muscles of a body (`physics.muscles.params`' scaling), NumPy float32 leaves."""
  return M.params(body_mass_kg, height_m, names=MUSCLES)


@functools.cache
def _cubes() -> tuple[np.ndarray, np.ndarray]:
  """Least-squares coefficient cubes C[m, i, j] of L_m = Σ C[m, i, j] x^i y^j (i + j <= degree):
  (4, D+1, D+1) over (hip, knee) for `HIP_KNEE`, (3, D+1, D+1) over (knee, ankle) for `KNEE_ANKLE`."""
  deg, n = M.FIT_DEGREE, 61
  ex = M._exponents(deg)
  (h0, h1), (k0, k1) = HIP_BOX, KNEE_BOX
  out = []
  for names, (x0, x1), (y0, y1), lengths in (
      ([MUSCLES[i] for i in HIP_KNEE], (h0, h1), (k0, k1),
       lambda x, y, nm: M.path_lengths(x, y, 0.0, nm)),
      ([MUSCLES[i] for i in KNEE_ANKLE], (k0, k1), ANKLE_BOX,
       lambda x, y, nm: M.path_lengths(0.0 * x, x, y, nm))):
    xx, yy = np.meshgrid(np.linspace(x0, x1, n), np.linspace(y0, y1, n), indexing="ij")
    target = lengths(xx, yy, names).reshape(-1, len(names))
    basis = np.stack([xx.ravel() ** i * yy.ravel() ** j for i, j in ex], -1)
    coef = np.linalg.lstsq(basis, target, rcond=None)[0].T
    cube = np.zeros((len(names), deg + 1, deg + 1))
    for t, (i, j) in enumerate(ex):
      cube[:, i, j] = coef[:, t]
    out.append(cube)
  return out[0], out[1]


def _poly2(cube, x, y):
  """A cube's lengths and their partial derivatives in x and y at (x, y), by Horner's rule."""
  n = np.arange(1, cube.shape[-1])
  cy = M._horner(jnp.asarray(cube, jnp.float32), y)
  dy = M._horner(M._horner(jnp.asarray(cube[:, :, 1:] * n, jnp.float32), y), x)
  return M._horner(cy, x), M._horner(cy[:, 1:] * jnp.asarray(n, jnp.float32), x), dy


def geometry(p: M.MuscleParams, q):
  """Lengths (7,) m and moment arms (3 joints: hip, knee, ankle; 7) m of one leg's units at joint
  angles q = (hip, knee, ankle) (flexion, flexion, dorsiflexion +), scaled to the subject."""
  hk, ka = _cubes()
  (h0, h1), (k0, k1) = HIP_BOX, KNEE_BOX
  hip, knee, ankle = jnp.clip(q[0], h0, h1), jnp.clip(q[1], k0, k1), jnp.clip(q[2], *ANKLE_BOX)
  l1, d_hip, d_knee1 = _poly2(hk, hip, knee)
  l2, d_knee2, d_ankle = _poly2(ka, knee, ankle)
  z1, z2 = jnp.zeros(len(HIP_KNEE)), jnp.zeros(len(KNEE_ANKLE))
  length = p.scale * jnp.concatenate([l1, l2])
  arms = -p.scale * jnp.stack([jnp.concatenate([d_hip, z2]), jnp.concatenate([d_knee1, d_knee2]),
                               jnp.concatenate([z1, d_ankle])])
  return length, arms


def tendon_force(lt_norm):
  """Tendon force / F0 at tendon length / slack length (De Groote et al. 2016, eq. S1), >= 0."""
  c1, c2, c3, kt = TENDON
  return jnp.maximum(c1 * jnp.exp(kt * (lt_norm - c2)) - c3, 0.0)


def inverse_force_velocity(fv):
  """The normalized fibre velocity v / (v_max l_opt) at which De Groote's f_V equals `fv`
  (closed form of `muscles.force_velocity`; fv clipped into its range (0, 1.79))."""
  d0, d1, d2, d3 = M.D
  fv = jnp.clip(fv, 1e-3, 1.79)
  return (jnp.sinh((fv - d3) / d0) - d2) / d1


def activation_step(a, u, dt):
  """One step of Thelen's (2003) excitation-activation dynamics (module docstring): exact for a
  held τ, with τ taken at the step's midpoint activation (one predictor step), second order."""
  u = jnp.clip(u, MIN_ACTIVATION, 1.0)
  up = u > a  # a moves towards u within the step, so the branch holds throughout
  tau = lambda x: jnp.where(up, TAU_ACT_S * (0.5 + 1.5 * x), TAU_DEACT_S / (0.5 + 1.5 * x))
  pred = u + (a - u) * jnp.exp(-dt / tau(a))
  return u + (a - u) * jnp.exp(-dt / tau(0.5 * (a + pred)))


def _compliant_velocity(p, idx, length, fiber, a):
  """Fibre velocity (m/s, lengthening +) of the compliant units `idx` at fibre length `fiber` (m),
  MTU length `length`, activation `a`, from the force equilibrium; and its tendon force (N)."""
  f0, lopt, lts, w = (x[jnp.array(idx)] for x in (p.max_force_n, p.optimal_fiber_m, p.tendon_slack_m, p.fiber_width_m))
  fiber = jnp.maximum(fiber, 1.02 * w)
  along = jnp.sqrt(fiber ** 2 - w ** 2)
  cos_a = along / fiber
  f_t = f0 * tendon_force((length - along) / lts)
  lt = fiber / lopt
  fv = (f_t / (f0 * cos_a) - jnp.maximum(M.passive_force(lt), 0.0)) / jnp.maximum(a * M.force_length(lt), 1e-3)
  return M.V_MAX * lopt * inverse_force_velocity(fv), f_t


@pytree
class MuscleState:
  activation: jax.Array  # (2 legs, 7)
  fiber_m: jax.Array  # (2 legs, 2) fibre lengths of the compliant units (GAS, SOL), m


@pytree
class LegForces:
  """One leg's units at a step (each (7,) unless named)."""
  force_n: jax.Array  # tendon force, N
  length_norm: jax.Array  # fibre length / l_opt (the reflexes' length signal)
  velocity_m_s: jax.Array  # fibre velocity, lengthening +
  fiber_force_n: jax.Array  # contractile force a F0 f_L f_V, N
  torque_nm: jax.Array  # (3,) hip, knee, ankle moments of the leg's units (flexion, flexion, dorsiflexion +)


def leg_forces(p: M.MuscleParams, a, fiber, q, qd, fiber_velocity=None) -> LegForces:
  """One leg's units at activation `a` (7,), compliant fibre lengths `fiber` (2,), joint angles q and
  velocities qd (3,); the compliant fibres' velocity (2,) given, or else from their equilibrium."""
  length, arms = geometry(p, q)
  lengthening = -(arms.T @ qd)  # dL/dt = −Σ r q̇
  # rigid tendons (all units; the compliant ones' values are replaced below)
  along = jnp.maximum(length - p.tendon_slack_m, 1e-4)
  lm = jnp.sqrt(along ** 2 + p.fiber_width_m ** 2)
  cos_a = along / lm
  lt = lm / p.optimal_fiber_m
  v = cos_a * lengthening
  vt = jnp.clip(v / (M.V_MAX * p.optimal_fiber_m), -1.0, 1.0)
  f_ce = a * p.max_force_n * M.force_length(lt) * M.force_velocity(vt)
  force = (f_ce + p.max_force_n * jnp.maximum(M.passive_force(lt), 0.0)) * cos_a
  idx = jnp.array(COMPLIANT)
  vc, f_t = _compliant_velocity(p, COMPLIANT, length[idx], fiber, a[idx])
  vc = vc if fiber_velocity is None else fiber_velocity
  ltc = fiber / p.optimal_fiber_m[idx]
  cos_c = jnp.sqrt(jnp.maximum(1.0 - (p.fiber_width_m[idx] / fiber) ** 2, 1e-6))
  f_ce_c = jnp.maximum(f_t / cos_c - p.max_force_n[idx] * jnp.maximum(M.passive_force(ltc), 0.0), 0.0)
  force = force.at[idx].set(f_t)
  return LegForces(force_n=force, length_norm=lt.at[idx].set(ltc), velocity_m_s=v.at[idx].set(vc),
                   fiber_force_n=f_ce.at[idx].set(f_ce_c), torque_nm=arms @ force)


def step_leg(p: M.MuscleParams, a, fiber, u, q, qd, dt):
  """One leg over one step: activation from excitation `u` (7,), the compliant fibres by implicit
  Euler (l' = l + dt v(l'), Newton's method), then `leg_forces` at the new state. Returns
  (activation, fiber, LegForces)."""
  a = activation_step(a, u, dt)
  idx = jnp.array(COMPLIANT)
  length, _ = geometry(p, q)
  lc, ac = length[idx], a[idx]
  residual = lambda f: f - fiber - dt * _compliant_velocity(p, COMPLIANT, lc, f, ac)[0]
  new = fiber
  for _ in range(NEWTON_STEPS):
    r, dr = jax.jvp(residual, (new,), (jnp.ones_like(new),))
    new = jnp.clip(new - r / dr, 0.2 * p.optimal_fiber_m[idx], 2.0 * p.optimal_fiber_m[idx])
  return a, new, leg_forces(p, a, new, q, qd, (new - fiber) / dt)


def equilibrium_fiber(p: M.MuscleParams, q, a):
  """Fibre lengths (2,) of the compliant units in static equilibrium at angles q (3,) and activation
  a (7,): a state to start from (bisection on the force balance at zero fibre velocity)."""
  idx = jnp.array(COMPLIANT)
  length, _ = geometry(p, q)
  lo, hi = 0.3 * p.optimal_fiber_m[idx], 1.8 * p.optimal_fiber_m[idx]
  def body(_, bounds):
    lo, hi = bounds
    mid = 0.5 * (lo + hi)
    v, _ = _compliant_velocity(p, COMPLIANT, length[idx], mid, a[idx])
    # v > 0: the tendon pulls harder than the fibre holds at rest, so the equilibrium is longer
    return jnp.where(v > 0, mid, lo), jnp.where(v > 0, hi, mid)
  lo, hi = jax.lax.fori_loop(0, 40, body, (lo, hi))
  return 0.5 * (lo + hi)
