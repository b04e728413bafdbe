"""The walker's width invariance where the process asks for it (`runtime.walker_width_invariant`: on
a CPU, $XLA_FLAGS with `runtime.WALKER_ISA_FLAG`, so no fused multiply-add): a subject's walk and
protocol have the same bits alone, beside others, and in a loop that compacts. In a subprocess,
since the ISA is the process's and this one's tracked-human tests need the native one."""

import os
import subprocess
import sys

import pytest

from hipexo_jax.core import runtime

SCRIPT = r"""
import numpy as np, jax, jax.numpy as jnp
import hipexo_jax  # noqa: F401
from hipexo_jax.core import runtime
assert runtime.walker_width_invariant()
from hipexo_jax.experiment import stream, trials, walker_tune as T
from hipexo_jax.experiment.protocol import ProtocolConfig
from hipexo_jax.people.subjects import Subject
from hipexo_jax.personalize import registry
from hipexo_jax.physics.walker import reflex, tuned, sim as W

# One walk alone (padded to 2 lanes), beside 2 others and beside 63: the same bits in every field.
b = (80.0, 1.72, 1.3)
runs = {w: T.simulate([b] * w, "assist", (25.0, 35.0), seconds=1.0, seed=0, ids=[0] * w) for w in (1, 3, 64)}
for w, r in runs.items():
    for got, want in zip(jax.tree.leaves(r), jax.tree.leaves(runs[1])):
        np.testing.assert_array_equal(np.asarray(got)[0], np.asarray(want)[0], err_msg=f"width {w}")

# The check stopping early (a rank walks only the bodies no earlier rank walked) chooses as walking
# every body at every rank does: a body its class drops (30 kg, 1.2 m) among two it keeps.
bodies = [(80.0, 1.72, 1.3), (30.0, 1.2, 1.3), (70.0, 1.65, 1.1)]
full, early = (T.select_gains(bodies, 1.0, 0, ids=[0, 1, 2], early_stop=st) for st in (False, True))
assert [c["name"] for c in full[0]] == [c["name"] for c in early[0]], (full, early)
assert (full[1] == early[1]).all() and (full[2] == early[2]).all()

# The protocol (BO, a short one): four subjects who fall at once (no muscle drive) interleaved with
# four who walk, in one 8-lane loop that compacts to 4 once half have stopped, against 4-lane
# chunks and against one subject alone.
limp = reflex.ReflexParams(**{k: jnp.float32(0.0) for k in reflex.FIELDS}).replace(stance_load=jnp.float32(0.1))
own = tuned.for_body
tuned.for_body = lambda m, h, v: (limp, jnp.zeros(len(W.START), jnp.float32)) if m < 60 else own(m, h, v)
cfg = ProtocolConfig(zero_torque_s=2.0, ramp_cycles=2, window_cycles=2, stop_count=3, max_assist_s=4.0,
                     capacity=16, metrics_cycles=4, human="walker", personalizer=registry.config("bayesopt"))
fall = [Subject(body_mass_kg=50.0 + i, height_m=1.65) for i in range(4)]
walk = [Subject(body_mass_kg=76.0 + 2 * i, height_m=1.72, speed_mps=1.3) for i in range(4)]
subs = [x for pair in zip(fall, walk) for x in pair]
ref = [trials.run(subs[i:i + 4], cfg, seed=7, subject_ids=list(range(i, i + 4))) for i in (0, 4)]
alone = trials.run([subs[1]], cfg, seed=7, subject_ids=[1])
for k, v in ref[0].items():
    np.testing.assert_array_equal(alone[k][0], v[1], err_msg=f"alone: {k}")
got = {}
def on_done(idx, r):
    for j, i in enumerate(idx):
        got[int(i)] = {k: x[j] for k, x in r.items()}
st = stream.stream([(s, i, None) for i, s in enumerate(subs)], cfg, lanes=8, seed=7, on_done=on_done, compact=0.5)
assert st.widths == (8, 4), st.widths
assert ref[0]["fell"][0::2].all() and not ref[0]["fell"][1::2].any(), ref[0]["fell"]
for i in range(8):
    for k, v in ref[i // 4].items():
        np.testing.assert_array_equal(got[i][k], v[i % 4], err_msg=f"compacted: {k}[{i}]")
print("OK")
"""


@pytest.mark.slow  # a subprocess: three walk widths, then the protocol at 8, 4 and 2 lanes (~5 min)
def test_without_fma_a_walker_has_the_same_bits_alone_beside_others_and_compacted(tmp_path):
  # XLA's own threading (the suite's workers run Eigen on one thread, where the walker is not
  # width-invariant: `runtime.walker_width_invariant`)
  env = {**os.environ, "XLA_FLAGS": runtime.WALKER_ISA_FLAG, "JAX_PLATFORMS": "cpu"}
  r = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=1500)
  assert r.returncode == 0 and r.stdout.strip().endswith("OK"), r.stderr[-3000:]


def test_the_walker_is_width_invariant_only_where_the_process_is_without_fma(monkeypatch):
  """`runtime.walker_width_invariant` reads the process's $XLA_FLAGS: the flag as a whole word, on
  a CPU, Eigen not on one thread; the walker's compaction default follows it."""
  import jax
  from hipexo_jax.experiment import stream
  from hipexo_jax.experiment.protocol import ProtocolConfig
  cpu = jax.default_backend() == "cpu"
  for flags, want in (("", False), (runtime.WALKER_ISA_FLAG, cpu), (f"--foo {runtime.WALKER_ISA_FLAG}", cpu),
                      (runtime.WALKER_ISA_FLAG + "512", False),
                      (f"{runtime.WALKER_ISA_FLAG} --xla_cpu_multi_thread_eigen=false", False)):
    monkeypatch.setenv("XLA_FLAGS", flags)
    assert runtime.walker_width_invariant() is want, flags
    compact = stream._checked_compact("default", ProtocolConfig(human="walker"))
    assert compact == (stream.COMPACT_AT.get(jax.default_backend()) if want else None), flags
