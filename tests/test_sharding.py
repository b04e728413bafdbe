"""Sharding the subject axis over 4 forced host devices gives the single-device results."""

import json
import os
import subprocess
import sys

import numpy as np

SCRIPT = r"""
import json, sys
import numpy as np
import jax
from hipexo_jax import evaluate, protocol, subjects, trials
bodies = [subjects.Subject(body_mass_kg=m, height_m=h) for m, h in ((80, 1.72), (60, 1.6), (95, 1.85))]
cfg = protocol.ProtocolConfig(zero_torque_s=2.0, ramp_cycles=2, window_cycles=2, update_period=3,
                              stop_count=3, max_assist_s=15.0, capacity=16, metrics_cycles=4)
r = trials.run(bodies, cfg, seed=3)
s = evaluate.simulate(bodies, "assist", timing_pct=(25.0, 35.0), n_cycles=3, warmup_cycles=2)
m, ax, params, keys = evaluate.prepare(bodies, "assist", (25.0, 35.0), 0, None, None, (True, False))
spread = len(params.mode.sharding.device_set)
print(json.dumps({"devices": jax.device_count(), "spread": spread, "batch": int(params.mode.shape[0]),
                  "trials": {k: np.asarray(v, float).tolist() for k, v in r.items()},
                  "cycles": {k: np.asarray(v, float).tolist() for k, v in s.items()}}))
"""


def run(devices):
  env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}",
             JAX_PLATFORMS="cpu")
  out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env,
                       timeout=900)
  assert out.returncode == 0, out.stderr[-3000:]
  return json.loads(out.stdout.strip().splitlines()[-1])


def test_four_devices_equal_one():
  one, four = run(1), run(4)
  assert one["devices"] == 1 and four["devices"] == 4
  assert four["spread"] == 4 and four["batch"] == 4  # inputs really split over the 4 devices
  # 3 subjects on 4 devices: padded to 4, the padding dropped; every result bit-identical.
  for group in ("trials", "cycles"):
    for k, v in one[group].items():
      np.testing.assert_array_equal(np.asarray(four[group][k]), np.asarray(v), err_msg=f"{group}.{k}")
