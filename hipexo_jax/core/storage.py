"""Writing results safely: atomic writes that leave no temporary file behind, output folders
checked before any computation, one writer per folder (`locked`), JSON that is always valid.

Every file hipexo_jax writes goes through `atomic_write`: a temporary file next to the target,
then `os.replace`, so a reader (or a resumed run) sees the old file or the new one, never half of
one; on a failure (a full disk, a lost permission) the temporary file is removed and the error
names the path. `check_out_dir` is called by every command that writes, before it builds
anything: the folder (or its nearest existing parent) must be a writable directory with at least
`HIPEXO_MIN_FREE_MB` (default 50) MB free.
"""

import contextlib
import fcntl
import hashlib
import json
import math
import os
import pathlib
import shutil
import time

import numpy as np

from hipexo_jax.core.errors import Locked, OutputError
from hipexo_jax.core.validation import Range


def checksum(data: dict) -> str:
  """SHA-256 of a dict of arrays (names, dtypes, shapes and bytes, in name order): a chunk file's,
  a kept row's, a saved in-flight state's."""
  h = hashlib.sha256()
  for k in sorted(data):
    a = np.ascontiguousarray(data[k])
    h.update(f"{k}|{a.dtype.str}|{a.shape}|".encode())
    h.update(a.tobytes())
  return h.hexdigest()


def atomic_write(path, write) -> pathlib.Path:
  """`write(tmp)` then `os.replace(tmp, path)`; on any failure the temporary file is removed and
  an OSError becomes an OutputError naming the path and the cause."""
  path = pathlib.Path(path)
  tmp = path.with_name(path.name + f".tmp{os.getpid()}")
  try:
    write(tmp)
    os.replace(tmp, path)
  except BaseException as e:
    try:
      tmp.unlink()
    except OSError:
      pass
    if isinstance(e, OSError):
      why = " ".join(str(e.strerror or e).split())  # one line, whatever the library's message
      raise OutputError(f"{path}: could not be written ({why}); finished results are kept") from None
    raise
  return path


def check_out_dir(path, min_free_mb: float | None = None) -> pathlib.Path:
  """The output folder `path` can be written: it is a directory or can be made one (nothing on
  its way is a regular file), its nearest existing folder is writable and has `min_free_mb` free.
  Creates nothing."""
  path = pathlib.Path(path)
  if min_free_mb is None:
    min_free_mb = float(os.environ.get("HIPEXO_MIN_FREE_MB", "50"))
  p = path
  while not p.exists():
    if p.parent == p:
      break
    p = p.parent
  if p.exists() and not p.is_dir():
    raise OutputError(f"out={str(path)!r} cannot be written: {p} is a file, not a folder")
  if not os.access(p, os.W_OK | os.X_OK):
    raise OutputError(f"out={str(path)!r} cannot be written: no permission to write in {p}")
  free = shutil.disk_usage(p).free / 2 ** 20
  if free < min_free_mb:
    raise OutputError(f"out={str(path)!r} cannot be written: {free:.0f} MB free on its disk, "
                      f"{min_free_mb:.0f} MB needed (HIPEXO_MIN_FREE_MB)")
  return path


@contextlib.contextmanager
def locked(out: pathlib.Path):
  """One writer at a time: an exclusive lock on `out/.lock` (released when the process ends, even
  by SIGKILL); a second writer is refused at once, naming the holder's pid, or, with
  `$HIPEXO_LOCK_WAIT` = S seconds, waits up to S s for the holder to finish. The lock file is
  removed when its holder leaves the block (a crash's file stays, and holds nothing: the lock is
  the kernel's, not the file's)."""
  out = pathlib.Path(out)
  out.mkdir(parents=True, exist_ok=True)
  raw = os.environ.get("HIPEXO_LOCK_WAIT") or "0"
  try:
    wait_s = float(raw)
  except ValueError:
    wait_s = math.nan
  Range(0.0, 7 * 86400.0)("HIPEXO_LOCK_WAIT", wait_s)  # seconds
  path = out / ".lock"
  while True:
    f = open(path, "a+")
    deadline = time.monotonic() + wait_s
    try:
      while True:
        try:
          fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
          break
        except BlockingIOError:
          if time.monotonic() < deadline:
            time.sleep(min(1.0, max(0.0, deadline - time.monotonic())))
            continue
          f.seek(0)
          holder = f.read().strip() or "?"
          waited = f" after waiting {wait_s:g} s" if wait_s else ""
          raise Locked(f"out={str(out)!r}: another run (pid {holder}) is writing into this folder{waited}; wait for "
                       "it (HIPEXO_LOCK_WAIT=seconds waits) or use another folder") from None
      # The holder before us may have removed the file after we opened it: then our lock is on a
      # file no one else will open; take the one at the path again.
      if not path.exists() or os.stat(path).st_ino != os.fstat(f.fileno()).st_ino:
        f.close()
        continue
    except BaseException:
      f.close()
      raise
    break
  try:
    f.seek(0)
    f.truncate()
    f.write(str(os.getpid()))
    f.flush()
    yield
  finally:
    try:
      path.unlink()
    except OSError:
      pass
    f.close()


def json_safe(obj):
  """NaN/inf → None, tuples → lists, NumPy scalars → Python numbers, recursively."""
  if isinstance(obj, dict):
    return {str(k): json_safe(v) for k, v in obj.items()}
  if isinstance(obj, (list, tuple)):
    return [json_safe(v) for v in obj]
  if isinstance(obj, (np.floating, float)):
    return float(obj) if np.isfinite(obj) else None
  if isinstance(obj, np.integer):
    return int(obj)
  return obj


def write_json(path, obj) -> pathlib.Path:
  """Writes `json_safe(obj)` to `path` atomically (a temporary file, then os.replace)."""
  text = json.dumps(json_safe(obj), indent=1) + "\n"
  return atomic_write(path, lambda p: p.write_text(text))
