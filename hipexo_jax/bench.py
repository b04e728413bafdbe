"""Benchmark: bare MJX step vs. the full stack, on the same subjects and batch.

(a) bare: `mjx.step` of the subject model with fixed controls, vmapped over subjects, in a scan;
(b) full: the protocol loop (human, sensors, both sides' controllers, assist profile, LSPI,
    records) on the same batch, assisted from the start so LSPI runs.
Steps/s count subject-steps (subjects × 1 kHz steps) per wall second, after compilation; compile
time is the first call's wall time minus a steady call's.
"""

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from hipexo_jax import evaluate, model, protocol, sharding, sim, subjects as subjects_lib, trials


def population(n: int) -> list:
  """A deterministic spread of bodies and speeds (benchmark only; not a population sampler)."""
  i = np.arange(n)
  return [subjects_lib.Subject(body_mass_kg=55 + 50 * ((k * 0.618) % 1), height_m=1.55 + 0.4 * ((k * 0.382) % 1),
                               speed_mps=1.1 + 0.4 * ((k * 0.7548) % 1)) for k in i]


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


def bench(n_subjects: int = 1024, seconds: float = 2.0, repeats: int = 2) -> dict:
  if n_subjects < 1:
    raise ValueError(f"subjects={n_subjects!r} is not allowed: must be an integer >= 1")
  if not 0 < seconds <= 60:
    raise ValueError(f"seconds={seconds!r} is not allowed: must be in (0, 60]")
  n_steps = int(round(seconds / 0.001))
  n_steps -= n_steps % sim.BLOCK_STEPS
  bodies = population(n_subjects)
  rss0 = _rss_bytes()
  t0 = time.perf_counter()
  built = subjects_lib.build(bodies)
  build_s = time.perf_counter() - t0
  m, in_axes, _ = built

  # (a) bare MJX.
  @jax.jit
  def bare(m):
    def one(m):
      d = mjx.make_data(m).replace(ctrl=jnp.full((6,), 1.0))
      def body(d, _):
        return mjx.step(m, d), None
      d, _ = jax.lax.scan(body, d, None, length=n_steps)
      return d.qpos
    return jax.vmap(one, in_axes=(in_axes,))(m)

  _, first = _timed(bare, m)
  bare_s = min(_timed(bare, m)[1] for _ in range(repeats))

  # (b) full stack: the protocol, assisted after 0.1 s, learning on 2-cycle windows.
  cfg = protocol.ProtocolConfig(zero_torque_s=0.1, ramp_cycles=1, window_cycles=1, update_period=3,
                                max_assist_s=3600.0, stop_count=10 ** 6)
  m_, _, sp, keys = evaluate.prepare(bodies, "zero-torque", (25.0, 35.0), 0, None, None,
                                     cfg.assist_sides, built)
  pp = evaluate._stack([cfg.traced()] * keys.shape[0])
  if jax.device_count() > 1:
    pp = sharding.place(pp)
  axes = model.flatten_axes(in_axes)
  full = lambda: trials._run(m_, sp, pp, keys, cfg=cfg, axes=axes, max_time_s=n_steps * 0.001)
  _, first_full = _timed(full)
  full_s = min(_timed(full)[1] for _ in range(repeats))
  steps = n_subjects * n_steps
  peak_dev = _device_peak_bytes()
  peak = peak_dev if peak_dev is not None else _rss_bytes() - rss0
  return {
      "peak_memory_bytes": peak, "peak_memory_per_subject_bytes": peak / n_subjects,
      "peak_memory_kind": "device peak_bytes_in_use" if peak_dev is not None else
                          "host RSS growth (includes compiled code; an upper bound)",
      "device": str(jax.devices()[0].device_kind), "platform": jax.default_backend(),
      "devices": jax.device_count(), "subjects": n_subjects, "steps_per_subject": n_steps,
      "bare_steps_per_s": steps / bare_s, "full_steps_per_s": steps / full_s,
      "ratio": bare_s / full_s, "compile_s": (first - bare_s) + (first_full - full_s),
      "bare_compile_s": first - bare_s, "full_compile_s": first_full - full_s,
      "build_subjects_s": build_s, "bare_wall_s": bare_s, "full_wall_s": full_s,
  }
