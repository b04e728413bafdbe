import os
import tempfile

# The suite's compile cache lives in a temporary folder of its own, set before JAX compiles
# anything: `cli.main` and the study scripts (also those run as subprocesses, and pytest-xdist's
# workers, which inherit the environment) use it, so timings do not depend on test order or on
# the user's ~/.cache. The first process (pytest itself) owns the folder; its children share it.
if "HIPEXO_TEST_CACHE_DIR" not in os.environ:
  _CACHE = tempfile.TemporaryDirectory(prefix="hipexo-test-cache-")
  os.environ["HIPEXO_TEST_CACHE_DIR"] = _CACHE.name
os.environ["HIPEXO_CACHE_DIR"] = os.environ["HIPEXO_TEST_CACHE_DIR"]
# and JAX's own variables, so that a subprocess that imports JAX without the CLI (a test's child)
# compiles nothing the suite already compiled
os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ["HIPEXO_TEST_CACHE_DIR"]
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.5"

import jax  # noqa: E402
import pytest  # noqa: E402

import hipexo_jax  # noqa: E402,F401  (quiet mjx import)
from hipexo_jax.core import runtime  # noqa: E402
from hipexo_jax.people import subjects

runtime.enable_compilation_cache(os.environ["HIPEXO_CACHE_DIR"])

if os.environ.get("PYTEST_XDIST_WORKER"):
  # Each pytest-xdist worker gets its share of the cores, as a cluster worker does
  # (`cluster.worker_env`; read when XLA's backend starts, which importing the package does not):
  # 2 workers on the 2-core CI machine otherwise run 2 × 2 XLA threads, and the default suite took
  # 208 s against 183 s with the share (set through $XLA_FLAGS; 2026-12-24, docs/measurements.md).
  from hipexo_jax.study import cluster as _cluster
  _n = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
  for _k, _v in _cluster.worker_env(max(1, (os.cpu_count() or 1) // _n)).items():
    if _k != "HIPEXO_WORKERS":  # the cluster tests start clusters of their own
      os.environ[_k] = _v


def pytest_collection_modifyitems(items):
  """The tests that run the suite's 4-lane protocol loop (`short.SHORT`) go to one pytest-xdist
  worker and those of its fixed-mode shape (`short.simulate`) to another (`--dist loadgroup`), so
  that each compiles once; the others are shared out one by one."""
  for item in items:
    for name in ("p1", "sim"):
      if item.get_closest_marker(name):
        item.add_marker(pytest.mark.xdist_group(name))


@pytest.fixture
def strict_dtypes():
  """JAX's strict dtype promotion while the test traces: mixed-dtype arithmetic must be explicit.
  Used by the tests of the learners and the protocol logic (no physics); MJX's own step mixes
  Python floats with booleans, so it cannot hold where `mjx.step` is traced."""
  with jax.numpy_dtype_promotion("strict"):
    yield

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
