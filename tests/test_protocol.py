"""The paper's protocol rules on scripted sequences (no physics): stopping, bounds, schedule."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytestmark = pytest.mark.usefixtures("strict_dtypes")

from hipexo_jax.experiment import protocol
from hipexo_jax.report import stats

CFG = protocol.ProtocolConfig()


def scripted(cfg, etas, timing=(25.0, 40.0), gain=(0.0, 0.0), explore=(0.0, 0.0)):
  """Feeds window means `etas` to on_window; returns the states after each action update."""
  p = cfg.traced().replace(personalizer=cfg.traced().personalizer.replace(
      explore_std_pct=np.asarray(explore, np.float32)))
  s = protocol.init(cfg, p, jax.random.key(0))
  pz = s.personalizer
  s = s.replace(stage=s.stage.replace(phase=jnp.asarray(protocol.ASSIST)),
                learner=s.learner.replace(timing=jnp.asarray(timing, jnp.float32)),
                personalizer=pz.replace(learner=pz.learner.replace(gain=jnp.asarray(gain, jnp.float32))))
  step = jax.jit(lambda s, e, t, k: protocol.on_window(cfg, p, s, e, t, k, do=s.stage.phase != protocol.DONE))
  out = []
  for i, e in enumerate(etas):
    s = step(s, jnp.float32(e), jnp.float32(i), jax.random.key(i))
    out.append(s)
  return out


def test_stops_after_ten_consecutive_in_tolerance():
  # 3 inside, 1 outside (resets), then 10 inside: stop at update 14, not before.
  etas = [0.165, 0.155, 0.16, 0.19] + [0.161] * 12
  states = scripted(CFG, etas)
  stopped = [bool(s.learner.converged) for s in states]
  assert stopped.index(True) == 13
  assert int(states[-1].learner.n_updates) == 14  # no action updates after the stop
  assert int(states[12].learner.in_tol) == 9


@pytest.mark.slow  # 7 s; the stop rule's own tests (test_tolerance_edge, ...) stay in the default run
def test_stop_after_counts_only_the_updates_from_that_time():
  """`stop_after_s` = 5 (a change at t = 5 s; here update i is at t = i s), every window in
  tolerance and exploring: the run stops at the update at t = 14, the 10th from t = 5, which is
  `stats.hold_time(after_s=5)` of the run with the rule off; up to it the two runs' timings are
  the same, after it the timing holds. The default counts from the start (stops at t = 9)."""
  etas = [0.161] * 20
  on = scripted(CFG.replace(stop_after_s=5.0), etas, explore=(2.0, 2.0))
  off = scripted(CFG.replace(stop_count=10 ** 6), etas, explore=(2.0, 2.0))
  assert [bool(s.learner.converged) for s in on].index(True) == 14 and not any(bool(s.learner.converged) for s in off)
  hold = stats.hold_time(np.asarray(off[-1].records.time_s)[None], np.asarray(off[-1].records.eta)[None],
                          CFG.eta_target, CFG.stop_tol, CFG.stop_count, after_s=5.0)
  assert float(hold[0]) == float(on[-1].stage.t_stop) == 14.0
  # held at the stop
  np.testing.assert_array_equal(np.asarray(on[14].learner.timing), np.asarray(on[13].learner.timing))
  for i in range(14):
    np.testing.assert_array_equal(np.asarray(on[i].learner.timing), np.asarray(off[i].learner.timing))
  # it did explore
  assert float(np.abs(np.asarray(off[13].learner.timing) - np.asarray(off[0].learner.timing)).max()) > 0
  assert [bool(s.learner.converged) for s in scripted(CFG, etas)].index(True) == 9
  # the top of the range
  assert not any(bool(s.learner.converged) for s in scripted(CFG.replace(stop_after_s=10800.0), etas))


def test_stop_after_is_in_a_manifest_only_when_set():
  """A field added after studies were written leaves their manifests (and so their chunks'
  fingerprints) as they were: absent at its default, present when set."""
  assert "stop_after_s" not in CFG.as_dict()
  assert CFG.replace(stop_after_s=360.0).as_dict()["stop_after_s"] == 360.0


def test_tolerance_edge():
  # |η − η_t| <= 0.01 counts (0.0099 either side), 0.0102 does not (float32 blurs the exact edge).
  assert int(scripted(CFG, [0.1699])[0].learner.in_tol) == 1
  assert int(scripted(CFG, [0.1501])[0].learner.in_tol) == 1
  assert int(scripted(CFG, [0.1702])[0].learner.in_tol) == 0


def test_out_of_bounds_keeps_old_timing():
  # gain 100 %/unit x and x = 7 (0.2 − 0.16) = 0.28: u = +28 % → offset 68 % > 55 %: kept.
  s = scripted(CFG, [0.2], timing=(25.0, 40.0), gain=(0.0, 100.0))[0]
  np.testing.assert_allclose(np.asarray(s.learner.timing), [25.0, 40.0])
  np.testing.assert_allclose(np.asarray(s.records.u[0]), [0.0, 0.0])
  # A small in-bounds action is applied.
  s = scripted(CFG, [0.2], timing=(25.0, 40.0), gain=(0.0, 10.0))[0]
  np.testing.assert_allclose(np.asarray(s.learner.timing), [25.0, 42.8], rtol=1e-5)


def test_out_of_bounds_clip_option():
  cfg = protocol.ProtocolConfig().replace(out_of_bounds="clip")
  s = scripted(cfg, [0.2], timing=(25.0, 40.0), gain=(-100.0, 100.0))[0]
  np.testing.assert_allclose(np.asarray(s.learner.timing), [15.0, 55.0])
  np.testing.assert_allclose(np.asarray(s.records.u[0]), [-10.0, 15.0], rtol=1e-5)


def test_min_gap_is_an_out_of_bound():
  # peak 30 → 34, offset 38 → 37: gap 3 % < 5 %: kept.
  s = scripted(CFG, [0.2], timing=(30.0, 38.0), gain=(4 / 0.28, -1 / 0.28))[0]
  np.testing.assert_allclose(np.asarray(s.learner.timing), [30.0, 38.0])


def test_policy_updates_every_fifteen_samples():
  # Outside the tolerance throughout, with exploration: a sample per update from the second on.
  etas = list(0.22 + 0.02 * np.sin(np.arange(50)))
  states = scripted(CFG, etas, explore=(1.0, 1.0))
  n_samples = [int(s.personalizer.learner.n_samples) for s in states]
  assert n_samples[:3] == [0, 1, 2] and n_samples[-1] == 49
  learners = [s.personalizer.learner for s in states]
  attempts = [int(lr.n_policy_updates + lr.n_rejected + lr.n_unstable) for lr in learners]
  # Policy updates at action updates 16, 31, 46 (samples 15, 30, 45).
  changes = [i + 1 for i in range(1, len(attempts)) if attempts[i] != attempts[i - 1]]
  assert changes == [16, 31, 46]
  at = np.asarray(states[-1].personalizer.weights_at)
  assert list(at[:3]) == [16, 31, 46]


@pytest.mark.parametrize("kw,field", [
    (dict(gamma=0.0), "gamma"), (dict(gamma=1.5), "gamma"), (dict(gamma=float("nan")), "gamma"),
    (dict(r_u=((1.0, 0.0), (0.0, -1.0))), "r_u"), (dict(r_u=((1.0, 2.0), (2.0, 1.0))), "r_u"),
    (dict(r_x=0.0), "r_x"), (dict(window_cycles=0), "window_cycles"),
    (dict(fallback_after=-1), "fallback_after"), (dict(stability_check=1), "stability_check"),
    (dict(update_period=0), "update_period"), (dict(eta_target=1.0), "eta_target"),
    (dict(eta_target=0.0), "eta_target"), (dict(peak_bounds_pct=(40.0, 15.0)), "peak_bounds_pct"),
    (dict(peak_bounds_pct=(50.0, 60.0), offset_bounds_pct=(30.0, 52.0)), "offset_bounds_pct"),
    (dict(out_of_bounds="wrap"), "out_of_bounds"), (dict(samples="some"), "samples"),
    (dict(stop_after_s=-1.0), "stop_after_s"),
])
def test_bad_config_rejected(kw, field):
  """Protocol fields and the personalizer's (LSPI's) alike, by name, with the allowed range."""
  with pytest.raises(ValueError, match=f"^{field}=?.* is not allowed"):
    protocol.ProtocolConfig().replace(**kw)
