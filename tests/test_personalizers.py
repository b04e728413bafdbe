"""Personalizers behind one interface (`protocol.on_window`), on synthetic landscapes with known
optima (no physics), and the shared-interface properties: bounds, determinism, batch invariance."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytestmark = pytest.mark.usefixtures("strict_dtypes")

from hipexo_jax.personalize import bayesopt, cmaes, base as personalizer
from hipexo_jax.experiment import protocol, surrogate
from hipexo_jax.personalize import registry
from hipexo_jax.personalize.fixed import FixedConfig
from hipexo_jax.personalize.oracle import OracleConfig
from hipexo_jax.personalize.oracle import OracleParams
from hipexo_jax.report import contour

CFG = protocol.ProtocolConfig()
NOISE = surrogate.WINDOW_NOISE
OPT = jnp.array([28.0, 45.0])


def bowl(t):
  """η_t at OPT, rising quadratically: |η − η_t| <= 0.01 within 2 % of the optimum."""
  return CFG.eta_target + 0.01 * jnp.sum((t - OPT) ** 2) / 4.0


def ramp(t):
  """Monotone in both timings (like the simulator's landscape): η = η_t on a line."""
  return CFG.eta_target + 0.004 * (t[0] - OPT[0]) + 0.002 * (t[1] - OPT[1])


def drive(cfg, landscape, key, windows=160):
  """Runs the personalizer for `windows` windows on η = landscape(timing) + noise; returns the
  final state and the timings walked."""
  return surrogate.windows(cfg, cfg.traced(), key, windows, landscape, NOISE)


# Issue 17's variants, through the same interface tests as the methods.
VARIANTS = {"bayesopt_fit": bayesopt.BOConfig(fit_hypers=True),
            "lspi_shrink_forget": registry.config("lspi", explore_floor=0.2, forget=0.95)}


# 7 s each: the GP's posterior and marginal likelihood against NumPy and CMA-ES on a noiseless
# quadratic (test_cmaes_minimizes_a_quadratic_without_noise) stay in the default run
@pytest.mark.parametrize("name,landscape,tol_pct", [pytest.param("bayesopt", bowl, 2.5, marks=pytest.mark.slow),
                                                    pytest.param("cmaes", bowl, 2.5, marks=pytest.mark.slow),
                                                    pytest.param("bayesopt_fit", bowl, 2.5, marks=pytest.mark.slow)])
def test_optimizers_find_the_known_optimum(name, landscape, tol_pct):
  cfg = dataclasses.replace(CFG, personalizer=VARIANTS.get(name, name))
  run = jax.jit(jax.vmap(lambda k: drive(cfg, landscape, k)))
  s, _ = run(jax.random.split(jax.random.key(0), 16))
  conv = np.asarray(s.learner.converged)
  err = np.abs(np.asarray(s.learner.timing) - np.asarray(OPT)).max(-1)
  assert conv.mean() >= 0.8, (name, conv)
  assert np.all(err[conv] <= tol_pct), err


@pytest.mark.slow  # 10 s; LSPI's own pieces (LSTD-Q, the DARE gain, the policy rules) stay in test_lspi.py
def test_lspi_reaches_the_target_contour():
  """On the calibrated landscape the optimum is the η = η_t contour (no unique timing). The reference
  is the paper's: its LSPI succeeded in 3 of 4 trials; 64 runs whose success rate is more than three
  binomial standard errors below 0.75 (0.75 − 3·sqrt(0.75·0.25/64) = 0.59) would be a learner worse
  than the paper's (measured on this surrogate: 0.88 when the defaults were tuned, sims/tune_lspi.py).
  Each converged timing's η within the stopping band ± 0.01 plus the window's noise."""
  eta_of = surrogate.eta_function()
  run = jax.jit(jax.vmap(lambda k: surrogate.windows(CFG, CFG.traced(), k, 164, eta_of)))
  s, _ = run(jax.random.split(jax.random.key(1), 64))
  conv = np.asarray(s.learner.converged)
  paper_rate = 3 / 4
  assert conv.mean() >= paper_rate - 3 * np.sqrt(paper_rate * (1 - paper_rate) / conv.size)
  eta = np.array([float(eta_of(t)) for t in np.asarray(s.learner.timing)[conv]])
  assert np.all(np.abs(eta - CFG.eta_target) <= 0.012)  # tol 0.01 + window noise


def test_fixed_never_moves():
  cfg = CFG.replace(personalizer=FixedConfig(timing_pct=(27.0, 44.0)))
  _, path = jax.jit(lambda k: drive(cfg, ramp, k, 30))(jax.random.key(2))
  np.testing.assert_array_equal(np.asarray(path), np.tile([27.0, 44.0], (30, 1)))


# CMA-ES's two and the hybrid (10-15 s each, compiles) under `slow`: metabolic_bo keeps the
# metabolic methods' shared base (`metabolic._MetabolicConfig`) in the default run.
SLOW_INTERFACE = ("cmaes", "metabolic_cmaes", "metabolic_refine")


@pytest.mark.parametrize(
  "name",
  [n if n not in SLOW_INTERFACE else pytest.param(n, marks=pytest.mark.slow) for n in registry.NAMES]
  + [pytest.param("lspi_shrink_forget", marks=pytest.mark.slow), pytest.param("bayesopt_fit", marks=pytest.mark.slow)],
)
def test_shared_interface(name):
  cfg = dataclasses.replace(CFG, personalizer=VARIANTS.get(name, name), stop_count=10 ** 6)  # never stop: all windows
  keys = jax.random.split(jax.random.key(3), 3)
  walk = jax.jit(jax.vmap(lambda k: drive(cfg, ramp, k, 60)[1]))  # one program for every call below
  path = np.asarray(walk(keys))
  lo, hi = np.array([CFG.peak_bounds_pct, CFG.offset_bounds_pct]).T
  assert np.all(path >= lo - 1e-4) and np.all(path <= hi + 1e-4)
  assert np.all(path[..., 1] - path[..., 0] >= CFG.min_gap_pct - 1e-4)
  moved = np.asarray(walk(keys[jnp.array([2, 0, 1])]))
  np.testing.assert_array_equal(moved[1], path[0])  # bit-identical at another batch position
  np.testing.assert_array_equal(np.asarray(walk(keys)), path)  # determinism
  if name not in ("fixed", "oracle"):
    assert np.ptp(path[0], 0).max() > 1.0  # it explores


def test_lanes_personalizer_names_and_rules():
  """`Lanes` (several methods as lanes of one loop): member outputs under their own names, the
  loop's device rules from its members, bad members refused."""
  from hipexo_jax.experiment import trials
  from hipexo_jax.personalize.lanes import Lanes
  lanes = Lanes((registry.config("lspi"), registry.config("bayesopt")))
  assert lanes.one_cpu_device  # a member's rule is the loop's
  r = {"converged": 1, "0:n_policy_updates": 2, "1:n_policy_updates": 3, "1:gp_noise": 4}
  assert lanes.member_outputs(r, 1) == {"converged": 1, "n_policy_updates": 3, "gp_noise": 4}
  assert lanes.member_outputs(r, 0) == {"converged": 1, "n_policy_updates": 2}
  assert int(lanes.params(1, lanes.members[1].traced()).which) == 1
  with pytest.raises(ValueError, match="members"):
    Lanes(())
  # two members with batched LAPACK solves in one loop: refused on a CPU, before anything compiles
  two_bo = Lanes((registry.config("bayesopt"), registry.config("bayesopt", fit_hypers=True)))
  assert two_bo.gpu_only and not lanes.gpu_only
  with pytest.raises(ValueError, match="GPU only"):
    trials.check_devices(CFG.replace(personalizer=two_bo))


def test_lanes_refuse_members_whose_hooks_a_lane_would_drop():
  """A metabolic method as a lane would run without respirometry and lose its own stopping rule and
  recommendation (the protocol would stop it by the η̄ rule and answer with its last timing):
  refused, naming the member; so is any member with a `stop` of its own; a duck-typed config that
  does not declare the interface is refused too. η members with no hooks pass."""
  from hipexo_jax.personalize.lanes import Lanes
  for name in ("metabolic_bo", "metabolic_cmaes", "metabolic_refine"):
    with pytest.raises(ValueError, match=f"members: {name} is not allowed as a lane"):
      Lanes((registry.config("lspi"), registry.config(name)))

  class OwnStop(StepDown):
    name = "own_stop"

    def make(self):
      return super().make()._replace(stop=lambda s: s > 3)

  with pytest.raises(ValueError, match="own_stop is not allowed as a lane .has its own stop"):
    Lanes((StepDown(), OwnStop()))

  class Duck:
    name, TRACED = "duck", ()
    traced = make = lambda self: None

  with pytest.raises(ValueError, match="members"):
    Lanes((StepDown(), Duck()))
  with pytest.raises(ValueError, match="personalizer"):
    CFG.replace(personalizer=Duck())
  assert Lanes((registry.config("lspi"), registry.config("cmaes"), StepDown())).members[2].name == "step_down"


def test_oracle_goes_straight_to_the_nearest_contour_point_and_holds():
  """Given a landscape's contour, the oracle walks the contour point nearest its (random) initial
  timing from the first window on, never moves, and converges in stop_count windows when the
  noise is well inside the tolerance."""
  from hipexo_jax.experiment import landscapes
  peaks, offsets = np.array(landscapes.PEAKS_PCT), np.array(landscapes.OFFSETS_PCT)
  eta_grid = np.array([[float(ramp(jnp.array([p, o]))) for o in offsets] for p in peaks])
  pts = contour.contour_points(eta_grid, peaks, offsets, CFG.eta_target)
  cfg = CFG.replace(personalizer="oracle")
  padded = np.full((OracleConfig.N_POINTS, 2), np.nan, np.float32)
  padded[:len(pts)] = pts
  p = cfg.traced().replace(personalizer=OracleParams(points=padded, closest=np.zeros(2, np.float32)))
  s, path = jax.jit(lambda k: surrogate.windows(cfg, p, k, 30, ramp, 0.001))(jax.random.key(5))
  path = np.asarray(path)
  k_init = jax.random.split(jax.random.key(5))[0]  # surrogate.windows → protocol.init's keys
  start = np.asarray(personalizer.random_timing(protocol.problem(p), jax.random.split(k_init)[0]))
  nearest = pts[np.argmin(np.sum((pts - start) ** 2, 1))]
  np.testing.assert_allclose(path[0], nearest, atol=1e-4)
  np.testing.assert_array_equal(path, np.tile(path[0], (30, 1)))
  assert bool(s.learner.converged) and int(s.learner.n_updates) == CFG.stop_count


def _numpy_nlml(x, y, ls, noise):
  """−log marginal likelihood of a GP with the empirical mean and variance (at least 1), NumPy."""
  mean = y.mean()
  var = max(np.mean((y - mean) ** 2), 1.0)
  d2 = np.sum(((x[:, None] - x[None]) / ls) ** 2, -1)
  k = var * np.exp(-0.5 * d2) + noise * np.eye(len(y))
  yc = y - mean
  sign, logdet = np.linalg.slogdet(k)
  return 0.5 * yc @ np.linalg.solve(k, yc) + 0.5 * logdet + 0.5 * len(y) * np.log(2 * np.pi)


def _gp_sample(n, ls, noise, seed):
  rng = np.random.default_rng(seed)
  x = rng.uniform(size=(n, 2))
  d2 = np.sum(((x[:, None] - x[None]) / np.asarray(ls)) ** 2, -1)
  y = rng.multivariate_normal(np.zeros(n), 2.0 * np.exp(-0.5 * d2) + noise * np.eye(n))
  return x, y + 3.0


def test_gp_marginal_likelihood_matches_numpy():
  """The masked −log p(y | X, θ) on 30 of 48 slots equals NumPy's on the 30 points alone."""
  x, y = _gp_sample(30, (0.15, 0.6), 0.05, 3)
  s = bayesopt.init(48)
  s = s.replace(x=s.x.at[:30].set(x), y=s.y.at[:30].set(y), valid=s.valid.at[:30].set(True), n=jnp.asarray(30))
  h = bayesopt.Hypers(jnp.log(jnp.array([0.2, 0.4])), jnp.log(jnp.float32(0.1)))
  got = float(bayesopt.neg_log_marginal_likelihood(s, h))
  assert got == pytest.approx(_numpy_nlml(x, y, np.array([0.2, 0.4]), 0.1), rel=1e-4)


@pytest.mark.slow  # 5 s; the marginal likelihood it climbs is checked against NumPy in the default run
def test_hyperparameter_fit_reaches_the_likelihood_optimum():
  """Adam (optax) on the masked likelihood against SciPy's L-BFGS-B on NumPy's, same bounds: the
  fitted −log likelihood within 0.05 of SciPy's optimum (values ~ 40), and the anisotropy of
  the generating kernel (ℓ = 0.15, 0.6) recovered in the length scales' order."""
  from scipy import optimize
  x, y = _gp_sample(40, (0.15, 0.6), 0.05, 4)
  s = bayesopt.init(48)
  s = s.replace(x=s.x.at[:40].set(x), y=s.y.at[:40].set(y), valid=s.valid.at[:40].set(True), n=jnp.asarray(40))
  h0 = bayesopt.Hypers(jnp.log(jnp.full(2, 0.2, jnp.float32)), jnp.log(jnp.float32(0.1)))
  h = jax.jit(lambda s, h: bayesopt.fit(s, h, 400, 0.05))(s, h0)
  got = float(bayesopt.neg_log_marginal_likelihood(s, h))
  b = [np.log(bayesopt.FIT_BOUNDS["length_scale"])] * 2 + [np.log(bayesopt.FIT_BOUNDS["noise"])]
  ref = optimize.minimize(lambda t: _numpy_nlml(x, y, np.exp(t[:2]), np.exp(t[2])), np.log([0.2, 0.2, 0.1]),
                          method="L-BFGS-B", bounds=b)
  assert got <= ref.fun + 0.05, (got, ref.fun)
  assert got < float(bayesopt.neg_log_marginal_likelihood(s, h0)) - 1.0
  ls = np.exp(np.asarray(h.log_length_scale))
  assert ls[0] < ls[1], ls


def test_gp_posterior_matches_numpy():
  """The masked GP against a NumPy GP on the valid points only."""
  rng = np.random.default_rng(0)
  s = bayesopt.init(8)
  x = rng.uniform(size=(5, 2))
  y = rng.uniform(0, 4, size=5)
  s = s.replace(x=s.x.at[:5].set(x), y=s.y.at[:5].set(y), valid=s.valid.at[:5].set(True), n=jnp.asarray(5))
  q = rng.uniform(size=(7, 2))
  mu, sd = bayesopt.posterior(s, jnp.asarray(q, jnp.float32), 0.3, 0.1)
  var = max(np.var(y), 1.0)
  k = lambda a, b: var * np.exp(-0.5 * ((a[:, None] - b[None]) ** 2).sum(-1) / 0.09)
  kxx = k(x, x) + 0.1 * np.eye(5)
  mu_ref = y.mean() + k(q, x) @ np.linalg.solve(kxx, y - y.mean())
  var_ref = var - np.einsum("ij,ji->i", k(q, x), np.linalg.solve(kxx, k(x, q)))
  np.testing.assert_allclose(mu, mu_ref, rtol=1e-3, atol=1e-3)
  np.testing.assert_allclose(sd, np.sqrt(var_ref), rtol=1e-3, atol=1e-3)


def test_cmaes_minimizes_a_quadratic_without_noise():
  """Hansen's update on f(u) = |u − u*|², no bounds active: the mean reaches u* and σ shrinks."""
  bounds = jnp.array([[0.0, 100.0], [0.0, 100.0]])
  target = jnp.array([0.3, 0.6])
  s = cmaes.init(bounds, 0.0, jnp.array([70.0, 20.0]), 0.3, jax.random.key(0))
  def gen(s, k):
    fit = jnp.sum((s.cand - target) ** 2, -1)
    s = cmaes.update(s.replace(fit=fit))
    return s.replace(cand=cmaes.sample(bounds, 0.0, s.mean, s.sigma, s.cov, k)), None
  s, _ = jax.lax.scan(gen, s, jax.random.split(jax.random.key(1), 60))
  np.testing.assert_allclose(s.mean, target, atol=1e-3)
  assert float(s.sigma) < 0.01


@pytest.mark.parametrize("make,field", [
    (lambda: protocol.ProtocolConfig(personalizer="random"), "personalizer"),
    (lambda: protocol.ProtocolConfig(personalizer=FixedConfig(timing_pct=(50.0, 35.0))),
     "personalizer.timing_pct"),
    (lambda: protocol.ProtocolConfig(peak_bounds_pct=(30.0, 40.0), personalizer="fixed"),
     "personalizer.timing_pct"),  # the default (25, 35) lies outside
    (lambda: bayesopt.BOConfig(max_points=0), "max_points"),
    (lambda: bayesopt.BOConfig(length_scale=float("inf")), "length_scale"),
    (lambda: cmaes.CMAESConfig(sigma0=0.0), "sigma0"),
    (lambda: protocol.ProtocolConfig().replace(personalizer="cmaes", sigma0=2.0), "sigma0"),
    (lambda: protocol.ProtocolConfig().replace(personalizer="bayesopt", gamma=0.5), "gamma"),
])
def test_bad_config(make, field):
  with pytest.raises(ValueError, match=field):
    make()


class StepDown(personalizer.MethodConfig):
  """A personalizer written outside the package (on the declared interface, `base.MethodConfig`):
  lowers t_offset by 1 % while η̄ is above η_t, raises it while below (a proportional-sign rule).
  The protocol runs it unchanged."""
  name = "step_down"

  def make(self):
    def init(params, problem, timing0, key):
      return jnp.zeros((), jnp.int32), timing0
    def tell_ask(params, problem, s, w, key):
      prop = w.timing + jnp.array([0.0, 1.0]) * jnp.sign(w.x) * -1.0
      new, _ = personalizer.apply_action(problem, w.timing, prop - w.timing, True)
      return s + 1, jnp.where(w.in_tol, w.timing, new)
    return personalizer.Personalizer(self.name, init, tell_ask, lambda s: {"steps": s})


def test_a_new_personalizer_plugs_in_without_changing_the_protocol():
  cfg = CFG.replace(personalizer=StepDown())
  s, path = jax.jit(lambda k: drive(cfg, ramp, k, 120))(jax.random.key(4))
  path = np.asarray(path)
  assert bool(s.learner.converged)
  assert np.all(path[:, 0] == path[0, 0])  # it only moves t_offset
  assert int(s.personalizer) == int(s.learner.n_updates)  # its own state, stepped once per window
  assert abs(float(ramp(s.learner.timing)) - CFG.eta_target) <= 0.012


def test_only_if_under_vmap():
  """The batch-gated update: f's value where `do`, the old value elsewhere; f is skipped when no
  subject of the batch needs it and otherwise computed on the gathered rows only (passes of
  `gather_width` rows). A row's value does not depend on which other rows are gathered with it
  nor on the batch's size (bit for bit); against f compiled alone it may differ in the last bit
  (XLA compiles the gathered f differently: 46 of 256 rows of this f differ from the ungathered
  compile in the last bit; which operation rounds differently was not pinned down), so that is
  checked to 1e-6. That the protocol's results are unchanged by the gather is
  measured on BO and CMA-ES runs by `sims/identity_probe.py` (0 of 94 arrays differ)."""
  calls = []

  def f(a):
    x, key = a
    jax.debug.callback(lambda v: calls.append(np.shape(v)[0] if np.ndim(v) == 2 else 1), x)  # rows computed
    m = jnp.outer(x, x) + jnp.eye(3) * (1.0 + jax.random.uniform(key))
    return jnp.linalg.cholesky(m).sum(0)

  gate = lambda do, x, k, o: personalizer.only_if(do, f, (x, k), o)
  n = 256
  x = jax.random.normal(jax.random.key(0), (n, 3))
  keys = jax.random.split(jax.random.key(1), n)
  old = jnp.full((n, 3), -7.0)
  g = jax.jit(jax.vmap(gate))
  k = personalizer.gather_width(n)
  assert (k, personalizer.gather_width(3), personalizer.gather_width(6400)) == (4, 3, 100)
  do = np.zeros(n, bool)
  do[[3, 17, 18, 100, 200, 255]] = True  # 6 rows: 2 passes of 4
  got = np.asarray(g(jnp.asarray(do), x, keys, old))
  jax.effects_barrier()
  assert sum(calls) == 2 * k, f"f computed {sum(calls)} rows for 6 subjects; expected 2 passes of {k}"
  alone = jax.jit(f)
  for i in range(n):
    if do[i]:
      np.testing.assert_allclose(got[i], np.asarray(alone((x[i], keys[i]))), rtol=1e-6)
    else:
      np.testing.assert_array_equal(got[i], -7.0)
  calls.clear()
  np.testing.assert_array_equal(g(jnp.zeros(n, bool), x, keys, old), old)
  jax.effects_barrier()
  assert not calls, "f ran although no subject needed it"
  # Whatever else is gathered, whatever the batch's size, nested vmaps: the same bits per row.
  every = np.asarray(g(jnp.ones(n, bool), x, keys, old))
  np.testing.assert_array_equal(every[do], got[do])
  rng = np.random.default_rng(0)
  for _ in range(5):
    some = rng.random(n) < rng.uniform(0.02, 0.5)
    np.testing.assert_array_equal(np.asarray(g(jnp.asarray(some), x, keys, old))[some], every[some])
  np.testing.assert_array_equal(g(jnp.ones(3, bool), x[:3], keys[:3], old[:3]), every[:3])
  gg = jax.jit(jax.vmap(jax.vmap(gate)))
  np.testing.assert_array_equal(gg(jnp.asarray(do).reshape(16, 16), x.reshape(16, 16, 3), keys.reshape(16, 16),
                                   old.reshape(16, 16, 3)).reshape(n, 3), got)
  # One subject, unbatched: the while loop of at most one iteration.
  np.testing.assert_allclose(personalizer.only_if(True, f, (x[3], keys[3]), old[3]), got[3], rtol=1e-6)
  np.testing.assert_array_equal(personalizer.only_if(False, f, (x[3], keys[3]), old[3]), old[3])
