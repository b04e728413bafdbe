"""The environment a run records and uses: its provenance (git commit) and JAX's persistent
compilation cache."""

import functools
import os
import pathlib
import subprocess


def git_commit() -> str:
  """HEAD of the package's checkout when this process first asked (so a long run that outlives a
  commit is labelled with the code it ran), with "+dirty" when tracked files differed from it."""
  global _COMMIT
  if _COMMIT is None:
    _COMMIT = _read_commit()
  return _COMMIT


_COMMIT = None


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
  v = os.environ.get(HOST_DEVICES_ENV, "").strip()
  if not v:
    return 1
  try:
    n = int(v)
  except ValueError:
    n = 0
  if n < 1:
    raise ValueError(f"{HOST_DEVICES_ENV}={v!r} is not allowed: must be an integer >= 1 (1: one CPU device)")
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
  if "jax" in sys.modules or "xla_force_host_platform_device_count" in flags or os.environ.get("HIPEXO_DISTRIBUTED") == "1":
    return
  if n > 1:
    os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()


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


# Exit codes of the CLI and the study scripts: 0 done; 2 bad input (nothing was built or
# written); 3 the output folder is locked by another run (nothing was written); 4 an output path
# that cannot be written (checked before any work; mid-run: finished chunks are kept, no
# temporary file is left); 130 interrupted (Ctrl-C; finished chunks are kept). Errors are one
# line; HIPEXO_DEBUG=1 shows the traceback too.
EXIT_BAD_INPUT, EXIT_LOCKED, EXIT_OUTPUT, EXIT_INTERRUPTED = 2, 3, 4, 130


def guarded(fn, prog: str) -> int:
  """fn() with every expected failure as one line on stderr and its exit code (above). Ctrl-C is
  taken by the process's one handler (`_Interrupt`, also `Deferred`'s) for the whole call: outside a segment loop it raises at once, and
  if that KeyboardInterrupt is swallowed (it can land in a garbage-collector callback, whose
  exceptions Python only prints) the Ctrl-C stays pending, so the next segment loop, or the end
  of fn(), still exits 130 instead of running on; that KeyboardInterrupt is not printed (the
  error stays one line). Other unraisable exceptions go to the previous hook."""
  import os
  import sys
  import traceback
  from hipexo_jax import storage, study

  def fail(line, code):
    if os.environ.get("HIPEXO_DEBUG"):
      traceback.print_exc()
    print(f"{prog}: {line}", file=sys.stderr)
    return code

  def unraisable(u, prev=sys.unraisablehook):
    if not isinstance(u.exc_value, KeyboardInterrupt):  # a swallowed Ctrl-C is kept pending: not printed
      prev(u)
  hook, sys.unraisablehook = sys.unraisablehook, unraisable
  try:
    with _Handler():
      code = fn() or 0
      _INTERRUPT.raise_pending()
      return code
  except ValueError as e:
    return fail(f"error: {e}", EXIT_BAD_INPUT)
  except study.Locked as e:
    return fail(f"error: {e}", EXIT_LOCKED)
  except storage.OutputError as e:
    return fail(f"error: {e}", EXIT_OUTPUT)
  except OSError as e:
    return fail(f"error: {e.filename or ''}: {e.strerror or e}; finished results are kept", EXIT_OUTPUT)
  except KeyboardInterrupt:
    _INTERRUPT.pending = False
    settle()
    return fail("interrupted; finished chunks are kept (rerun the same command to resume)", EXIT_INTERRUPTED)
  finally:
    sys.unraisablehook = hook


class _Interrupt:
  """The process's one Ctrl-C state: `pending` until a KeyboardInterrupt is raised for it;
  `held` counts the open `Deferred` blocks (inside one the first Ctrl-C waits for a check)."""

  def __init__(self):
    self.pending = False
    self.held = 0

  def on_sigint(self, signum, frame):
    now = self.pending or not self.held  # a second Ctrl-C, or none held: raise at once
    self.pending = True  # until a KeyboardInterrupt for it leaves a Deferred block or guarded takes it
    if now:
      raise KeyboardInterrupt

  def raise_pending(self):
    if self.pending:
      self.pending = False
      raise KeyboardInterrupt


_INTERRUPT = _Interrupt()


class _Handler:
  """Installs `_INTERRUPT.on_sigint` as SIGINT's handler (main thread only: signals reach only the
  main thread) unless it is already installed, and restores the previous one on exit."""

  def __enter__(self):
    import signal
    import threading
    self._prev = None
    if threading.current_thread() is threading.main_thread():
      prev = signal.getsignal(signal.SIGINT)
      if prev != _INTERRUPT.on_sigint:
        self._prev = prev
        signal.signal(signal.SIGINT, _INTERRUPT.on_sigint)
    return self

  def __exit__(self, kind, value, tb):
    import signal
    if self._prev is not None:
      signal.signal(signal.SIGINT, self._prev)
    return False


class Deferred:
  """Within `with Deferred() as intr:` a first Ctrl-C (SIGINT) is held until `intr.check()`, which
  raises KeyboardInterrupt; the segment loops call it after each segment's results are on the
  host, so the interrupt never lands inside JAX (whose dispatch has bare `except:` clauses that
  can swallow it) nor while a computation is in flight. A second Ctrl-C raises at once. A Ctrl-C
  still pending from outside the block (see `guarded`) is raised on entry. Off the main thread it
  holds nothing (signals reach only the main thread)."""

  def __enter__(self):
    self._handler = _Handler().__enter__()
    _INTERRUPT.held += 1
    try:
      _INTERRUPT.raise_pending()
    except KeyboardInterrupt:
      self._leave()
      raise
    return self

  def _leave(self):
    _INTERRUPT.held -= 1
    self._handler.__exit__(None, None, None)

  @property
  def hit(self) -> bool:
    """A Ctrl-C is held, not yet raised."""
    return _INTERRUPT.pending

  @staticmethod
  def check():
    _INTERRUPT.raise_pending()

  def __exit__(self, kind, value, tb):
    self._leave()
    if kind is not None and issubclass(kind, KeyboardInterrupt):
      _INTERRUPT.pending = False  # delivered: it leaves the block
    if kind is None:
      self.check()  # a Ctrl-C during the last segment: raised now, outside
    return False


def settle():
  """Waits for every computation still in flight (a Ctrl-C lands between dispatch and result):
  exiting while XLA's threads still run one crashed the interpreter's teardown (SIGSEGV)."""
  import sys
  if "jax" not in sys.modules:
    return
  import jax
  for a in jax.live_arrays():
    try:
      a.block_until_ready()
    except Exception:  # a deleted or failed buffer: nothing left to wait for
      pass
