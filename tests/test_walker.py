"""The walker's parts against independent references: MuJoCo's own kinematics and Jacobians, the
source's muscle paths, SciPy's stiff integrator, the closed forms of the contact law, and the
reflex rules as Geyer & Herr (2010) state them."""

import json

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from hipexo_jax.physics import muscles as M
from hipexo_jax.physics.walker import body as B
from hipexo_jax.physics.walker import contact, mtu, reflex

# the accepted body box's corners and the paper's subject
BODIES = [(80.0, 1.72), (30.0, 1.2), (200.0, 1.2), (30.0, 2.2), (200.0, 2.2)]
KIN_TOL_M = 1e-5  # float32 closed-form chain against MuJoCo's float64 (a 1 m chain's rounding ~1e-7)

_points = jax.jit(B.contact_points)


@pytest.mark.parametrize("mass,height", BODIES)
def test_contact_points_and_their_jacobian_are_mujocos(mass, height):
  """The heel and toe positions of the closed-form chain are MuJoCo's site positions, and the
  generalized force of a ground force is MuJoCo's site Jacobian transposed times it."""
  mj = B.build_walker_model(mass, height)
  d = mujoco.MjData(mj)
  body = B.body_values(mass, height)
  rng = np.random.default_rng(int(mass + 100 * height))
  for _ in range(4):
    d.qpos[:] = rng.uniform(-0.6, 0.6, B.NQ)
    d.qpos[B.ROOT_Z] = rng.uniform(0.5, 1.2)
    mujoco.mj_kinematics(mj, d)
    mujoco.mj_comPos(mj, d)
    got = np.asarray(_points(body, jnp.asarray(d.qpos, jnp.float32)), float)
    force = rng.normal(0, 300.0, (2, 2, 2))
    q_ref = np.zeros(mj.nv)
    for leg, s in enumerate(B.SIDES):
      for k, name in enumerate(("heel", "toe")):
        site = d.site(f"{name}_{s}")
        np.testing.assert_allclose(got[leg, k], site.xpos[[0, 2]], atol=KIN_TOL_M)
        jacp = np.zeros((3, mj.nv))
        mujoco.mj_jacSite(mj, d, jacp, None, site.id)
        q_ref += jacp[[0, 2]].T @ force[leg, k]
    p = contact.params(mass)
    _, tangent = jax.linearize(lambda q: B.contact_points(body, q), jnp.asarray(d.qpos, jnp.float32))
    (q_got,) = jax.linear_transpose(tangent, jnp.asarray(d.qpos, jnp.float32))(jnp.asarray(force, jnp.float32))
    np.testing.assert_allclose(np.asarray(q_got), q_ref, rtol=1e-4, atol=1e-3 * np.abs(q_ref).max())
    assert p.stiffness > 0


def test_hunt_crossley_and_friction_closed_forms():
  """A point at rest half a body weight deep in SINK_M carries half the body weight (the stated
  scaling, every body); pressing in adds the dissipative 3/2 c δ̇ share; pulling out never pulls;
  friction never exceeds μ F_n and the stuck spring's force is −k_t Δx."""
  for mass, height in BODIES:
    body = jax.tree.map(jnp.asarray, B.body_values(mass, height))
    p = contact.params(mass)
    q = jnp.zeros(B.NQ)
    z0 = -float(B.contact_points(body, q)[..., 1].min())
    q = q.at[B.ROOT_Z].set(z0 - contact.SINK_M)  # every point SINK_M deep (upright, feet flat)
    anchor = B.contact_points(body, q)[..., 0]
    rest = contact.forces(p, body, q, jnp.zeros(B.NQ), anchor, 0.0, 1e-3)
    np.testing.assert_allclose(rest.force[..., 1], 0.5 * mass * contact.GRAVITY, rtol=1e-4)
    np.testing.assert_allclose(rest.force[..., 0], 0.0, atol=1e-6)
    # the whole weight on the four points: the root's generalized vertical force is their sum
    assert float(rest.qfrc[B.ROOT_Z]) == pytest.approx(2 * mass * contact.GRAVITY, rel=1e-4)
    press = contact.forces(p, body, q, jnp.zeros(B.NQ).at[B.ROOT_Z].set(-0.1), anchor, 0.0, 1e-3)
    np.testing.assert_allclose(press.force[..., 1], 0.5 * mass * contact.GRAVITY * (1 + 1.5 * 2.0 * 0.1), rtol=1e-4)
    lift = contact.forces(p, body, q, jnp.zeros(B.NQ).at[B.ROOT_Z].set(5.0), anchor, 0.0, 1e-3)
    assert float(lift.force[..., 1].min()) == 0.0
    shifted = anchor - 0.001  # stuck 1 mm behind: the spring pulls back, within the cone
    stick = contact.forces(p, body, q, jnp.zeros(B.NQ), shifted, 0.0, 1e-3)
    np.testing.assert_allclose(stick.force[..., 0], -float(p.tangent_n_m) * 0.001, rtol=1e-3)
    slide = contact.forces(p, body, q, jnp.zeros(B.NQ), anchor - 0.5, 0.0, 1e-3)
    np.testing.assert_allclose(np.abs(slide.force[..., 0]), contact.FRICTION * slide.force[..., 1], rtol=1e-5)
  # a slide that stops leaves the spring holding at most μ F_n against the slide, never along it
  for mass, height in BODIES:
    body = jax.tree.map(jnp.asarray, B.body_values(mass, height))
    p = contact.params(mass)
    q = jnp.zeros(B.NQ)
    q = q.at[B.ROOT_Z].set(-float(B.contact_points(body, q)[..., 1].min()) - contact.SINK_M)
    anchor = B.contact_points(body, q)[..., 0]
    fast = contact.forces(p, body, q, jnp.zeros(B.NQ).at[B.ROOT_X].set(3.0), anchor, 0.0, 1e-3)
    assert bool(jnp.all(fast.force[..., 0] < 0))  # sliding forward: friction backward
    stopped = contact.forces(p, body, q, jnp.zeros(B.NQ), fast.anchor, 0.0, 1e-3)
    assert bool(jnp.all(stopped.force[..., 0] <= 0))
    np.testing.assert_allclose(-stopped.force[..., 0], contact.FRICTION * stopped.force[..., 1], rtol=1e-4)
  # off the ground: no force, the anchor follows the point
  body = jax.tree.map(jnp.asarray, B.body_values(80.0, 1.72))
  q = jnp.zeros(B.NQ).at[B.ROOT_Z].set(2.0)
  air = contact.forces(contact.params(80.0), body, q, jnp.zeros(B.NQ), jnp.zeros((2, 2)), 1.3, 1e-3)
  assert float(jnp.abs(air.force).max()) == 0.0
  np.testing.assert_allclose(air.anchor, B.contact_points(body, q)[..., 0], atol=1e-6)


LENGTH_TOL_M = 5e-4
# moment-arm tolerance per unit: the fit's residual; VAS and GAS cross a conditional path point in
# the walker's knee range (at 1.42 and 0.785 rad), whose kink the polynomial smooths
ARM_TOL_M = np.array([1.5e-3, 1.5e-3, 1.5e-3, 4e-3, 4e-3, 1.5e-3, 1.5e-3])


def test_moment_arms_are_the_sources_paths():
  """Each unit's length and moment arm from the fitted polynomial equal gait10dof18musc's own path
  and −∂L/∂q of it (finite differences of `muscles.path_lengths`, ankle included) over the fit's
  whole box; signs as anatomy has them at a walking posture."""
  rng = np.random.default_rng(3)
  q = np.stack([rng.uniform(*mtu.HIP_BOX, 300), rng.uniform(*mtu.KNEE_BOX, 300), rng.uniform(*mtu.ANKLE_BOX, 300)], -1)
  p = jax.tree.map(jnp.asarray, mtu.params(M.GENERIC_MASS_KG, M.GENERIC_HEIGHT_M))
  length, arms = jax.jit(jax.vmap(lambda x: mtu.geometry(p, x)))(jnp.asarray(q, jnp.float32))
  src = lambda x: M.path_lengths(x[:, 0], x[:, 1], x[:, 2], mtu.MUSCLES)
  assert np.abs(np.asarray(length) - src(q)).max() < LENGTH_TOL_M
  e = 1e-6
  fd = np.stack([-(src(q + e * np.eye(3)[j]) - src(q - e * np.eye(3)[j])) / (2 * e) for j in range(3)], 1)
  assert np.all(np.abs(np.asarray(arms) - fd).max(axis=(0, 1)) < ARM_TOL_M)
  _, r = mtu.geometry(p, jnp.deg2rad(jnp.asarray([10.0, 20.0, 5.0])))
  assert r[2, mtu.SOL] < -0.03 and r[2, mtu.GAS] < -0.03 and r[2, mtu.TA] > 0.02
  assert r[1, mtu.GAS] > 0 and r[1, mtu.VAS] < 0 and r[0, mtu.GLU] < 0 and r[0, mtu.HFL] > 0 and r[0, mtu.HAM] < 0


def test_activation_dynamics_against_scipy():
  """Thelen's (2003) excitation-activation ODE stepped at 1 kHz against SciPy's Radau on a
  switching excitation: within 0.005 (the step holds τ for 1 ms)."""
  u_of = lambda t: 0.8 if (t % 0.4) < 0.15 else 0.02
  def rhs(t, a):
    u = u_of(t)
    tau = mtu.TAU_ACT_S * (0.5 + 1.5 * a) if u > a else mtu.TAU_DEACT_S / (0.5 + 1.5 * a)
    return (u - a) / tau
  ts = np.arange(0, 0.8, 1e-3)
  ref = solve_ivp(rhs, (0, 0.8), [0.01], t_eval=ts, method="Radau", rtol=1e-9, atol=1e-12, max_step=1e-4).y[0]
  step = jax.jit(mtu.activation_step)
  a, got = jnp.float32(0.01), []
  for t in ts:
    got.append(float(a))
    a = step(a, jnp.float32(u_of(t)), 1e-3)
  assert np.abs(np.asarray(got) - ref).max() < 0.005


def test_compliant_soleus_against_scipy():
  """The soleus's fibre (compliant tendon) under a stretch-shorten cycle of the ankle at two
  activations: the implicit 1 kHz step against SciPy's Radau on the same ODE, tendon force within
  1 % of F0 (implicit Euler's first-order error at 1 ms)."""
  p = jax.tree.map(jnp.asarray, mtu.params(80.0, 1.72))
  i = mtu.COMPLIANT.index(mtu.SOL)
  ankle = lambda t: 0.25 * np.sin(2 * np.pi * t)
  ankle_v = lambda t: 0.25 * 2 * np.pi * np.cos(2 * np.pi * t)
  for act in (0.05, 0.6):
    a = jnp.full(7, act)
    q_of = lambda t: jnp.asarray([0.0, 0.3, ankle(t)], jnp.float32)
    idx = jnp.array(mtu.COMPLIANT)
    vel = jax.jit(lambda f, q: mtu._compliant_velocity(p, mtu.COMPLIANT, mtu.geometry(p, q)[0][idx], f, a[idx]))
    pair = lambda f: jnp.asarray([0.05, f] if i == 1 else [f, 0.05], jnp.float32)  # the other unit's value unused
    def rhs(t, f):
      return np.asarray(vel(pair(f[0]), q_of(t))[0])[i:i + 1].astype(float)
    f0 = float(mtu.equilibrium_fiber(p, q_of(0.0), a)[i])
    ts = np.arange(0, 1.0, 1e-3)
    ref = solve_ivp(rhs, (0, 1.0), [f0], t_eval=ts, method="Radau", rtol=1e-7, atol=1e-10, max_step=5e-4).y[0]
    step = jax.jit(lambda f, q, qd: mtu.step_leg(p, a, f, a, q, qd, 1e-3))
    fib = mtu.equilibrium_fiber(p, q_of(0.0), a)
    got_f, ref_f = [], []
    for k, t in enumerate(ts[1:]):
      _, fib, out = step(fib, q_of(t), jnp.asarray([0.0, 0.0, ankle_v(t)], jnp.float32))
      got_f.append(float(out.force_n[mtu.SOL]))
      ref_f.append(float(vel(pair(ref[k + 1]), q_of(t))[1][i]))
    err = np.abs(np.asarray(got_f) - np.asarray(ref_f)).max() / float(p.max_force_n[mtu.SOL])
    assert err < 0.01, (act, err)


def test_reflex_ring_delays_and_the_stated_rules():
  """The ring returns the signal of exactly 5, 10, 20 steps ago; with those signals the
  excitations follow Geyer & Herr's rules: soleus positive force feedback only in stance, the
  vasti only in stance with the knee flexed, swing hip flexion from the hip flexor's stretch."""
  z = lambda: jnp.zeros((2, 7))
  sig = lambda k: reflex.Signals(force=z() + 0.01 * k, length=z() + 1.0 + 0.001 * k, knee=jnp.full(2, 0.5),
                                 trunk=jnp.zeros(2) + 0.0)
  s = reflex.init(sig(0))
  for k in range(1, 40):
    s = reflex.push(s, sig(k))
  for d in (reflex.DELAY_SHORT, reflex.DELAY_MID, reflex.DELAY_LONG):
    np.testing.assert_allclose(reflex.delayed(s, d).force, 0.01 * (39 - d), rtol=1e-6)
  p = reflex.published()
  stance = jnp.array([True, False])
  u = reflex.excitations(p, s, stance, jnp.array([False, False]), 0.0, 0.0)
  f_long = 0.01 * (39 - reflex.DELAY_LONG)
  assert float(u[0, mtu.SOL]) == pytest.approx(float(p.prestim) + float(p.g_sol) * f_long, rel=1e-5)
  assert float(u[1, mtu.SOL]) == pytest.approx(0.01, abs=1e-6)  # swing: prestim only (clipped at 0.01)
  f_mid = 0.01 * (39 - reflex.DELAY_MID)
  assert float(u[0, mtu.VAS]) == pytest.approx(float(p.prestim + p.s0_vas + p.g_vas * f_mid), rel=1e-5)
  l_short = 1.0 + 0.001 * (39 - reflex.DELAY_SHORT)
  swing_hfl = float(p.prestim + p.g_hfl * (l_short - p.loff_hfl) - p.g_ham_hfl * (l_short - p.loff_ham)
                    + p.k_lean * (0.0 - p.theta_ref))
  assert float(u[1, mtu.HFL]) == pytest.approx(min(max(swing_hfl, 0.01), 1.0), rel=1e-5)
  # a leg in stance behind a loaded other leg is in liftoff
  st, lo = reflex.gait_states(p, jnp.array([0.5, 0.5]), jnp.array([-0.2, 0.1]))
  assert bool(st.all()) and bool(lo[0]) and not bool(lo[1])


def test_the_reports_fall_kinds_are_the_walkers():
  """report/ names the walker's fall kinds without importing physics/: the two lists agree."""
  from hipexo_jax.physics.walker import sim as W
  from hipexo_jax.report import summary
  assert summary.FALL_KINDS == W.FALL_KINDS


def test_a_body_takes_its_class_gains(monkeypatch):
  """The shipped classes: a body inside a class's box takes that class's gains, one outside every
  box the nearest (in half-widths of the boxes); without an asset, the published gains."""
  from hipexo_jax.physics.walker import tuned
  box = lambda m, h, v: {"mass_kg": m, "height_m": h, "speed_mps": v}
  light = {"name": "light", "box": box([30, 70], [1.2, 2.2], [0.4, 2.0]), "reflex": {"g_sol": 1.0},
           "start": {k: 0.0 for k in tuned.START}}
  heavy = {"name": "heavy", "box": box([70, 200], [1.2, 2.2], [0.4, 2.0]), "reflex": {"g_sol": 1.5},
           "start": {k: 0.01 for k in tuned.START}}
  monkeypatch.setattr(tuned, "classes", lambda: (light, heavy))
  assert tuned.class_of(50, 1.7, 1.3)["name"] == "light" and tuned.class_of(120, 1.7, 1.3)["name"] == "heavy"
  assert tuned.class_of(250, 1.7, 1.3)["name"] == "heavy"  # outside: the nearest box
  rp, start = tuned.for_body(150, 1.9, 1.0)
  assert float(rp.g_sol) == pytest.approx(1.5) and float(rp.g_gas) == pytest.approx(reflex.PUBLISHED["g_gas"])
  np.testing.assert_allclose(start, 0.01)
  monkeypatch.setattr(tuned, "classes", lambda: ())
  rp, start = tuned.for_body(80, 1.72, 1.3)
  assert float(rp.g_sol) == pytest.approx(reflex.PUBLISHED["g_sol"]) and float(jnp.abs(start).max()) == 0.0


def test_the_shipped_classes_cover_their_bodies_and_the_paper_subject_keeps_its_gains():
  """The asset: every class's tuning bodies lie in its own box and take its gains; the paper's
  subject (80 kg, 1.72 m, 1.3 m/s) takes the `nominal` class, whose walk docs/walker.md validates;
  every class carries its walk check and provenance."""
  from hipexo_jax.physics.walker import tuned
  cs = tuned.classes()
  assert cs and tuned.class_of(80.0, 1.72, 1.3)["name"] == "nominal"
  for c in cs:
    for b in c["bodies"]:
      assert tuned.class_of(*b)["name"] == c["name"], (c["name"], b)
    assert set(c["reflex"]) <= set(reflex.FIELDS) and set(c["start"]) == set(tuned.START)
    assert c["walk_check"]["seconds"] >= 60 and c["provenance"]["commit"]


def test_a_class_is_tuned_on_held_out_bodies_it_carries():
  """`sims/tune_walker_classes.py --bodies-per-class N`: each adult class keeps its four box bodies
  and is filled up to N with bodies of a held-out population that take its gains; corners keep
  their one body; seed 0 (the population runs' subjects) is refused before anything runs."""
  import importlib.util
  import pathlib

  from hipexo_jax.physics.walker import tuned
  path = pathlib.Path(__file__).parents[1] / "sims" / "tune_walker_classes.py"
  spec = importlib.util.spec_from_file_location("tune_walker_classes", path)
  tw = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(tw)
  cs = tw.population_bodies(tw.CLASSES, 6, seed=1, pool=512)
  assert [c["name"] for c in cs] == [c["name"] for c in tw.CLASSES]
  for c, c0 in zip(cs, tw.CLASSES):
    assert c["bodies"][: len(c0["bodies"])] == [list(b) for b in c0["bodies"]]
    if c["name"].startswith("adult_"):
      assert len(c["bodies"]) == 6, c["name"]
      for b in c["bodies"][4:]:
        assert tuned.class_of(*b)["name"] == c["name"] and 30 <= b[0] <= 200 and 0.4 <= b[2] <= 2.0
    else:
      assert len(c["bodies"]) == 1
  assert cs == tw.population_bodies(tw.CLASSES, 6, seed=1, pool=512)  # the same bodies on a resume
  assert cs != tw.population_bodies(tw.CLASSES, 6, seed=2, pool=512)
  with pytest.raises(SystemExit):
    tw.main(["--bodies-per-class", "6", "--body-seed", "0", "--generations", "0"])


def test_a_walker_without_muscle_drive_collapses_and_the_fall_is_recorded():
  """Every reflex gain and prestimulation at zero (excitations at their 0.01 floor): nothing holds
  the body up, it falls within 2 s, as a collapse, and the walk says when; the exo's sensors never
  see it (the fall is the simulator's truth)."""
  from hipexo_jax.experiment import walker_tune as T
  from hipexo_jax.physics import sim as tracked
  from hipexo_jax.physics.walker import build
  from hipexo_jax.physics.walker import sim as W
  limp = reflex.ReflexParams(**{k: jnp.float32(0.0) for k in reflex.FIELDS}).replace(stance_load=jnp.float32(0.1))
  p = build.walker_params(80.0, 1.72, 1.3, limp)
  m = build.single(80.0, 1.72)
  r = jax.jit(lambda k: T.walk(m, p, tracked.inputs("zero-torque", (25.0, 35.0)), k, 2000))(jax.random.PRNGKey(0))
  assert bool(r.fallen) and W.FALL_KINDS[int(r.fall_kind)] == "collapse"
  assert 0.0 < float(r.fall_time_s) < 2.0 and float(r.walked_s) == pytest.approx(float(r.fall_time_s), abs=0.11)


@pytest.mark.slow
def test_a_walker_protocol_ends_at_its_fall(monkeypatch):
  """The protocol on the walker (human = "walker"): a limp walker falls in the zero-torque phase;
  its protocol ends there, unconverged, and its results say it fell, how and when; a study's
  failure class for it is `fell`."""
  from hipexo_jax.experiment import trials
  from hipexo_jax.experiment.protocol import ProtocolConfig
  from hipexo_jax.people.subjects import Subject
  from hipexo_jax.physics.walker import sim as W
  from hipexo_jax.physics.walker import tuned
  limp = reflex.ReflexParams(**{k: jnp.float32(0.0) for k in reflex.FIELDS}).replace(stance_load=jnp.float32(0.1))
  cfg = ProtocolConfig(zero_torque_s=3.0, ramp_cycles=1, window_cycles=2, stop_count=3, max_assist_s=5.0, capacity=8,
                       metrics_cycles=2, human="walker")
  monkeypatch.setattr(tuned, "for_body", lambda *b: (limp, jnp.zeros(len(W.START), jnp.float32)))
  r = trials.run([Subject(), Subject(body_mass_kg=120.0, height_m=1.9)], cfg)
  assert r["fell"].all() and not r["converged"].any()
  assert all(W.FALL_KINDS[int(k)] == "collapse" for k in r["fall_kind"])
  np.testing.assert_allclose(r["sim_time_s"], r["fall_time_s"], atol=0.06)  # the loop stopped at the fall's block
  assert (r["fall_time_s"] < 3.0).all()


@pytest.mark.slow
def test_classes_in_one_batch_score_as_each_class_alone():
  """`walker_tune.make_class_evaluator`: two classes (two bodies and one body) in one batch, and in
  calls of 5 lanes (`lane_batch`, the last padded), give each candidate the cost its class's own
  `make_evaluator` gives with the key `fold_in(key, k)`. Within 1e-3 relative: the programs differ
  in width, so XLA:CPU rounds them differently, and a walk, being chaotic, grows a last-bit
  difference over its 0.3 s (measured: ~5e-5); the lanes' mapping to classes and candidates is
  what this checks, and a wrong one moves a cost by its whole size (walks of other bodies)."""
  from hipexo_jax.experiment import walker_tune as T
  bodies = [[(80.0, 1.72, 1.3), (60.0, 1.6, 1.1)], [(90.0, 1.8, 1.5)]]
  conditions = T.CONDITIONS[:2]
  x = (np.random.default_rng(0).normal(size=(2, 3, len(T.SEARCH))) * 0.3).astype(np.float32)
  key, bases = jax.random.PRNGKey(5), jnp.asarray(np.tile(T.base_vector(), (2, 1)))
  for lane_batch in (None, 5):
    ev, lc, lj = T.make_class_evaluator(bodies, 3, 300, conditions, lane_batch)
    got = T.lane_means(ev(jnp.asarray(x), bases, key).cost, lc, lj, (2, 3))
    for k in range(2):
      alone = T.make_evaluator(bodies[k], 300, conditions)(jnp.asarray(x[k]), bases[k], jax.random.fold_in(key, k))
      np.testing.assert_allclose(got[k], np.asarray(alone.cost).mean(1), rtol=1e-3)


def test_encode_inverts_decode():
  """`walker_tune.encode` (a shipped class's gains as a search start) is `decode`'s inverse, to
  float32 rounding of the scaled units (~1e-6 of a unit, a unit being a tenth of a gain)."""
  from hipexo_jax.experiment import walker_tune as T
  x = (np.random.default_rng(1).normal(size=len(T.SEARCH)) * 2.0).astype(np.float32)
  np.testing.assert_allclose(T.encode(*T.decode(x, T.base_vector())), x, atol=1e-4)


@pytest.mark.slow
def test_simulate_gives_each_body_its_own_params():
  """`walker_tune.simulate(params=[...])`: two bodies with their own gains in one batch walk as
  each alone with its gains (rtol 1e-3, the widths' rounding as above); swapped gains change
  the walks (the mapping is what this checks)."""
  from hipexo_jax.experiment import walker_tune as T
  from hipexo_jax.physics.walker import tuned
  bodies = [(80.0, 1.72, 1.3), (55.0, 1.55, 1.0)]
  pa, pb = tuned.for_body(*bodies[0]), T.decode(np.full(len(T.SEARCH), 0.5, np.float32), T.base_vector())
  both = T.simulate(bodies, seconds=0.4, params=[pa, pb])
  for i, p in enumerate((pa, pb)):
    alone = T.simulate([bodies[i]], seconds=0.4, params=p, first=i)
    np.testing.assert_allclose(both.metabolic_w[i], alone.metabolic_w[0], rtol=1e-3)
  swapped = T.simulate(bodies, seconds=0.4, params=[pb, pa])
  assert not np.allclose(swapped.metabolic_w, both.metabolic_w, rtol=1e-2)


@pytest.mark.parametrize("early_stop", [False, True])
def test_select_gains_keeps_the_own_class_where_it_walks_else_the_nearest_that_walks(monkeypatch, early_stop):
  """`walker_tune.select_gains`'s rule, the walks stubbed (which class's gains fall on which body is
  given): a body its own class walks in every condition keeps it; one that falls in any condition
  takes the nearest class that walks all; one no class walks takes the class it stood longest on
  (summed over the conditions; ties: the nearest) and is reported; every candidate walks the body's
  own key (its index). The candidates walk rank by rank, one batch a rank and never two classes of
  one body in a batch; with `early_stop` a rank walks only the bodies no earlier rank walked, else
  every body (one width a rank), the same choice either way."""
  from hipexo_jax.experiment import walker_tune as T
  from hipexo_jax.physics.walker import tuned
  box = lambda m: {"mass_kg": m, "height_m": [1.2, 2.2], "speed_mps": [0.4, 2.0]}
  cs = tuple({"name": n, "box": box(m), "reflex": {"g_sol": g}, "start": {k: 0.0 for k in tuned.START}}
             for n, m, g in (("a", [30, 70], 1.0), ("b", [70, 110], 1.1), ("c", [110, 200], 1.2)))
  monkeypatch.setattr(tuned, "classes", lambda: cs)
  # (body, g_sol of the gains, mode) walks that fall. Body 1's ranking is b (its own), c, a: its own
  # falls assisted only, c at zero torque only, a walks both; body 2 falls on every class
  falls = {(1, 1.1, "assist"), (1, 1.2, "zero-torque")} | {(2, g, m) for g in (1.0, 1.1, 1.2)
                                                           for m in ("zero-torque", "assist")}
  seen = []

  # when each fall comes (s): body 2 stands longest on b (its second nearest), ties elsewhere
  stood = {(2, 1.1): 0.6}

  def fake(lanes, modes, timings, seconds, seed, params, ids):
    fallen = [(int(i), round(float(p[0].g_sol), 2), mo) in falls for i, p, mo in zip(ids, params, modes)]
    t_fall = [stood.get((int(i), round(float(p[0].g_sol), 2)), 0.2) for i, p in zip(ids, params)]
    seen.append(list(ids))
    return T.WalkScore(**{f: np.zeros(len(lanes)) for f in T.WalkScore.__dataclass_fields__
                          if f not in ("fallen", "fall_time_s")}, fallen=np.asarray(fallen),
                       fall_time_s=np.asarray(t_fall))
  monkeypatch.setattr(T, "simulate", fake)
  seen_gains = []
  real_gains = tuned.gains
  monkeypatch.setattr(tuned, "gains", lambda c: (seen_gains.append(c["name"]), real_gains(c))[1])
  chosen, rank, found = T.select_gains([(50.0, 1.7, 1.3), (90.0, 1.7, 1.3), (150.0, 1.7, 1.3)], seconds=1.0,
                                       early_stop=early_stop)
  assert [c["name"] for c in chosen] == ["a", "a", "b"]
  assert rank.tolist() == [0, 2, 1] and found.tolist() == [True, True, False]
  n_c = len(T.SELECT_CONDITIONS)
  lanes = lambda which: [i for i in which for _ in range(n_c)]
  if early_stop:
    assert seen == [lanes(range(3)), lanes((1, 2)), lanes((1, 2))]
  else:
    assert seen == [lanes(range(3))] * 3
  # each rank's batch walks one class per body: rank 0 the own classes a, b, c; body 1's order b, c, a,
  # body 2's c, b, a
  per_rank = ([["a", "b", "c"], ["c", "b"], ["a", "a"]] if early_stop
              else [["a", "b", "c"], ["b", "c", "b"], ["c", "a", "a"]])
  assert seen_gains == [n for r in per_rank for n in r]
  stood.clear()  # body 2 stands as long on every class: its own
  chosen, rank, found = T.select_gains([(150.0, 1.7, 1.3)], seconds=1.0, ids=[2], early_stop=early_stop)
  assert [c["name"] for c in chosen] == ["c"] and rank.tolist() == [0] and found.tolist() == [False]


def test_walker_gains_checked_is_refused_for_the_tracked_human():
  """`[protocol] walker_gains = "checked"` chooses the walker's gains: with the tracked human it is
  a one-line error naming the field; at its default it stays out of the manifest's table (the
  committed studies' fingerprints hold)."""
  from hipexo_jax.experiment.protocol import ProtocolConfig
  with pytest.raises(ValueError, match=r"^walker_gains='checked' is not allowed with human='tracked'"):
    ProtocolConfig(walker_gains="checked")
  with pytest.raises(ValueError, match="walker_gains"):
    ProtocolConfig(human="walker", walker_gains="best")
  assert "walker_gains" not in ProtocolConfig(human="walker").as_dict()
  assert ProtocolConfig(human="walker", walker_gains="checked").as_dict()["walker_gains"] == "checked"


@pytest.mark.slow
def test_a_protocol_with_checked_gains_walks_the_subject_its_class_drops(monkeypatch):
  """Two shipped classes, the subject's own limp (it collapses within 2 s) and a neighbour with the
  nominal gains: on its class's gains the subject's protocol ends at its fall; with
  `walker_gains = "checked"` it takes the neighbour's, which walk it, and walks the whole protocol."""
  from hipexo_jax.experiment import trials
  from hipexo_jax.experiment import walker_tune as T
  from hipexo_jax.experiment.protocol import ProtocolConfig
  from hipexo_jax.people.subjects import Subject
  from hipexo_jax.physics.walker import tuned
  nominal = next(c for c in tuned.classes() if c["name"] == "nominal")
  box = lambda m: {"mass_kg": m, "height_m": [1.6, 1.8], "speed_mps": [1.2, 1.4]}
  limp = {"name": "limp", "box": box([60, 90]), "reflex": {k: 0.0 for k in reflex.FIELDS} | {"stance_load": 0.1},
          "start": {k: 0.0 for k in tuned.START}}
  monkeypatch.setattr(tuned, "classes", lambda: (limp, {**nominal, "box": box([90, 120])}))
  T.checked_gains.cache_clear()
  cfg = ProtocolConfig(zero_torque_s=3.0, ramp_cycles=1, window_cycles=2, stop_count=3, max_assist_s=3.0, capacity=8,
                       metrics_cycles=2, human="walker")
  subject = [Subject(body_mass_kg=80.0, height_m=1.72, speed_mps=1.3)]
  assert trials.run(subject, cfg)["fell"].all()
  r = trials.run(subject, cfg.replace(walker_gains="checked"))
  assert not r["fell"].any() and float(r["sim_time_s"][0]) >= 6.0 - 0.06
  T.checked_gains.cache_clear()


def test_the_walker_main_job_config_is_what_it_says():
  """`studies/walker.toml` (docs/walker.md's main job on the walker) reads as a study of the 48
  default adults on the walker with checked gains and BO."""
  import pathlib

  from hipexo_jax.study import config
  sp = config.study_spec(pathlib.Path(__file__).resolve().parents[1] / "studies" / "walker.toml")
  assert (sp.preset, sp.subjects, sp.seed) == ("adults", 48, 0)
  assert sp.protocol.human == "walker" and sp.protocol.walker_gains == "checked"
  assert sp.protocol.personalizer.name == "bayesopt"


def _adapt_case(model, n_base=3.0, base=0.02, hip=-0.03, u_glu=0.3, x=(0.01, 0.002)):
  """A lift-off of the left leg (in stance last step, not now) after a stance whose averages are
  `hip` rad and `u_glu`, with `n_base` zero-torque stances averaged at `base` rad."""
  from hipexo_jax.physics.walker import build
  from hipexo_jax.physics.walker import sim as W
  p = build.walker_params(80.0, 1.72, 1.3, adapt=dict(model=model, two_state=(0.92, 0.03, 0.996, 0.004),
                                                       effort_fg=(0.98, 0.10)))
  t = 0.6
  s = W.AdaptState(x_fast=jnp.array([x[0], x[0]]), x_slow=jnp.array([x[1], x[1]]),
                   base_rad=jnp.full(2, base), n_base=jnp.full(2, n_base),
                   acc=jnp.array([[hip * t, u_glu * t, t], [0.0, 0.0, 0.0]]), was_stance=jnp.array([True, True]))
  u = jnp.full((2, 7), 0.2)
  qpos = jnp.zeros(B.NQ)
  return p, s, u, jnp.array([False, True]), qpos


@pytest.mark.parametrize("model", ["none", "error_based", "error_effort"])
def test_walker_adaptation_is_the_stated_update_at_a_lift_off(model):
  """At the left leg's lift-off while assisted, its gluteus correction takes one stride of the
  tracked human's update (Smith et al. 2006's two states; Emken et al. 2007's retention of the
  total drive) with e = G (h − h₀), by hand; the right leg, still in stance, keeps its state and
  gets the correction added to its gluteus excitation; `none` adds exactly nothing."""
  from hipexo_jax.physics.walker import sim as W
  p, s, u, stance, qpos = _adapt_case(model)
  u2, new, c = W._adapt(p, s, u, stance, qpos, jnp.asarray(W.ASSIST))
  e = W.ADAPT_GAIN * (-0.03 - 0.02)
  want = {"none": (0.0, 0.0), "error_based": (0.92 * 0.01 + 0.03 * e, 0.996 * 0.002 + 0.004 * e),
          "error_effort": (0.98 * 0.01 + 0.10 * e - 0.02 * 0.3, 0.0)}[model]
  np.testing.assert_allclose([float(new.x_fast[0]), float(new.x_slow[0])], want, rtol=1e-5, atol=1e-7)
  f32 = np.float32
  assert new.x_fast[1] == f32(0.01) and float(new.acc[0, 2]) == 0.0 and float(new.acc[1, 2]) == pytest.approx(1e-3)
  np.testing.assert_allclose(np.asarray(c), [0.012, 0.012], rtol=1e-6)  # the state before this lift-off's update
  assert float(u2[1, mtu.GLU]) == pytest.approx(0.2 + 0.012) and u2[0, mtu.GLU] == f32(0.2)  # left now in swing
  if model == "none":
    p0, s0, u0, st0, q0 = _adapt_case("none", x=(0.0, 0.0))
    u3, new0, c0 = W._adapt(p0, s0, u0, st0, q0, jnp.asarray(W.ASSIST))
    assert np.array_equal(np.asarray(u3), np.asarray(u0)) and not np.any(np.asarray(c0))


def test_walker_adaptation_learns_its_baseline_at_zero_torque_and_waits_for_it():
  """At zero torque a lift-off adds the stance's mean hip angle to the running baseline and does not
  adapt; while assisted, nothing is learned before a baseline exists."""
  from hipexo_jax.physics.walker import sim as W
  p, s, u, stance, qpos = _adapt_case("error_based", n_base=3.0, base=0.02, hip=-0.06)
  _, new, _ = W._adapt(p, s, u, stance, qpos, jnp.asarray(W.ZERO_TORQUE))
  assert float(new.base_rad[0]) == pytest.approx(0.02 + (-0.06 - 0.02) / 4) and float(new.n_base[0]) == 4.0
  assert new.x_fast[0] == np.float32(0.01) and new.x_slow[0] == np.float32(0.002)
  p, s, u, stance, qpos = _adapt_case("error_based", n_base=0.0)
  _, new, _ = W._adapt(p, s, u, stance, qpos, jnp.asarray(W.ASSIST))
  assert new.x_fast[0] == np.float32(0.01) and float(new.n_base[0]) == 0.0


def test_walker_adaptation_needs_its_rates():
  from hipexo_jax.physics.walker import sim as W
  with pytest.raises(ValueError, match="two_state"):
    W.adapt_params("error_effort")


@pytest.mark.slow  # ~90 s of walking, three compiles
def test_on_the_walker_an_adapting_wearer_gives_up_extensor_drive_to_the_exo():
  """The paper's subject, 30 s at zero torque then 60 s assisted at (25, 35) % on its left side
  (`walker_tune.adaptation_walk`): with either adaptation model the assisted leg's gluteus
  correction ends negative (the walker answers the exo's extension with less drive of its own),
  with none it stays exactly zero, and the error–effort model (whose retention gives up drive) ends
  with a lower metabolic cost than no adaptation. None of them falls."""
  from hipexo_jax.experiment import walker_tune as T
  out = {m: T.adaptation_walk((80.0, 1.72, 1.3), m) for m in ("none", "error_based", "error_effort")}
  assert not any(r["fell"] for r in out.values())
  assert out["none"]["glu_correction_end"] == [0.0, 0.0]
  assert out["error_based"]["glu_correction_end"][0] < 0.0 and out["error_effort"]["glu_correction_end"][0] < 0.0
  assert out["error_effort"]["metabolic_w_kg_assisted"] < out["none"]["metabolic_w_kg_assisted"]


# The bodies that `hipexo simulate --human walker` walks 60 s at zero torque (issue 48's first
# done-when item): the paper's subject and the three mass-by-height corners at 1.3 m/s that the
# shipped classes carry. The speed corners and 30 kg / 1.2 m fall (docs/walker.md says why).
WALKING_BODIES = [(80.0, 1.72, 1.3), (30.0, 2.2, 1.3), (200.0, 1.2, 1.3), (200.0, 2.2, 1.3)]
# The hip-exo literature's metabolic band at the paper's timing (Young et al. 2017 -8 to -10 %,
# Kim et al. 2019 -9.3 %, Ding et al. 2018 -17.4 %: bilateral devices; docs/walker.md).
BAND = (-0.20, -0.05)


@pytest.mark.slow  # 5 walks of 60 s, two compiles
def test_the_walker_walks_a_minute_and_both_sides_assisted_save_inside_the_band(capsys):
  """`hipexo simulate --human walker --json --seconds 60`: the paper's subject and the corners that
  walk do not fall at zero torque (`fell` false, `metabolic_w_kg` a number); the paper's subject
  assisted on both hips at (25, 35) % spends (1 + change) times its zero-torque cost, the change
  inside the band of the studies whose devices assist both hips."""
  from hipexo_jax.cli import main as cli

  def walk(body, *mode):
    m, h, v = body
    assert cli.main(["simulate", "--human", "walker", "--seconds", "60", "--json", "--mass", str(m),
                     "--height", str(h), "--speed", str(v), *mode]) == 0
    return json.loads(capsys.readouterr().out)

  free = {}
  for body in WALKING_BODIES:
    free[body] = walk(body, "--mode", "zero-torque")
    assert free[body]["fell"] is False and free[body]["falls"] == 0, body
    assert 1.0 < free[body]["metabolic_w_kg"] < 20.0, body  # W/kg: above rest, below sprinting
  both = walk(WALKING_BODIES[0], "--mode", "assist", "--sides", "both")
  assert both["fell"] is False and both["assisted_sides"] == "both"
  change = both["metabolic_w_kg"] / free[WALKING_BODIES[0]]["metabolic_w_kg"] - 1
  assert BAND[0] <= change <= BAND[1], change


@pytest.mark.slow  # one compile, three walks of 0.1 s
def test_a_light_body_with_its_strength_and_device_scaled_walks_as_the_heavy_one():
  """Dimensional analysis (`sims/walker_scaling.py`): at one height every term of the walker but
  the muscles' strength (Handsfield's volume intercept) and the device is proportional to body mass,
  so a 30-kg body whose F0 is matched to a 200-kg body's relative strength and whose device is scaled
  by 30/200 walks the 200-kg body's walk. Over 100 ms the two differ by no more than the same
  200-kg walk differs from itself with F0 × (1 + 1e-6) (the walk's own sensitivity to rounding),
  times 3; one device term left unscaled (the cuff's damping) puts them ~50x apart."""
  import importlib.util
  import pathlib

  from hipexo_jax.physics import sim as tracked
  from hipexo_jax.physics.walker import build, tuned
  from hipexo_jax.physics.walker import sim as W
  path = pathlib.Path(__file__).parents[1] / "sims" / "walker_scaling.py"
  spec = importlib.util.spec_from_file_location("walker_scaling", path)
  ws = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(ws)
  rp, start = tuned.gains(next(c for c in tuned.classes() if c["name"] == ws.GAINS))
  exo = ws.exo_bodies(ws.LIGHT_KG, ws.HEIGHT_M)
  inputs = tracked.inputs("zero-torque", (25.0, 35.0), (True, False))
  walk = jax.jit(lambda p, m: W.rollout(m, p, inputs, jax.random.PRNGKey(0), 100)[1].qpos)
  match = ws.relative_strength(ws.HEAVY_KG, ws.HEIGHT_M) / ws.relative_strength(ws.LIGHT_KG, ws.HEIGHT_M)

  def qpos(mass, strength, device, cuff_unscaled=False):
    p = build.walker_params(mass, ws.HEIGHT_M, ws.SPEED_MPS, reflex_params=jax.tree.map(jnp.asarray, rp), start=start)
    p, m = ws.scaled(p, build.single(mass, ws.HEIGHT_M), strength, device, exo)
    if cuff_unscaled:
      p = p.replace(exo=p.exo.replace(cuff_damping_nms_rad=p.exo.cuff_damping_nms_rad / device))
    return np.asarray(walk(p, m))

  heavy = qpos(ws.HEAVY_KG, 1.0, 1.0)
  rounding = np.abs(qpos(ws.HEAVY_KG, 1.0 + 1e-6, 1.0) - heavy).max()
  light = np.abs(qpos(ws.LIGHT_KG, match, ws.LIGHT_KG / ws.HEAVY_KG) - heavy).max()
  broken = np.abs(qpos(ws.LIGHT_KG, match, ws.LIGHT_KG / ws.HEAVY_KG, cuff_unscaled=True) - heavy).max()
  assert 0 < rounding < 0.01 and light <= 3 * rounding, (light, rounding)
  assert broken > 10 * rounding, (broken, rounding)
