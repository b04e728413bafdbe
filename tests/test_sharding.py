"""Sharding the subject axis over 4 forced host devices gives the single-device results (LSPI, and
CMA-ES, whose gated update gathers rows on one device and keeps the masked loop on several:
`personalizer.only_if`)."""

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
r.update({"cmaes/" + k: v for k, v in trials.run(bodies, SHORT.replace(personalizer="cmaes"), seed=3).items()})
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
  assert any(k.startswith("cmaes/") for k in one["trials"])
  for i, row in enumerate(four["streamed"]):
    for k, v in row.items():
      np.testing.assert_array_equal(np.asarray(v), np.asarray(one["trials"][k][i]), err_msg=f"streamed.{k}[{i}]")


def test_cli_host_devices_and_what_a_bad_count_is(tmp_path):
  """The CLI asks XLA for $HIPEXO_HOST_DEVICES CPU devices (`runtime.use_host_cores`; default 1);
  a bad value is one line, exit 2, before JAX starts."""
  from hipexo_jax import runtime
  probe = ("import os, sys; from hipexo_jax import runtime; runtime.use_host_cores(); import jax; "
           "print(jax.device_count(), os.environ.get('XLA_FLAGS', ''))")
  env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", runtime.HOST_DEVICES_ENV)}
  got = lambda **e: subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                                   env={**env, "JAX_PLATFORMS": "cpu", **e}, timeout=120).stdout.split()
  assert got() == ["1"] and got(HIPEXO_HOST_DEVICES="1") == ["1"]
  assert got(HIPEXO_HOST_DEVICES="3") == ["3", "--xla_force_host_platform_device_count=3"]
  assert got(XLA_FLAGS="--xla_force_host_platform_device_count=2", HIPEXO_HOST_DEVICES="3")[0] == "2"  # XLA_FLAGS wins
  for bad in ("0", "two", "-1"):
    r = subprocess.run([sys.executable, "-m", "hipexo_jax.cli", "run", "--out", str(tmp_path / "x")],
                       capture_output=True, text=True, env={**env, "HIPEXO_HOST_DEVICES": bad}, timeout=120)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "HIPEXO_HOST_DEVICES" in lines[0] and ">= 1" in lines[0], r.stderr
    assert not (tmp_path / "x").exists()
  # Bayesian optimization on several CPU devices would deadlock (jaxlib's batched LAPACK): refused
  # in one line, before anything is built or written.
  toml = tmp_path / "bo.toml"
  toml.write_text("[protocol.personalizer]\nmethod = 'bayesopt'\n")
  r = subprocess.run([sys.executable, "-m", "hipexo_jax.cli", "run", "--config", str(toml), "--out", str(tmp_path / "bo")],
                     capture_output=True, text=True, env={**env, "HIPEXO_HOST_DEVICES": "2", "JAX_PLATFORMS": "cpu"}, timeout=300)
  lines = r.stderr.strip().splitlines()
  assert r.returncode == 2 and len(lines) == 1 and "protocol.personalizer: bayesopt" in lines[0], r.stderr
  assert "HIPEXO_HOST_DEVICES=1" in lines[0] and not (tmp_path / "bo").exists()
  # hipexo run's default (no config) is BO: refused the same way, the line naming the way out.
  r = subprocess.run([sys.executable, "-m", "hipexo_jax.cli", "run", "--out", str(tmp_path / "default")],
                     capture_output=True, text=True, env={**env, "HIPEXO_HOST_DEVICES": "2", "JAX_PLATFORMS": "cpu"}, timeout=300)
  lines = r.stderr.strip().splitlines()
  assert r.returncode == 2 and len(lines) == 1 and 'personalizer = "lspi"' in lines[0], r.stderr
  assert not (tmp_path / "default").exists()


def test_a_first_ctrl_c_waits_for_the_segment_a_second_is_at_once():
  """`runtime.Deferred`, as the segment loops use it: a first SIGINT is held until `check()`, a
  second raises at once, one still held when the block ends is raised on leaving it."""
  import signal
  import pytest
  from hipexo_jax import runtime
  before = signal.getsignal(signal.SIGINT)
  with runtime.Deferred() as intr:
    os.kill(os.getpid(), signal.SIGINT)
    for _ in range(10 ** 5):  # the handler runs between bytecodes: held, nothing raised
      pass
    assert intr.hit
    with pytest.raises(KeyboardInterrupt):
      intr.check()
    intr.check()  # delivered once
  with pytest.raises(KeyboardInterrupt):
    with runtime.Deferred():
      os.kill(os.getpid(), signal.SIGINT)
      os.kill(os.getpid(), signal.SIGINT)
      for _ in range(10 ** 6):
        pass
      pytest.fail("the second SIGINT did not raise")
  with pytest.raises(KeyboardInterrupt):
    with runtime.Deferred():
      os.kill(os.getpid(), signal.SIGINT)
  assert signal.getsignal(signal.SIGINT) is before  # restored


def test_a_swallowed_ctrl_c_still_ends_the_run_with_130(capsys, monkeypatch):
  """The CI failure of 22c034a: a SIGINT outside the segment loops raised its KeyboardInterrupt
  inside a garbage-collector callback, which Python prints and ignores, and the run went on to
  exit 0. Here it lands in a `__del__` (ignored the same way): the run must still stop at the next
  segment loop, before its body, and exit 130 with one line (the ignored KeyboardInterrupt's
  traceback not printed); and one swallowed after the last
  segment must still give 130, not 0. The handler is restored afterwards. (Python's own
  unraisable hook, which prints and ignores, instead of pytest's, which reports; guarded
  replaces it for the call and restores it.)"""
  import signal
  import sys
  monkeypatch.setattr(sys, "unraisablehook", sys.__unraisablehook__)
  from hipexo_jax import runtime
  before = signal.getsignal(signal.SIGINT)

  class Swallowed:
    def __del__(self):
      os.kill(os.getpid(), signal.SIGINT)
      for _ in range(10 ** 4):  # the handler runs here, inside __del__
        pass

  ran = []

  def run(segment_after):
    def fn():
      if not segment_after:
        with runtime.Deferred():
          ran.append("segment")
      Swallowed()
      ran.append("after")
      if segment_after:
        with runtime.Deferred():
          ran.append("segment")
    return runtime.guarded(fn, "prog")

  assert run(segment_after=True) == runtime.EXIT_INTERRUPTED and ran == ["after"]
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and err[0].startswith("prog: interrupted"), err  # the ignored one not printed
  ran.clear()
  assert run(segment_after=False) == runtime.EXIT_INTERRUPTED and ran == ["segment", "after"]
  assert signal.getsignal(signal.SIGINT) is before
  assert runtime.guarded(lambda: None, "prog") == 0  # nothing left pending
  assert sys.unraisablehook is sys.__unraisablehook__
