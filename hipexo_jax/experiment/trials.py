"""Batched protocol runs: many subjects (or many trials of one) through `protocol.run` at once, in
segments (`core.segments`); streamed through lanes in `stream.py`."""

import dataclasses
import functools
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from hipexo_jax.experiment import batch as batch_lib, oracle, protocol, walker_tune
from hipexo_jax.physics import metrics, sim
from hipexo_jax.core import runtime, segments, sharding
from hipexo_jax.core.progress import Progress
from hipexo_jax.experiment.protocol import ProtocolConfig
from hipexo_jax.people.subjects import Subject


@functools.partial(runtime.jit, static_argnames=("cfg", "max_time_s"))
def run_batch(b: batch_lib.SubjectBatch, *, cfg: ProtocolConfig, max_time_s: float) -> protocol.TrialResult:
  """`protocol.run` vmapped over a `SubjectBatch` that carries protocol parameters; `cfg` must be
  a config's `static()` part (its traced fields come from the batch)."""
  return jax.vmap(lambda b: protocol.run(cfg, b.model, b.sim, b.protocol, b.key(), max_time_s),
                  in_axes=(b.in_axes(),))(b)


@functools.partial(runtime.jit, static_argnames=("cfg",))
def start_batch(b: batch_lib.SubjectBatch, *, cfg: ProtocolConfig) -> protocol.Loop:
  """`protocol.start` vmapped over the batch."""
  return sharding.constrain(
    jax.vmap(lambda b: protocol.start(cfg, b.model, b.sim, b.protocol, b.key()), in_axes=(b.in_axes(),))(b)
  )


@functools.partial(runtime.jit, static_argnames=("cfg",))
def advance_batch(b: batch_lib.SubjectBatch, loop: protocol.Loop, until_blocks, *, cfg: ProtocolConfig):
  """`protocol.advance` vmapped over the batch, each lane to its own `until_blocks` (a traced
  (lanes,) bound: every segment of a run is one compile); with each lane's blocks so far, its
  simulated time and whether it has not stopped."""
  loop = sharding.constrain(jax.vmap(lambda b, lp, u: protocol.advance(cfg, b.model, b.sim, b.protocol, lp, u),
                                    in_axes=(b.in_axes(), 0, 0))(b, loop, until_blocks))
  return loop, loop.blocks, loop.ss.time_s, protocol.running(loop)


@functools.partial(runtime.jit, static_argnames=("cfg",))
def finish_batch(loop: protocol.Loop, *, cfg: ProtocolConfig) -> protocol.TrialResult:
  return jax.vmap(lambda lp: protocol.finish(cfg, lp))(loop)


def run_segments(b: batch_lib.SubjectBatch, cfg: ProtocolConfig, max_time_s: float, n: int,
                 progress=None) -> protocol.TrialResult:
  """The protocol for the batch as a series of `advance_batch` calls (`segments.drive`) up to
  `max_time_s`: the same results as one call (`protocol.advance`), with `progress(Progress)`
  called after each segment and a Ctrl-C taken between segments (within a few seconds)."""
  cfg = cfg.static()
  total = protocol.max_blocks(max_time_s, b.sim.dt)
  bound = lambda k: jnp.full((b.size,), k, jnp.int32)
  loop = None

  def start():
    nonlocal loop
    loop = start_batch(b, cfg=cfg)

  def advance(until):
    nonlocal loop
    loop, _, t, alive = advance_batch(b, loop, bound(until), cfg=cfg)
    return np.asarray(t)[:n], np.asarray(alive)[:n]

  def report(compile_s, wall_s, t, alive, finished):
    if progress is not None:
      progress(Progress(n, compile_s, wall_s, t, alive, max_time_s, finished))

  segments.drive(start, advance, total, sim.BLOCK_STEPS * b.sim.dt, report)
  return jax.block_until_ready(finish_batch(loop, cfg=cfg))


def max_time_s(cfg: ProtocolConfig, subjects: Sequence[Subject], protocol_params=None) -> float:
  """Simulated-time bound: zero-torque phase, ramp, the cap, the final hold and one window of
  slack, rounded up to 60 s so that nearby populations share a compile."""
  stride = max(max(s.stride_s, s.stride_after_event_s) for s in subjects) * 1.3
  pp = protocol_params or [cfg.traced()]
  zt = max(float(p.zero_torque_s) for p in pp)
  cap = max(float(p.max_assist_s) for p in pp)
  wc = max(int(p.window_cycles) for p in pp)
  t = zt + (cfg.ramp_cycles + 2 * wc + 2) * stride + cap + cfg.final_hold_s
  return float(60.0 * math.ceil(t / 60.0))


def check_devices(cfg: ProtocolConfig) -> None:
  """Raises ValueError (one line, before anything compiles) for a personalizer that cannot run on
  the devices JAX has: one marked `one_cpu_device` (Bayesian optimization) on several CPU devices,
  and methods as lanes of one loop marked `gpu_only` (`personalize.lanes.Lanes`) on a CPU."""
  p = cfg.personalizer
  if p.gpu_only and jax.default_backend() == "cpu":
    raise ValueError(f"protocol.personalizer: {', '.join(m.name for m in p.members)} as lanes of one loop "
                     "run on a GPU only (two methods' batched LAPACK solves at once hang XLA:CPU); "
                     "on a CPU run them one after another (study.runner.compute without methods=True)")
  if p.one_cpu_device and jax.default_backend() == "cpu" and jax.device_count() > 1:
    raise ValueError(f"protocol.personalizer: {p.name} runs on one CPU device only, not {jax.device_count()} "
                     f"(jaxlib's batched LAPACK solves deadlock XLA:CPU's thread pool); "
                     f"set {runtime.HOST_DEVICES_ENV}=1, use a GPU or another personalizer "
                     f"(e.g. [protocol] personalizer = \"lspi\"; {p.name} is hipexo run's default)")


def prepare(subjects, cfg: ProtocolConfig, seed: int = 0, exo=None, ctrl=None,
            protocol_params=None, built=None, subject_ids=None) -> batch_lib.SubjectBatch:
  """The `SubjectBatch` for `run_batch`: per subject `protocol_params` (default: `cfg.traced()`
  for all)."""
  check_devices(cfg)
  pp = list(protocol_params or [cfg.traced()] * len(subjects))
  gains = None
  if cfg.human == "walker" and cfg.walker_gains == "checked":
    ids = range(len(subjects)) if subject_ids is None else subject_ids
    gains = [walker_tune.checked_gains((s.body_mass_kg, s.height_m, s.speed_mps), int(i), seed)
             for s, i in zip(subjects, ids)]
  return batch_lib.build(subjects, seed, exo, ctrl, subject_ids, protocol=pp, built=built, human=cfg.human,
                         walker_gains=gains)


_NESTED = ("records", "assisted", "zero_torque", "personalizer", "human")


def flatten_fields() -> tuple:
  """The names `flatten` gives the protocol's own outputs (the personalizer's come on top)."""
  names = [f"rec_{f.name}" for f in dataclasses.fields(protocol.Records)]
  names += [
    f"{part}_{f.name}" for part in ("assisted", "zero_torque") for f in dataclasses.fields(metrics.CycleMetrics)
  ]
  return tuple(names + [f.name for f in dataclasses.fields(protocol.TrialResult) if f.name not in _NESTED])


def flatten(out: protocol.TrialResult, n: int) -> dict:
  """A TrialResult as flat NumPy arrays of the first `n` lanes: records as `rec_<field>`, the
  cycle metrics as `assisted_<field>` / `zero_torque_<field>`, the personalizer's own by name."""
  flat = {f"rec_{k}": v for k, v in vars(out.records).items()}
  for part in ("assisted", "zero_torque"):
    flat.update({f"{part}_{k}": v for k, v in vars(getattr(out, part)).items()})
  flat.update({k: v for k, v in vars(out).items() if k not in _NESTED})
  clash = set(flat) & set(out.personalizer)
  if clash:
    raise ValueError(f"personalizer report: names {sorted(clash)} are the protocol's own")
  flat.update(out.personalizer)
  flat.update(out.human)
  return {k: sharding.to_host(v)[:n] for k, v in flat.items()}


def subject_params(personalizer, subjects, subject_ids, seed: int, cfg: ProtocolConfig):
  """The personalizer's traced parameters, one per subject, where they differ by subject; else
  None. The oracle's come from each subject's measured landscape (`experiment.oracle`); a method
  may bring its own `subject_params(subjects, subject_ids, seed, cfg)` (e.g. a population prior's
  initial timings, `personalize.prior`)."""
  if personalizer.needs_landscape:
    return oracle.subject_params(personalizer, subjects, subject_ids, seed, cfg)
  hook = personalizer.subject_params
  return None if hook is None else hook(list(subjects), [int(i) for i in subject_ids], seed, cfg)


def run(subjects: Sequence[Subject], cfg: ProtocolConfig | None = None, seed: int = 0,
        exo=None, ctrl=None, protocol_params: Sequence[protocol.ProtocolParams] | None = None,
        built=None, subject_ids=None, progress=None) -> dict:
  """Runs the protocol for every subject; subject i uses stream fold_in(key(seed), subject_ids[i])
  (default ids 0..N-1). In segments (`run_segments`), with `progress(Progress)` after each.

  A personalizer whose parameters are per subject (`subject_params`, e.g. the oracle's landscape)
  gets them here unless `protocol_params` are given. Returns NumPy arrays with a leading subject
  axis (`flatten`; records are (subject, action update)).
  """
  cfg = cfg or ProtocolConfig()
  if protocol_params is None:
    ids = list(range(len(subjects))) if subject_ids is None else [int(i) for i in subject_ids]
    own = subject_params(cfg.personalizer, subjects, ids, seed, cfg)  # e.g. the oracle's measured landscapes
    if own is not None:
      protocol_params = [cfg.traced().replace(personalizer=q) for q in own]
  b = prepare(subjects, cfg, seed, exo, ctrl, protocol_params, built, subject_ids)
  out = run_segments(b, cfg, max_time_s(cfg, subjects, protocol_params), len(subjects), progress)
  return flatten(out, len(subjects))
