"""One named batch of subjects: every per-subject parameter a batched trial needs, built once.

`build(subjects, ...)` is the only place where per-subject parameters are assembled: the stacked
MJX models and their vmap axes, the human's, the exo's and the controller's parameters, each
subject's PRNG stream and (for the protocol) its traced protocol parameters. `evaluate`,
`trials`, `bench` and `profiling` all use it, and vmap one-subject functions over it once, at the
outside, with `SubjectBatch.in_axes()`.

With several devices the batch is padded (repeating the last subject) to a multiple of the device
count and placed with the subject axis sharded (`sharding.py`); callers keep the first
`len(subjects)` results.
"""

import os
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from hipexo_jax.physics import defaults, model, muscles, sim
from hipexo_jax.physics.walker import build as walker_build
from hipexo_jax.physics.walker import tuned as walker_tuned
from hipexo_jax.core import runtime, sharding
from hipexo_jax.people import subjects as subjects_lib
from hipexo_jax.physics.model import mjx
from hipexo_jax.core.pytrees import pytree, static


@pytree
class SubjectBatch:
  """Per-subject fields with a leading subject axis (the model's shared fields have none)."""
  model: mjx.Model  # stacked subject models; which fields vary is in `axes`
  sim: sim.SimParams  # human, exo and controller parameters
  keys: jax.Array  # (N, 2) raw PRNG key data, stream fold_in(key(seed), subject_id)
  protocol: object = ()  # traced protocol parameters (`protocol.ProtocolParams`), or ()
  axes: tuple = static(())  # the model's vmap in_axes, flattened (`model.flatten_axes`)

  @property
  def size(self) -> int:
    """Lanes in the batch (real subjects plus device padding)."""
    return int(self.keys.shape[0])

  def in_axes(self) -> "SubjectBatch":
    """The vmap `in_axes` of this batch: the model's axes, 0 for everything else."""
    return SubjectBatch(model=model.unflatten_axes(self.model, self.axes), sim=0, keys=0,
                        protocol=0, axes=self.axes)

  def key(self):
    """The PRNG key of one subject (inside a function vmapped over the batch)."""
    return jax.random.wrap_key_data(self.keys)


def stack(trees):
  """Stacks per-subject pytrees of NumPy leaves into one batch of device arrays."""
  return jax.tree.map(lambda *x: jnp.asarray(np.stack(x)), *trees)


def subject_keys(seed: int, subject_ids) -> np.ndarray:
  """Raw key data (N, 2) of one PRNG stream per subject, fold_in(key(seed), subject_id):
  independent of batching. Wrap with `jax.random.wrap_key_data`."""
  base = jax.random.key(seed)
  keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(subject_ids, jnp.uint32))
  return np.asarray(jax.random.key_data(keys))


def pad(values: list, n_pad: int) -> list:
  """`values` padded to `n_pad` entries by repeating the last one."""
  return list(values) + [values[-1]] * (n_pad - len(values))


# Memory a batch needs per subject (measured at this commit on the 2-core CPU; see check_size):
# the host's per-subject models and parameters while building (marginal RSS of a 2,000-subject
# `build`: 145 KB), and the compiled protocol loop's arguments, outputs and temporaries per lane
# (XLA's memory analysis of a 16-lane loop: 32 KB).
HOST_BYTES_PER_SUBJECT = 150 * 1024
DEVICE_BYTES_PER_LANE = 32 * 1024


def available_memory_bytes() -> int:
  """Free host memory (what the batch is built in; on the CPU also where it runs)."""
  try:
    return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
  except (ValueError, OSError):
    return 1 << 62


def check_size(n: int, what: str = "subjects"):
  """Refuses, before anything is built, a batch whose estimated memory (twice the measured
  per-subject figures above, for headroom) exceeds the free host memory."""
  need = 2 * n * (HOST_BYTES_PER_SUBJECT + DEVICE_BYTES_PER_LANE)
  have = available_memory_bytes()
  if need > have:
    raise ValueError(f"{what}={n} is not allowed: one batch of {n} would need about {need / 2 ** 30:.1f} GiB, "
                     f"{have / 2 ** 30:.1f} GiB is free; use fewer (or a smaller --chunk-size)")


def build(subjects: Sequence[subjects_lib.Subject], seed: int = 0, exo=None, ctrl=None,
          subject_ids=None, protocol: Sequence | None = None, built=None, human: str = "tracked",
          walker_gains: Sequence | None = None) -> SubjectBatch:
  """The batch of `subjects`, padded to the device count and placed on the devices.

  `exo`, `ctrl`: override dicts of `defaults.exo_params` / `defaults.controller_params`, one for
  all or a list with one per subject. `subject_ids` (default 0..N-1) name the PRNG streams.
  `protocol`: one traced protocol parameter set per subject (a list), or None. `built`: the
  result of `subjects.build(subjects)` if the caller already has it. `human`: "tracked", or
  "walker" (its `sim` is then a `walker.sim.WalkerParams`, each body with its class's shipped
  reflex gains, `walker.tuned`, or `walker_gains`' (ReflexParams, start) per subject; the tracked
  human's stride variability and adaptation do not apply).
  """
  n = len(subjects)
  if n < 1:
    raise ValueError("subjects: need at least 1 subject")
  check_size(n)
  ids = np.arange(n) if subject_ids is None else np.asarray(subject_ids)
  if ids.shape != (n,):
    raise ValueError(f"subject_ids: need one id per subject ({n}), got shape {ids.shape}")
  exo = [exo or {}] * n if exo is None or isinstance(exo, dict) else list(exo)
  ctrl = [ctrl or {}] * n if ctrl is None or isinstance(ctrl, dict) else list(ctrl)
  for name, v in (("exo", exo), ("ctrl", ctrl), ("protocol", protocol)):
    if v is not None and len(v) != n:
      raise ValueError(f"{name}: need one entry per subject ({n}), got {len(v)}")
  n_pad = sharding.padded_size(n)
  if human == "walker" and runtime.walker_width_invariant():
    n_pad = max(n_pad, sharding.padded_size(2))  # its 1-lane loop rounds otherwise (runtime says why)
  subjects = list(subjects)
  if n_pad != n:
    subjects, exo, ctrl = pad(subjects, n_pad), pad(exo, n_pad), pad(ctrl, n_pad)
    protocol = pad(protocol, n_pad) if protocol is not None else None
    walker_gains = pad(walker_gains, n_pad) if walker_gains is not None else None
    ids = np.concatenate([ids, ids.max() + 1 + np.arange(n_pad - n)])
    built = None  # the caller's models lack the padding subjects
  if human == "walker":
    bodies = [(s.body_mass_kg, s.height_m, s.speed_mps) for s in subjects]
    gains = list(walker_gains) if walker_gains is not None else [walker_tuned.for_body(*b) for b in bodies]
    adapt = [dict(model=s.adaptation, two_state=tuple(s.two_state), effort_fg=tuple(s.effort_fg)) for s in subjects]
    m, in_axes, params = walker_build.batch(bodies, stack([g[0] for g in gains]), stack([g[1] for g in gains]),
                                            exo=exo, ctrl=ctrl, adapt=adapt)
  else:
    m, in_axes, hp = built if built is not None else subjects_lib.build(subjects)
    params = sim.SimParams(
        human=hp, exo=stack([defaults.exo_params(**e) for e in exo]),
        ctrl=stack([defaults.controller_params(s.body_mass_kg, **c) for s, c in zip(subjects, ctrl)]),
        muscles=stack([muscles.params(s.body_mass_kg, s.height_m) for s in subjects]))
  keys = subject_keys(seed, ids)
  pp = stack(protocol) if protocol is not None else ()
  if jax.device_count() > 1:
    m, params, keys = sharding.place(m, in_axes), sharding.place(params), sharding.place(keys)
    pp = sharding.place(pp)
  else:  # committed, as a refill's (jit outputs) are: one cache entry for both
    m, params, keys, pp = sharding.commit((m, params, jnp.asarray(keys), pp))
  return SubjectBatch(model=m, sim=params, keys=keys, protocol=pp,
                      axes=model.flatten_axes(in_axes))


def inputs(modes: Sequence[str], timing_pct, assist_sides, ramp_cycles: float) -> sim.SimInputs:
  """Batched `sim.SimInputs` (one mode and timing per lane), placed like the batch."""
  n = len(modes)
  timing = np.broadcast_to(np.asarray(timing_pct, np.float32), (n, 2))
  u = sim.SimInputs(
      mode=jnp.asarray([sim.MODES.index(md) for md in modes], jnp.int32),
      assist_sides=jnp.broadcast_to(jnp.asarray(assist_sides, bool), (n, 2)),
      timing_pct=jnp.asarray(np.repeat(timing[:, None], 2, 1)), ramp_cycles=jnp.full((n,), ramp_cycles, jnp.float32))
  return sharding.place(u) if jax.device_count() > 1 else u
