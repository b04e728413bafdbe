"""Benchmark helpers: the per-loop kernel count read from compiled HLO, and bad input."""

import jax
import jax.numpy as jnp
import pytest

from hipexo_jax import bench, cli, subjects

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
  loops = dict(bench.loop_body_ops(HLO))
  assert loops == {"outer_body": {"copy": 1, "custom-call": 1, "fusion": 1, "while": 1},
                   "inner_body": {"fusion": 2}}
  assert [b for b, _ in bench.loop_body_ops(HLO)] == ["outer_body", "inner_body"]  # largest first


def test_loop_body_ops_finds_a_compiled_scan():
  # A real module from this machine's XLA: exactly one loop, and its body launches work.
  f = jax.jit(lambda x: jax.lax.scan(lambda c, _: (jnp.sin(c) * 2 + jnp.cos(c), None), x, None, length=5)[0])
  loops = bench.loop_body_ops(f.lower(jnp.ones(3)).compile().as_text())
  assert len(loops) == 1 and sum(loops[0][1].values()) >= 1


@pytest.mark.parametrize("flag", ["--kernels", "--protocol", None])
def test_bench_bad_subjects_exit_2(flag, capsys, monkeypatch):
  def no_build(*a, **k):
    raise AssertionError("built a model before validating the input")
  monkeypatch.setattr(subjects, "build", no_build)
  assert cli.main(["bench", "--subjects", "0"] + ([flag] if flag else [])) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and err[0].startswith("hipexo: error: ") and "subjects" in err[0]
