"""The one wrapper of every command (the CLI's and the study scripts'): expected failures as one
line and their exit code (`core.errors`), Ctrl-C as exit 130 with finished chunks kept."""

import os
import sys
import traceback

from hipexo_jax.core import interrupt
from hipexo_jax.core.errors import (EXIT_BAD_INPUT, EXIT_CLUSTER, EXIT_INTERRUPTED, EXIT_LOCKED, EXIT_OUTPUT,
                                    ClusterError, Locked, OutputError)


def guarded(fn, prog: str) -> int:
  """fn() with every expected failure as one line on stderr and its exit code. Ctrl-C is taken by
  the process's one handler (`interrupt.Interrupt`, also `Deferred`'s) for the whole call: outside
  a segment loop it raises at once, and if that KeyboardInterrupt is swallowed (it can land in a
  garbage-collector callback, whose exceptions Python only prints) the Ctrl-C stays pending, so
  the next segment loop, or the end of fn(), still exits 130 instead of running on; that
  KeyboardInterrupt is not printed (the error stays one line). Other unraisable exceptions go to
  the previous hook."""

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
    with interrupt.Handler():
      code = fn() or 0
      interrupt.STATE.raise_pending()
      return code
  except ValueError as e:
    return fail(f"error: {e}", EXIT_BAD_INPUT)
  except Locked as e:
    return fail(f"error: {e}", EXIT_LOCKED)
  except OutputError as e:
    return fail(f"error: {e}", EXIT_OUTPUT)
  except ClusterError as e:
    return fail(f"error: {e}; finished chunks are kept", EXIT_CLUSTER)
  except OSError as e:
    return fail(f"error: {e.filename or ''}: {e.strerror or e}; finished results are kept", EXIT_OUTPUT)
  except KeyboardInterrupt:
    interrupt.STATE.pending = False
    interrupt.settle()
    return fail("interrupted; finished chunks are kept, and a streamed run's finished subjects and walking lanes "
                "too (rerun the same command to resume)", EXIT_INTERRUPTED)
  finally:
    sys.unraisablehook = hook
