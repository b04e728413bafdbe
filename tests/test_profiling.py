"""Benchmark and profiling helpers: per-loop kernel counts and source lines read from HLO text, bad input."""

import jax
import jax.numpy as jnp
import pytest

from hipexo_jax.cli import main as cli
from hipexo_jax.experiment import profiling
from hipexo_jax.people import subjects

# A hand-written optimized module in XLA's text format: an outer loop whose body holds a fusion, a
# copy, a custom call, the inner loop and bookkeeping (parameter, get-tuple-element, constant,
# bitcast, tuple); the inner loop's body holds two fusions.
HLO = """HloModule m, is_scheduled=true

%fused_a (p: f32[3]) -> f32[3] {
  %p = f32[3]{0} parameter(0)
  ROOT %s = f32[3]{0} sine(%p)
}

%inner_body (t: (s32[], f32[3])) -> (s32[], f32[3]) {
  %t = (s32[], f32[3]{0}) parameter(0)
  %g0 = s32[] get-tuple-element(%t), index=0
  %g1 = f32[3]{0} get-tuple-element(%t), index=1
  %f1 = f32[3]{0} fusion(%g1), kind=kLoop, calls=%fused_a
  %inc = s32[] fusion(%g0), kind=kLoop, calls=%fused_a
  ROOT %r = (s32[], f32[3]{0}) tuple(%inc, %f1)
}

%inner_cond (t: (s32[], f32[3])) -> pred[] {
  %t = (s32[], f32[3]{0}) parameter(0)
  ROOT %c = pred[] constant(true)
}

%outer_body (t: (s32[], f32[3])) -> (s32[], f32[3]) {
  %t = (s32[], f32[3]{0}) parameter(0)
  %one = s32[] constant(1)
  %g1 = f32[3]{0} get-tuple-element(%t), index=1
  %b = f32[3]{0} bitcast(%g1)
  %cp = f32[3]{0} copy(%b)
  %cc = f32[3]{0} custom-call(%cp), custom_call_target="x"
  %fz = f32[3]{0} fusion(%cc), kind=kLoop, calls=%fused_a
  %w = (s32[], f32[3]{0}) while(%t), condition=%inner_cond, body=%inner_body
  ROOT %r = (s32[], f32[3]{0}) tuple(%one, %fz)
}

ENTRY %main (x: f32[3]) -> (s32[], f32[3]) {
  %x = f32[3]{0} parameter(0)
  %z = s32[] constant(0)
  %t = (s32[], f32[3]{0}) tuple(%z, %x)
  ROOT %w = (s32[], f32[3]{0}) while(%t), condition=%inner_cond, body=%outer_body
}
"""


def test_loop_body_ops_hand_written():
  loops = dict(profiling.loop_body_ops(HLO))
  assert loops == {"outer_body": {"copy": 1, "custom-call": 1, "fusion": 1, "while": 1},
                   "inner_body": {"fusion": 2}}
  assert [b for b, _ in profiling.loop_body_ops(HLO)] == ["outer_body", "inner_body"]  # largest first


def test_loop_body_ops_finds_a_compiled_scan():
  # A real module from this machine's XLA: exactly one loop, and its body launches work.
  f = jax.jit(lambda x: jax.lax.scan(lambda c, _: (jnp.sin(c) * 2 + jnp.cos(c), None), x, None, length=5)[0])
  loops = profiling.loop_body_ops(f.lower(jnp.ones(3)).compile().as_text())
  assert len(loops) == 1 and sum(loops[0][1].values()) >= 1


# Metadata tables as XLA writes them: frame 2 (a hipexo_jax line) is called from frame 1 (a script);
# frame 3 is inside jax, called from frame 2.
HLO_META = """HloModule m

FileNames
1 "/home/u/run.py"
2 "/site-packages/hipexo_jax/sim.py"
3 "/site-packages/jax/_src/random.py"

FunctionNames
1 "<module>"
2 "step"
3 "normal"

FileLocations
1 {file_name_id=1 function_name_id=1 line=10 end_line=10 column=1 end_column=5}
2 {file_name_id=2 function_name_id=2 line=114 end_line=114 column=3 end_column=9}
3 {file_name_id=3 function_name_id=3 line=700 end_line=700 column=3 end_column=9}

StackFrames
1 {file_location_id=1 parent_frame_id=1}
2 {file_location_id=2 parent_frame_id=1}
3 {file_location_id=3 parent_frame_id=2}

ENTRY %main (x: f32[3]) -> f32[3] {
  %x = f32[3]{0} parameter(0)
  %a = f32[3]{0} fusion(%x), kind=kLoop, calls=%f, metadata={op_name="jit(f)/mul" stack_frame_id=3}
  %b = f32[3]{0} copy(%a), metadata={op_name="jit(f)/copy" stack_frame_id=1}
  ROOT %c = f32[3]{0} negate(%b)
}
"""


def test_instruction_sources_innermost_own_frame():
  src = profiling.instruction_sources(HLO_META)
  assert src["a"] == ("/site-packages/hipexo_jax/sim.py", "step", 114)  # not jax's random.py
  assert src["b"] == ("/home/u/run.py", "<module>", 10)  # no frame of ours: the innermost one
  assert "c" not in src and "x" not in src


@pytest.mark.parametrize("flag", ["--kernels", "--protocol", "--profile", None])
def test_bench_bad_subjects_exit_2(flag, capsys, monkeypatch):
  def no_build(*a, **k):
    raise AssertionError("built a model before validating the input")
  monkeypatch.setattr(subjects, "build", no_build)
  assert cli.main(["bench", "--subjects", "0"] + ([flag] if flag else [])) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and err[0].startswith("hipexo: error: ") and "subjects" in err[0]


@pytest.mark.parametrize("seconds", ["0", "2.5"])
def test_profile_bad_seconds_exit_2(seconds, capsys, monkeypatch):
  def no_build(*a, **k):
    raise AssertionError("built a model before validating the input")
  monkeypatch.setattr(subjects, "build", no_build)
  assert cli.main(["bench", "--profile", "--seconds", seconds]) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and err[0].startswith("hipexo: error: ") and "seconds" in err[0]


def _events(host_pid=None):
  meta = [{"ph": "M", "name": "process_name", "pid": 2, "args": {"name": "/device:GPU:0 (pid 2)"}}]
  if host_pid is not None:
    meta.append({"ph": "M", "name": "process_name", "pid": host_pid, "args": {"name": "/host:CPU"}})
  return meta + [
    {"ph": "X", "pid": host_pid, "name": "PjRtCApiLoadedExecutable::Execute", "dur": 100.0},
    {"ph": "X", "pid": 2, "name": "fusion.1", "dur": 30.0},
    {"ph": "X", "pid": 2, "name": "fusion.2", "dur": 10.0},
  ]


def test_leaf_times_count_only_a_devices_events_where_it_has_them():
  """On a GPU's trace the host's launch events (which contain whole calls) are left out and the
  device's kernels are attributed to their sources; a trace without device processes (the CPU's)
  counts every leaf event, as before."""
  src = {"fusion.1": ("/x/hipexo_jax/physics/muscles.py", "forces", 10)}
  by_file, by_line = profiling.leaf_times(_events(host_pid=1), src)
  assert by_file == {"physics/muscles.py": 30.0, "(no source: fusion)": 10.0}
  assert by_line["physics/muscles.py:forces:10"] == 30.0
  cpu = [e for e in _events(host_pid=1) if e["ph"] != "M"]
  by_file, _ = profiling.leaf_times(cpu, src)
  assert by_file["(no source: PjRtCApiLoadedExecutable::Execute)"] == 100.0 and sum(by_file.values()) == 140.0
