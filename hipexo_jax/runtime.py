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
    return fail("interrupted; finished chunks are kept (rerun the same command to resume)", EXIT_INTERRUPTED)
