"""Subjects: validated bodies, and the per-subject models and human parameters built from them."""

import dataclasses
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from hipexo_jax.physics import gait, human, model
from hipexo_jax.core import limits
from hipexo_jax.core.validation import check_range

RANGES = limits.SUBJECT_RANGES  # allowed ranges, checked before anything is built or compiled
# Two-state model (Smith, Ghazizadeh & Shadmehr 2006, PLoS Biol 4:e179): A_f, B_f, A_s, B_s.
TWO_STATE_SMITH_2006 = (0.92, 0.03, 0.996, 0.004)
# Error-effort model u <- f u + g e (Emken et al. 2007). The papers fit f, g per subject and
# require 0 < f < 1; their fitted numbers were not available to us, so these are our choice in
# that range: without assistance the human gives up (1-f)/(1-f+g) = 17 % of its feed-forward.
EFFORT_FG_DEFAULT = (0.98, 0.10)
# Human joint impedance per kg of body mass: hip, knee. Stiffness of ~3 N·m/rad/kg at the hip is
# within walking estimates of hip quasi-stiffness (e.g. Shamaei et al., PLoS ONE 2013: 1.5-6
# N·m/rad/kg over speeds); damping gives a damping ratio ~0.7 for the 80 kg leg.
KP_PER_KG = (3.0, 1.5)
KD_PER_KG = (0.3, 0.08)


@dataclasses.dataclass(frozen=True)
class Subject:
  """One person. Defaults: the paper's subject (male, 80 kg, 1.72 m, treadmill 1.3 m/s)."""
  body_mass_kg: float = 80.0
  height_m: float = 1.72
  speed_mps: float = 1.3
  stride_cv: float = 0.02  # stride-duration CV ~2-3 % in healthy adults (Hausdorff, J Appl Physiol 1995)
  amp_cv: float = 0.02
  load_scale: float = 1.0
  adaptation: str = "none"  # one of human.ADAPTATION_MODELS
  two_state: tuple = TWO_STATE_SMITH_2006  # A_f, B_f, A_s, B_s (error_based)
  effort_fg: tuple = EFFORT_FG_DEFAULT  # f, g (error_effort)
  event_time_s: float = math.inf  # simulated time of a treadmill-speed / load change (inf: none)
  event_speed_factor: float = 1.0  # speed after the event / speed before
  event_load_kg: float = 0.0  # load carried from the event on

  def __post_init__(self):
    for name, (lo, hi) in RANGES.items():
      check_range(name, getattr(self, name), lo, hi)
    if self.adaptation not in human.ADAPTATION_MODELS:
      raise ValueError(f"adaptation={self.adaptation!r} is not allowed: must be one of "
                       f"{', '.join(human.ADAPTATION_MODELS)}")
    ts = tuple(self.two_state)
    if len(ts) != 4 or not all(math.isfinite(float(v)) for v in ts) \
        or not (0 <= ts[0] < ts[2] < 1 and 0 <= ts[3] < ts[1] <= 1):
      raise ValueError(f"two_state={self.two_state!r} is not allowed: must be (A_f, B_f, A_s, B_s) "
                       "with 0 <= A_f < A_s < 1 and 0 <= B_s < B_f <= 1 (fast learns and forgets faster)")
    fg = tuple(self.effort_fg)
    if len(fg) != 2 or not all(math.isfinite(float(v)) for v in fg) or not (0 < fg[0] <= 1 and 0 <= fg[1] <= 1):
      raise ValueError(f"effort_fg={self.effort_fg!r} is not allowed: must be (f, g) with 0 < f <= 1 and 0 <= g <= 1")
    if not (self.event_time_s >= 0):
      raise ValueError(f"event_time_s={self.event_time_s!r} is not allowed: must be >= 0 (inf: no event)")

  @property
  def stride_s(self) -> float:
    return float(gait.stride_duration_s(self.height_m, self.speed_mps))

  @property
  def stride_after_event_s(self) -> float:
    return float(gait.stride_duration_s(self.height_m, self.speed_mps * self.event_speed_factor))


def human_params(subject: Subject, mj_model, ff=None) -> human.HumanParams:
  """`ff`: the subject's (gravity, inertial) feed-forward coefficients, if already computed."""
  g, i = ff if ff is not None else human.feedforward_coefficients(mj_model, subject.stride_s)
  f = lambda x: np.asarray(x, np.float32)
  return human.HumanParams(
      mass_kg=f(subject.body_mass_kg), stride_s=f(subject.stride_s), stride_cv=f(subject.stride_cv),
      amp_cv=f(subject.amp_cv), kp=f(np.array(KP_PER_KG) * subject.body_mass_kg),
      kd=f(np.array(KD_PER_KG) * subject.body_mass_kg), ff_gravity=f(g), ff_inertial=f(i),
      load_scale=f(subject.load_scale),
      adapt_model=np.asarray(human.ADAPTATION_MODELS.index(subject.adaptation), np.int32),
      two_state=f(subject.two_state), effort_fg=f(subject.effort_fg),
      event_time_s=f(subject.event_time_s), stride_after_s=f(subject.stride_after_event_s),
      load_after=f((subject.body_mass_kg + subject.event_load_kg) / subject.body_mass_kg))


def build(subjects: Sequence[Subject], impl: str | None = None):
  """Per-subject MuJoCo models (stacked for MJX with implementation `impl`, default
  `model.default_impl()`), vmap axes, and batched human parameters.

  Each distinct subject is compiled (and its inverse dynamics computed) once; repeats share it.
  """
  if len(subjects) == 0:
    raise ValueError("subjects: need at least 1 subject")
  impl = model.resolve_impl(impl)
  bodies, hp = {}, []
  for s in subjects:
    body = (s.body_mass_kg, s.height_m, s.speed_mps)  # what the model and inverse dynamics need
    if body not in bodies:
      m = model.build_subject_model(s.body_mass_kg, s.height_m)
      bodies[body] = (m, human.feedforward_coefficients(m, s.stride_s))
    hp.append(human_params(s, *bodies[body]))
  mj = [bodies[(s.body_mass_kg, s.height_m, s.speed_mps)][0] for s in subjects]
  batched, in_axes = model.stack_models(mj, impl)
  return batched, in_axes, jax.tree.map(lambda *x: jnp.asarray(np.stack(x)), *hp)
