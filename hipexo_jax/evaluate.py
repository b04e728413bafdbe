"""Batch evaluation: many subjects (or many parameter sets) through `sim.run_cycles` at once.

Host-side glue used by the CLI and the calibration: builds and validates inputs, broadcasts
per-subject parameters, and vmaps the one-subject trial once, at the outside.
"""

import functools
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from hipexo_jax import defaults, detection, gait, model, profile, sharding, sim, subjects as subjects_lib
from hipexo_jax.subjects import Subject, check_range


def check_timing(t_peak_pct: float, t_offset_pct: float):
  """Timings inside the paper's bounds with t_offset > t_peak, else ValueError naming the field."""
  check_range("t_peak", t_peak_pct, *profile.PEAK_BOUNDS_PCT)
  check_range("t_offset", t_offset_pct, *profile.OFFSET_BOUNDS_PCT)
  if not t_offset_pct > t_peak_pct:
    raise ValueError(f"t_offset={t_offset_pct!r} is not allowed: must be greater than t_peak={t_peak_pct!r}")


@functools.partial(jax.jit, static_argnames=("axes", "n_cycles", "warmup_cycles", "max_steps", "true_power"))
def _run(m, params, keys, *, axes, n_cycles, warmup_cycles, max_steps, true_power=False):
  in_axes = model.unflatten_axes(m, axes)
  return jax.vmap(
      lambda m_, p, k: sim.run_cycles(m_, p, k, n_cycles, warmup_cycles, max_steps, true_power),
      in_axes=(in_axes, 0, 0))(m, params, jax.random.wrap_key_data(keys))


def _stack(trees):
  """Stacks per-subject pytrees of NumPy leaves into one batch of device arrays."""
  return jax.tree.map(lambda *x: jnp.asarray(np.stack(x)), *trees)


def subject_keys(seed: int, subject_ids) -> np.ndarray:
  """Raw key data (N, 2) of one PRNG stream per subject, fold_in(key(seed), subject_id):
  independent of batching. Wrap with `jax.random.wrap_key_data`."""
  base = jax.random.key(seed)
  keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(subject_ids, jnp.uint32))
  return np.asarray(jax.random.key_data(keys))


def prepare(subjects, mode, timing_pct, seed, exo, ctrl, assist_sides, built=None, subject_ids=None):
  """Validated, batched (model, in_axes, SimParams, per-subject key data) for a list of subjects.

  `subject_ids` (default 0..N-1) name each subject's PRNG stream. With several devices the batch
  is padded (repeating the last subject) to a multiple of the device count and placed with the
  subject axis sharded (`sharding.py`); callers keep the first len(subjects) results."""
  n = len(subjects)
  ids = np.arange(n) if subject_ids is None else np.asarray(subject_ids)
  if ids.shape != (n,):
    raise ValueError(f"subject_ids: need one id per subject ({n}), got shape {ids.shape}")
  n_pad = sharding.padded_size(n) if n > 0 else 0
  if n_pad != n:
    pad = lambda v: list(v) + [v[-1]] * (n_pad - n) if isinstance(v, (list, tuple)) else v
    timing_pct = np.asarray(timing_pct, np.float32)
    if timing_pct.ndim == 2:
      timing_pct = np.concatenate([timing_pct, np.repeat(timing_pct[-1:], n_pad - n, 0)])
    subjects, mode, exo, ctrl = pad(list(subjects)), pad(mode), pad(exo), pad(ctrl)
    ids = np.concatenate([ids, ids.max() + 1 + np.arange(n_pad - n)])
    built = None  # the caller's batch lacks the padding subjects
  n = n_pad
  modes = [mode] * n if isinstance(mode, str) else list(mode)
  for md in modes:
    if md not in sim.MODES:
      raise ValueError(f"mode={md!r} is not allowed: must be one of {', '.join(sim.MODES)}")
  timing = np.broadcast_to(np.asarray(timing_pct, np.float32), (n, 2))
  for tp, to in timing:
    check_timing(float(tp), float(to))
  exo = [exo or {}] * n if exo is None or isinstance(exo, dict) else list(exo)
  ctrl = [ctrl or {}] * n if ctrl is None or isinstance(ctrl, dict) else list(ctrl)

  m, in_axes, hp = built if built is not None else subjects_lib.build(subjects)
  params = sim.SimParams(
      human=hp,
      exo=_stack([defaults.exo_params(**e) for e in exo]),
      ctrl=_stack([defaults.controller_params(s.body_mass_kg, **c) for s, c in zip(subjects, ctrl)]),
      mode=jnp.asarray([sim.MODES.index(md) for md in modes], jnp.int32),
      assist_sides=jnp.broadcast_to(jnp.asarray(assist_sides, bool), (n, 2)),
      timing_pct=jnp.asarray(timing))
  keys = subject_keys(seed, ids)
  if jax.device_count() > 1:
    m, params, keys = sharding.place(m, in_axes), sharding.place(params), sharding.place(keys)
  return m, in_axes, params, keys


def simulate(subjects: Sequence[Subject], mode: str | Sequence[str], timing_pct=(25.0, 45.0),
             n_cycles: int = 20, warmup_cycles: int = 5, seed: int = 0,
             exo: Sequence[dict] | dict | None = None, ctrl: Sequence[dict] | dict | None = None,
             assist_sides=(True, False), built=None, true_power: bool = False) -> dict:
  """Runs each subject for `n_cycles` recorded cycles; returns per-cycle NumPy arrays.

  `true_power` also scores η from the true torque × velocity (`eta_true`; `sim.run_cycles`).

  `mode`, `timing_pct` (shape (2,) or (N, 2)), `exo` and `ctrl` (override dicts) may be given per
  subject. Subject i uses PRNG stream fold_in(key(seed), i).
  """
  n = len(subjects)
  if n < 1:
    raise ValueError("subjects: need at least 1 subject")
  if n_cycles < 1:
    raise ValueError(f"cycles={n_cycles!r} is not allowed: must be an integer >= 1")
  m, in_axes, params, keys = prepare(subjects, mode, timing_pct, seed, exo, ctrl, assist_sides, built)
  max_steps = int((warmup_cycles + n_cycles + 3) * 1.3 * max(s.stride_s for s in subjects) / 0.001)
  table = _run(m, params, keys, axes=model.flatten_axes(in_axes), n_cycles=n_cycles, warmup_cycles=warmup_cycles,
               max_steps=max_steps, true_power=true_power)
  return {k: sharding.to_host(v)[:n] for k, v in vars(table).items()}


PEAK_GRID_PCT = (15.0, 20.0, 25.0, 30.0, 35.0, 40.0)
OFFSET_GRID_PCT = (30.0, 35.0, 40.0, 45.0, 50.0, 55.0)


def landscape(subject: Subject | None = None, peaks=PEAK_GRID_PCT, offsets=OFFSET_GRID_PCT,
              n_cycles: int = 10, seed: int = 0, exo: dict | None = None,
              ctrl: dict | None = None) -> dict:
  """Assisted-mode η, peak positive power and effort over a (t_peak, t_offset) grid.

  One batch: each admissible grid point (t_offset > t_peak) is a copy of the subject. Returns
  2-D arrays (rows = peak values) of cycle means on the assisted (left) side; NaN where
  t_offset <= t_peak.
  """
  subject = subject or Subject()
  pts = [(p, o) for p in peaks for o in offsets if o > p]
  r = simulate([subject] * len(pts), "assist", timing_pct=np.array(pts), n_cycles=n_cycles,
               seed=seed, exo=exo, ctrl=ctrl, true_power=True)
  out = {k: np.full((len(peaks), len(offsets)), np.nan)
         for k in ("eta", "eta_true", "peak_positive_power_w", "human_effort")}
  for j, (p, o) in enumerate(pts):
    i, k = list(peaks).index(p), list(offsets).index(o)
    out["eta"][i, k] = np.nanmean(r["eta"][j, 0])
    out["eta_true"][i, k] = np.nanmean(r["eta_true"][j, 0])
    out["peak_positive_power_w"][i, k] = np.nanmean(r["peak_power_w"][j, 0])
    out["human_effort"][i, k] = np.nanmean(r["effort_rms_nm"][j, 0])
  return {"peak_pct": list(peaks), "offset_pct": list(offsets), **out}


@functools.partial(jax.jit, static_argnames=("axes", "n_steps"))
def _trace(m, params, keys, *, axes, n_steps):
  in_axes = model.unflatten_axes(m, axes)
  return jax.vmap(lambda m_, p, k: sim.rollout(m_, p, k, n_steps), in_axes=(in_axes, 0, 0))(
      m, params, jax.random.wrap_key_data(keys))


def trace(subjects: Sequence[Subject], mode, timing_pct=(25.0, 45.0), seconds: float = 5.0,
          seed: int = 0, exo=None, ctrl=None, assist_sides=(True, False)) -> dict:
  """1 kHz traces (NumPy, (subject, step, ...)) for a few subjects, for plots and checks."""
  if not 0 < seconds <= 120:
    raise ValueError(f"seconds={seconds!r} is not allowed: must be in (0, 120]")
  m, in_axes, params, keys = prepare(subjects, mode, timing_pct, seed, exo, ctrl, assist_sides)
  out = _trace(m, params, keys, axes=model.flatten_axes(in_axes), n_steps=int(round(seconds / 0.001)))
  flat = {f"cycle_{k}": v for k, v in vars(out.cycle).items()}
  flat.update({k: v for k, v in vars(out).items() if k != "cycle"})
  return {k: sharding.to_host(v)[:len(subjects)] for k, v in flat.items()}


@functools.partial(jax.jit, static_argnames=("axes", "n_steps"))
def _events(m, params, keys, *, axes, n_steps):
  """`sim.rollout` keeping only the events, the true phase and the true hip angle (XLA drops the
  other traces)."""
  in_axes = model.unflatten_axes(m, axes)
  def one(m_, p, k):
    out = sim.rollout(m_, p, k, n_steps)
    return out.cycle.event, out.gait_phase, out.qpos[:, jnp.array(model.HIP)]
  return jax.vmap(one, in_axes=(in_axes, 0, 0))(m, params, jax.random.wrap_key_data(keys))


def detection_check(subjects: Sequence[Subject], mode, timing_pct=(25.0, 35.0), seconds=None,
                    seed: int = 0, exo=None, ctrl=None, assist_sides=(True, True)) -> list[dict]:
  """Scores the gait-cycle detector against the simulator's truth, per subject and side
  (`detection.score_starts`): each subject walks `seconds` (default: 12 of the longest
  stride); returns one dict per subject with `stride_s` and a score per side."""
  n = len(subjects)
  if n < 1:
    raise ValueError("subjects: need at least 1 subject")
  seconds = seconds or 12 * max(s.stride_s for s in subjects)
  m, in_axes, params, keys = prepare(subjects, mode, timing_pct, seed, exo, ctrl, assist_sides)
  ev, phase, thigh = _events(m, params, keys, axes=model.flatten_axes(in_axes),
                             n_steps=int(round(seconds / 0.001)))
  ev, phase, thigh = (sharding.to_host(x)[:n] for x in (ev, phase, thigh))
  cutoff = sharding.to_host(params.ctrl.detector.cutoff_hz)[:n]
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
