"""The population prior (`prior.py`): its fit against closed forms, its predictions inside the box,
its validation, and its start in the personalizers."""


import jax
import numpy as np
import pytest
import xarray as xr

from hipexo_jax.personalize import cmaes, lspi, prior
from hipexo_jax.experiment import protocol
from hipexo_jax.people import subjects


def synthetic(n=40, seed=0):
  """A landscapes-like dataset whose targets are exactly linear in the standardized features and
  whose slopes are the same for every subject; subjects 0 and 1 unreachable (NaN targets)."""
  rng = np.random.default_rng(seed)
  mass, height, stride = rng.uniform(30, 200, n), rng.uniform(1.2, 2.2, n), rng.uniform(0.8, 1.6, n)
  x = np.stack([mass, height, stride], 1)
  z = (x - x[2:].mean(0)) / x[2:].std(0)
  peak = 27.0 + 2.0 * z[:, 0] - 1.0 * z[:, 1] + 0.5 * z[:, 2]
  off = 45.0 - 1.0 * z[:, 0] + 0.5 * z[:, 1] + 1.5 * z[:, 2]
  reach = np.ones(n, bool)
  reach[:2] = False
  nanif = lambda a: np.where(reach, a, np.nan)
  return xr.Dataset(
    {
      "body_mass_kg": ("subject", mass),
      "height_m": ("subject", height),
      "stride_s": ("subject", stride),
      "reachable": ("subject", reach.astype(np.int32)),
      "near_t_peak": ("subject", nanif(peak)),
      "near_t_offset": ("subject", nanif(off)),
      "slope_peak": ("subject", nanif(np.full(n, -0.004))),
      "slope_offset": ("subject", nanif(np.full(n, -0.002))),
    },
    attrs={"preset": "test", "seed": 3},
  )


def test_fit_recovers_a_linear_population_and_the_dead_beat_gain():
  ds = synthetic()
  p = prior.fit(ds, alpha=7.0, ridge=1e-9, damping=0.5)
  np.testing.assert_allclose(p.timing_coef, [[27.0, 2.0, -1.0, 0.5], [45.0, -1.0, 0.5, 1.5]], atol=1e-5)
  g = np.array([-0.004, -0.002])
  np.testing.assert_allclose(p.gain, -0.5 * g / (7.0 * g @ g), rtol=1e-12)
  assert "38 of 40" in p.trained_on
  # A gain of −g / (α |g|²) takes x to 0 in one window on the linear landscape η′ = η + g·u.
  k = np.asarray(p.gain) / 0.5
  assert abs(1.0 + 7.0 * g @ k) < 1e-12


def test_predictions_are_inside_the_box_with_the_gap():
  p = prior.Prior(feature_mean=(75.0, 1.75, 1.1), feature_scale=(15.0, 0.1, 0.1),
                  timing_coef=((26.0, 30.0, 0.0, 0.0), (44.0, -30.0, 0.0, 0.0)), gain=(-8.0, -4.0), alpha=7.0)
  cfg = protocol.ProtocolConfig()
  bounds = np.array([cfg.peak_bounds_pct, cfg.offset_bounds_pct])
  for mass in (30.0, 75.0, 200.0):  # far outside the box at both ends of the body range
    t = p.timing(subjects.Subject(body_mass_kg=mass), bounds, cfg.min_gap_pct)
    assert np.all(t >= bounds[:, 0]) and np.all(t <= bounds[:, 1]) and t[1] - t[0] >= cfg.min_gap_pct - 1e-5


def test_load_round_trip_and_errors(tmp_path):
  p = prior.fit(synthetic())
  p.save(tmp_path / "p.json")
  assert prior.load(str(tmp_path / "p.json")) == p
  assert lspi.LSPIConfig(prior=str(tmp_path / "p.json")).prior == p  # a path in a config (TOML)
  (tmp_path / "bad.json").write_text("{")
  for value, field in ((str(tmp_path / "bad.json"), "prior="), (str(tmp_path / "none.json"), "prior="),
                       ({**p.as_dict(), "gain": [1.0]}, "prior.gain"), ({"gain": [1.0, 2.0]}, "missing"),
                       (3, "prior=")):
    with pytest.raises(ValueError, match=field) as e:
      lspi.LSPIConfig(prior=value)
    assert "\n" not in str(e.value)
  with pytest.raises(ValueError, match="subjects with a reachable target"):
    prior.fit(synthetic(n=5))


def test_the_personalizers_start_at_the_prior():
  """LSPI: the prior's timing and gain; CMA-ES: its mean at the prior's timing; the shared random
  start where the subject has none (NaN)."""
  p = prior.fit(synthetic())
  t = np.array([24.0, 47.0], np.float32)
  for cfg_pz in (lspi.LSPIConfig(prior=p), cmaes.CMAESConfig(prior=p)):
    cfg = protocol.ProtocolConfig(personalizer=cfg_pz)
    assert cfg.static().personalizer.prior is None  # one compiled loop with or without a prior
    pp = cfg.traced().replace(personalizer=cfg_pz.traced().replace(init_timing=t))
    s = protocol.init(cfg, pp, jax.random.key(0))
    np.testing.assert_array_equal(s.learner.timing, t)
    if isinstance(cfg_pz, lspi.LSPIConfig):
      np.testing.assert_array_equal(s.personalizer.learner.gain, np.float32(p.gain))
    else:
      b = np.asarray(pp.bounds)
      np.testing.assert_allclose(s.personalizer.mean, (t - b[:, 0]) / (b[:, 1] - b[:, 0]), rtol=1e-6)
    none = protocol.init(cfg, cfg.traced(), jax.random.key(0))
    plain = protocol.init(protocol.ProtocolConfig(personalizer=type(cfg_pz)()), protocol.ProtocolConfig(
        personalizer=type(cfg_pz)()).traced(), jax.random.key(0))
    np.testing.assert_array_equal(none.learner.timing, plain.learner.timing)
