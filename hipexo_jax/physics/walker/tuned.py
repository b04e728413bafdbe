"""The reflex gains and start postures that ship with the package (`assets/walker_reflex.json`,
written by `sims/tune_walker.py` with its provenance): one set per class of body and speed; a body
takes its class's (the class whose box holds it, else the one whose centre is nearest)."""

import functools
import json
from importlib import resources

import jax.numpy as jnp
import numpy as np

from hipexo_jax.physics.walker import reflex
from hipexo_jax.physics.walker.sim import START

ASSET = resources.files("hipexo_jax.physics") / "assets" / "walker_reflex.json"
AXES = ("mass_kg", "height_m", "speed_mps")


@functools.cache
def classes() -> tuple[dict, ...]:
  """The shipped classes ([] without the asset: the published gains, zero start offsets)."""
  if not ASSET.is_file():
    return ()
  return tuple(json.loads(ASSET.read_text())["classes"])


def _distance(c: dict, body) -> float:
  d = 0.0
  for ax, v in zip(AXES, body):
    lo, hi = c["box"][ax]
    centre, half = 0.5 * (lo + hi), max(0.5 * (hi - lo), 1e-9)
    d = max(d, abs(v - centre) / half)
  return d  # <= 1: inside the box


def ranked(body_mass_kg: float, height_m: float, speed_mps: float) -> list[dict]:
  """The shipped classes from the body's own (the one whose box holds it, else the nearest) to
  the farthest, by the distance in half-widths of each box."""
  return sorted(classes(), key=lambda c: _distance(c, (body_mass_kg, height_m, speed_mps)))


def class_of(body_mass_kg: float, height_m: float, speed_mps: float) -> dict | None:
  cs = ranked(body_mass_kg, height_m, speed_mps)
  return cs[0] if cs else None


def gains(c: dict | None):
  """(ReflexParams, start offsets (7,)) of a shipped class (None: the published gains, no offsets)."""
  if c is None:
    return reflex.published(), jnp.zeros(len(START), jnp.float32)
  values = {**reflex.PUBLISHED, **c["reflex"]}  # host arrays: a batch stacks thousands of them
  return (reflex.ReflexParams(**{k: np.float32(values[k]) for k in reflex.FIELDS}),
          np.asarray([c["start"][k] for k in START], np.float32))


def for_body(body_mass_kg: float, height_m: float, speed_mps: float):
  """(ReflexParams, start offsets (7,)) for one body: its class's."""
  return gains(class_of(body_mass_kg, height_m, speed_mps))
