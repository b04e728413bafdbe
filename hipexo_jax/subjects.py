"""Subjects: validated bodies, and the per-subject models and human parameters built from them."""

import dataclasses
import math
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from hipexo_jax import gait, human, model

# Allowed ranges (adults; see README). Checked before anything is built or compiled.
RANGES = {
    "body_mass_kg": (30.0, 200.0),
    "height_m": (1.2, 2.2),
    "speed_mps": (0.4, 2.0),
    "stride_cv": (0.0, 0.1),
    "amp_cv": (0.0, 0.1),
    "load_scale": (0.0, 3.0),
}
# Human joint impedance per kg of body mass: hip, knee. Stiffness of ~3 N·m/rad/kg at the hip is
# within walking estimates of hip quasi-stiffness (e.g. Shamaei et al., PLoS ONE 2013: 1.5-6
# N·m/rad/kg over speeds); damping gives a damping ratio ~0.7 for the 80 kg leg.
KP_PER_KG = (3.0, 1.5)
KD_PER_KG = (0.3, 0.08)


def check_range(name: str, value, lo: float, hi: float, lo_open: bool = False):
  """Raises ValueError naming the field and its allowed range, for a non-finite or out-of-range value."""
  v = float(value)
  bad = not math.isfinite(v) or v > hi or (v <= lo if lo_open else v < lo)
  if bad:
    left = "(" if lo_open else "["
    raise ValueError(f"{name}={value!r} is not allowed: must be a finite number in {left}{lo}, {hi}]")


@dataclasses.dataclass(frozen=True)
class Subject:
  """One person. Defaults: the paper's subject (male, 80 kg, 1.72 m, treadmill 1.3 m/s)."""
  body_mass_kg: float = 80.0
  height_m: float = 1.72
  speed_mps: float = 1.3
  stride_cv: float = 0.02  # stride-duration CV ~2-3 % in healthy adults (Hausdorff, J Appl Physiol 1995)
  amp_cv: float = 0.02
  load_scale: float = 1.0

  def __post_init__(self):
    for name, (lo, hi) in RANGES.items():
      check_range(name, getattr(self, name), lo, hi)

  @property
  def stride_s(self) -> float:
    return float(gait.stride_duration_s(self.height_m, self.speed_mps))


def human_params(subject: Subject, mj_model) -> human.HumanParams:
  g, i = human.feedforward_coefficients(mj_model, subject.stride_s)
  f = lambda x: np.asarray(x, np.float32)
  return human.HumanParams(
      mass_kg=f(subject.body_mass_kg), stride_s=f(subject.stride_s), stride_cv=f(subject.stride_cv),
      amp_cv=f(subject.amp_cv), kp=f(np.array(KP_PER_KG) * subject.body_mass_kg),
      kd=f(np.array(KD_PER_KG) * subject.body_mass_kg), ff_gravity=f(g), ff_inertial=f(i),
      load_scale=f(subject.load_scale))


def build(subjects: Sequence[Subject]):
  """Per-subject MuJoCo models (stacked for MJX), vmap axes, and batched human parameters.

  Each distinct subject is compiled (and its inverse dynamics computed) once; repeats share it.
  """
  if len(subjects) == 0:
    raise ValueError("subjects: need at least 1 subject")
  cache = {}
  for s in subjects:
    if s not in cache:
      m = model.build_subject_model(s.body_mass_kg, s.height_m)
      cache[s] = (m, human_params(s, m))
  mj = [cache[s][0] for s in subjects]
  batched, in_axes = model.stack_models(mj)
  hp = [cache[s][1] for s in subjects]
  return batched, in_axes, jax.tree.map(lambda *x: jnp.asarray(np.stack(x)), *hp)
