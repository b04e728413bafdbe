"""The environment a run records and uses: its provenance (git commit) and JAX's persistent
compilation cache."""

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
  """fn() with every expected failure as one line on stderr and its exit code (above)."""
  import os
  import sys
  import traceback
  from hipexo_jax import storage, study

  def fail(line, code):
    if os.environ.get("HIPEXO_DEBUG"):
      traceback.print_exc()
    print(f"{prog}: {line}", file=sys.stderr)
    return code
  try:
    return fn() or 0
  except ValueError as e:
    return fail(f"error: {e}", EXIT_BAD_INPUT)
  except study.Locked as e:
    return fail(f"error: {e}", EXIT_LOCKED)
  except storage.OutputError as e:
    return fail(f"error: {e}", EXIT_OUTPUT)
  except OSError as e:
    return fail(f"error: {e.filename or ''}: {e.strerror or e}; finished results are kept", EXIT_OUTPUT)
  except KeyboardInterrupt:
    settle()
    return fail("interrupted; finished chunks are kept (rerun the same command to resume)", EXIT_INTERRUPTED)


class Deferred:
  """Within `with Deferred() as intr:` a first Ctrl-C (SIGINT) is held until `intr.check()`, which
  raises KeyboardInterrupt; the segment loops call it after each segment's results are on the
  host, so the interrupt never lands inside JAX (whose dispatch has bare `except:` clauses that
  can swallow it) nor while a computation is in flight. A second Ctrl-C raises at once. Off the
  main thread it holds nothing (signals reach only the main thread)."""

  def __init__(self):
    self.hit = False
    self._prev = None

  def __enter__(self):
    import signal
    import threading
    if threading.current_thread() is threading.main_thread():
      self._prev = signal.getsignal(signal.SIGINT)
      signal.signal(signal.SIGINT, self._handler)
    return self

  def _handler(self, signum, frame):
    if self.hit:
      raise KeyboardInterrupt
    self.hit = True

  def check(self):
    if self.hit:
      self.hit = False  # delivered
      raise KeyboardInterrupt

  def __exit__(self, kind, value, tb):
    import signal
    if self._prev is not None:
      signal.signal(signal.SIGINT, self._prev)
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
