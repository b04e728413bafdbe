"""A study's chunk files: one folder, files written atomically, none trusted unchecked.

`ChunkStore(folder)` knows files, not studies: what it is told of a study is its manifest (a
plain table) and each chunk's fingerprint (`StudySpec.fingerprint`). Layout:

    folder/manifest.json                    the study the folder holds
    folder/chunks/chunk_NNNNN.npz           one finished chunk (arrays over its subjects)
    folder/chunks/pending/chunk_NNNNN/row_MMMMM.npz   a streamed run's finished subjects of an
                                            unfinished chunk (dropped once the chunk is written)
    folder/chunks/damaged/                  untrusted files, moved aside (never deleted)

Every file carries its chunk's fingerprint and a SHA-256 checksum of its arrays; one that is
unreadable, fails its checksum or belongs to another study is moved aside, named in one line on
stderr, and recomputed by the caller. A folder whose manifest.json is missing gets it back only if
its chunks' fingerprints are this study's, so finished chunks are never relabelled with another
config or seed. The caller holds the folder's lock (`core.storage.locked`) while it writes.
"""

import abc
import json
import os
import pathlib
import shutil
import sys
import time
import zipfile

import numpy as np

from hipexo_jax.core import runtime, storage

LEGACY = "legacy"  # the fingerprint given to a chunk from before fingerprints
checksum = storage.checksum  # a chunk's arrays' SHA-256


def savez(path, data: dict):
  """`np.savez` to `path`, flushed to the disk."""
  with open(path, "wb") as f:
    np.savez(f, **data)
    f.flush()
    os.fsync(f.fileno())


def read_chunk(path: pathlib.Path):
  """(arrays, problem): a chunk file's arrays with its fingerprint, or None and why it cannot be trusted."""
  try:
    with open(path, "rb") as f, np.load(f, allow_pickle=False) as z:
      data = {k: z[k] for k in z.files}  # zip checks each member's CRC-32 as it is read
  except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as e:
    return None, f"damaged (unreadable: {type(e).__name__}: {e})".replace("\n", " ")
  want = data.pop("_sha256", None)
  if want is None and "_fingerprint" not in data:
    # Written before chunks carried checksums (zip's own CRC-32 was checked on reading): trusted
    # only inside a folder whose manifest matches (`check_manifest` runs first).
    data["_fingerprint"] = np.array(LEGACY)
    return data, None
  if want is None or checksum(data) != str(want):
    return None, "damaged (checksum mismatch)"
  return data, None


class Store(abc.ABC):
  """What the execution layer (`study.execute`) writes a study's results through, and reads a
  resumed run's finished parts from: the interface of the study folder's `ChunkStore` and of a
  cluster worker's in-memory collector (`cluster._Collect`). Every `fingerprint` is the chunk's
  (`StudySpec.fingerprint`); what does not carry it is not this study's and is not returned."""

  @property
  @abc.abstractmethod
  def inflight_folder(self) -> pathlib.Path | None:
    """Where a streamed run keeps its walking lanes between calls (`stream.INFLIGHT` inside it);
    None: a store that keeps nothing on disk, whose stream starts afresh each time."""

  @abc.abstractmethod
  def pending_rows(self, index: int, fingerprint: str, n: int) -> list:
    """The `n` rows of unfinished chunk `index`: each a finished subject's arrays, or None."""

  @abc.abstractmethod
  def write_row(self, index: int, row: int, data: dict, fingerprint: str) -> None:
    """Keeps one finished subject's row of unfinished chunk `index`."""

  @abc.abstractmethod
  def finish(self, index: int, data: dict, fingerprint: str) -> None:
    """Keeps chunk `index`'s arrays, all its subjects finished."""

  @abc.abstractmethod
  def own(self, index: int, fingerprint: str) -> dict | None:
    """The kept per-subject parameters of chunk `index`, or None (then they are computed)."""

  @abc.abstractmethod
  def write_own(self, index: int, data: dict, fingerprint: str) -> None:
    """Keeps the per-subject parameters of unfinished chunk `index`."""


class ChunkStore(Store):
  """The chunk files of one study folder (module docstring)."""

  def __init__(self, folder):
    self.folder = pathlib.Path(folder)
    self.chunks = self.folder / "chunks"

  @property
  def inflight_folder(self) -> pathlib.Path:
    return self.chunks

  def path(self, index: int) -> pathlib.Path:
    return self.chunks / f"chunk_{index:05d}.npz"

  def pending_dir(self, index: int) -> pathlib.Path:
    return self.chunks / "pending" / f"chunk_{index:05d}"

  def own_path(self, index: int) -> pathlib.Path:
    """The per-subject parameters of unfinished chunk `index` that cost a computation of their own
    (the oracle's measured landscapes: `execute.own_params_of_chunks`), kept until the chunk is written."""
    return self.chunks / "own" / f"chunk_{index:05d}.npz"

  # -- the manifest --------------------------------------------------------------------------

  def refuse_other(self, manifest: dict) -> bool:
    """Whether the folder has a manifest.json (raising if it is another study's)."""
    path = self.folder / "manifest.json"
    if not path.exists():
      return False
    if json.loads(path.read_text()) != manifest:
      raise ValueError(f"out={str(self.folder)!r} is not allowed: it holds a different study (manifest.json "
                       "differs); use another folder")
    return True

  def open(self, manifest: dict, fingerprint):
    """Makes the folder this study's: its manifest.json is this one, or is written, but only if
    every chunk already there is this study's (`fingerprint(index)`)."""
    self.chunks.mkdir(parents=True, exist_ok=True)
    if self.refuse_other(manifest):
      return
    for c in sorted(self.chunks.glob("chunk_*.npz")):
      data, problem = read_chunk(c)
      if data is None or str(data["_fingerprint"]) != fingerprint(int(c.stem.split("_")[1])):
        raise ValueError(f"out={str(self.folder)!r} is not allowed: manifest.json is missing and {c.name} is not "
                         f"this study's ({problem or 'fingerprint differs'}); use another folder")
    storage.atomic_write(self.folder / "manifest.json", lambda p: p.write_text(json.dumps(manifest, indent=1)))

  # -- reading -------------------------------------------------------------------------------

  def verified(self, index: int, fingerprint: str) -> bool:
    """Whether chunk `index` exists and is this study's, intact; a damaged or foreign one is moved
    to chunks/damaged/ and named on stderr (the caller recomputes it)."""
    path = self.path(index)
    if not path.exists():
      return False
    data, problem = read_chunk(path)
    if data is not None and str(data["_fingerprint"]) not in (fingerprint, LEGACY):
      problem = "from another study or version (fingerprint differs)"
    if problem is None:
      return True
    self.move_aside(path, problem)
    return False

  def finished_prefix(self, n_chunks: int, fingerprint) -> int:
    """How many leading chunks are finished, intact and this study's (a run may be writing the
    others). Read only: nothing is moved, written or recomputed."""
    k = 0
    for i in range(n_chunks):
      c = self.path(i)
      data, _ = read_chunk(c) if c.exists() else (None, None)
      if data is None or str(data["_fingerprint"]) != fingerprint(i):
        break
      k += 1
    return k

  def load(self, n_chunks: int, fingerprint) -> tuple[list, set]:
    """The arrays of chunks 0..n_chunks-1 (without their fingerprints) and the commits that
    computed them; a chunk that is missing, damaged or another study's is refused in one line."""
    parts, commits = [], set()
    for i in range(n_chunks):
      path = self.path(i)
      data, problem = read_chunk(path)
      if data is None or str(data["_fingerprint"]) not in (fingerprint(i), LEGACY):
        raise ValueError(f"out={str(self.folder)!r} is not allowed: {path.name}: {problem or 'another study'}; "
                         "rerun the study to recompute it")
      data.pop("_fingerprint")
      commits.add(str(data.pop("_git_commit", "unknown (a chunk from before chunks recorded it)")))
      parts.append(data)
    return parts, commits

  def pending_rows(self, index: int, fingerprint: str, n: int) -> list:
    """The finished subjects' rows of chunk `index` kept by a streamed run that stopped before the
    chunk's last subject finished (None where a row is missing); a damaged row, or another
    study's, is moved aside (the caller recomputes it)."""
    rows = [None] * n
    d = self.pending_dir(index)
    for path in sorted(d.glob("row_*.npz")) if d.exists() else ():
      data, problem = read_chunk(path)
      j = int(path.stem.split("_")[1])
      if data is not None and (str(data["_fingerprint"]) != fingerprint or j >= n):
        problem = "from another study or version (fingerprint differs)"
      if problem is not None:
        self.move_aside(path, problem)
        continue
      rows[j] = {k: v for k, v in data.items() if not k.startswith("_")}
    return rows

  # -- writing -------------------------------------------------------------------------------

  @staticmethod
  def _write(path: pathlib.Path, data: dict, fingerprint: str):
    data = {**data, "_fingerprint": np.array(fingerprint), "_git_commit": np.array(runtime.git_commit())}
    data["_sha256"] = np.array(checksum(data))
    storage.atomic_write(path, lambda p: savez(p, data))

  def write_row(self, index: int, row: int, data: dict, fingerprint: str):
    """Keeps one finished subject's row of unfinished chunk `index` (a streamed run)."""
    d = self.pending_dir(index)
    d.mkdir(parents=True, exist_ok=True)
    self._write(d / f"row_{row:05d}.npz", data, fingerprint)

  def finish(self, index: int, data: dict, fingerprint: str):
    """Writes chunk `index`'s file; the rows and parameters a streamed run kept for it are then dropped."""
    self._write(self.path(index), data, fingerprint)
    shutil.rmtree(self.pending_dir(index), ignore_errors=True)
    self.own_path(index).unlink(missing_ok=True)

  def write_own(self, index: int, data: dict, fingerprint: str):
    """Keeps the per-subject parameters of unfinished chunk `index` (`own_path`)."""
    self.own_path(index).parent.mkdir(parents=True, exist_ok=True)
    self._write(self.own_path(index), data, fingerprint)

  def own(self, index: int, fingerprint: str) -> dict | None:
    """The kept per-subject parameters of chunk `index` if intact and this study's; a damaged or
    foreign file is moved aside (the caller recomputes them)."""
    path = self.own_path(index)
    if not path.exists():
      return None
    data, problem = read_chunk(path)
    if data is not None and str(data["_fingerprint"]) != fingerprint:
      problem = "from another study or version (fingerprint differs)"
    if problem is not None:
      self.move_aside(path, problem)
      return None
    return {k: v for k, v in data.items() if not k.startswith("_")}

  def move_aside(self, path: pathlib.Path, problem: str):
    """Moves an untrusted file into chunks/damaged/ (named on stderr, with why)."""
    aside = self.chunks / "damaged"
    aside.mkdir(parents=True, exist_ok=True)
    dest = aside / f"{path.name}.{time.strftime('%Y%m%dT%H%M%S')}.{os.getpid()}"
    os.replace(path, dest)
    print(f"hipexo: {path}: {problem}; moved to {dest}, recomputing", file=sys.stderr)
