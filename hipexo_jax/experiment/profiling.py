"""Where the benchmark loops spend their time, read from XLA itself.

- `kernel_counts`: work items (fusions, copies, custom calls: each a kernel on a GPU) per iteration
  of every compiled loop of the bare and full-stack benchmarks, from the optimized HLO text. At small
  batches a GPU step costs about its number of kernels times the launch gap.
- `trace_profile`: runs the compiled full-stack loop once under `jax.profiler`, sums the time of
  every leaf operation (thunk) in the trace, and attributes each to the source line that produced
  it (the HLO's stack-frame metadata), grouped by file: MJX's modules and ours. On the CPU the
  trace names each operation after its HLO instruction; on a GPU only the device's events count
  (`leaf_times`; measured there before that rule: the host's launch events dominated, and XLA's
  command buffers hide the kernels unless `--xla_gpu_enable_command_buffer=` is set). Events that
  match no instruction are reported under "(no source: …)".
"""

import collections
import glob
import gzip
import json
import re
import tempfile

import jax

from hipexo_jax.experiment import bench
from hipexo_jax.core import runtime
from hipexo_jax.physics import sim
from hipexo_jax.people import subjects as subjects_lib

_NOT_LAUNCHED = {"parameter", "get-tuple-element", "tuple", "bitcast", "constant"}
# Trace events that contain others (or are host bookkeeping), not leaf work.
_CONTAINERS = ("while", "conditional", "call", "ThunkExecutor", "PjitFunction", "Common", "Parse", "Slinky",
               "ThreadpoolListener", "$", "end:")


def _computations(hlo_text: str) -> dict:
  """{computation name: [instruction lines]} of an HLO module's text."""
  comps, cur = {}, None
  for line in hlo_text.splitlines():
    head = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$", line) if line and not line[0].isspace() else None
    if head:
      cur = comps.setdefault(head.group(1), [])
    elif cur is not None and line.strip() == "}":
      cur = None
    elif cur is not None:
      cur.append(line.strip())
  return comps


def loop_body_ops(hlo_text: str) -> list:
  """Per `while` loop of a compiled (optimized) HLO module: (body name, {opcode: count}) of the
  body's top-level instructions that do work (on a GPU each fusion, copy or custom call is a
  kernel; parameters, tuples, bitcasts and constants are not; a nested `while` counts as one item,
  its body gets its own row). Sorted by total count, largest first."""
  comps = _computations(hlo_text)
  loops = []
  for lines in comps.values():
    for ins in lines:
      w = re.search(r"\bwhile\(.*\bbody=%?([\w.\-]+)", ins)
      if w and w.group(1) in comps:
        ops = {}
        for b in comps[w.group(1)]:
          o = re.search(r"= (?:\([^=]*\)|[^ ]+) ([\w\-]+)\(", b)
          if o and o.group(1) not in _NOT_LAUNCHED:
            ops[o.group(1)] = ops.get(o.group(1), 0) + 1
        loops.append((w.group(1), ops))
  return sorted(loops, key=lambda t: -sum(t[1].values()))


def instruction_sources(hlo_text: str) -> dict:
  """{instruction name: (file, function, line)}: for each instruction with stack-frame metadata,
  the innermost frame in MJX or in this package (else the innermost frame)."""
  tables = {"FileNames": {}, "FunctionNames": {}, "FileLocations": {}, "StackFrames": {}}
  section = None
  frame_of = {}
  for line in hlo_text.splitlines():
    s = line.strip()
    if s in tables:
      section = tables[s]
      continue
    ins = re.match(r"(?:ROOT )?%([\w.\-]+) = .*\bstack_frame_id=(\d+)", s)
    if ins:
      frame_of[ins.group(1)] = int(ins.group(2))
    if not s or s.startswith(("%", "ENTRY", "HloModule", "ROOT")):
      section = None
    elif section is not None and re.match(r"\d+ ", s):
      key, rest = s.split(" ", 1)
      section[int(key)] = (
        rest.strip('"') if rest.startswith('"') else {k: int(v) for k, v in re.findall(r"(\w+)=(\d+)", rest)}
      )
  files, funcs, locs, frames = (tables[k] for k in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"))

  def chain(fid):
    seen = set()
    while fid in frames and fid not in seen:
      seen.add(fid)
      loc = locs[frames[fid]["file_location_id"]]
      yield files[loc["file_name_id"]], funcs[loc["function_name_id"]], loc["line"]
      fid = frames[fid]["parent_frame_id"]

  out = {}
  for name, fid in frame_of.items():
    frs = list(chain(fid))
    ours = [f for f in frs if "/mjx/" in f[0] or "hipexo_jax/" in f[0]]
    if frs:
      out[name] = (ours or frs)[0]
  return out


def _short(path: str) -> str:
  for marker in ("/mjx/", "hipexo_jax/"):
    if marker in path:
      return ("mjx/" if marker == "/mjx/" else "") + path.split(marker)[-1]
  return path.rsplit("/", 1)[-1]


def _full_stack(n_subjects: int, seconds: float):
  """The benchmark's bodies built, and its full-stack loop compiled for them: (built, compiled, args)."""
  bodies = bench.population(n_subjects)
  built = subjects_lib.build(bodies)
  fn, args = bench.protocol_fn(bodies, built, bench.FULL_CFG, seconds)
  return built, fn.lower(*args).compile(), args


def leaf_times(events: list, sources: dict) -> tuple[collections.Counter, collections.Counter]:
  """Leaf-operation time (µs) of a trace's complete events by source file and by source line
  (`sources`: `instruction_sources`). Where the trace has device processes (a GPU's, named
  "/device:…"), only their events count: the host's threads there only launch and wait (on one
  H200 its Execute events, each containing a whole call, were most of the "leaf" time), while on
  the CPU the host's threads run the operations themselves."""
  devices = {e.get("pid") for e in events if e.get("ph") == "M" and e.get("name") == "process_name"
             and str(e.get("args", {}).get("name", "")).startswith("/device:")}
  by_file, by_line = collections.Counter(), collections.Counter()
  for e in events:
    if e.get("ph") != "X" or e["name"].startswith(_CONTAINERS) or (devices and e.get("pid") not in devices):
      continue
    src = sources.get(e["name"])
    f = _short(src[0]) if src else f"(no source: {e['name'].split('.')[0]})"
    by_file[f] += e.get("dur", 0.0)
    by_line[f"{f}:{src[1]}:{src[2]}" if src else f] += e.get("dur", 0.0)
  return by_file, by_line


def trace_profile(n_subjects: int = 1024, seconds: float = 0.3) -> dict:
  """Leaf-operation time of one call of the compiled full-stack benchmark loop, by source file
  and by source line: shares of the leaf time summed over the runtime's threads. The runtime's own
  scheduling between operations is not in it, so the shares need not add up to wall time."""
  bench.check_subjects(n_subjects)
  if not 0 < seconds <= 2:
    raise ValueError(f"seconds={seconds!r} is not allowed: must be in (0, 2] (every operation is traced)")
  _, compiled, args = _full_stack(n_subjects, seconds)
  sources = instruction_sources(compiled.as_text())
  jax.block_until_ready(compiled(*args))
  with tempfile.TemporaryDirectory() as tmp:
    with jax.profiler.trace(tmp, create_perfetto_trace=True):
      jax.block_until_ready(compiled(*args))
    with gzip.open(glob.glob(f"{tmp}/plugins/profile/*/perfetto_trace.json.gz")[0]) as f:
      trace = json.load(f)
  by_file, by_line = leaf_times(trace["traceEvents"] if isinstance(trace, dict) else trace, sources)
  total = sum(by_file.values())
  share = lambda c, k: [{"where": w, "share": v / total} for w, v in c.most_common(k)]
  mjx_share = sum(v for f, v in by_file.items() if f.startswith("mjx/")) / total
  return {
    "device": str(jax.devices()[0].device_kind),
    "subjects": n_subjects,
    "steps": round(seconds / 0.001),
    "leaf_time_s": total / 1e6,
    "mjx_share": mjx_share,
    "by_file": share(by_file, 30),
    "by_line": share(by_line, 30),
  }


def kernel_counts(n_subjects: int = 1024) -> dict:
  """Work items per loop iteration of the compiled bare and full-stack benchmarks. With
  `sim.scan_unroll()` = u, a step loop's body holds u steps."""
  bench.check_subjects(n_subjects)
  (m, in_axes, _), full, _ = _full_stack(n_subjects, 1.0)
  bare_txt = runtime.jit(bench.bare_fn(in_axes, 100)).lower(m).compile().as_text()
  full_txt = full.as_text()
  as_rows = lambda loops: [{"body": b, "items": sum(o.values()), "ops": o} for b, o in loops]
  return {"device": str(jax.devices()[0].device_kind), "subjects": n_subjects, "scan_unroll": sim.scan_unroll(),
          "bare_loops": as_rows(loop_body_ops(bare_txt)), "full_loops": as_rows(loop_body_ops(full_txt))}
