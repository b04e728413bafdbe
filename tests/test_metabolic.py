"""The metabolic HILO methods (`personalize.metabolic`) and the protocol's respirometry, cap and
final hold, without physics (`experiment.surrogate.trial`: the whole protocol per block on a
known cost landscape) and against closed forms; CMA-ES's and the hybrid's runs on the known
landscape and one MJX trial under `slow`."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hipexo_jax.core import first_order
from hipexo_jax.experiment import protocol, surrogate
from hipexo_jax.personalize import metabolic, registry
from hipexo_jax.physics import respirometry as resp
from hipexo_jax.study import config

RANGE_PCT = 25.0  # both timings' bounds are 25 % wide (`profile.PEAK_BOUNDS_PCT`, `OFFSET_BOUNDS_PCT`)


def bowl(opt):
  """A known cost landscape: 300 W at `opt`, +36 % at a whole range's distance on one timing."""
  opt = jnp.asarray(opt, jnp.float32)

  def cost_of(t):
    d = (t - opt) / RANGE_PCT
    return 300.0 * (1.0 + 1.2 * jnp.sum(d * d))
  return cost_of


def run_surrogate(method, n, cap_s, opt, two_min_sd=resp.TWO_MIN_SD, hold_s=120.0, **fields):
  cfg = protocol.ProtocolConfig(personalizer=registry.config(method, **fields), max_assist_s=cap_s, capacity=1024,
                                final_hold_s=hold_s, respirometry=resp.RespirometryParams(two_min_sd=two_min_sd))
  p = cfg.traced()
  cost_of = bowl(opt)
  f = jax.jit(
    jax.vmap(lambda k: surrogate.trial(cfg, p, k, cfg.zero_torque_s + cap_s + hold_s + 60.0, cost_of, 330.0)[0])
  )
  s = f(jax.random.split(jax.random.key(0), n))
  report = jax.vmap(cfg.personalizer.make().report)(s.personalizer)
  dist = np.abs((np.asarray(s.learner.timing) - np.asarray(opt)) / RANGE_PCT).max(1)
  return cfg, s, report, dist, cost_of


def test_the_online_respirometry_is_the_closed_form_step_response():
  """The protocol's per-block lag and breaths (`protocol._breathe`) without noise: a step from
  300 W to 500 W after the first block reads 500 − 200 e^{−(t − 0.05)/τ} at every breath (3 s
  apart) for 2 min, and the ring keeps them in order."""
  cfg = protocol.ProtocolConfig(personalizer="metabolic_bo", respirometry=resp.RespirometryParams(two_min_sd=0.0))
  r = protocol.init(cfg, cfg.traced(), jax.random.key(0)).resp
  n = 2400  # 120 s of 50-ms blocks

  def body(r, i):
    t = (i + 1).astype(jnp.float32) * 0.05
    x = jnp.where(i == 0, 300.0, 500.0)
    return protocol._breathe(cfg, r, jnp.asarray(True), x, t, jax.random.key(1)), None
  r, _ = jax.lax.scan(body, r, jnp.arange(n))
  k = int(r.n)
  assert k == 40
  t, y = np.asarray(r.breath_t[:k]), np.asarray(r.breath_y[:k])
  np.testing.assert_allclose(t, np.arange(1, 41) * 3.0, atol=1e-4)
  np.testing.assert_allclose(y, 500.0 - 200.0 * np.exp(-(t - 0.05) / resp.TAU_S), rtol=2e-5)


def test_the_masked_fit_and_mean_are_numpys():
  """`first_order.fit_masked` / `mean_masked` (fixed shapes, float32) on a ring with empty slots
  and readings before the condition began: NumPy's least squares and mean of the readings that
  count, within float32 rounding."""
  rng = np.random.default_rng(0)
  t = np.concatenate([np.arange(1, 61) * 3.0, np.full(20, np.nan)]).astype(np.float32)
  y = (400.0 + 30.0 * rng.standard_normal(80)).astype(np.float32)
  t0 = 57.0
  got = float(first_order.fit_masked(jnp.asarray(t), jnp.asarray(y), jnp.isfinite(jnp.asarray(t)), t0, 42.0))
  use = np.isfinite(t) & (t >= t0)
  want = first_order.first_order_fit(t[use] - t0, y[use], 42.0)[0]
  assert got == pytest.approx(want, rel=2e-4)
  got_mean = float(first_order.mean_masked(jnp.asarray(t), jnp.asarray(y), jnp.isfinite(jnp.asarray(t)), 120.0))
  assert got_mean == pytest.approx(float(np.mean(y[np.isfinite(t) & (t >= 120.0)])), rel=1e-5)
  none = first_order.fit_masked(jnp.asarray(t), jnp.asarray(y), jnp.zeros(80, bool), t0, 42.0)
  assert np.isnan(float(none))


def excess_cost(timing, opt):
  """The relative cost above the optimum of `bowl(opt)` at each answer (n, 2): 1.2 Σ d²."""
  d = (np.asarray(timing) - np.asarray(opt)) / RANGE_PCT
  return 1.2 * (d * d).sum(-1)


def random_guess_excess(opt, n=200_000):
  """The median `excess_cost` of a timing drawn uniformly inside the bounds (offset > peak): what an
  answer must beat to be better than a guess."""
  rng = np.random.default_rng(0)
  t = np.stack([rng.uniform(15.0, 40.0, n), rng.uniform(30.0, 55.0, n)], 1)
  return float(np.median(excess_cost(t[t[:, 1] > t[:, 0]], opt)))


# The references of the metabolic tests below, none read off this code's output: the lab's noise, a
# 2-min estimate's SD (`resp.TWO_MIN_SD`, Kutulakos & Slade 2024): an answer whose cost is within
# it of the optimum's cannot be told from the optimum by one measurement; a uniform guess in the
# bounds (`random_guess_excess`); and Ding et al. (2018, Sci Robot 3:eaar5438), whose BO stopped for
# all 8 of their subjects (21.4 ± 1.0 min).
DING_STOPPED = (8, 8)


@pytest.mark.slow  # 17 s; its shared interface and the cap's records stay in the default run
def test_metabolic_bo_finds_the_known_optimum_within_the_cap():
  """Ding et al.'s BO on a known landscape with the lab's noise: 16 subjects, 40-min cap. Its stop
  rate is not below Ding et al.'s 8 of 8 by Fisher's exact test (two-sided p >= 0.05); the median
  answer costs less above the optimum than one 2-min estimate's noise, and the worst less than a
  uniform guess's median; at most one condition per 2 min of the cap. (Measured at the commit: 15/16
  stop, median 26 min; excess cost median 0.015, worst 0.12, the guess's median 0.19.)"""
  from scipy.stats import fisher_exact
  opt = (22.0, 45.0)
  cfg, s, rep, dist, _ = run_surrogate("metabolic_bo", 16, 2400.0, opt)
  k = int(np.sum(s.learner.converged))
  assert fisher_exact([[k, 16 - k], [DING_STOPPED[0], DING_STOPPED[1] - DING_STOPPED[0]]])[1] >= 0.05, k
  ex = excess_cost(s.learner.timing, opt)
  assert np.median(ex) <= resp.TWO_MIN_SD and ex.max() <= random_guess_excess(opt)
  ev = np.asarray(rep["evaluations"])
  assert ev.min() >= metabolic.N_SEEDS + 3 and ev.max() <= 2400 // 120
  stopped = np.asarray(s.stage.t_stop - s.stage.t_assist_start)[np.asarray(s.learner.converged)]
  assert stopped.max() < 2400.0


@pytest.mark.slow  # 20-30 s each; BO's sibling below the same protocol stays in the default run
def test_metabolic_cmaes_converges_on_the_optimum_without_noise():
  """Zhang et al.'s CMA-ES on the known landscape. Noise-free breaths, 2-h cap: every answer's cost is
  within a tenth of one 2-min estimate's noise of the optimum's (on a noise-free convex bowl an
  evolution strategy converges; measured worst 0.0014 against 0.0046). With the lab's noise in 40
  min it runs one condition per 2 min + a window (17-20: the cap's arithmetic) and its median answer
  is within one estimate's noise (measured 0.032 against 0.046)."""
  opt = (22.0, 45.0)
  _, s, rep, dist, _ = run_surrogate("metabolic_cmaes", 8, 7200.0, opt, two_min_sd=0.0, hold_s=0.0)
  assert excess_cost(s.learner.timing, opt).max() <= resp.TWO_MIN_SD / 10
  _, s, rep, dist, _ = run_surrogate("metabolic_cmaes", 8, 2400.0, opt, hold_s=0.0)
  ev = np.asarray(rep["evaluations"])
  assert 17 <= ev.min() and ev.max() <= 20
  assert np.median(excess_cost(s.learner.timing, opt)) <= resp.TWO_MIN_SD


@pytest.mark.slow  # 20-30 s each; BO's sibling below the same protocol stays in the default run
def test_metabolic_refine_starts_from_the_proxy_and_improves_on_it():
  """The hybrid on a landscape whose optimum (22, 40) lies off the calibrated η landscape's η_t
  contour, noise-free breaths (the algorithm, not the noise): the η phase converges (each
  subject's proxy timing recorded) and the 5 metabolic conditions near it move every answer
  closer to the optimum or leave it: measured median distance 0.18 → 0.075 of the range, none
  worse; asserted a drop of at least 0.05, none worse by more than 0.02, each answer inside its
  ± 5 % box, every subject stopped within proxy + 5 conditions (+ a window each). With the lab's
  noise the same run gives 0.18 → 0.165 (measured; not asserted: 5 conditions of 7.5 % noise)."""
  _, s, rep, dist, _ = run_surrogate("metabolic_refine", 16, 2400.0, (22.0, 40.0), two_min_sd=0.0)
  proxy = np.stack([np.asarray(rep["proxy_t_peak"]), np.asarray(rep["proxy_t_offset"])], 1)
  d_proxy = np.abs((proxy - [22.0, 40.0]) / RANGE_PCT).max(1)
  assert np.all(np.isfinite(d_proxy)) and np.all(np.asarray(s.learner.converged))
  assert np.median(dist) <= np.median(d_proxy) - 0.05 and np.all(dist <= d_proxy + 0.02)
  assert np.all(np.abs(np.asarray(s.learner.timing) - proxy) <= 5.0 + 1e-4)
  assert np.all(np.asarray(rep["evaluations"]) == 5)
  stop = np.asarray(s.stage.t_stop)
  assert np.all(stop <= np.asarray(rep["proxy_trial_time_s"]) + 5 * (120.0 + 10 * 1.1) + 1.0)


def test_when_the_cap_ends_a_metabolic_run():
  """CMA-ES capped at 600 s (5 conditions, no stop): not converged, stopped at the cap (within a
  block), the final timing its recommendation (the distribution's mean, repaired into the box),
  not the last candidate; then the 120-s hold at that timing, whose mean metabolic power is the
  landscape's cost there; the records hold every window, in time order."""
  cfg, s, rep, _, cost_of = run_surrogate("metabolic_cmaes", 4, 600.0, (22.0, 45.0))
  assert not np.any(np.asarray(s.learner.converged))
  np.testing.assert_allclose(np.asarray(s.stage.t_stop - s.stage.t_assist_start), 600.0, atol=0.051)
  pz = cfg.personalizer.make()
  p = cfg.traced()
  rec = jax.vmap(lambda st: pz.recommend(st, protocol.problem(p), jnp.zeros(2)))(s.personalizer)
  np.testing.assert_allclose(np.asarray(s.learner.timing), np.asarray(rec), atol=1e-5)
  assert np.all(np.asarray(rep["evaluations"]) == 4)  # 600 s / (120 s + a window): the 5th unfinished
  hold = np.asarray(s.hold.metabolic / s.hold.n)
  assert np.all(np.abs(np.asarray(s.hold.n) - 120.0 / 1.1) <= 1.5)
  np.testing.assert_allclose(hold, np.asarray(jax.vmap(cost_of)(s.learner.timing)), rtol=1e-5)
  n = np.asarray(s.learner.n_updates)
  t = np.asarray(s.records.time_s)
  for i in range(4):
    assert np.all(np.diff(t[i, :n[i]]) > 0) and np.all(np.isnan(t[i, n[i]:]))
  assert np.all(np.asarray(s.stage.phase) == protocol.DONE)


def test_the_eta_rule_stops_the_eta_methods_and_the_hold_keeps_their_timing():
  """BO on η (no stop of its own) through the same per-block protocol with a hold: it stops by the
  η̄ rule at the timing that held, and walks that timing through the hold (no learning there)."""
  cfg = protocol.ProtocolConfig(personalizer="bayesopt", final_hold_s=60.0)
  p = cfg.traced()
  s, timings = jax.jit(lambda k: surrogate.trial(cfg, p, k, 120.0 + 900.0 + 120.0, bowl((22.0, 45.0)), 330.0))(
      jax.random.key(3))
  assert bool(s.learner.converged)
  stop_block = int(np.ceil(float(s.stage.t_stop) / 0.05))
  walked = np.asarray(timings)[stop_block:]
  assert np.all(walked == walked[0]) and np.all(walked[0] == np.asarray(s.learner.timing))
  assert abs(int(s.hold.n) - 60.0 / 1.1) <= 1.5


def test_config_reads_the_respirometry_and_refuses_bad_values(tmp_path):
  f = tmp_path / "c.toml"
  f.write_text("[protocol]\nfinal_hold_s = 120.0\n[protocol.respirometry]\nbreath_s = 4.0\n"
               "[protocol.personalizer]\nmethod = \"metabolic_bo\"\ncondition_s = 180.0\nestimator = \"mean\"\n")
  spec = config.study_spec(f)
  assert spec.protocol.respirometry.breath_s == 4.0 and spec.protocol.measures_metabolic
  assert spec.protocol.personalizer.condition_s == 180.0
  assert spec.protocol.as_dict()["respirometry"]["breath_s"] == 4.0
  for text, needle in (
    ("[protocol.respirometry]\nbreath_s = 0.1\n", "protocol.respirometry.breath_s=0.1 is not allowed"),
    ("[protocol.respirometry]\nbreaths = 3\n", "protocol.respirometry.breaths is not allowed"),
    ("[protocol]\nfinal_hold_s = -1.0\n", "protocol.final_hold_s=-1.0 is not allowed"),
    (
      "[protocol.personalizer]\nmethod = \"metabolic_bo\"\nestimator = \"median\"\n",
      "protocol.personalizer.estimator='median' is not allowed: must be one of fit, mean",
    ),
    (
      "[protocol.personalizer]\nmethod = \"metabolic_refine\"\nrefine_evals = 0\n",
      "protocol.personalizer.refine_evals=0 is not allowed",
    ),
  ):
    f.write_text(text)
    with pytest.raises(ValueError) as e:
      config.study_spec(f)
    assert needle in str(e.value) and "\n" not in str(e.value)


def test_a_default_protocol_compiles_no_respirometry():
  """Without a metabolic method the breath ring is one slot (nothing of it runs) and the hold is
  off: the η studies' loops are the ones they were."""
  cfg = protocol.ProtocolConfig()
  s = protocol.init(cfg, cfg.traced(), jax.random.key(0))
  assert s.resp.breath_t.shape == (1,) and not cfg.measures_metabolic
  assert "respirometry" not in cfg.as_dict() and "final_hold_s" not in cfg.as_dict()
  m = protocol.ProtocolConfig(personalizer="metabolic_cmaes")
  assert protocol.init(m, m.traced(), jax.random.key(0)).resp.breath_t.shape == (math.ceil(420 / 3),)


@pytest.mark.slow
def test_a_metabolic_trial_in_mjx_ends_at_its_cap_with_its_answer():
  """Two adults in MJX, metabolic BO with 30-s conditions capped at 75 s, an 8-s hold: both end at
  the cap (2 conditions), walk BO's answer through the hold, and the hold's metabolic power and the
  zero-torque walking's are finite and of the model's size."""
  from hipexo_jax.experiment import trials
  from hipexo_jax.people import population
  subs, _ = population.sample("adults", 2, seed=0)
  cfg = protocol.ProtocolConfig(
    zero_torque_s=5.0,
    ramp_cycles=2,
    window_cycles=2,
    max_assist_s=75.0,
    capacity=64,
    metrics_cycles=4,
    final_hold_s=8.0,
    personalizer=metabolic.MetabolicBOConfig(condition_s=30.0),
  )
  r = trials.run(subs, cfg, seed=0)
  assert not r["converged"].any()
  np.testing.assert_allclose(r["assisted_time_s"], 75.0, atol=0.06)
  assert np.all(r["evaluations"] == 2)
  np.testing.assert_array_equal(r["t_peak"], r["answer_t_peak"])
  np.testing.assert_array_equal(r["t_offset"], r["answer_t_offset"])
  assert np.all((r["hold_metabolic_w"] > 50) & (r["hold_metabolic_w"] < 2000))
  assert np.all(np.abs(r["sim_time_s"] - (r["t_assist_start_s"] + 75.0 + 8.0)) < 1.5)
