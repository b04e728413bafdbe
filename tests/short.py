"""The suite's shared shapes, so that each compiled program compiles once per run (and, through the
session's compile cache in conftest.py, once for the subprocesses too):

- `SHORT`, the one short protocol (2 s zero-torque, 2 ramp cycles, 2-cycle windows, a policy
  update every 3 samples, stop after 3 windows in tolerance, 12 s cap: the paper's code paths, a
  few thousand times fewer steps), run on `CHUNK` lanes; its TOML twin `SHORT_TOML`;
- `SIM`, the one fixed-mode shape (`evaluate.simulate` on `SIM_LANES` lanes, `SIM_CYCLES` cycles
  after `SIM_WARMUP`, true power on): `simulate()` pads any list of bodies to it;
- `fake_chunk`, a chunk runner without physics for the storage, resume and fault tests (every
  field a chunk file holds, drawn from each subject's own stream, so a subject's row is the same
  whatever the chunking); `fake_stream`, the same for streamed runs.
"""

import dataclasses

import numpy as np

from hipexo_jax.experiment import evaluate, protocol
from hipexo_jax.physics import metrics
from hipexo_jax.personalize import lspi
from hipexo_jax.study import dataset

SHORT = protocol.ProtocolConfig(zero_torque_s=2.0, ramp_cycles=2, window_cycles=2, stop_count=3,
                                max_assist_s=12.0, capacity=16, metrics_cycles=4,
                                personalizer=lspi.LSPIConfig(update_period=3))
SHORT_TOML = ("[protocol]\nzero_torque_s = 2.0\nramp_cycles = 2\nwindow_cycles = 2\nstop_count = 3\n"
              "max_assist_s = 12.0\ncapacity = 16\nmetrics_cycles = 4\n"
              "[protocol.personalizer]\nmethod = \"lspi\"\nupdate_period = 3\n")
CHUNK = 4  # subjects per compiled chunk in study tests

SIM_LANES, SIM_CYCLES, SIM_WARMUP = 6, 4, 5  # the warm-up: `hipexo simulate`'s


def simulate(bodies, mode="assist", timing_pct=(25.0, 35.0), **kw):
  """`evaluate.simulate` in the suite's one fixed-mode shape: `bodies` (at most SIM_LANES; modes,
  timings and controller overrides may be given per body) padded with the last one, which runs
  beside them and is dropped (a subject's results do not depend on its batch)."""
  n = len(bodies)
  pad = lambda x: list(x) + [x[-1]] * (SIM_LANES - n)
  if not isinstance(mode, str):
    mode = pad(mode)
  timing = np.asarray(timing_pct, float)
  if timing.ndim == 2:
    timing = np.asarray(pad(list(timing)))
  for k in ("ctrl", "exo", "subject_ids"):
    if kw.get(k) is not None and not isinstance(kw[k], dict):
      kw[k] = pad(list(kw[k]))
  r = evaluate.simulate(pad(bodies), mode, timing_pct=timing, n_cycles=SIM_CYCLES, warmup_cycles=SIM_WARMUP,
                        true_power=True, **kw)
  return {k: v[:n] for k, v in r.items()}


def fake_results(subjects, ids, cfg, seed: int) -> dict:
  """What `trials.run` returns (flat, one row per subject), made up from each subject's own stream
  (seed, id): cheap, and the same row whatever the batch."""
  cap = cfg.capacity
  rows = []
  for s, i in zip(subjects, ids):
    rng = np.random.default_rng([seed, int(i)])
    n = int(rng.integers(3, cap))
    rec = lambda: np.where(np.arange(cap) < n, rng.uniform(0, 1, cap), np.nan).astype(np.float32)
    row = {f"rec_{k}": rec() for k in ("time_s", "eta", "x", "t_peak", "t_offset", "metabolic_w", "gluteus_rms")}
    row["rec_u"] = np.stack([rec(), rec()], -1)
    row.update({f"{part}_{f.name}": np.float32(rng.uniform(0.1, 1)) for part in ("assisted", "zero_torque")
                for f in dataclasses.fields(metrics.CycleMetrics)})
    row.update(
      converged=bool(rng.integers(2)),
      action_updates=np.int32(n),
      assisted_time_s=np.float32(rng.uniform(10, 900)),
      t_peak=np.float32(rng.uniform(15, 40)),
      t_offset=np.float32(rng.uniform(30, 55)),
      eta_final=np.float32(rng.uniform(0, 1)),
      sim_time_s=np.float32(rng.uniform(10, 1000)),
      initial_timing=rng.uniform(15, 40, 2).astype(np.float32),
      policy_updates=np.int32(rng.integers(5)),
      rejected_policy_updates=np.int32(rng.integers(2)),
      unstable_policy_updates=np.int32(0),
      body_mass_seen=np.float32(s.body_mass_kg),
    )
    rows.append(row)
  return {k: np.stack([r[k] for r in rows]) for k in rows[0]}


def fake_chunk(spec, index: int, bar=None) -> dict:
  """A chunk file's arrays without physics (module docstring): the chunk runner of `run_study`."""
  subs, ids, meta, n = spec.chunk_subjects(index)
  return dataset.payload(fake_results(subs, ids, spec.protocol, spec.seed), subs, meta, n)


def fake_stream(stop_after: int | None = None, group: int = 2, seen: list | None = None):
  """A stand-in for `stream.stream` without physics: finishes the jobs `group` at a time (each
  job's row is `fake_results`'), records how many jobs each call was given in `seen`, and raises
  KeyboardInterrupt once `stop_after` jobs have been handed over."""
  def run(jobs, cfg, lanes, seed=0, on_done=None, progress=None, refill=None, checkpoint=None, job_keys=None):
    assert checkpoint is None or len(set(job_keys)) == len(jobs)  # one key per job, none repeated
    if seen is not None:
      seen.append(len(jobs))
    done = 0
    for a in range(0, len(jobs), group):
      part = jobs[a:a + group]
      r = fake_results([j[0] for j in part], [j[1] for j in part], cfg, seed)
      on_done(np.arange(a, a + len(part)), r)
      done += len(part)
      if stop_after is not None and done >= stop_after:
        raise KeyboardInterrupt
    return None
  return run

