"""Whole protocol runs (physics + LSPI): determinism and batch invariance, on a short protocol."""

import numpy as np
import pytest

from hipexo_jax import protocol, trials

# A shortened protocol: 2 s zero-torque, 2 ramp cycles, 2-cycle windows, policy update every 3
# samples, 40 s cap. Same code paths as the paper's settings, a few thousand times fewer steps.
SHORT = protocol.ProtocolConfig(zero_torque_s=2.0, ramp_cycles=2, window_cycles=2,
                                update_period=3, stop_count=3, max_assist_s=40.0, capacity=32,
                                metrics_cycles=4)
KEYS = ("rec_eta", "rec_t_peak", "rec_t_offset", "rec_u", "action_updates", "converged",
        "assisted_time_s", "t_peak", "t_offset", "final_gain")


@pytest.fixture(scope="module")
def pair(bodies):
  return trials.run(bodies[:2], SHORT, seed=7)


def test_deterministic(bodies, pair):
  again = trials.run(bodies[:2], SHORT, seed=7)
  for k in KEYS:
    np.testing.assert_array_equal(again[k], pair[k], err_msg=k)


def assert_same_subject(a, i, b, j):
  # Bit-identical: nothing in a subject's computation reduces across the batch (the learner keeps
  # running sums rather than reducing a buffer; see lspi.py), so no tolerance is needed.
  for k in KEYS:
    np.testing.assert_array_equal(a[k][i], b[k][j], err_msg=k)


def test_batch_invariance(bodies, pair):
  # Subject 1 (stream id 1) alone, and at another batch position next to another body.
  solo = trials.run(bodies[1:2], SHORT, seed=7, subject_ids=[1])
  swapped = trials.run([bodies[1], bodies[2]], SHORT, seed=7, subject_ids=[1, 5])
  assert_same_subject(solo, 0, pair, 1)
  assert_same_subject(swapped, 0, pair, 1)


def test_protocol_ran_and_records_are_consistent(pair):
  n = pair["action_updates"]
  assert np.all(n >= 3)  # several windows happened within the cap
  for i in range(2):
    k = int(min(n[i], SHORT.capacity))
    assert np.all(np.isfinite(pair["rec_eta"][i, :k]))
    assert np.all(np.isnan(pair["rec_eta"][i, k:]))
    tp, to = pair["rec_t_peak"][i, :k], pair["rec_t_offset"][i, :k]
    assert np.all((tp >= 15) & (tp <= 40) & (to >= 30) & (to <= 55) & (to - tp >= 5 - 1e-4))
    # x is eq. 3 of the recorded window mean.
    np.testing.assert_allclose(pair["rec_x"][i, :k], 7 * (pair["rec_eta"][i, :k] - 0.16), rtol=1e-5, atol=1e-6)
  # A converged trial stopped inside the tolerance; zero-torque eta was measured before assisting.
  conv = pair["converged"].astype(bool)
  assert np.all(np.abs(pair["eta_final"][conv] - 0.16) <= 0.01 + 1e-6)
  assert np.all(np.isfinite(pair["zero_torque"]))
