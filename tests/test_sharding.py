"""Sharding the subject axis over 4 forced host devices gives the single-device results."""

import json
import os
import pathlib
import subprocess
import sys

import numpy as np

SCRIPT = r"""
import json, sys
import numpy as np
import jax
from hipexo_jax import evaluate, protocol, subjects, trials
bodies = [subjects.Subject(body_mass_kg=m, height_m=h) for m, h in ((80, 1.72), (60, 1.6), (95, 1.85))]
sys.path.insert(0, %r)
from short import SHORT
r = trials.run(bodies, SHORT, seed=3)
got = {}
def on_done(idx, res):
  for j, i in enumerate(idx):
    got[int(i)] = {k: np.asarray(v[j], float).tolist() for k, v in res.items()}
trials.stream([(x, i, None) for i, x in enumerate(bodies)], SHORT, lanes=2, seed=3, on_done=on_done)
s = evaluate.simulate(bodies, "assist", timing_pct=(25.0, 35.0), n_cycles=3, warmup_cycles=2)
b, u = evaluate.prepare(bodies, "assist", (25.0, 35.0), 0, None, None, (True, False))
spread = len(b.keys.sharding.device_set)
print(json.dumps({"devices": jax.device_count(), "spread": spread, "batch": b.size,
                  "trials": {k: np.asarray(v, float).tolist() for k, v in r.items()},
                  "streamed": [got[i] for i in range(len(bodies))],
                  "cycles": {k: np.asarray(v, float).tolist() for k, v in s.items()}}))
""" % str(pathlib.Path(__file__).parent)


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
  # Streamed through 2 lanes (refilled mid-run), on 4 devices: each subject's one-device results.
  for i, row in enumerate(four["streamed"]):
    for k, v in row.items():
      np.testing.assert_array_equal(np.asarray(v), np.asarray(one["trials"][k][i]), err_msg=f"streamed.{k}[{i}]")
