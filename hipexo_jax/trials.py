"""Batched protocol runs: many subjects (or many trials of one) through `protocol.run` at once."""

import dataclasses
import functools
import math
from typing import Sequence

import jax

from hipexo_jax import batch as batch_lib, metrics, protocol, sharding
from hipexo_jax.protocol import ProtocolConfig
from hipexo_jax.subjects import Subject


@functools.partial(jax.jit, static_argnames=("cfg", "max_time_s"))
def run_batch(b: batch_lib.SubjectBatch, *, cfg: ProtocolConfig, max_time_s: float) -> protocol.TrialResult:
  """`protocol.run` vmapped over a `SubjectBatch` that carries protocol parameters; `cfg` must be
  a config's `static()` part (its traced fields come from the batch)."""
  return jax.vmap(lambda b: protocol.run(cfg, b.model, b.sim, b.protocol, b.key(), max_time_s),
                  in_axes=(b.in_axes(),))(b)


def max_time_s(cfg: ProtocolConfig, subjects: Sequence[Subject], protocol_params=None) -> float:
  """Simulated-time bound: zero-torque phase, ramp, the cap, and one window of slack, rounded up
  to 60 s so that nearby populations share a compile."""
  stride = max(max(s.stride_s, s.stride_after_event_s) for s in subjects) * 1.3
  pp = protocol_params or [cfg.traced()]
  zt = max(float(p.zero_torque_s) for p in pp)
  cap = max(float(p.max_assist_s) for p in pp)
  wc = max(int(p.window_cycles) for p in pp)
  t = zt + (cfg.ramp_cycles + 2 * wc + 2) * stride + cap
  return float(60.0 * math.ceil(t / 60.0))


def prepare(subjects, cfg: ProtocolConfig, seed: int = 0, exo=None, ctrl=None,
            protocol_params=None, built=None, subject_ids=None) -> batch_lib.SubjectBatch:
  """The `SubjectBatch` for `run_batch`: per subject `protocol_params` (default: `cfg.traced()`
  for all)."""
  pp = list(protocol_params or [cfg.traced()] * len(subjects))
  return batch_lib.build(subjects, seed, exo, ctrl, subject_ids, protocol=pp, built=built)


_NESTED = ("records", "assisted", "zero_torque", "personalizer")


def flatten_fields() -> tuple:
  """The names `flatten` gives the protocol's own outputs (the personalizer's come on top)."""
  names = [f"rec_{f.name}" for f in dataclasses.fields(protocol.Records)]
  names += [f"{part}_{f.name}" for part in ("assisted", "zero_torque") for f in dataclasses.fields(metrics.CycleMetrics)]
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
  return {k: sharding.to_host(v)[:n] for k, v in flat.items()}


def run(subjects: Sequence[Subject], cfg: ProtocolConfig | None = None, seed: int = 0,
        exo=None, ctrl=None, protocol_params: Sequence[protocol.ProtocolParams] | None = None,
        built=None, subject_ids=None) -> dict:
  """Runs the protocol for every subject; subject i uses stream fold_in(key(seed), subject_ids[i])
  (default ids 0..N-1).

  A personalizer whose parameters are per subject (`subject_params`, e.g. the oracle's landscape)
  gets them here unless `protocol_params` are given. Returns NumPy arrays with a leading subject
  axis (`flatten`; records are (subject, action update)).
  """
  cfg = cfg or ProtocolConfig()
  per_subject = getattr(cfg.personalizer, "subject_params", None)
  if protocol_params is None and per_subject is not None:  # e.g. the oracle's measured landscapes
    ids = list(range(len(subjects))) if subject_ids is None else [int(i) for i in subject_ids]
    protocol_params = [cfg.traced().replace(personalizer=q) for q in per_subject(subjects, ids, seed, cfg)]
  b = prepare(subjects, cfg, seed, exo, ctrl, protocol_params, built, subject_ids)
  out = run_batch(b, cfg=cfg.static(), max_time_s=max_time_s(cfg, subjects, protocol_params))
  return flatten(out, len(subjects))
