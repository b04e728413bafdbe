"""Sharding the subject axis over forced host devices gives the single-device results: 2 devices
in the default suite (the suite's fixed-mode shape, 3 lanes a device); 4 devices with the whole
protocol, CMA-ES's gated update (which gathers rows on one device and keeps the masked loop on
several: `base.only_if`), a streamed run and fixed-mode walking, under `slow`."""

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from hipexo_jax.cli import main as cli
from hipexo_jax.core import errors, runtime
from hipexo_jax.people import subjects


BODIES = [subjects.Subject(body_mass_kg=m, height_m=h) for m, h in ((80, 1.72), (60, 1.6), (95, 1.85), (120, 1.95))]

SCRIPT = r"""
import json, sys
import numpy as np
import jax
sys.path.insert(0, %r)
from hipexo_jax.experiment import evaluate, stream, trials
import test_sharding as t
from short import SHORT, simulate
full = sys.argv[1] == "full"
bodies = t.BODIES if not full else t.BODIES[:3]
out = {"devices": jax.device_count()}
if not full:
  out["cycles"] = {k: np.asarray(v, float).tolist() for k, v in simulate(bodies).items()}
  b, _ = evaluate.prepare(bodies * 2, "assist", (25.0, 35.0), 0, None, None, (True, False))
  out["spread"] = len(b.keys.sharding.device_set)
else:
  r = trials.run(bodies, SHORT, seed=3)
  b = trials.prepare(bodies, SHORT, 3)
  out["spread"], out["batch"] = len(b.keys.sharding.device_set), b.size
  r.update({"cmaes/" + k: v for k, v in trials.run(bodies, SHORT.replace(personalizer="cmaes"), seed=3).items()})
  out["trials"] = {k: np.asarray(v, float).tolist() for k, v in r.items()}
  got = {}
  def on_done(idx, res):
    for j, i in enumerate(idx):
      got[int(i)] = {k: np.asarray(v[j], float).tolist() for k, v in res.items()}
  stream.stream([(x, i, None) for i, x in enumerate(bodies)], SHORT, lanes=2, seed=3, on_done=on_done)
  s = evaluate.simulate(bodies, "assist", timing_pct=(25.0, 35.0), n_cycles=3, warmup_cycles=2)
  out["streamed"] = [got[i] for i in range(len(bodies))]
  out["cycles"] = {k: np.asarray(v, float).tolist() for k, v in s.items()}
print(json.dumps(out))
""" % str(pathlib.Path(__file__).parent)


def run(devices, what="short"):
  env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}", JAX_PLATFORMS="cpu")
  out = subprocess.run([sys.executable, "-c", SCRIPT, what], capture_output=True, text=True, env=env, timeout=900)
  assert out.returncode == 0, out.stderr[-3000:]
  return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow
@pytest.mark.sim
def test_two_devices_equal_one():
  """4 subjects walking assisted in the suite's fixed-mode shape (6 lanes, 3 a device) over 2 host
  devices: every per-cycle output bit-identical to this process's one-device run of them."""
  from short import simulate
  one = simulate(BODIES)
  two = run(2)
  assert two["devices"] == 2 and two["spread"] == 2
  for k, v in one.items():
    np.testing.assert_array_equal(np.asarray(two["cycles"][k]), np.asarray(v, float), err_msg=k)


@pytest.mark.slow
def test_four_devices_equal_one():
  one, four = run(1, "full"), run(4, "full")
  assert one["devices"] == 1 and four["devices"] == 4
  assert four["spread"] == 4 and four["batch"] == 4  # inputs really split over the 4 devices
  # 3 subjects on 4 devices: padded to 4, the padding dropped; every result bit-identical.
  for group in ("trials", "cycles"):
    for k, v in one[group].items():
      np.testing.assert_array_equal(np.asarray(four[group][k]), np.asarray(v), err_msg=f"{group}.{k}")
  # Streamed through 2 lanes (refilled mid-run), on 4 devices: each subject's one-device results.
  assert any(k.startswith("cmaes/") for k in one["trials"])
  for i, row in enumerate(four["streamed"]):
    for k, v in row.items():
      np.testing.assert_array_equal(np.asarray(v), np.asarray(one["trials"][k][i]), err_msg=f"streamed.{k}[{i}]")


def test_host_devices_come_from_the_environment():
  """The CLI asks XLA for $HIPEXO_HOST_DEVICES CPU devices (`runtime.use_host_cores`; default 1),
  and XLA_FLAGS, where it names a count, wins (fresh interpreters: the count is fixed when JAX
  starts)."""
  probe = ("import os, sys; from hipexo_jax.core import runtime; runtime.use_host_cores(); import jax; "
           "print(jax.device_count(), os.environ.get('XLA_FLAGS', ''))")
  env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", runtime.HOST_DEVICES_ENV)}
  got = lambda **e: subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                                   env={**env, "JAX_PLATFORMS": "cpu", **e}, timeout=120).stdout.split()
  assert got(HIPEXO_HOST_DEVICES="3") == ["3", "--xla_force_host_platform_device_count=3"]
  assert got(XLA_FLAGS="--xla_force_host_platform_device_count=2", HIPEXO_HOST_DEVICES="3")[0] == "2"


@pytest.mark.parametrize("bad", ["0", "two", "-1"])
def test_a_bad_device_count_is_one_line(bad, tmp_path, capsys, monkeypatch):
  monkeypatch.setenv(runtime.HOST_DEVICES_ENV, bad)
  assert cli.main(["run", "--out", str(tmp_path / "x")]) == errors.EXIT_BAD_INPUT
  lines = capsys.readouterr().err.strip().splitlines()
  assert len(lines) == 1 and "HIPEXO_HOST_DEVICES" in lines[0] and ">= 1" in lines[0], lines
  assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("toml", ["[protocol.personalizer]\nmethod = 'bayesopt'\n", None])
def test_bayesopt_on_several_cpu_devices_is_refused(toml, tmp_path, capsys, monkeypatch):
  """Bayesian optimization on several CPU devices would deadlock (jaxlib's batched LAPACK):
  refused in one line naming the way out, before anything is built or written; `hipexo run`
  with no config uses BO, so it is refused the same way."""
  import jax
  monkeypatch.setattr(jax, "device_count", lambda *a: 2)
  argv = ["run", "--out", str(tmp_path / "o")]
  if toml:
    (tmp_path / "bo.toml").write_text(toml)
    argv += ["--config", str(tmp_path / "bo.toml")]
  assert cli.main(argv) == errors.EXIT_BAD_INPUT
  lines = capsys.readouterr().err.strip().splitlines()
  assert len(lines) == 1 and "protocol.personalizer: bayesopt" in lines[0] and "HIPEXO_HOST_DEVICES=1" in lines[0], (
    lines
  )
  assert 'personalizer = "lspi"' in lines[0] and not (tmp_path / "o").exists()
