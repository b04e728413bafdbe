"""The invariant the project rests on, as a test: the results are the same bit for bit across
batching, chunking, streaming and refactors. `sims/identity_probe.py` (every personalizer on the
corners of the accepted bodies and speeds, the nominal subject and 4 adults, a protocol cut to
20 s + 90 s; LSPI streamed through 3 lanes; two settings as lanes of one loop; free, zero-torque
and assisted walking) against the arrays committed in `tests/reference/identity.npz`. A change
meant to move results regenerates them (`python sims/identity_probe.py tests/reference/identity.npz`)
and says so in its commit; `tests/reference/README.md` holds their provenance.

The references are this project's CPU builds' (XLA:CPU on x86-64): another instruction set or
jaxlib may round differently, which this test reports as a difference, as it should."""

import importlib.util
import pathlib
import subprocess
import sys

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PROBE = ROOT / "sims" / "identity_probe.py"
REFERENCE = ROOT / "tests" / "reference" / "identity.npz"


def _probe():
  spec = importlib.util.spec_from_file_location("identity_probe", PROBE)
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  return mod


def test_the_comparison_names_every_kind_of_difference():
  """One bit, a dtype, a shape, a lost array: each named; NaNs in the same places are equal; a
  new array is counted apart."""
  compare = _probe().compare
  a = np.array([1.0, np.nan, 3.0], np.float32)
  old = {"same": a, "bit": a, "dtype": a, "shape": a, "gone": a}
  bit = a.copy()
  bit.view(np.uint32)[0] ^= 1  # the last bit of the mantissa
  new = {"same": a.copy(), "bit": bit, "dtype": a.astype(np.float64), "shape": a[None], "added": a}
  differ, added = compare(old, new)
  assert sorted(differ) == ["bit", "dtype", "gone", "shape"] and added == ["added"]


@pytest.mark.slow
def test_results_are_the_committed_references_bit_for_bit(tmp_path):
  assert REFERENCE.is_file(), f"{REFERENCE} is missing"
  r = subprocess.run([sys.executable, str(PROBE), str(tmp_path / "now.npz"), "--against", str(REFERENCE)],
                     capture_output=True, text=True, cwd=ROOT)
  assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
  assert "0 of" in r.stdout, r.stdout
