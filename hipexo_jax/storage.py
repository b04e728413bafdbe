"""Writing results safely: atomic writes that leave no temporary file behind, and output folders
checked before any computation.

Every file hipexo_jax writes goes through `atomic_write`: a temporary file next to the target,
then `os.replace`, so a reader (or a resumed run) sees the old file or the new one, never half of
one; on a failure (a full disk, a lost permission) the temporary file is removed and the error
names the path. `check_out_dir` is called by every command that writes, before it builds
anything: the folder (or its nearest existing parent) must be a writable directory with at least
`HIPEXO_MIN_FREE_MB` (default 50) MB free.
"""

import os
import pathlib
import shutil


class OutputError(RuntimeError):
  """An output path that cannot be written (wrong type, permissions, space): one line, exit 4."""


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
      raise OutputError(f"{path}: could not be written ({e.strerror or e}); finished results are kept") from None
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
