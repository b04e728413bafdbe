"""Muscles for the effort, not for the motion: the hip and knee moments the human produces,
resolved into six muscle-tendon units per leg by static optimization, as Uchida et al. (2016, PLoS
ONE 11:e0163417) and Dembia et al. (2017, PLoS ONE 12:e0180320) simulated ideal assistive
devices. The torque-driven human (`human.py`) still walks the simulation; this module only
reads its joint torques, angles and velocities, so nothing here changes the motion.

Muscles (per leg; `MUSCLES`): gluteus maximus, iliopsoas, hamstrings (biarticular), biceps
femoris short head, rectus femoris (biarticular), vasti; the sagittal set of OpenSim's
gait10dof18musc model (A. Seth, after Delp et al. 1990, IEEE TBME 37:757), whose parameters and
paths are `assets/gait10dof18musc.json` (the source file and its commit are named there). The
ankle's muscles are left out: this model has no ankle (its foot is welded to the shank), and
gastrocnemius, which also flexes the knee, would need an ankle moment to share.

Geometry. A muscle-tendon unit's length L(q_hip, q_knee) is the length of its path through the
source's points (pelvis, femur and tibia frames; the tibia placed by the source's knee splines;
conditional points where their coordinate is in range; the quadriceps' moving points), computed
here on the host (`path_lengths`) and fitted once by a polynomial in the two angles over the
walking range `FIT_BOX` (degree `FIT_DEGREE`; the fit's error is checked in
tests/test_muscles.py and stated in docs/muscles.md). Moment arms are r = −∂L/∂q (flexion +: a hip
flexor has r_hip > 0), from the polynomial's own derivative, so length and moment arm agree
exactly. Outside `FIT_BOX` the angles are clamped to it (the path's conditional points change
its shape there).

Body scaling. Path points, optimal fibre and tendon slack lengths scale with height
(h / 1.80 m, the generic subject's), uniformly. Maximum isometric forces scale with the
muscles' volume over their fibre length: total lower-limb muscle volume V = 47.05 m h + 1289.6
(cm³; m kg, h m; Handsfield et al. 2014, J Biomech 47:631, Fig. 5), so F0 = F0_generic ·
(V / V_generic) · (1.80 / h) — a heavier body has stronger muscles; a taller one at the same
volume, longer and weaker ones. The generic subject is 75.16 kg, 1.80 m.

Muscle model: Hill-type with a rigid tendon (static optimization needs no state, and the tendons
of these six muscles are short next to those of the ankle plantarflexors, where compliance
matters most; Anderson & Pandy 2001, J Biomech Eng 123:381, solve walking this way). Fibre length
at constant thickness, l_M = sqrt((L − l_ts)² + (l_opt sin α₀)²), cos α = (L − l_ts) / l_M; fibre
velocity v_M = cos α · dL/dt. Active force-length, force-velocity and passive force-length are
the smooth curves of De Groote et al. (2016, Ann Biomed Eng 44:2922, supplement; the constants
as OpenSim's DeGrooteFregly2016Muscle has them, which fix f_L(1) = f_V(0) = 1), v_max = 10 l_opt/s.
Tendon force F = (a F0 f_L f_V + F0 f_PE) cos α; the joint moment Σ r F.

Static optimization (each 1 kHz step, each leg): minimize Σ aᵢ² + Σⱼ (ρⱼ / R)² subject to
Σᵢ rⱼᵢ Fᵢ(a) + ρⱼ = τⱼ for the hip and knee and 0 ≤ a ≤ 1. The reserves ρ (N·m) carry what the
muscles cannot produce, at a cost that makes them the last resort (R = `RESERVE_NM`, 1 N·m: a
reserve of R costs what one fully active muscle does); they are reported, never dropped. With ρ
eliminated this is a box-constrained least-squares problem in six unknowns, solved in its
two-unknown dual by a fixed number of Newton steps (`solve_activations`; checked against SciPy's
`lsq_linear` in the tests): each 1 ms step starts from the previous step's multipliers and takes
`WARM_ITERATIONS` (3) steps, which on walking at the corners of the accepted bodies agree with 30
cold steps to float32 (≤ 9·10⁻⁴ in activation, docs/muscles.md); a cold start takes `SO_ITERATIONS`.
"""

import functools
import json
from importlib import resources

import jax
import jax.numpy as jnp
import numpy as np

from hipexo_jax.core.pytrees import pytree

SOURCE = resources.files("hipexo_jax.physics") / "assets" / "gait10dof18musc.json"
MUSCLES = ("glut_max", "iliopsoas", "hamstrings", "bifemsh", "rect_fem", "vasti")
GLUT_MAX = 0
N_MUSCLES = len(MUSCLES)
GENERIC_MASS_KG, GENERIC_HEIGHT_M = 75.16, 1.80
FIT_BOX = ((-0.55, 0.75), (0.0, 1.35))  # rad: hip (flexion +) and knee (flexion +) of the fit
FIT_DEGREE = 7
V_MAX = 10.0  # maximum contraction velocity, optimal fibre lengths per second (the source's)
RESERVE_NM = 1.0  # the reserve torque that costs as much as one fully active muscle, N·m
WARM_ITERATIONS = 3  # from the previous 1 ms step's multipliers: converged to float32 on walking (docs/muscles.md)
SO_ITERATIONS = 12  # Newton steps of the static optimization's dual (2 unknowns) from a cold start

# De Groote et al. (2016) curves, the constants of OpenSim's DeGrooteFregly2016Muscle.
B = ((0.8150671134243542, 1.055033428970575, 0.162384573599574, 0.063303448465465),
     (0.433004984392647, 0.716775413397760, -0.029947116970696, 0.200356847296188),
     (0.1, 1.0, 0.353553390593274, 0.0))
D = (-0.3211346127989808, -8.149, -0.374, 0.8825327733249912)
K_PE, E0_PE, MIN_FIBER = 4.0, 0.6, 0.2


@functools.cache
def source() -> dict:
  return json.loads(SOURCE.read_text())


# --- geometry, on the host ---------------------------------------------------------------------

def _spline(x, y):
  from scipy.interpolate import CubicSpline
  return CubicSpline(np.asarray(x, float), np.asarray(y, float), bc_type="natural")


def _rot(q):
  """Rotations about +z by angles q (...,): (..., 3, 3)."""
  c, s = np.cos(q), np.sin(q)
  z, o = np.zeros_like(q), np.ones_like(q)
  return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def path_lengths(hip, knee, ankle=0.0, names=MUSCLES) -> np.ndarray:
  """Muscle-tendon lengths (..., len(names)) of the generic right leg at hip flexion `hip`, knee
  flexion `knee` and ankle dorsiflexion `ankle` (rad, arrays of one shape), through the source's
  path points (module docstring; the ankle muscles' points in calcn_r, placed through the source's
  ankle: `source()["ankle"]`), m."""
  src = source()
  hip, knee, ankle = np.broadcast_arrays(np.asarray(hip, float), np.asarray(knee, float), np.asarray(ankle, float))
  q_os = -knee  # OpenSim's knee_angle: 0 straight, negative flexed
  hip_c = np.asarray(src["hip_in_pelvis_m"])
  r_hip = _rot(hip)
  tib_origin = np.stack([_spline(**src["knee_tx"])(q_os), _spline(**src["knee_ty"])(q_os), np.zeros_like(q_os)], -1)
  r_knee = _rot(q_os)
  mov = src["moving_points"]
  moving = {k: np.stack([_spline(mov["knots"], mov[k]["x"])(q_os), _spline(mov["knots"], mov[k]["y"])(q_os),
                         np.full_like(q_os, mov[k]["z"])], -1) for k in ("patella_rf", "patella_vas")}

  def place(frame, p):
    if frame == "pelvis":
      return np.broadcast_to(np.asarray(p, float), hip.shape + (3,))
    if frame == "femur":
      return hip_c + np.einsum("...ij,j->...i", r_hip, np.asarray(p, float))
    local = moving[p] if frame == "tibia_moving" else np.broadcast_to(np.asarray(p, float), hip.shape + (3,))
    if frame == "calcn":
      ank = src["ankle"]
      in_talus = np.asarray(ank["calcn_in_talus_m"]) + local
      local = np.asarray(ank["ankle_in_tibia_m"]) + np.einsum("...ij,...j->...i", _rot(ankle), in_talus)
    in_femur = tib_origin + np.einsum("...ij,...j->...i", r_knee, local)
    return hip_c + np.einsum("...ij,...j->...i", r_hip, in_femur)

  out = []
  for name in names:
    pts, active = [], []
    for point in src["muscles"][name]["path"]:
      frame, p = point[0], point[1]
      cond = point[2] if len(point) > 2 else None
      pts.append(place(frame, p))
      if cond is None:
        active.append(np.ones(hip.shape, bool))
      else:
        (coord, (lo, hi)), = cond.items()
        v = hip if coord == "hip" else q_os
        active.append((v >= lo) & (v <= hi))
    length = np.zeros(hip.shape)
    prev = pts[0]
    for p, on in zip(pts[1:], active[1:]):  # a point off its range is skipped: the path goes past it
      seg = np.linalg.norm(p - prev, axis=-1)
      length = length + np.where(on, seg, 0.0)
      prev = np.where(on[..., None], p, prev)
    out.append(length)
  return np.stack(out, -1)


def _exponents(degree: int):
  return [(i, j) for i in range(degree + 1) for j in range(degree + 1 - i)]


@functools.cache
def polynomials(degree: int = FIT_DEGREE, n: int = 61) -> np.ndarray:
  """Least-squares coefficients (6, terms) of each muscle's length in hip^i · knee^j (i + j <=
  degree, the order of `_exponents`) over an n × n grid of `FIT_BOX`, m."""
  (h0, h1), (k0, k1) = FIT_BOX
  hh, kk = np.meshgrid(np.linspace(h0, h1, n), np.linspace(k0, k1, n), indexing="ij")
  lengths = path_lengths(hh, kk).reshape(-1, N_MUSCLES)
  ex = _exponents(degree)
  basis = np.stack([hh.ravel() ** i * kk.ravel() ** j for i, j in ex], -1)
  return np.linalg.lstsq(basis, lengths, rcond=None)[0].T


# --- per-subject parameters ----------------------------------------------------------------------

def muscle_volume_cm3(mass_kg, height_m):
  """Total lower-limb muscle volume, cm³ (Handsfield et al. 2014, J Biomech 47:631, Fig. 5)."""
  return 47.05 * np.asarray(mass_kg, float) * np.asarray(height_m, float) + 1289.6


SPECIFIC_TENSION_PA = 0.25e6  # muscle mass from F0 (Umberger et al. 2003, as OpenSim's probe)
DENSITY_KG_M3 = 1059.7


@pytree
class MuscleParams:
  """One subject's muscles (each array (6,), in `MUSCLES` order; the same on both legs)."""
  scale: jax.Array  # height / 1.80 m: path lengths and moment arms scale by it
  max_force_n: jax.Array  # F0
  optimal_fiber_m: jax.Array  # l_opt
  tendon_slack_m: jax.Array  # l_ts
  fiber_width_m: jax.Array  # l_opt sin α₀ (constant-thickness pennation)
  slow_twitch: jax.Array  # ratio of slow-twitch fibres (Umberger 2010 probe's)
  mass_kg: jax.Array  # muscle mass: F0 / σ · ρ · l_opt


def params(body_mass_kg: float, height_m: float, names=MUSCLES, **overrides) -> MuscleParams:
  """The muscles `names` of a body (module docstring's scaling), NumPy float32 leaves. `overrides`:
  a field's (len(names),) values (e.g. for a test), checked: finite and positive (slow_twitch in
  [0, 1])."""
  src = source()["muscles"]
  col = lambda k: np.array([src[m][k] for m in names], float)
  s = float(height_m) / GENERIC_HEIGHT_M
  force = col("max_isometric_force_n") * muscle_volume_cm3(body_mass_kg, height_m) / muscle_volume_cm3(
      GENERIC_MASS_KG, GENERIC_HEIGHT_M) / s
  lopt = col("optimal_fiber_length_m") * s
  values = dict(
    scale=np.float64(s),
    max_force_n=force,
    optimal_fiber_m=lopt,
    tendon_slack_m=col("tendon_slack_length_m") * s,
    fiber_width_m=lopt * np.sin(col("pennation_rad")),
    slow_twitch=col("slow_twitch_ratio"),
  )
  for k, v in overrides.items():
    if k not in values or k == "scale":
      raise ValueError(f"muscle.{k} is not allowed: must be one of {', '.join(x for x in values if x != 'scale')}")
    v = np.broadcast_to(np.asarray(v, float), (len(names),))
    lo_ok = (v >= 0) if k == "fiber_width_m" else (v > 0) if k != "slow_twitch" else (v >= 0) & (v <= 1)
    if not (np.all(np.isfinite(v)) and np.all(lo_ok)):
      want = "in [0, 1]" if k == "slow_twitch" else ">= 0" if k == "fiber_width_m" else "> 0"
      raise ValueError(f"muscle.{k}={v.tolist()!r} is not allowed: every value must be finite and {want}")
    values[k] = v
  values["mass_kg"] = values["max_force_n"] / SPECIFIC_TENSION_PA * DENSITY_KG_M3 * values["optimal_fiber_m"]
  return MuscleParams(**{k: np.asarray(v, np.float32) for k, v in values.items()})


# --- one leg, in JAX ---------------------------------------------------------------------------

@functools.cache
def _coefficient_cube() -> np.ndarray:
  """`polynomials()` as C (6, D + 1, D + 1): L_m = Σ_ij C[m, i, j] hip^i knee^j (zero where i + j > D)."""
  c = np.zeros((N_MUSCLES, FIT_DEGREE + 1, FIT_DEGREE + 1))
  for t, (i, j) in enumerate(_exponents(FIT_DEGREE)):
    c[:, i, j] = polynomials()[:, t]
  return c


def _horner(coef, x):
  """Σ_d coef[..., d] x^d by Horner's rule: a fixed order of multiply-adds, so that the rounding
  does not depend on how XLA vectorizes a reduction for the batch at hand."""
  acc = coef[..., -1]
  for d in range(coef.shape[-1] - 2, -1, -1):
    acc = acc * x + coef[..., d]
  return acc


def geometry(p: MuscleParams, q, qd):
  """Lengths (6,) m, velocities (6,) m/s and moment arms (2 joints, 6) m of one leg's muscles at
  joint angles q = (hip, knee) and velocities qd (flexion +), scaled to the subject: the
  polynomial and its derivatives by Horner's rule in the knee, then in the hip."""
  cube = _coefficient_cube()
  n = np.arange(1, FIT_DEGREE + 1)
  d_knee = jnp.asarray(cube[:, :, 1:] * n, jnp.float32)  # ∂/∂knee: j C[m, i, j] knee^(j−1)
  cube = jnp.asarray(cube, jnp.float32)
  (h0, h1), (k0, k1) = FIT_BOX
  h, k = jnp.clip(q[0], h0, h1), jnp.clip(q[1], k0, k1)
  ck = _horner(cube, k)  # (6, D + 1): Σ_j C[m, i, j] k^j
  length = p.scale * _horner(ck, h)
  r = -p.scale * jnp.stack([_horner(ck[:, 1:] * jnp.asarray(n, jnp.float32), h), _horner(_horner(d_knee, k), h)])
  velocity = -(r[0] * qd[0] + r[1] * qd[1])  # r = −∂L/∂q
  return length, velocity, r


def force_length(lt):
  """Active force-length multiplier of normalized fibre length (De Groote et al. 2016)."""
  return sum(b1 * jnp.exp(-0.5 * (lt - b2) ** 2 / (b3 + b4 * lt) ** 2) for b1, b2, b3, b4 in B)


def force_velocity(vt):
  """Force-velocity multiplier of normalized fibre velocity v / (v_max l_opt), lengthening +."""
  x = D[1] * vt + D[2]
  return D[0] * jnp.log(x + jnp.sqrt(x * x + 1.0)) + D[3]


def passive_force(lt):
  """Passive force-length multiplier (De Groote et al. 2016; zero at MIN_FIBER l_opt)."""
  offset = np.exp(K_PE * (MIN_FIBER - 1.0) / E0_PE)
  return (jnp.exp(K_PE * (lt - 1.0) / E0_PE) - offset) / (np.exp(K_PE) - offset)


@pytree
class Fibers:
  """One leg's fibres at a step (each (6,))."""
  length_norm: jax.Array  # l_M / l_opt
  velocity_norm: jax.Array  # v_M / (v_max l_opt), lengthening +
  cos_alpha: jax.Array
  f_active: jax.Array  # F0 f_L f_V: the fibre force of full activation, N
  f_passive: jax.Array  # F0 f_PE, N
  arms: jax.Array  # (2, 6) moment arms, m


def fibers(p: MuscleParams, q, qd) -> Fibers:
  length, velocity, arms = geometry(p, q, qd)
  along = jnp.maximum(length - p.tendon_slack_m, 1e-4)
  lm = jnp.sqrt(along ** 2 + p.fiber_width_m ** 2)
  cos_a = along / lm
  lt = lm / p.optimal_fiber_m
  vt = jnp.clip(cos_a * velocity / (V_MAX * p.optimal_fiber_m), -1.0, 1.0)
  return Fibers(length_norm=lt, velocity_norm=vt, cos_alpha=cos_a,
                f_active=p.max_force_n * force_length(lt) * force_velocity(vt),
                f_passive=p.max_force_n * jnp.maximum(passive_force(lt), 0.0), arms=arms)


def _solve2(m00, m01, m11, det, r0, r1):
  """(m00 m01; m01 m11)⁻¹ (r0, r1) by Cramer's rule, given its determinant."""
  return (m11 * r0 - m01 * r1) / det, (m00 * r1 - m01 * r0) / det


def solve_activations(a_mat, b, iterations: int = SO_ITERATIONS, mu_start=None, return_mu: bool = False):
  """argmin Σ aᵢ² + Σⱼ (ρⱼ / R)² over 0 <= a <= 1, ρ = b − A a (A: (2, 6) N·m per unit
  activation, b: (2,) N·m). Returns (a, ρ), and the dual μ if `return_mu`. `mu_start`: the
  multipliers to start from (default: those of the problem without bounds).

  Solved in its dual: with multipliers μ (2,), a(μ) = clip(Aᵀμ, 0, 1) and ρ = R² μ, and μ maximizes
  the concave, piecewise-quadratic g(μ) = Σ (aᵢ² − 2 cᵢ aᵢ) − R² |μ|² + 2 μᵀ b (c = Aᵀμ). Newton
  steps on g, whose Hessian is −2 (A_F A_Fᵀ + R² I) over the muscles F strictly inside their
  bounds, each followed by an exact line search (g is concave and piecewise quadratic along the
  step: `line_max`), so g never decreases and the active set settles in a few steps. Everything is 2 × 2 and in
  closed form, with the determinant summed from squares (Cauchy–Binet: no cancellation in float32,
  where the primal 6 × 6 normal equations, of condition ~10⁷, lose every digit); no LAPACK call."""
  r2 = RESERVE_NM ** 2
  a0_, a1_ = a_mat[0], a_mat[1]
  i, k = np.triu_indices(N_MUSCLES, 1)
  minors = (a0_[i] * a1_[k] - a0_[k] * a1_[i]) ** 2  # the 2 × 2 minors of A, squared

  def newton_system(free):
    w = free.astype(a_mat.dtype)
    m00, m11, m01 = jnp.sum(w * a0_ * a0_) + r2, jnp.sum(w * a1_ * a1_) + r2, jnp.sum(w * a0_ * a1_)
    det = jnp.sum(w[i] * w[k] * minors) + r2 * (m00 + m11 - 2 * r2) + r2 * r2
    return m00, m01, m11, det

  def line_max(mu, d):
    """The step t >= 0 that maximizes g(μ + t d) (g is concave along the line): g'(t) / 2 =
    dᵀ(b − R² μ) − φ(t), φ(t) = t R² |d|² + Σ eᵢ clip(cᵢ + t eᵢ, 0, 1) with e = Aᵀd, is piecewise
    linear and increasing, so its zero lies between the largest breakpoint (where a cᵢ + t eᵢ meets
    0 or 1, or t = 0) with φ <= the target and the smallest with φ >= it: adjacent breakpoints,
    found by masked max and min (no sort), between which φ is linear and is interpolated exactly.
    Past the last breakpoint φ's slope is the last segment's."""
    c = mu[0] * a0_ + mu[1] * a1_
    e = d[0] * a0_ + d[1] * a1_
    target = jnp.dot(d, b - r2 * mu)
    dd = r2 * jnp.dot(d, d)
    safe = jnp.where(jnp.abs(e) > 1e-30, e, 1.0)
    brk = jnp.concatenate([jnp.zeros(1), -c / safe, (1.0 - c) / safe])
    ok = jnp.concatenate([jnp.ones(1, bool), (jnp.abs(jnp.concatenate([e, e])) > 1e-30) & (brk[1:] > 0.0)])
    ts = jnp.where(ok, brk, 0.0)
    phi = jnp.sum(e[None, :] * jnp.clip(c[None, :] + ts[:, None] * e[None, :], 0.0, 1.0), -1) + ts * dd
    below, above = ok & (phi <= target), ok & (phi >= target)
    t0 = jnp.max(jnp.where(below, ts, -jnp.inf))
    t1 = jnp.min(jnp.where(above, ts, jnp.inf))
    p0 = jnp.max(jnp.where(below & (ts == t0), phi, -jnp.inf))
    p1 = jnp.min(jnp.where(above & (ts == t1), phi, jnp.inf))
    t_far = 2.0 * jnp.where(jnp.isfinite(t0), t0, 0.0) + 1.0  # past every breakpoint when t1 is infinite
    slope_last = dd + jnp.sum(e * e * ((c + t_far * e > 0.0) & (c + t_far * e < 1.0)))
    t_beyond = t0 + (target - p0) / jnp.maximum(slope_last, 1e-30)
    t_in = t0 + (t1 - t0) * jnp.clip((target - p0) / jnp.where(p1 > p0, p1 - p0, 1.0), 0.0, 1.0)
    t = jnp.where(jnp.isfinite(t1), jnp.where(jnp.isfinite(t0), t_in, 0.0), t_beyond)
    return jnp.where(target <= phi[0], 0.0, t)

  def step(mu, _):
    c = mu[0] * a0_ + mu[1] * a1_
    a = jnp.clip(c, 0.0, 1.0)
    resid = b - a_mat @ a - r2 * mu  # ∇g / 2
    d = jnp.stack(_solve2(*newton_system((c > 0.0) & (c < 1.0)), resid[0], resid[1]))
    return mu + line_max(mu, d) * d, None

  if mu_start is None:
    m00, m01, m11, det = newton_system(jnp.ones(N_MUSCLES, bool))
    mu_start = jnp.stack(_solve2(m00, m01, m11, det, b[0], b[1]))  # the bounds ignored
  mu, _ = jax.lax.scan(step, mu_start, None, length=iterations)
  a = jnp.clip(mu[0] * a0_ + mu[1] * a1_, 0.0, 1.0)
  return (a, b - a_mat @ a, mu) if return_mu else (a, b - a_mat @ a)


@pytree
class LegMuscles:
  """One leg's muscles at a step."""
  activation: jax.Array  # (6,)
  reserve_nm: jax.Array  # (2,) hip, knee: what the muscles could not produce
  fiber_force_n: jax.Array  # (6,) contractile element force a F0 f_L f_V
  fiber_velocity_m_s: jax.Array  # (6,) lengthening +
  fibers: Fibers
  dual: jax.Array  # (2,) the static optimization's multipliers μ: the next step's start


def resolve(p: MuscleParams, q, qd, tau, mu_start=None) -> LegMuscles:
  """Static optimization of one leg (module docstring): joint angles q, velocities qd and the
  human's joint moments tau (hip, knee; flexion +, N·m). From `mu_start` (the previous step's
  `dual`), `WARM_ITERATIONS` Newton steps; without it, `SO_ITERATIONS` from the unbounded
  solution."""
  f = fibers(p, q, qd)
  a_mat = f.arms * (f.cos_alpha * f.f_active)[None, :]
  b = tau - f.arms @ (f.cos_alpha * f.f_passive)
  iterations = SO_ITERATIONS if mu_start is None else WARM_ITERATIONS
  a, reserve, mu = solve_activations(a_mat, b, iterations, mu_start, return_mu=True)
  return LegMuscles(activation=a, reserve_nm=reserve, fiber_force_n=a * f.f_active,
                    fiber_velocity_m_s=f.velocity_norm * V_MAX * p.optimal_fiber_m, fibers=f, dual=mu)
