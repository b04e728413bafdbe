import jax
import pytest

import hipexo_jax  # noqa: F401  (quiet mjx import)
from hipexo_jax import subjects

# A small, varied population shared by tests (compiled functions are cached by shape).
BODIES = [
    subjects.Subject(body_mass_kg=80.0, height_m=1.72, speed_mps=1.3),
    subjects.Subject(body_mass_kg=55.0, height_m=1.58, speed_mps=1.1),
    subjects.Subject(body_mass_kg=105.0, height_m=1.90, speed_mps=1.5),
]


@pytest.fixture(scope="session")
def bodies():
  return BODIES


@pytest.fixture(scope="session")
def built(bodies):
  return subjects.build(bodies)


@pytest.fixture
def getkey():
  key = [jax.random.key(1234)]
  def next_key():
    key[0], sub = jax.random.split(key[0])
    return sub
  return next_key
