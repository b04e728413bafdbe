"""Command line: JSON keys, and bad input rejected in one line with exit status 2."""

import json
import subprocess
import sys

import pytest

from hipexo_jax import cli


def hipexo(*args):
  return subprocess.run([sys.executable, "-m", "hipexo_jax.cli", *args], capture_output=True,
                        text=True, timeout=600)


def test_simulate_json_keys():
  r = hipexo("simulate", "--mode", "zero-torque", "--cycles", "2", "--json")
  assert r.returncode == 0, r.stderr
  out = json.loads(r.stdout)
  for k in ("mode", "subjects", "cycles", "eta_mean", "w_pos_j", "w_neg_j",
            "peak_positive_power_w", "human_effort", "stride_s"):
    assert k in out, k
  assert out["mode"] == "zero-torque" and out["cycles"] == 2 and len(out["per_cycle"]) == 2
  assert 0 <= out["eta_mean"] <= 1 and 0.9 < out["stride_s"] < 1.3


@pytest.mark.parametrize("args,field", [
    (["--mass", "0"], "body_mass_kg"),
    (["--mass", "nan"], "body_mass_kg"),
    (["--height", "3.0"], "height_m"),
    (["--speed", "5"], "speed_mps"),
    (["--mode", "assist", "--peak", "30", "--offset", "30"], "t_offset"),
    (["--mode", "assist", "--peak", "10"], "t_peak"),
    (["--mode", "assist", "--offset", "60"], "t_offset"),
    (["--subjects", "0"], "subjects"),
    (["--cycles", "0"], "cycles"),
])
def test_bad_input_exit_2(args, field, capsys, monkeypatch):
  # In-process: validation must fail before any model is built or anything compiled.
  from hipexo_jax import evaluate, subjects
  def no_build(*a, **k):
    raise AssertionError("built a model before validating the input")
  monkeypatch.setattr(subjects, "build", no_build)
  cache = evaluate._run._cache_size()
  assert cli.main(["simulate", *args]) == 2
  assert evaluate._run._cache_size() == cache
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and err[0].startswith("hipexo: error: ") and field in err[0]
