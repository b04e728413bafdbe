"""The environment a run records and uses: its provenance (git commit) and JAX's persistent
compilation cache."""

import functools
import os
import pathlib
import subprocess

VERSION = "0.1.0"  # the package's version (`hipexo_jax.__version__`); part of every chunk's fingerprint


def git_commit() -> str:
  """HEAD of the package's checkout when this process first asked (so a long run that outlives a
  commit is labelled with the code it ran), with "+dirty" when tracked files differed from it."""
  global _COMMIT
  if _COMMIT is None:
    _COMMIT = _read_commit()
  return _COMMIT


_COMMIT = None


def provenance(argv) -> dict:
  """What a script's result file records of its run: the command (`argv`, as `sys.argv`), the
  commit (`git_commit`), the machine (host name and JAX's backend) and the UTC date."""
  import platform
  import time
  import jax
  return {"command": "python " + " ".join(argv), "git_commit": git_commit(),
          "machine": f"{platform.node()}, {jax.default_backend()}", "date": time.strftime("%Y-%m-%d", time.gmtime())}


def _read_commit() -> str:
  here = pathlib.Path(__file__).parent
  try:
    git = lambda *a: subprocess.run(["git", *a], capture_output=True, text=True, cwd=here, timeout=10).stdout
    head = git("rev-parse", "HEAD").strip()
    if not head:
      return "unknown"
    return head + ("+dirty" if git("status", "--porcelain", "--untracked-files=no").strip() else "")
  except (OSError, subprocess.SubprocessError):
    return "unknown"


HOST_DEVICES_ENV = "HIPEXO_HOST_DEVICES"


def host_devices() -> int:
  """XLA host (CPU) devices to ask for: $HIPEXO_HOST_DEVICES if set, else 1."""
  return env_count(HOST_DEVICES_ENV, 1, " (1: one CPU device)")


def env_count(name: str, default: int, note: str = "") -> int:
  """$`name` as an integer >= 1 (`default` when unset or empty), else a one-line error."""
  v = os.environ.get(name, "").strip()
  if not v:
    return default
  try:
    n = int(v)
  except ValueError:
    n = 0
  if n < 1:
    raise ValueError(f"{name}={v!r} is not allowed: must be an integer >= 1{note}")
  return n


def use_host_cores():
  """Before JAX starts: $HIPEXO_HOST_DEVICES XLA CPU devices (`host_devices`; e.g. one per core),
  so that on a CPU the batch's subject axis is split over them like over GPUs (`sharding.py`;
  results are bit-identical: tests/test_sharding.py). XLA's CPU client runs one device's vmapped
  loop on about one core; on the 2-core CPU two devices run the LSPI main job 1.8x faster. Off by
  default: with 2 host devices and 2 or more subjects per device, the Bayesian-optimization
  personalizer's loop never finishes (docs/throughput.md). Does nothing when JAX is already
  imported, when XLA_FLAGS already names a host device count, or under HIPEXO_DISTRIBUTED=1.
  Raises ValueError on a bad $HIPEXO_HOST_DEVICES."""
  import sys
  n = host_devices()
  flags = os.environ.get("XLA_FLAGS", "")
  if (
    "jax" in sys.modules
    or "xla_force_host_platform_device_count" in flags
    or os.environ.get("HIPEXO_DISTRIBUTED") == "1"
  ):
    return
  if n > 1:
    os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()


# The walker's width invariance on a CPU (docs/walker.md): its loop's multiply-adds are contracted into
# fused multiply-adds differently at different loop widths, so a walk's last bits (and, the walk
# being chaotic, its outcome) depended on how many lanes ran beside it. Without AVX2 (so without
# FMA) for the whole process, the same walk is the same at 2, 3, 5, 8, 13 and 32 lanes; 1 lane still
# differs, so the walker's batches are then padded to 2 (`walker_width_invariant`). The ISA is the
# process's (XLA reads $XLA_FLAGS when its CPU backend starts; a per-program option does not carry
# it), and it would move the tracked human's committed bits, so it is the walker's opt-in.
WALKER_ISA_FLAG = "--xla_cpu_max_isa=AVX"


def walker_width_invariant() -> bool:
  """Whether this process's walker loops give a lane the same bits at any width of 2 or more: on a
  CPU, with `WALKER_ISA_FLAG` in $XLA_FLAGS (set before JAX's backend started). Then the walker's
  loops compact like the tracked human's and its 1-lane batches are padded to 2. Elsewhere False
  (on a GPU the walker's width invariance is not measured), and False where Eigen runs on one
  thread (`--xla_cpu_multi_thread_eigen=false`, as a one-thread cluster worker's and the test
  suite's workers): there the same walk at 64 lanes differed from 1 and 2 lanes even without FMA
  (measured; a dot of the loop taken by Eigen's matrix product at that width, not yet found)."""
  import jax
  flags = os.environ.get("XLA_FLAGS", "").split()
  return (jax.default_backend() == "cpu" and WALKER_ISA_FLAG in flags
          and "--xla_cpu_multi_thread_eigen=false" not in flags)


# The XLA:CPU options every program of the package is compiled with (`jit`).
CPU_COMPILER_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}


def jit(fun=None, **kwargs):
  """`jax.jit` that compiles with `CPU_COMPILER_OPTIONS` when the default backend is the CPU (decided
  at the first call, so importing the package starts no backend), for every compiled program of
  the package: a subject's arithmetic must not depend on how many lanes run beside it.

  Why: XLA:CPU (jaxlib 0.10) hands a dot to YNNPACK's kernels when a cost model of its size says
  so, and vmapping over subjects makes the batch a dot's M dimension (a shared model matrix times
  every lane's vector). Past some lane count a dot moves from XLA's own emitter to YNNPACK, whose
  kernels round differently: measured, 4 such dots in a 32-lane protocol loop and 12 in a 160-lane
  one, and the same subjects' zero-torque η 1-3 ulp apart (25 of 32), a 0.5 s trace's sensor
  torques too. With YNNPACK fusion off (an empty list) every dot is XLA's own at any size and the
  lanes are bit-identical (tests/test_sim.py); `hipexo bench`'s full stack ran faster with it on the
  2-core CPU (docs/throughput.md). On a GPU the programs compile as plain `jax.jit` ones."""
  if fun is None:
    return lambda f: jit(f, **kwargs)
  return _Jit(fun, kwargs)


class _Jit:
  """A `jit` function: the `jax.jit` one, built at the first call or `lower`."""

  def __init__(self, fun, kwargs):
    functools.update_wrapper(self, fun)
    self._fun, self._kwargs, self._jitted, self._nested = fun, kwargs, None, None

  def _get(self):
    if self._jitted is None:
      import jax
      opts = CPU_COMPILER_OPTIONS if jax.default_backend() == "cpu" else None
      self._jitted = jax.jit(self._fun, compiler_options=opts, **self._kwargs)
    return self._jitted

  def __call__(self, *args, **kwargs):
    import jax
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((args, kwargs))):
      # Inside another jit (e.g. `bench.protocol_fn`): JAX refuses compiler options on a nested
      # jit, and the outer program's options apply to all of it anyway.
      if self._nested is None:
        self._nested = jax.jit(self._fun, **self._kwargs)
      return self._nested(*args, **kwargs)
    return self._get()(*args, **kwargs)

  def lower(self, *args, **kwargs):
    return self._get().lower(*args, **kwargs)

  def cache_size(self) -> int:
    """How many programs this function has compiled (one per static argument and shape)."""
    return self._get()._cache_size()


def cache_dir() -> str | None:
  """JAX's persistent compilation cache: $HIPEXO_CACHE_DIR if set ('' disables it), else
  $XDG_CACHE_HOME/hipexo_jax/jax, else ~/.cache/hipexo_jax/jax."""
  if "HIPEXO_CACHE_DIR" in os.environ:
    return os.environ["HIPEXO_CACHE_DIR"] or None
  base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
  return os.path.join(base, "hipexo_jax", "jax")


def enable_compilation_cache(path: str | None = None):
  """Turns JAX's persistent compilation cache on in `path` (default `cache_dir()`; None: off)."""
  path = path or cache_dir()
  if path:
    import jax
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
