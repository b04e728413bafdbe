"""Batch evaluation: many subjects (or many parameter sets) through `sim.run_cycles` at once.

Host-side glue used by the CLI and the calibration: validates the fixed-mode inputs, builds the
subject batch (`batch.build`), and vmaps the one-subject trial once, at the outside.
"""

import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from hipexo_jax.experiment import batch as batch_lib
from hipexo_jax.physics import detection, gait, model, profile, sim
from hipexo_jax.core import runtime, segments, sharding
from hipexo_jax.core.progress import Progress
from hipexo_jax.people.subjects import Subject
from hipexo_jax.core.validation import check_range


def check_timing(t_peak_pct: float, t_offset_pct: float):
  """Timings inside the paper's bounds with t_offset > t_peak, else ValueError naming the field."""
  check_range("t_peak", t_peak_pct, *profile.PEAK_BOUNDS_PCT)
  check_range("t_offset", t_offset_pct, *profile.OFFSET_BOUNDS_PCT)
  if not t_offset_pct > t_peak_pct:
    raise ValueError(f"t_offset={t_offset_pct!r} is not allowed: must be greater than t_peak={t_peak_pct!r}")


RAMP_CYCLES = 3.0  # assist ramp of fixed-mode evaluations, detected cycles (inside their warm-up)


@functools.partial(runtime.jit, static_argnames=("n_cycles", "warmup_cycles", "true_power"))
def run_batch(b: batch_lib.SubjectBatch, u: sim.SimInputs, max_steps, *, n_cycles, warmup_cycles, true_power=False):
  """`sim.run_cycles` vmapped over the batch; `max_steps` is traced (the bound of the loop's
  condition), so bodies of other strides share the program."""
  return jax.vmap(
      lambda b, u: sim.run_cycles(b.model, b.sim, u, b.key(), n_cycles, warmup_cycles, max_steps, true_power),
      in_axes=(b.in_axes(), 0))(b, u)


@functools.partial(runtime.jit, static_argnames=("n_cycles",))
def start_batch(b: batch_lib.SubjectBatch, u: sim.SimInputs, *, n_cycles):
  """`sim.start_cycles` vmapped over the batch."""
  return sharding.constrain(jax.vmap(lambda b, u: sim.start_cycles(b.model, b.sim, u, b.key(), n_cycles),
                                    in_axes=(b.in_axes(), 0))(b, u))


@functools.partial(runtime.jit, static_argnames=("n_cycles", "warmup_cycles", "true_power"))
def advance_batch(b: batch_lib.SubjectBatch, u: sim.SimInputs, carry, until_steps, *, n_cycles, warmup_cycles,
                  true_power=False):
  """`sim.advance_cycles` vmapped over the batch to `until_steps` (traced); with each lane's
  steps so far and whether it still records."""
  carry = sharding.constrain(jax.vmap(lambda b, u, c: sim.advance_cycles(b.model, b.sim, u, c, n_cycles, warmup_cycles,
                                                                       until_steps, true_power),
                                      in_axes=(b.in_axes(), 0, 0))(b, u, carry))
  return carry, carry[4], jnp.any(carry[1].recorded < n_cycles, -1)


def _segments(b, u, n_cycles, warmup_cycles, max_steps, true_power, n, progress):
  """`run_batch` as a series of `advance_batch` calls (`segments.drive`), `progress(Progress)`
  after each (the same results as one call)."""
  kw = dict(n_cycles=n_cycles, warmup_cycles=warmup_cycles, true_power=true_power)
  carry = None

  def start():
    nonlocal carry
    carry = start_batch(b, u, n_cycles=n_cycles)

  def advance(until):
    nonlocal carry
    carry, steps, going = advance_batch(b, u, carry, until * sim.BLOCK_STEPS, **kw)
    return np.asarray(steps)[:n] * b.sim.dt, np.asarray(going)[:n]

  def report(compile_s, wall_s, t, going, finished):
    progress(Progress(n, compile_s, wall_s, t, going, max_steps * b.sim.dt, finished))

  segments.drive(start, advance, -(-max_steps // sim.BLOCK_STEPS), sim.BLOCK_STEPS * b.sim.dt, report)
  return jax.block_until_ready(carry[1])


def prepare(subjects, mode, timing_pct, seed, exo, ctrl, assist_sides, built=None, subject_ids=None,
            ramp_cycles: float = RAMP_CYCLES):
  """Validated (SubjectBatch, batched SimInputs) for a list of subjects in fixed modes.

  `mode` and `timing_pct` ((2,) or (N, 2)) once or per subject; the batch is padded and placed
  like `batch.build`, and the inputs with it."""
  n = len(subjects)
  modes = [mode] * n if isinstance(mode, str) else list(mode)
  if len(modes) != n:
    raise ValueError(f"mode: need one mode per subject ({n}), got {len(modes)}")
  for md in modes:
    if md not in sim.MODES:
      raise ValueError(f"mode={md!r} is not allowed: must be one of {', '.join(sim.MODES)}")
  timing = np.broadcast_to(np.asarray(timing_pct, np.float32), (n, 2))
  for tp, to in timing:
    check_timing(float(tp), float(to))
  b = batch_lib.build(subjects, seed, exo, ctrl, subject_ids, built=built)
  return b, batch_lib.inputs(batch_lib.pad(modes, b.size), batch_lib.pad(list(timing), b.size),
                             assist_sides, ramp_cycles)


def simulate(subjects: Sequence[Subject], mode: str | Sequence[str], timing_pct=(25.0, 45.0),
             n_cycles: int = 20, warmup_cycles: int = 5, seed: int = 0,
             exo: Sequence[dict] | dict | None = None, ctrl: Sequence[dict] | dict | None = None,
             assist_sides=(True, False), built=None, true_power: bool = False,
             subject_ids=None, progress=None) -> dict:
  """Runs each subject for `n_cycles` recorded cycles; returns per-cycle NumPy arrays.

  `true_power` also scores η from the true torque × velocity (`eta_true`; `sim.run_cycles`).

  `mode`, `timing_pct` (shape (2,) or (N, 2)), `exo` and `ctrl` (override dicts) may be given per
  subject. Subject i uses PRNG stream fold_in(key(seed), subject_ids[i]) (default ids 0..N-1).
  `progress`: called with a `progress.Progress` after each segment of the run (the same results).
  """
  n = len(subjects)
  if n < 1:
    raise ValueError("subjects: need at least 1 subject")
  if n_cycles < 1:
    raise ValueError(f"cycles={n_cycles!r} is not allowed: must be an integer >= 1")
  b, u = prepare(subjects, mode, timing_pct, seed, exo, ctrl, assist_sides, built, subject_ids)
  max_steps = int((warmup_cycles + n_cycles + 3) * 1.3 * max(s.stride_s for s in subjects) / 0.001)
  if progress is None:
    table = run_batch(b, u, jnp.asarray(max_steps, jnp.int32), n_cycles=n_cycles, warmup_cycles=warmup_cycles,
                      true_power=true_power)
  else:
    table = _segments(b, u, n_cycles, warmup_cycles, max_steps, true_power, n, progress)
  flat = {k: v for k, v in vars(table).items() if k != "muscle"}
  flat.update(vars(table.muscle))  # the muscles' cycle means by their own names (`metrics.MUSCLE_FIELDS`)
  return {k: sharding.to_host(v)[:n] for k, v in flat.items()}


PEAK_GRID_PCT = (15.0, 20.0, 25.0, 30.0, 35.0, 40.0)
OFFSET_GRID_PCT = (30.0, 35.0, 40.0, 45.0, 50.0, 55.0)


LANDSCAPE_MUSCLES = ("metabolic_w", "gluteus_rms", "activation_sq", "flexor_rms_nm", "reserve_rms_nm")


def landscape(subject: Subject | None = None, peaks=PEAK_GRID_PCT, offsets=OFFSET_GRID_PCT,
              n_cycles: int = 10, seed: int = 0, exo: dict | None = None,
              ctrl: dict | None = None) -> dict:
  """Assisted-mode η, peak positive power, the hip extensor effort and the muscles' cycle means
  (`LANDSCAPE_MUSCLES`) over a (t_peak, t_offset) grid, and the same at zero torque.

  One batch: each admissible grid point (t_offset > t_peak) is a copy of the subject, and one
  more copy walks in zero-torque mode. Returns 2-D arrays (rows = peak values) of cycle means on
  the assisted (left) side, NaN where t_offset <= t_peak; `zero_torque`: {name: value}.
  """
  subject = subject or Subject()
  pts = [(p, o) for p in peaks for o in offsets if o > p]
  r = simulate([subject] * (len(pts) + 1), ["assist"] * len(pts) + ["zero-torque"], timing_pct=np.array(pts + [pts[0]]),
               n_cycles=n_cycles, seed=seed, exo=exo, ctrl=ctrl, true_power=True)
  names = {"eta": "eta", "eta_true": "eta_true", "peak_positive_power_w": "peak_power_w",
           "human_effort": "effort_rms_nm", **{k: k for k in LANDSCAPE_MUSCLES}}
  out = {k: np.full((len(peaks), len(offsets)), np.nan) for k in names}
  for j, (p, o) in enumerate(pts):
    i, k = list(peaks).index(p), list(offsets).index(o)
    for key, src in names.items():
      out[key][i, k] = np.nanmean(r[src][j, 0])
  zero = {key: float(np.nanmean(r[src][len(pts), 0])) for key, src in names.items() if key not in ("eta", "eta_true",
                                                                                                     "peak_positive_power_w")}
  return {"peak_pct": list(peaks), "offset_pct": list(offsets), **out, "zero_torque": zero}


@functools.partial(runtime.jit, static_argnames=("n_steps",))
def _trace(b: batch_lib.SubjectBatch, u: sim.SimInputs, *, n_steps):
  return jax.vmap(lambda b, u: sim.rollout(b.model, b.sim, u, b.key(), n_steps), in_axes=(b.in_axes(), 0))(b, u)


def trace(subjects: Sequence[Subject], mode, timing_pct=(25.0, 45.0), seconds: float = 5.0,
          seed: int = 0, exo=None, ctrl=None, assist_sides=(True, False)) -> dict:
  """1 kHz traces (NumPy, (subject, step, ...)) for a few subjects, for plots and checks."""
  if not 0 < seconds <= 120:
    raise ValueError(f"seconds={seconds!r} is not allowed: must be in (0, 120]")
  b, u = prepare(subjects, mode, timing_pct, seed, exo, ctrl, assist_sides)
  out = _trace(b, u, n_steps=int(round(seconds / 0.001)))
  flat = {f"cycle_{k}": v for k, v in vars(out.cycle).items()}
  flat.update({f"muscle_{k}": v for k, v in vars(out.muscle).items()})
  flat.update({k: v for k, v in vars(out).items() if k not in ("cycle", "muscle")})
  return {k: sharding.to_host(v)[:len(subjects)] for k, v in flat.items()}


@functools.partial(runtime.jit, static_argnames=("n_steps",))
def _events(b: batch_lib.SubjectBatch, u: sim.SimInputs, *, n_steps):
  """`sim.rollout` keeping only the events, the true phase and the true hip angle (XLA drops the
  other traces)."""
  def one(b, u):
    out = sim.rollout(b.model, b.sim, u, b.key(), n_steps)
    return out.cycle.event, out.gait_phase, out.qpos[:, jnp.array(model.HIP)]
  return jax.vmap(one, in_axes=(b.in_axes(), 0))(b, u)


def detection_check(subjects: Sequence[Subject], mode, timing_pct=(25.0, 35.0), seconds=None,
                    seed: int = 0, exo=None, ctrl=None, assist_sides=(True, True)) -> list[dict]:
  """Scores the gait-cycle detector against the simulator's truth, per subject and side
  (`detection.score_starts`): each subject walks `seconds` (default: 12 of the longest
  stride); returns one dict per subject with `stride_s` and a score per side."""
  n = len(subjects)
  if n < 1:
    raise ValueError("subjects: need at least 1 subject")
  seconds = seconds or 12 * max(s.stride_s for s in subjects)
  b, u = prepare(subjects, mode, timing_pct, seed, exo, ctrl, assist_sides)
  ev, phase, thigh = _events(b, u, n_steps=int(round(seconds / 0.001)))
  ev, phase, thigh = (sharding.to_host(x)[:n] for x in (ev, phase, thigh))
  cutoff = sharding.to_host(b.sim.ctrl.detector.cutoff_hz)[:n]
  out = []
  for i, s in enumerate(subjects):
    lag = 2.0 / (2 * np.pi * float(cutoff[i]))  # the detector dates its starts back by its lag
    row = {"subject": i, "stride_s": s.stride_s}
    for side, name in enumerate(("left", "right")):
      det = np.nonzero(ev[i, :, side])[0] * 0.001 - lag
      row[name] = detection.score_starts(det, phase[i, :, side], thigh[i, :, side], 0.001,
                                         gait.MAX_FLEXION_PHASE)
    out.append(row)
  return out
