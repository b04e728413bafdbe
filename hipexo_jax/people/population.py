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
  - adaptation model: Categorical(none, error_based, error_effort), probability 1/3 each (our
    choice: a balanced design for comparing the models; `adaptation=` forces one model).
  - the adaptation model's rates, around the published values (`subjects.TWO_STATE_SMITH_2006`,
    `subjects.EFFORT_FG_DEFAULT`): each forgetting rate (1 − A_f, 1 − A_s, 1 − f) and each
    learning rate (B_f, B_s, g) times LogNormal(0, 0.3), independently, then clipped to the
    models' valid orderings. Fitted rates vary several-fold between people (e.g. Trewartha et al.,
    J Neurosci 34:13411, 2014); no population distribution is published, so the spread is ours.
  Mass and height are clipped to the simulator's allowed ranges (`subjects.RANGES`).

Events (`event=`): every subject gets the same treadmill-speed / load change at the same time.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np

from hipexo_jax.physics import human
from hipexo_jax.core import limits
from hipexo_jax.people.subjects import EFFORT_FG_DEFAULT, RANGES, TWO_STATE_SMITH_2006, Subject

PRESETS = limits.PRESETS
ADAPTATION = ("mixed",) + human.ADAPTATION_MODELS
EVENT_FIELDS = ("event_time_s", "event_speed_factor", "event_load_kg")
RATE_SPREAD = 0.3  # log-SD of the per-subject adaptation rates


@jax.jit
def _draws(base, ids):
  """Every random draw of subjects `ids` (each from its own stream fold_in(base, id)), vmapped in
  one call: the body's (`_adult`) and the adaptation's (`_adaptation`, streams fold_in(key, 100+j),
  apart from the body's, so adding quantities never changes the body of a subject). The draws are
  the same bits as one subject's own calls; all arithmetic on them is the host's (`_adult`)."""
  def one(i):
    key = jax.random.fold_in(base, i)
    k = jax.random.split(key, 6)
    ka = [jax.random.fold_in(key, 100 + j) for j in range(7)]
    return dict(
      male=jax.random.bernoulli(k[0], 0.5),
      z_height=jax.random.normal(k[1]),
      z_bmi=jax.random.normal(k[2]),
      z_speed=jax.random.normal(k[3]),
      stride_cv=jax.random.uniform(k[4], minval=0.015, maxval=0.035),
      amp_cv=jax.random.uniform(k[5], minval=0.01, maxval=0.03),
      model=jax.random.randint(ka[0], (), 0, 3),
      z_rates=jnp.stack([jax.random.normal(kk) for kk in ka[1:]]),
    )

  return jax.vmap(one)(ids)


def _adaptation(model: int, z) -> dict:
  """Per-subject adaptation model and rates (module docstring) from its draws."""
  z = [float(x) for x in z]
  spread = lambda v, zz: v * math.exp(RATE_SPREAD * zz)
  a_f, b_f, a_s, b_s = TWO_STATE_SMITH_2006
  a_f, b_f = 1 - min(spread(1 - a_f, z[0]), 0.5), min(spread(b_f, z[1]), 0.5)
  a_s, b_s = 1 - min(spread(1 - a_s, z[2]), 0.5 * (1 - a_f)), min(spread(b_s, z[3]), 0.5 * b_f)
  f, g = EFFORT_FG_DEFAULT
  f, g = 1 - min(spread(1 - f, z[4]), 0.5), min(spread(g, z[5]), 1.0)
  return dict(adaptation=human.ADAPTATION_MODELS[int(model)], two_state=(a_f, b_f, a_s, b_s), effort_fg=(f, g))


def _adult(d: dict, i: int) -> dict:
  """An adult's body from its draws (row `i` of `_draws`)."""
  male = bool(d["male"][i])
  mean, sd = (1.754, 0.074) if male else (1.617, 0.070)
  height = np.float32(mean) + np.float32(sd) * d["z_height"][i]  # in float32, as the draws are (Normal(mean, sd))
  bmi = float(np.exp(np.log(26.5) + 0.17 * float(d["z_bmi"][i])))
  height = float(np.clip(float(height), *RANGES["height_m"]))
  mass = float(np.clip(bmi * height ** 2, *RANGES["body_mass_kg"]))
  speed = float(np.clip(1.30 + 0.12 * float(d["z_speed"][i]), 0.9, 1.7))
  return dict(body_mass_kg=mass, height_m=height, speed_mps=speed, stride_cv=float(d["stride_cv"][i]),
              amp_cv=float(d["amp_cv"][i]), male=male)


def check(preset: str, adaptation: str = "mixed", event: dict | None = None):
  """Raises ValueError naming the field, for an unknown preset, adaptation or event field."""
  if preset not in PRESETS:
    raise ValueError(f"preset={preset!r} is not allowed: must be one of {', '.join(PRESETS)}")
  if adaptation not in ADAPTATION:
    raise ValueError(f"adaptation={adaptation!r} is not allowed: must be one of {', '.join(ADAPTATION)}")
  for k in (event or {}):
    if k not in EVENT_FIELDS:
      raise ValueError(f"event.{k} is not allowed: unknown field (allowed: {', '.join(EVENT_FIELDS)})")
  Subject(**(event or {}))  # range checks of the event fields


def sample(preset: str, n: int, seed: int = 0, first_id: int = 0, adaptation: str = "mixed",
           event: dict | None = None) -> tuple[list[Subject], dict]:
  """Subjects first_id .. first_id+n-1 of a preset population, and per-subject metadata.

  `adaptation`: "mixed" samples each subject's model (adults; paper-nominal: none), any other
  value gives every subject that model (with its own sampled rates). `event`: fields
  `EVENT_FIELDS` applied to every subject.
  """
  check(preset, adaptation, event)
  if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 1:
    raise ValueError(f"subjects={n!r} is not allowed: must be an integer >= 1")
  ids = np.arange(first_id, first_id + n)
  rows = []
  if preset == "adults":
    d = {k: np.asarray(v) for k, v in _draws(jax.random.key(seed), jnp.asarray(ids, jnp.uint32)).items()}
  for j in range(n):
    if preset == "adults":
      row = _adult(d, j)
      row.update(_adaptation(d["model"][j], d["z_rates"][j]))
      if adaptation != "mixed":
        row["adaptation"] = adaptation
    else:
      row = {"male": True}
      if adaptation != "mixed":
        row["adaptation"] = adaptation
    rows.append({**row, **(event or {})})
  male = np.array([r.pop("male") for r in rows])
  return [Subject(**r) for r in rows], {"subject_id": ids, "male": male}


def chunk(preset: str, total: int, chunk_size: int, index: int, seed: int = 0, adaptation: str = "mixed",
          event: dict | None = None):
  """Chunk `index` of subjects 0..total-1 cut into chunks of `chunk_size`: (the chunk's subjects
  padded to `chunk_size` by repeating the last, so every chunk has one compiled shape; their
  stream ids, padded alike; the real subjects' metadata; the real count)."""
  first = index * chunk_size
  n = min(chunk_size, total - first)
  subs, meta = sample(preset, n, seed, first_id=first, adaptation=adaptation, event=event)
  ids = meta["subject_id"]
  pad = chunk_size - n
  return subs + [subs[-1]] * pad, np.concatenate([ids, np.full(pad, ids[-1])]), meta, n
