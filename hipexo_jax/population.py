"""Seeded populations of subjects; one PRNG stream per subject, fold_in(key(seed), subject_id),
so subject i is the same person whatever the population size or chunking.

Presets (each sampled quantity with its distribution):

`paper-nominal`: the paper's subject (80 kg, 1.72 m, 1.3 m/s) with stride noise only
  (stride and amplitude CV 2 %).

`adults`: healthy adults.
  - sex: Bernoulli(0.5).
  - height, m: Normal(1.754, 0.074) men, Normal(1.617, 0.070) women (US adults 20+, NHANES
    2015-2018: Fryar et al., Vital Health Stat 3(46), 2021).
  - BMI, kg/m²: LogNormal(ln 26.5, 0.17), independent of height (same survey: median ~27-28,
    IQR ~24-32); body mass = BMI × height², which gives the usual height-mass correlation (~0.5).
  - comfortable treadmill speed, m/s: Normal(1.30, 0.12), clipped to [0.9, 1.7] (healthy adults
    20-59 y: 1.3-1.4 m/s; Bohannon & Andrews, Physiotherapy 97:182, 2011).
  - stride-duration CV: Uniform(0.015, 0.035); amplitude CV: Uniform(0.01, 0.03) (healthy young
    adults 1.5-3 %: Hausdorff et al., J Appl Physiol 78:349, 1995).
  Mass and height are clipped to the simulator's allowed ranges (`subjects.RANGES`).
"""

import jax
import numpy as np

from hipexo_jax.subjects import RANGES, Subject

PRESETS = ("paper-nominal", "adults")


def _adult(key) -> dict:
  k = jax.random.split(key, 6)
  male = bool(jax.random.bernoulli(k[0], 0.5))
  mean, sd = (1.754, 0.074) if male else (1.617, 0.070)
  height = float(mean + sd * jax.random.normal(k[1]))
  bmi = float(np.exp(np.log(26.5) + 0.17 * float(jax.random.normal(k[2]))))
  height = float(np.clip(height, *RANGES["height_m"]))
  mass = float(np.clip(bmi * height ** 2, *RANGES["body_mass_kg"]))
  speed = float(np.clip(1.30 + 0.12 * float(jax.random.normal(k[3])), 0.9, 1.7))
  return dict(body_mass_kg=mass, height_m=height, speed_mps=speed,
              stride_cv=float(jax.random.uniform(k[4], minval=0.015, maxval=0.035)),
              amp_cv=float(jax.random.uniform(k[5], minval=0.01, maxval=0.03)), male=male)


def sample(preset: str, n: int, seed: int = 0, first_id: int = 0) -> tuple[list[Subject], dict]:
  """Subjects first_id .. first_id+n-1 of a preset population, and per-subject metadata."""
  if preset not in PRESETS:
    raise ValueError(f"preset={preset!r} is not allowed: must be one of {', '.join(PRESETS)}")
  if not isinstance(n, (int, np.integer)) or n < 1:
    raise ValueError(f"subjects={n!r} is not allowed: must be an integer >= 1")
  ids = np.arange(first_id, first_id + n)
  if preset == "paper-nominal":
    return [Subject() for _ in ids], {"subject_id": ids, "male": np.ones(n, bool)}
  base = jax.random.key(seed)
  rows = [_adult(jax.random.fold_in(base, int(i))) for i in ids]
  male = np.array([r.pop("male") for r in rows])
  return [Subject(**r) for r in rows], {"subject_id": ids, "male": male}
