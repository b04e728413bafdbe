"""Benchmark: bare MJX step vs. the full stack, on the same subjects and batch.

(a) bare: `mjx.step` of the subject model with fixed controls, vmapped over subjects, in a scan;
(b) full: the protocol loop (human, sensors, both sides' controllers, assist profile, LSPI,
    records) on the same batch, assisted from the start so LSPI runs.
Steps/s count subject-steps (subjects × 1 kHz steps) per wall second, after compilation (the best
of `repeats` calls); compile time is the ahead-of-time compile's wall time. Bare and full calls
alternate, and the ratio is the median of the paired ratios, so a busy machine slows both sides
of a pair alike.
"""

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from hipexo_jax.experiment import batch as batch_lib, protocol, stream, trials
from hipexo_jax.physics import model, sim
from hipexo_jax.core import runtime
from hipexo_jax.people import population as population_lib
from hipexo_jax.people import subjects as subjects_lib
from hipexo_jax.physics.model import mjx


DISTINCT_BODIES = 512


def population(n: int) -> list:
  """A deterministic spread of bodies and speeds (benchmark only; not a population sampler):
  `DISTINCT_BODIES` different bodies tiled over the batch, so building 10⁵ subjects takes
  seconds; every subject still has its own stacked model fields and its own PRNG stream."""
  i = np.arange(n) % DISTINCT_BODIES
  return [subjects_lib.Subject(body_mass_kg=55 + 50 * ((k * 0.618) % 1), height_m=1.55 + 0.4 * ((k * 0.382) % 1),
                               speed_mps=1.1 + 0.4 * ((k * 0.7548) % 1)) for k in i]

# The full-stack benchmark's protocol: assisted after 0.1 s, LSPI learning on 1-cycle windows.
FULL_CFG = protocol.ProtocolConfig(zero_torque_s=0.1, ramp_cycles=1, window_cycles=1, max_assist_s=3600.0,
                                   stop_count=10 ** 6).replace(update_period=3)


def bare_fn(in_axes, n_steps: int):
  """The bare MJX benchmark: `mjx.step` with fixed controls in a scan, vmapped over subjects."""
  def bare(m):
    def one(m):
      d = model.blank_data(m).replace(ctrl=jnp.full((6,), 1.0))
      def body(d, _):
        return mjx.step(m, d), None
      d, _ = jax.lax.scan(body, d, None, length=n_steps, unroll=sim.scan_unroll())
      return d.qpos
    return jax.vmap(one, in_axes=(in_axes,))(m)
  return bare


def check_subjects(n):
  if not isinstance(n, int) or n < 1:
    raise ValueError(f"subjects={n!r} is not allowed: must be an integer >= 1")


def _rss_bytes() -> int:
  import resource
  return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: KiB


def _device_peak_bytes():
  stats = jax.devices()[0].memory_stats() or {}
  return stats.get("peak_bytes_in_use")


def _timed(fn, *args):
  t = time.perf_counter()
  out = fn(*args)
  jax.block_until_ready(out)
  return out, time.perf_counter() - t


def protocol_fn(bodies, built, cfg, max_time_s):
  """The batched protocol, jitted, and its arguments: (fn, args)."""
  b = trials.prepare(bodies, cfg, built=built)
  return runtime.jit(functools.partial(trials.run_batch, cfg=cfg.static(), max_time_s=max_time_s)), (b,)


def _compiled_protocol(bodies, built, cfg, max_time_s):
  """AOT-compiled batched protocol and its arguments: (compiled, compile_s, args)."""
  fn, args = protocol_fn(bodies, built, cfg, max_time_s)
  compiled, compile_s = _timed(lambda: fn.lower(*args).compile())
  return compiled, compile_s, args


def protocol_walltime(n_subjects: int = 1024, impl: str | None = None) -> dict:
  """The whole paper protocol (default ProtocolConfig) for a population, timed after compiling."""
  check_subjects(n_subjects)
  impl = model.resolve_impl(impl)
  bodies = population(n_subjects)
  cfg = protocol.ProtocolConfig()
  built = subjects_lib.build(bodies, impl)
  compiled, compile_s, args = _compiled_protocol(bodies, built, cfg, trials.max_time_s(cfg, bodies))
  out, wall = _timed(compiled, *args)
  conv = np.asarray(out.converged)[:n_subjects]
  sim_s = np.asarray(out.sim_time_s)[:n_subjects]
  return {"device": str(jax.devices()[0].device_kind), "subjects": n_subjects, "impl": impl,
          "protocol_compile_s": compile_s, "protocol_wall_s": wall,
          "max_simulated_s": float(sim_s.max()), "success_rate": float(conv.mean()),
          "subject_steps_per_s": float(sim_s.sum() / 0.001 / wall)}


def bench(n_subjects: int = 1024, seconds: float = 2.0, repeats: int = 3, impl: str | None = None) -> dict:
  check_subjects(n_subjects)
  impl = model.resolve_impl(impl)
  if not 0 < seconds <= 60:
    raise ValueError(f"seconds={seconds!r} is not allowed: must be in (0, 60]")
  n_steps = int(round(seconds / 0.001))
  n_steps -= n_steps % sim.BLOCK_STEPS
  bodies = population(n_subjects)
  rss0 = _rss_bytes()
  t0 = time.perf_counter()
  built = subjects_lib.build(bodies, impl)
  build_s = time.perf_counter() - t0
  m, in_axes, _ = built

  # (a) bare MJX.
  bare = bare_fn(in_axes, n_steps)
  bare_c, bare_compile = _timed(lambda: runtime.jit(bare).lower(m).compile())

  # (b) full stack: the protocol, assisted after 0.1 s, learning on 1-cycle windows.
  full_c, full_compile, args = _compiled_protocol(bodies, built, FULL_CFG, n_steps * 0.001)
  pairs = np.array([(_timed(bare_c, m)[1], _timed(full_c, *args)[1]) for _ in range(repeats)])
  bare_s, full_s = pairs.min(0)
  steps = n_subjects * n_steps
  peak_dev = _device_peak_bytes()
  peak = peak_dev if peak_dev is not None else _rss_bytes() - rss0
  return {
    "peak_memory_bytes": peak,
    "peak_memory_per_subject_bytes": peak / n_subjects,
    "peak_memory_kind": "device peak_bytes_in_use"
    if peak_dev is not None
    else "host RSS growth (includes compiled code; an upper bound)",
    "device": str(jax.devices()[0].device_kind),
    "platform": jax.default_backend(),
    "devices": jax.device_count(),
    "subjects": n_subjects,
    "impl": impl,
    "steps_per_subject": n_steps,
    "bare_steps_per_s": float(steps / bare_s),
    "full_steps_per_s": float(steps / full_s),
    "ratio": float(np.median(pairs[:, 0] / pairs[:, 1])),
    "repeats": repeats,
    "compile_s": bare_compile + full_compile,
    "bare_compile_s": bare_compile,
    "full_compile_s": full_compile,
    "build_subjects_s": build_s,
    "scan_unroll": sim.scan_unroll(),
    "bare_wall_s": bare_s,
    "full_wall_s": full_s,
  }


POPULATION_MAX = 200_000  # subjects the population benchmark holds (and its results) in host memory


POPULATION_MODES = ("chunked", "compacted", "streamed", "streamed_compacted")


def _population_mode(mode: str, subs: list, cfg, lanes: int, seed: int) -> tuple[dict, dict]:
  """One mode of `population_throughput`: its row and every subject's results (arrays over subjects)."""
  n = len(subs)
  t0 = time.perf_counter()
  got, stats = {}, []

  def on_done(idx, r, first=0):
    for j, i in enumerate(idx):
      got[first + int(i)] = {key: v[j] for key, v in r.items()}
  compact = stream.compact_default() if mode.endswith("compacted") else None
  if mode in ("chunked", "compacted"):
    for first in range(0, n, lanes):
      chunk = subs[first:first + lanes]
      k = len(chunk)
      ids = list(range(first, first + k)) + [first + k - 1] * (lanes - k)  # one compiled width
      jobs = [(s, i, None) for s, i in zip(batch_lib.pad(chunk, lanes), ids)]
      stats.append(
        stream.stream(
          jobs,
          cfg,
          lanes,
          seed=seed,
          compact=compact,
          on_done=lambda idx, r, f=first: on_done(idx[idx < k], {key: v[idx < k] for key, v in r.items()}, f),
        )
      )
  else:
    stats.append(stream.stream([(s, i, None) for i, s in enumerate(subs)], cfg, lanes, seed=seed, on_done=on_done,
                               compact=compact))
  wall = time.perf_counter() - t0
  flat = {key: np.stack([got[i][key] for i in range(n)]) for key in got[0]}
  # the real subjects' blocks (not a padding lane's)
  busy = float(flat["sim_time_s"].sum()) / (sim.BLOCK_STEPS * 0.001)
  spent = sum(st.lane_blocks for st in stats)
  row = {
    "wall_s": wall,
    "start_up_s": stats[0].compile_s,
    "start_up_s_all_loops": float(sum(st.compile_s for st in stats)),
    "work_efficiency": busy / max(spent, 1),
    "lane_steps_computed": int(spent * sim.BLOCK_STEPS),
    "lane_steps_needed": int(round(busy * sim.BLOCK_STEPS)),
    "segments": int(sum(st.segments for st in stats)),
    "widths": [list(st.widths) for st in stats],
    "compact_s": float(sum(st.compact_s for st in stats)),
  }
  sim_total = float(flat["sim_time_s"].sum())
  row["run_s"] = wall - row["start_up_s"]  # after the first compile
  row.update({"subjects_per_min": 60.0 * n / wall, "subject_steps_per_s": sim_total / 0.001 / wall,
              "success_rate": float(flat["converged"].mean())})
  return row, flat


def population_throughput(n: int, lanes: int, modes=("chunked", "streamed"), preset: str = "adults",
                          seed: int = 0, cfg: protocol.ProtocolConfig | None = None) -> dict:
  """The real job for `n` subjects of `preset` through `lanes` lanes, each mode one after the other
  in this process: `chunked` (chunk after chunk of `lanes`, every lane to its chunk's end: the
  loop before compaction), `compacted` (chunk after chunk, each loop compacting as its subjects
  stop: `hipexo run`'s default), `streamed` (`stream.stream`, a finished lane taking the next
  subject) and `streamed_compacted` (streamed, compacting once nothing is queued). Per mode: wall
  time, start-up (building and compiling, on a cold cache the compile), subjects per minute,
  subject-steps per second, the work efficiency (lane-steps spent on a subject still walking, of
  all lane-steps computed), the loop widths run; and whether every subject's results are the same
  in every mode."""
  check_subjects(n)
  if n > POPULATION_MAX:
    raise ValueError(f"population={n} is not allowed: at most {POPULATION_MAX} (the benchmark holds the whole "
                     "population's subjects and results in memory)")
  check_subjects(lanes)
  batch_lib.check_size(lanes, "lanes")
  for m in modes:
    if m not in POPULATION_MODES:
      raise ValueError(f"modes={m!r} is not allowed: must be one of {', '.join(POPULATION_MODES)}")
  cfg = cfg or protocol.ProtocolConfig()
  subs, _ = population_lib.sample(preset, n, seed)
  out = {"device": str(jax.devices()[0].device_kind), "platform": jax.default_backend(), "population": n,
         "preset": preset, "lanes": lanes, "personalizer": cfg.personalizer.name,
         "compact_at": stream.compact_default()}
  results = {}
  for mode in modes:
    out[mode], results[mode] = _population_mode(mode, subs, cfg, lanes, seed)
  if len(results) >= 2:
    first = next(iter(results.values()))
    out["same_results"] = all(
      all(np.array_equal(first[k], r[k], equal_nan=True) for k in first) for r in results.values()
    )
    base = out[modes[0]]
    for mode in modes[1:]:
      out[f"speedup_{mode}"] = base["wall_s"] / out[mode]["wall_s"]  # as run: the first pays the compile
      out[f"speedup_{mode}_running"] = base["run_s"] / out[mode]["run_s"]
  return out
