"""Human-adaptation models: each model's signature on scripted errors (against closed forms and
a NumPy state-space reference), then in the physics (effort, events)."""


import jax.numpy as jnp
import numpy as np
import pytest

from hipexo_jax.experiment import evaluate
from hipexo_jax.physics import human
from hipexo_jax.people.subjects import EFFORT_FG_DEFAULT, TWO_STATE_SMITH_2006, Subject


def closed_loop(model_id, perturbation, clamp=None, u_nom=0.0, params=TWO_STATE_SMITH_2006,
                fg=EFFORT_FG_DEFAULT):
  """Scripted paradigm: error e = p − x (x: the net adaptation), or 0 on error-clamp trials."""
  xf = xs = jnp.zeros(())
  out = []
  for n, p in enumerate(perturbation):
    x = xf + xs
    e = 0.0 if clamp is not None and clamp[n] else p - x
    out.append((float(xf), float(xs), float(e)))
    xf, xs = human.adapt_update(model_id, jnp.asarray(params), jnp.asarray(fg), xf, xs, jnp.asarray(e),
                                jnp.asarray(u_nom))
  return np.array(out)


def numpy_two_state(perturbation, clamp, a_f, b_f, a_s, b_s):
  """Smith et al. 2006 eq. 1-2 written as a linear state space, independently of the library."""
  a, b = np.diag([a_f, a_s]), np.array([b_f, b_s])
  x, out = np.zeros(2), []
  for n, p in enumerate(perturbation):
    e = 0.0 if clamp[n] else p - x.sum()
    out.append((x[0], x[1], e))
    x = a @ x + b * e
  return np.array(out)


def paradigm():
  """Smith et al. 2006 Fig. 2: 300 trials of adaptation, 15 of de-adaptation, 100 of error clamp."""
  p = np.r_[np.ones(300), -np.ones(15), np.zeros(100)]
  clamp = np.r_[np.zeros(315, bool), np.ones(100, bool)]
  return p, clamp


def test_two_state_matches_reference_and_shows_its_signature():
  p, clamp = paradigm()
  ours = closed_loop(human.ERROR_BASED, p, clamp)
  ref = numpy_two_state(p, clamp, *TWO_STATE_SMITH_2006)
  np.testing.assert_allclose(ours, ref, atol=1e-5)
  xf, xs = ours[:, 0], ours[:, 1]
  # Fast then slow: the fast state leads early, then hands over to the slow one.
  assert xf[10] > xs[10] and xs[299] > xf[299]
  assert np.argmax(xf[:300]) < 60 < 299
  # The net approaches the closed-form asymptote G/(1+G), G = B_f/(1−A_f) + B_s/(1−A_s)
  # (0.58: the published rates compensate about half a sustained perturbation); 15 trials of
  # de-adaptation bring it back to ~0.
  a_f, b_f, a_s, b_s = TWO_STATE_SMITH_2006
  gain = b_f / (1 - a_f) + b_s / (1 - a_s)
  assert 0.9 * gain / (1 + gain) < xf[299] + xs[299] < gain / (1 + gain)
  assert abs(xf[314] + xs[314]) < 0.05
  # Spontaneous recovery in the clamp: the fast state decays first, so the net rebounds positive.
  net_clamp = xf[315:] + xs[315:]
  assert net_clamp.max() > 0.2 and net_clamp[-1] > 0
  # Pure decay in the clamp at the slow retention rate (ratio of successive net values -> A_s).
  assert abs(net_clamp[-1] / net_clamp[-2] - TWO_STATE_SMITH_2006[2]) < 0.01


def test_none_never_adapts():
  p, clamp = paradigm()
  assert np.all(closed_loop(human.NONE, p, clamp)[:, :2] == 0)


@pytest.mark.parametrize("assist", [0.0, 0.4])
def test_error_effort_slacks_to_its_closed_form(assist):
  """Need N, exo gives `assist`; the human's total feed-forward u = N + c, error e = N − assist − u.
  Greedy error/effort: c* = −((1 − f) N + g·assist) / (1 − f + g)."""
  f, g = EFFORT_FG_DEFAULT
  need, n = 1.0, 600
  out = closed_loop(human.ERROR_EFFORT, np.full(n, -assist), u_nom=need)  # e = −assist − c
  c_star = -((1 - f) * need + g * assist) / (1 - f + g)
  assert abs(out[-1, 0] - c_star) < 1e-4
  effort = need + out[-1, 0]
  error = -assist - out[-1, 0]
  # Slacking: the human gives up the assist and then some, accepting the error
  # (1 − f)(N − assist)/(1 − f + g), which shrinks as the exo takes more of the need.
  assert abs(error - (1 - f) * (need - assist) / (1 - f + g)) < 1e-4
  assert abs((need - effort) - (assist + error)) < 1e-4 and error > 0


@pytest.fixture(scope="module")
def assisted():  # 120 cycles: the slow tests' (the adaptation's time constant is ~50 strides)
  subs = [Subject(adaptation=a) for a in human.ADAPTATION_MODELS]
  return evaluate.simulate(subs, "assist", (25.0, 35.0), n_cycles=120, warmup_cycles=2, seed=3)


@pytest.mark.slow
def test_physics_error_effort_hands_work_to_the_exo(assisted):
  late = lambda i: float(np.nanmean(assisted["effort_rms_nm"][i, 0, 80:]))
  none, based, effort = (late(i) for i in range(3))
  # Slacking: clearly less human effort than a non-adapting human under the same assistance
  # (measured ~16 %; the bound leaves room for stride noise).
  assert effort < 0.9 * none
  # The error-based human also learns the exo torque, but keeps most of its effort.
  assert effort < based < 1.02 * none
  # The exo's work ratio moves as the human changes: what the controller must track.
  eta = lambda i: float(np.nanmean(assisted["eta"][i, 0, 80:]))
  assert eta(2) > eta(0) + 0.01


@pytest.mark.slow  # 20-50 s; a change run through the protocol stays in the default run (test_trials)
@pytest.mark.sim
def test_speed_and_load_events():
  """A speed change and a 20 kg load at 2 s (in the warm-up of the suite's fixed-mode shape): every
  recorded stride is the new speed's, and the load raises the stance load the hip extensors carry."""
  from short import simulate
  base = Subject()
  subs = [base, Subject(event_time_s=2.0, event_speed_factor=1.25), Subject(event_time_s=2.0, event_load_kg=20.0)]
  r = simulate(subs, "zero-torque", seed=1)
  dur = r["duration_s"][:, 0]
  assert abs(np.mean(dur[0]) / base.stride_s - 1) < 0.02
  assert abs(np.mean(dur[1]) / subs[1].stride_after_event_s - 1) < 0.02
  assert subs[1].stride_after_event_s < 0.95 * base.stride_s
  # The load raises the effort by more than three standard errors of the cycles' noise, and by at
  # most the load's own factor: only the stance term scales, by (m + L) / m (`human.py`), and it acts
  # with the extensor effort in stance, so the RMS cannot grow faster (measured +7.5 % of 25 %).
  eff = r["effort_rms_nm"][:, 0]
  a, b = eff[0], eff[2]
  se = np.sqrt(np.var(a, ddof=1) / a.size + np.var(b, ddof=1) / b.size)
  assert np.mean(b) - np.mean(a) > 3 * se
  assert np.mean(b) <= (base.body_mass_kg + 20.0) / base.body_mass_kg * np.mean(a)


@pytest.mark.parametrize("kw,field", [
    (dict(adaptation="lazy"), "adaptation"),
    (dict(two_state=(0.99, 0.03, 0.9, 0.004)), "two_state"),
    (dict(effort_fg=(1.5, 0.1)), "effort_fg"),
    (dict(event_speed_factor=3.0), "event_speed_factor"),
    (dict(event_time_s=-1.0), "event_time_s"),
])
def test_bad_adaptation_input(kw, field):
  with pytest.raises(ValueError, match=field):
    Subject(**kw)
