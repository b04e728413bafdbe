"""Muscles and their metabolic cost, checked against independent references: SciPy's bounded least
squares for the static optimization, the path geometry of the source model for the moment arms,
the source's curve properties, a hand computation of Umberger's model, the scaling rule."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import lsq_linear

from hipexo_jax.core import runtime
from hipexo_jax.physics import metabolics, muscles as M

NOMINAL = M.params(80.0, 1.72)


def _fibers(p, q, qd):
  return jax.jit(jax.vmap(lambda q, qd: M.fibers(p, q, qd)))(jnp.asarray(q, jnp.float32), jnp.asarray(qd, jnp.float32))


@pytest.fixture(scope="module")
def problems():
  """1,500 static-optimization problems over the walking box: random angles, fast joint
  velocities and hip/knee moments of up to ~±300 N·m, a third of them beyond what the muscles can
  produce."""
  rng = np.random.default_rng(0)
  n = 1500
  (h0, h1), (k0, k1) = M.FIT_BOX
  q = np.stack([rng.uniform(h0, h1, n), rng.uniform(k0, k1, n)], -1)
  qd = rng.normal(0, 3, (n, 2))
  tau = rng.normal(0, 40, (n, 2)) * rng.uniform(0, 3, (n, 1))
  f = _fibers(NOMINAL, q, qd)
  a_mat = np.asarray(f.arms * (f.cos_alpha * f.f_active)[:, None, :], float)
  b = tau - np.einsum("njm,nm->nj", np.asarray(f.arms), np.asarray(f.cos_alpha * f.f_passive))
  return a_mat.astype(np.float32), b.astype(np.float32)


def test_static_optimization_matches_scipy_including_infeasible_moments(problems):
  """`solve_activations` against `scipy.optimize.lsq_linear` (BVLS, float64) of the same problem,
  min ||a||² + ||(b − A a) / R||² over 0 <= a <= 1: every activation within 2e-3 (float32 against
  float64), and the reserve, what the muscles cannot produce, within 0.3 N·m + 1 % of the exact
  one where it is up to hundreds of N·m (float32: with a saturated muscle of ~10³ N·m per unit
  activation, the free ones' last bits are worth tenths of a N·m); at least a quarter of the
  problems need a reserve over 1 N·m."""
  a_mat, b = problems
  a, reserve = jax.jit(jax.vmap(M.solve_activations))(jnp.asarray(a_mat), jnp.asarray(b))
  a, reserve = np.asarray(a, float), np.asarray(reserve, float)
  want_a, want_r = [], []
  for A, bb in zip(a_mat.astype(float), b.astype(float)):
    r = lsq_linear(
      np.vstack([np.eye(M.N_MUSCLES), A / M.RESERVE_NM]),
      np.concatenate([np.zeros(M.N_MUSCLES), bb / M.RESERVE_NM]),
      bounds=(0, 1),
      method="bvls",
      tol=1e-12,
    )
    want_a.append(r.x)
    want_r.append(bb - A @ r.x)
  want_a, want_r = np.array(want_a), np.array(want_r)
  np.testing.assert_allclose(a, want_a, atol=2e-3)
  np.testing.assert_allclose(reserve, want_r, atol=0.3, rtol=0.01)
  assert np.all((a >= 0) & (a <= 1))
  assert np.mean(np.abs(want_r).max(1) > 1.0) > 0.25  # the infeasible ones are there, and reported


def test_moments_within_reach_are_produced_by_the_muscles(problems):
  """Where no muscle had to saturate (every a < 0.9), the muscles produce the moment: the reserve,
  R² (A_F A_Fᵀ + R²)⁻¹ b at the optimum, is under 0.5 % of it for 90 % of the problems and under 5 %
  for all (R = 1 N·m makes it the last resort)."""
  a_mat, b = problems
  a, reserve = jax.jit(jax.vmap(M.solve_activations))(jnp.asarray(a_mat), jnp.asarray(b))
  inside = np.asarray(a).max(1) < 0.9
  assert inside.sum() > 500
  rel = np.abs(np.asarray(reserve)[inside]).max(1) / np.maximum(np.abs(b[inside]).max(1), 1.0)
  assert np.percentile(rel, 90) < 5e-3 and rel.max() < 0.05


@pytest.mark.parametrize("hip_deg,knee_deg", [(-20, 0), (0, 0), (0, 45), (25, 60), (40, 75)])
def test_moment_arms_are_the_paths_geometry(hip_deg, knee_deg):
  """The polynomial's moment arms r = −∂L/∂q against the source's path: (1) the central difference
  of its path length (within 1 mm: the fit; its worst is the quadriceps within 4° of full knee
  extension, where the source's knee splines bend sharply, docs/muscles.md), and (2) for the
  muscles that cross only the hip, the hip axis' lever on the crossing segment's line, (p − c) × u
  about z (an independent formula; within 0.5 mm)."""
  q = np.deg2rad([hip_deg, knee_deg])
  _, _, arms = jax.jit(lambda q: M.geometry(M.params(M.GENERIC_MASS_KG, M.GENERIC_HEIGHT_M), q, jnp.zeros(2)))(
      jnp.asarray(q, jnp.float32))
  arms = np.asarray(arms, float)
  e = 1e-6
  fd = np.stack([-(M.path_lengths(q[0] + e, q[1]) - M.path_lengths(q[0] - e, q[1])) / (2 * e),
                 -(M.path_lengths(q[0], q[1] + e) - M.path_lengths(q[0], q[1] - e)) / (2 * e)])
  np.testing.assert_allclose(arms, fd, atol=1e-3)
  src = M.source()
  c = np.asarray(src["hip_in_pelvis_m"])
  rot = M._rot(np.asarray(q[0]))
  for name in ("glut_max", "iliopsoas"):
    path = src["muscles"][name]["path"]
    last_pelvis = max(i for i, p in enumerate(path) if p[0] == "pelvis")
    p0 = np.asarray(path[last_pelvis][1])
    p1 = c + rot @ np.asarray(path[last_pelvis + 1][1])
    u = (p1 - p0) / np.linalg.norm(p1 - p0)
    lever = np.cross(p1 - c, u)[2]  # the muscle pulls the femur's point along −u
    assert arms[0, M.MUSCLES.index(name)] == pytest.approx(-lever, abs=5e-4), name
  # signs: gluteus maximus and hamstrings extend the hip, iliopsoas and rectus femoris flex it;
  # hamstrings and the short head flex the knee, vasti and rectus femoris extend it
  r = dict(zip(M.MUSCLES, arms.T))
  assert r["glut_max"][0] < 0 < r["iliopsoas"][0] and r["hamstrings"][0] < 0 < r["rect_fem"][0]
  assert r["vasti"][1] < 0 and r["rect_fem"][1] < 0 < r["hamstrings"][1] and r["bifemsh"][1] > 0


def test_polynomial_lengths_follow_the_path_over_the_walking_box():
  (h0, h1), (k0, k1) = M.FIT_BOX
  hh, kk = np.meshgrid(np.linspace(h0, h1, 17), np.linspace(k0, k1, 17), indexing="ij")
  length, _, _ = jax.jit(
    jax.vmap(lambda q: M.geometry(M.params(M.GENERIC_MASS_KG, M.GENERIC_HEIGHT_M), q, jnp.zeros(2)))
  )(jnp.asarray(np.stack([hh.ravel(), kk.ravel()], -1), jnp.float32))
  np.testing.assert_allclose(np.asarray(length), M.path_lengths(hh, kk).reshape(-1, M.N_MUSCLES), atol=2e-4)


def test_curves_have_the_sources_landmarks():
  """De Groote et al. (2016): f_L(1) = 1 and its peak within 2 % of l_opt, no higher than 1 %
  above it; f_V(0) = 1, f_V(−1) ≈ 0 (at v_max),
  f_V(1) ≈ 1.79 (the eccentric plateau); f_PE is 1 at the passive strain e0 = 0.6 and ~0 below
  optimal length."""
  lt = jnp.linspace(0.5, 1.5, 1001)
  fl = np.asarray(M.force_length(lt))
  assert float(M.force_length(jnp.float32(1.0))) == pytest.approx(1.0, abs=1e-6)
  assert abs(float(lt[np.argmax(fl)]) - 1.0) < 0.02 and fl.max() < 1.01
  assert float(M.force_velocity(jnp.float32(0.0))) == pytest.approx(1.0, abs=1e-6)
  assert abs(float(M.force_velocity(jnp.float32(-1.0)))) < 0.01
  assert float(M.force_velocity(jnp.float32(1.0))) == pytest.approx(1.794, abs=0.01)
  assert float(M.passive_force(jnp.float32(1.6))) == pytest.approx(1.0, abs=2e-3)
  assert abs(float(M.passive_force(jnp.float32(1.0)))) < 0.02


def _hand_umberger(a, v_norm, lt, fl, r, force, mass, lopt):
  """Umberger (2010) for one muscle, by hand from the paper's formulas (W)."""
  S, vmax = 1.5, 10.0
  am = S * a ** 0.6 * (128 * (1 - r) + 25) * ((0.4 + 0.6 * fl) if lt > 1 else 1.0)
  a_st, a_ft = 100 / (vmax / 2.5), 153 / vmax
  if v_norm <= 0:
    sl = S * a ** 2 * (min(-a_st * v_norm, 100) * r - a_ft * v_norm * (1 - r))
  else:
    sl = S * a * 0.3 * a_st * v_norm
  sl *= fl if lt > 1 else 1.0
  heat = max(am + sl, 1.0)
  work = -force * v_norm * lopt / mass if v_norm <= 0 else 0.0
  return (heat + work) * mass


@pytest.mark.parametrize(
  "a,v_norm,lt", [(0.3, -2.0, 0.95), (0.8, -0.5, 1.1), (0.5, 1.5, 1.05), (0.02, 0.0, 0.9), (1.0, -6.0, 1.0)]
)
def test_metabolic_power_is_umbergers_by_hand(a, v_norm, lt):
  """Constant activation and fibre velocity: `metabolics` against the formulas written out by hand
  (shortening, lengthening, past optimal length, the 1 W/kg floor)."""
  p = NOMINAL
  n = M.N_MUSCLES
  fl = float(M.force_length(jnp.float32(lt)))
  fv = float(M.force_velocity(jnp.float32(v_norm / M.V_MAX)))
  fibers = M.Fibers(
    length_norm=jnp.full(n, lt, jnp.float32),
    velocity_norm=jnp.full(n, v_norm / M.V_MAX, jnp.float32),
    cos_alpha=jnp.ones(n),
    f_active=p.max_force_n * fl * fv,
    f_passive=jnp.zeros(n),
    arms=jnp.zeros((2, n)),
  )
  leg = M.LegMuscles(
    activation=jnp.full(n, a, jnp.float32),
    reserve_nm=jnp.zeros(2),
    fiber_force_n=a * p.max_force_n * fl * fv,
    fiber_velocity_m_s=v_norm * p.optimal_fiber_m,
    fibers=fibers,
    dual=jnp.zeros(2),
  )
  got = float(metabolics.power_w(p, leg))
  want = sum(_hand_umberger(a, v_norm, lt, fl, float(p.slow_twitch[i]), a * float(p.max_force_n[i]) * fl * fv,
                            float(p.mass_kg[i]), float(p.optimal_fiber_m[i])) for i in range(n))
  assert got == pytest.approx(want, rel=1e-5)


def test_a_heavier_body_has_stronger_muscles_by_the_stated_rule():
  """F0 ∝ V / h with V = 47.05 m h + 1289.6 (Handsfield et al. 2014); lengths ∝ h; the corners of the
  accepted body box included."""
  base = M.params(M.GENERIC_MASS_KG, M.GENERIC_HEIGHT_M)
  src = M.source()["muscles"]
  np.testing.assert_allclose(base.max_force_n, [src[m]["max_isometric_force_n"] for m in M.MUSCLES], rtol=1e-6)
  prev = None
  for mass in (30.0, 55.0, 80.0, 120.0, 200.0):
    p = M.params(mass, 1.75)
    ratio = (
      (47.05 * mass * 1.75 + 1289.6)
      / (47.05 * M.GENERIC_MASS_KG * M.GENERIC_HEIGHT_M + 1289.6)
      * M.GENERIC_HEIGHT_M
      / 1.75
    )
    np.testing.assert_allclose(p.max_force_n, base.max_force_n * ratio, rtol=1e-5)
    assert prev is None or np.all(p.max_force_n > prev)
    prev = p.max_force_n
  for h in (1.2, 2.2):
    p = M.params(80.0, h)
    np.testing.assert_allclose(p.optimal_fiber_m, base.optimal_fiber_m * h / M.GENERIC_HEIGHT_M, rtol=1e-6)
    assert float(p.scale) == pytest.approx(h / M.GENERIC_HEIGHT_M)
    assert np.all(np.isfinite(p.mass_kg)) and np.all(p.mass_kg > 0)


@pytest.mark.slow  # 7 s of its own shape; the protocol's muscle outputs' batch independence is test_trials'
def test_a_subjects_muscles_do_not_depend_on_the_batch():
  """A leg's static optimization at one step, alone and among 160 lanes of other bodies and states:
  bit-identical (nothing reduces across lanes)."""
  rng = np.random.default_rng(3)
  n = 160
  bodies = [M.params(float(m), float(h)) for m, h in zip(rng.uniform(30, 200, n), rng.uniform(1.2, 2.2, n))]
  stack = jax.tree.map(lambda *x: jnp.asarray(np.stack(x)), *bodies)
  q = jnp.asarray(np.stack([rng.uniform(-0.3, 0.5, n), rng.uniform(0, 1.2, n)], -1), jnp.float32)
  qd = jnp.asarray(rng.normal(0, 2, (n, 2)), jnp.float32)
  tau = jnp.asarray(rng.normal(0, 50, (n, 2)), jnp.float32)
  f = runtime.jit(jax.vmap(M.resolve))  # as every program of the package (no YNNPACK dots)
  many = f(stack, q, qd, tau)
  for i in (0, 77, 159):
    one = f(jax.tree.map(lambda x: x[i:i + 1], stack), q[i:i + 1], qd[i:i + 1], tau[i:i + 1])
    for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(many)):
      np.testing.assert_array_equal(np.asarray(a)[0], np.asarray(b)[i])


@pytest.mark.parametrize("field,value,why", [("max_force_n", -1.0, "> 0"), ("optimal_fiber_m", np.nan, "finite"),
                                             ("slow_twitch", 1.5, "in [0, 1]"), ("tendon_slack_m", 0.0, "> 0"),
                                             ("strength", 1.0, "must be one of")])
def test_a_bad_muscle_parameter_is_one_line_naming_it(field, value, why):
  with pytest.raises(ValueError, match=f"muscle.{field}") as e:
    M.params(80.0, 1.72, **{field: value})
  assert why in str(e.value) and "\n" not in str(e.value)
