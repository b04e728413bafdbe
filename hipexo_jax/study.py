"""Resumable population studies: fixed-shape chunks, atomic per-chunk files, one dataset.

`run_study(spec, out_dir)` runs the protocol for `spec.subjects` subjects of a preset population
in chunks of `spec.chunk_size` (the last chunk padded, so every chunk has one compiled shape).
Each finished chunk is written atomically (`chunks/chunk_NNNNN.npz`, via a temporary file and
`os.replace`), so a killed run loses at most the chunk in flight; a rerun into the same folder
checks that the folder holds the same study (`manifest.json`) and skips finished chunks. Subject
i always uses PRNG stream fold_in(key(seed), i), so the dataset does not depend on the chunk
size or on interruptions. At the end the chunks are joined into `study.nc`, a self-describing
xarray dataset over (subject, action update), with the config, seed, package version and git
commit as attributes.

A damaged chunk is never trusted: every chunk file carries its fingerprint (a hash of the study's
manifest, its chunk index and the package version) and a SHA-256 checksum of its arrays. On resume
and before assembly each chunk is verified; one that is unreadable, fails its checksum or belongs
to another study is moved aside to `chunks/damaged/` (never deleted), named in one line on
stderr, and recomputed. A folder whose `manifest.json` is missing gets it back only if its chunks'
fingerprints are this study's; otherwise the run is refused, so that old chunks are never
relabelled with another config or seed.
"""

import contextlib
import dataclasses
import fcntl
import hashlib
import json
import math
import os
import pathlib
import shutil
import sys
import time
import zipfile

import numpy as np

import hipexo_jax
from hipexo_jax import batch, failures, limits, personalizers, population, storage, trials
from hipexo_jax import progress as progress_lib
from hipexo_jax.protocol import ProtocolConfig
from hipexo_jax.runtime import git_commit
from hipexo_jax.validation import SEED_MAX, Integer, OneOf, Range, check_fields, field

# Kept per subject: these, the cycle metrics (`assisted_*`, `zero_torque_*`) and every scalar the
# personalizer reports (e.g. LSPI's policy-update counts).
PER_SUBJECT = ("converged", "action_updates", "assisted_time_s", "t_peak", "t_offset", "eta_final", "sim_time_s")
PER_UPDATE = ("rec_time_s", "rec_eta", "rec_x", "rec_t_peak", "rec_t_offset")
METRICS = tuple(f"{part}_{k}" for part in ("assisted", "zero_torque")
                for k in ("eta", "peak_positive_power_w", "human_effort_nm"))


@dataclasses.dataclass(frozen=True)
class StudySpec:
  """A population and the protocol to run on it (each field with its allowed values)."""
  preset: str = field(limits.STUDY["preset"], OneOf(population.PRESETS))
  subjects: int = field(limits.STUDY["subjects"], Integer(1))
  seed: int = field(limits.STUDY["seed"], Integer(0, SEED_MAX))
  chunk_size: int = field(limits.STUDY["chunk_size"], Integer(1))  # subjects per compiled chunk (each written atomically)
  adaptation: str = field("mixed", OneOf(population.ADAPTATION))  # "mixed": sampled per subject
  event_time_s: float = math.inf  # a treadmill-speed / load change for everyone (inf: none)
  event_speed_factor: float = 1.0
  event_load_kg: float = 0.0
  protocol: ProtocolConfig = ProtocolConfig()

  def __post_init__(self):
    check_fields(self)
    population.check(self.preset, self.adaptation, self.event)  # the event's fields, as a Subject's

  @property
  def event(self) -> dict:
    return {k: getattr(self, k) for k in population.EVENT_FIELDS}

  def manifest(self) -> dict:
    return {"preset": self.preset, "subjects": self.subjects, "seed": self.seed,
            "adaptation": self.adaptation, **{k: str(v) for k, v in self.event.items()},
            "protocol": self.protocol.as_dict(),
            "chunk_size": self.chunk_size}


def _atomic_write_bytes(path: pathlib.Path, write):
  storage.atomic_write(path, write)


def _savez(path, data):
  with open(path, "wb") as f:
    np.savez(f, **data)
    f.flush()
    os.fsync(f.fileno())


class Locked(RuntimeError):
  """Another process is writing into the study folder (its pid in the message)."""


@contextlib.contextmanager
def locked(out: pathlib.Path):
  """One writer at a time: an exclusive lock on `out/.lock` (released when the process ends, even
  by SIGKILL); a second writer is refused at once, naming the holder's pid, or, with
  `$HIPEXO_LOCK_WAIT` = S seconds, waits up to S s for the holder to finish."""
  out.mkdir(parents=True, exist_ok=True)
  raw = os.environ.get("HIPEXO_LOCK_WAIT") or "0"
  try:
    wait_s = float(raw)
  except ValueError:
    wait_s = math.nan
  Range(0.0, 7 * 86400.0)("HIPEXO_LOCK_WAIT", wait_s)  # seconds
  f = open(out / ".lock", "a+")
  try:
    deadline = time.monotonic() + wait_s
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
    f.seek(0)
    f.truncate()
    f.write(str(os.getpid()))
    f.flush()
    yield
  finally:
    f.close()


def fingerprint(spec: StudySpec, index: int) -> str:
  """Which study and chunk a chunk file belongs to: SHA-256 of the manifest, index and version."""
  text = json.dumps({"manifest": json.loads(json.dumps(spec.manifest())), "chunk": index,
                     "version": hipexo_jax.__version__}, sort_keys=True)
  return hashlib.sha256(text.encode()).hexdigest()


def _checksum(data: dict) -> str:
  h = hashlib.sha256()
  for k in sorted(data):
    a = np.ascontiguousarray(data[k])
    h.update(f"{k}|{a.dtype.str}|{a.shape}|".encode())
    h.update(a.tobytes())
  return h.hexdigest()


def digest(ds) -> str:
  """SHA-256 of a study dataset's content, as it reads back from its NetCDF file: every variable
  and coordinate (name, dims, shape, values; numbers as float64 with one NaN, text as UTF-8, so the
  file's narrower dtypes and its string encoding give the same digest) and every attribute but
  `data_sha256` itself. Stored as that attribute by `assemble`; checked by `stored`."""
  h = hashlib.sha256()
  for kind, names in (("var", sorted(ds.data_vars)), ("coord", sorted(ds.coords))):
    for k in names:
      a = np.asarray(ds[k].values)
      h.update(f"{kind}|{k}|{ds[k].dims}|{a.shape}|".encode())
      if a.dtype.kind in "OUS":
        h.update("\x00".join(x.decode() if isinstance(x, bytes) else str(x) for x in a.ravel()).encode())
      else:
        f = np.ascontiguousarray(a, dtype=np.float64)
        h.update(np.where(np.isnan(f), np.nan, f).tobytes())
  for k in sorted(ds.attrs):
    if k != "data_sha256":
      h.update(f"attr|{k}|{ds.attrs[k]}|".encode())
  return h.hexdigest()


LEGACY = "legacy"  # the fingerprint given to a chunk from before fingerprints


def _matches(data, spec, index) -> bool:
  return str(data["_fingerprint"]) in (fingerprint(spec, index), LEGACY)


def _write_chunk(path: pathlib.Path, data: dict, spec: StudySpec, index: int):
  data = {**data, "_fingerprint": np.array(fingerprint(spec, index)), "_git_commit": np.array(git_commit())}
  data["_sha256"] = np.array(_checksum(data))
  _atomic_write_bytes(path, lambda p: _savez(p, data))


def read_chunk(path: pathlib.Path):
  """(arrays, problem): a chunk's arrays with its fingerprint, or None and why it cannot be trusted."""
  try:
    with open(path, "rb") as f, np.load(f, allow_pickle=False) as z:
      data = {k: z[k] for k in z.files}  # zip checks each member's CRC-32 as it is read
  except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as e:
    return None, f"damaged (unreadable: {type(e).__name__}: {e})".replace("\n", " ")
  want = data.pop("_sha256", None)
  if want is None and "_fingerprint" not in data:
    # Written before chunks carried checksums (zip's own CRC-32 was checked on reading): trusted
    # only inside a folder whose manifest matches (`_check_manifest` runs first).
    data["_fingerprint"] = np.array(LEGACY)
    return data, None
  if want is None or _checksum(data) != str(want):
    return None, "damaged (checksum mismatch)"
  return data, None


def _verified(out: pathlib.Path, spec: StudySpec, index: int) -> bool:
  """Whether chunk `index` exists and is this study's, intact; a damaged or foreign one is moved
  to chunks/damaged/ and named on stderr (it will be recomputed)."""
  path = out / "chunks" / f"chunk_{index:05d}.npz"
  if not path.exists():
    return False
  data, problem = read_chunk(path)
  if data is not None and not _matches(data, spec, index):
    problem = "from another study or version (fingerprint differs)"
  if problem is None:
    return True
  _move_aside(path, out / "chunks" / "damaged", problem)
  return False


def _move_aside(path: pathlib.Path, aside: pathlib.Path, problem: str):
  """Moves an untrusted file into `aside` (named on stderr, with why); it will be recomputed."""
  aside.mkdir(parents=True, exist_ok=True)
  dest = aside / f"{path.name}.{time.strftime('%Y%m%dT%H%M%S')}.{os.getpid()}"
  os.replace(path, dest)
  print(f"hipexo: {path}: {problem}; moved to {dest}, recomputing", file=sys.stderr)


def _n_chunks(spec: StudySpec) -> int:
  return -(-spec.subjects // spec.chunk_size)


def _refuse_other_manifest(out: pathlib.Path, spec: StudySpec) -> bool:
  """Whether `out` has a manifest.json (raising if it is another study's)."""
  path = out / "manifest.json"
  if not path.exists():
    return False
  if json.loads(path.read_text()) != json.loads(json.dumps(spec.manifest())):
    raise ValueError(f"out={str(out)!r} is not allowed: it holds a different study (manifest.json differs); "
                     "use another folder")
  return True


def _check_manifest(out: pathlib.Path, spec: StudySpec):
  if _refuse_other_manifest(out, spec):
    return
  path, want = out / "manifest.json", json.loads(json.dumps(spec.manifest()))
  # No manifest: the chunks there must be this study's, else they would be relabelled.
  for c in sorted((out / "chunks").glob("chunk_*.npz")):
    data, problem = read_chunk(c)
    i = int(c.stem.split("_")[1])
    if data is None or str(data["_fingerprint"]) != fingerprint(spec, i):
      raise ValueError(f"out={str(out)!r} is not allowed: manifest.json is missing and {c.name} is not this "
                       f"study's ({problem or 'fingerprint differs'}); use another folder")
  _atomic_write_bytes(path, lambda p: p.write_text(json.dumps(want, indent=1)))


def _chunk_subjects(spec: StudySpec, index: int):
  """(subjects padded to the chunk size, their stream ids, metadata, real count) of chunk `index`."""
  first = index * spec.chunk_size
  n = min(spec.chunk_size, spec.subjects - first)
  subs, meta = population.sample(spec.preset, n, spec.seed, first_id=first,
                                 adaptation=spec.adaptation, event=spec.event)
  ids = meta["subject_id"]
  pad = spec.chunk_size - n
  return subs + [subs[-1]] * pad, np.concatenate([ids, np.full(pad, ids[-1])]), meta, n


def run_chunk(spec: StudySpec, index: int, bar=None) -> dict:
  """The protocol for chunk `index`: arrays over the chunk's real subjects (`bar`: a
  `progress.StudyBar` told of every segment)."""
  subs, ids, meta, n = _chunk_subjects(spec, index)
  if bar is not None:
    bar.chunk_started(len(subs))
  return _payload(trials.run(subs, spec.protocol, seed=spec.seed, subject_ids=ids, progress=bar), subs, meta, n)


def _finish_chunk(folder: pathlib.Path, data: dict, spec: StudySpec, index: int):
  """Writes chunk `index`'s file; the rows a streamed run kept for it are then dropped."""
  _write_chunk(folder / "chunks" / f"chunk_{index:05d}.npz", data, spec, index)
  shutil.rmtree(_pending_dir(folder, index), ignore_errors=True)


def _pending_dir(folder: pathlib.Path, index: int) -> pathlib.Path:
  return folder / "chunks" / "pending" / f"chunk_{index:05d}"


def _pending_rows(folder: pathlib.Path, spec: StudySpec, index: int, n: int) -> list:
  """The finished subjects' rows of chunk `index` kept in `_pending_dir` by a streamed run that
  stopped before the chunk's last subject finished (None where a row is missing); a damaged row,
  or another study's, is moved aside and recomputed."""
  rows = [None] * n
  d = _pending_dir(folder, index)
  for path in sorted(d.glob("row_*.npz")) if d.exists() else ():
    data, problem = read_chunk(path)
    j = int(path.stem.split("_")[1])
    if data is not None and (str(data["_fingerprint"]) != fingerprint(spec, index) or j >= n):
      problem = "from another study or version (fingerprint differs)"
    if problem is not None:
      _move_aside(path, folder / "chunks" / "damaged", problem)
      continue
    rows[j] = {k: v for k, v in data.items() if not k.startswith("_")}
  return rows


def stream_chunks(studies, todo, lanes: int, progress: bool = False) -> trials.StreamStats | None:
  """The chunks `todo` ((study index, chunk index) pairs) of `studies` ((folder, spec) pairs of one
  population and compiled loop: the same spec but for traced fields) streamed through `lanes` lanes:
  jobs are settings × subjects in chunk order, and each setting's chunk file is written
  (atomically) once its last subject finishes, the file its chunked run writes. Until then each
  finished subject's row is kept in `chunks/pending/chunk_<i>/row_<j>.npz` (atomically, with the
  chunk's fingerprint and a checksum), so a rerun after an interruption streams only the subjects
  not yet finished. Returns the run's `trials.StreamStats` (None when nothing was left to run)."""
  base, todo = studies[0][1], set(todo)
  cfg, wrap, outputs = _lanes_protocol([sp for _, sp in studies])
  jobs, where, chunks = [], [], {}

  def write_if_complete(s_i, i):
    c = chunks[(s_i, i)]
    if any(x is None for x in c["rows"]):
      return
    folder, sp = studies[s_i]
    data = {k: np.stack([x[k] for x in c["rows"]]) for k in c["rows"][0]}
    _finish_chunk(folder, _payload(data, c["subs"], c["meta"], c["n"]), sp, i)
    del chunks[(s_i, i)]

  for i in sorted({i for _, i in todo}):
    for s_i, ((folder, sp), (subs, ids, meta, n)) in enumerate(zip(studies, _lane_subjects([sp for _, sp in studies], i))):
      if (s_i, i) not in todo:
        continue
      own = _own_params(sp, subs[:n], ids[:n])
      rows = _pending_rows(folder, sp, i, n)
      chunks[(s_i, i)] = {"subs": subs, "meta": meta, "n": n, "rows": rows}
      for j in range(n):
        if rows[j] is None:
          jobs.append((subs[j], int(ids[j]), wrap(s_i, own[j])))
          where.append((s_i, i, j))
      write_if_complete(s_i, i)
  if not jobs:
    return None
  bar = progress_lib.stream_bar(progress, len(jobs), desc=f"{len(jobs)} subject runs through {min(lanes, len(jobs))} lanes")

  def on_done(idx, r):
    for row, job in enumerate(idx):
      s_i, i, j = where[job]
      c = chunks[(s_i, i)]
      c["rows"][j] = outputs(s_i, {k: v[row] for k, v in r.items()})
      folder, sp = studies[s_i]
      pending = _pending_dir(folder, i)
      pending.mkdir(parents=True, exist_ok=True)
      _write_chunk(pending / f"row_{j:05d}.npz", c["rows"][j], sp, i)
      write_if_complete(s_i, i)
  try:
    return trials.stream(jobs, cfg, lanes, seed=base.seed, on_done=on_done, progress=bar)
  finally:
    if bar is not None:
      bar.close()


def _lane_subjects(specs, index: int) -> list:
  """`_chunk_subjects(spec, index)` for each spec of a lane group, sampled once per distinct event
  (the only population field in which a group's specs may differ; 256 subjects take ~2 s)."""
  memo = {}
  for sp in specs:
    key = tuple(sp.event.items())
    if key not in memo:
      memo[key] = _chunk_subjects(sp, index)
  return [memo[tuple(sp.event.items())] for sp in specs]


def _own_params(spec: StudySpec, subs, ids) -> list:
  """Each subject's traced ProtocolParams of `spec`: its protocol's, with the personalizer's
  per-subject parameters where it has them (`subject_params`, e.g. the oracle's landscape)."""
  hook = getattr(spec.protocol.personalizer, "subject_params", None)
  base = spec.protocol.traced()
  if hook is None:
    return [base] * len(subs)
  return [base.replace(personalizer=q) for q in hook(list(subs), [int(i) for i in ids], spec.seed, spec.protocol)]


def _lanes_protocol(specs):
  """(the loop's ProtocolConfig, wrap(j, params), outputs(j, results)) for specs that run as lanes
  of one loop. Where their personalizers differ (`compute(methods=True)`), the loop runs them
  all (`personalizers.Lanes`): `wrap` makes spec j's lane parameters, `outputs` gives back spec
  j's results under its own method's names."""
  members = []
  for sp in specs:
    m = sp.protocol.static().personalizer
    if m not in members:
      members.append(m)
  if len(members) == 1:
    return specs[0].protocol, lambda j, q: q, lambda j, r: r
  lanes = personalizers.Lanes(tuple(members))
  which = [members.index(sp.protocol.static().personalizer) for sp in specs]
  cfg = dataclasses.replace(specs[0].protocol, personalizer=lanes)
  return (cfg, lambda j, q: q.replace(personalizer=lanes.params(which[j], q.personalizer)),
          lambda j, r: lanes.member_outputs(r, which[j]))


def _payload(r: dict, subs, meta, n: int) -> dict:
  """A chunk file's arrays: the kept outputs of `trials.run` and the subjects' metadata."""
  reported = set(r) - set(trials.flatten_fields())  # the personalizer's own diagnostics
  keep = set(PER_SUBJECT + PER_UPDATE + METRICS) | {k for k in reported if np.ndim(r[k]) == 1}
  out = {k: np.asarray(v)[:n] for k, v in r.items() if k in keep}
  out["initial_t_peak"], out["initial_t_offset"] = (np.asarray(r["initial_timing"])[:n, j] for j in (0, 1))
  out["subject_id"] = meta["subject_id"]
  out["male"] = meta["male"]
  for k in ("body_mass_kg", "height_m", "speed_mps", "stride_cv"):
    out[k] = np.array([getattr(s, k) for s in subs[:n]])
  out["adaptation_model"] = np.array([s.adaptation for s in subs[:n]])
  out["two_state"] = np.array([s.two_state for s in subs[:n]])
  out["effort_fg"] = np.array([s.effort_fg for s in subs[:n]])
  return out


def run_study(spec: StudySpec, out_dir, progress: bool = True, lanes: int | None = None) -> pathlib.Path:
  """Runs (or resumes) a study into `out_dir`; returns the path of `study.nc`. One writer at a
  time (`locked`). `lanes`: stream the subjects through this many lanes of one compiled loop
  (`trials.stream`) instead of running chunk after chunk; the chunk files, and so the dataset,
  are the same (each written when its last subject finishes)."""
  out = pathlib.Path(out_dir)
  if lanes is not None:
    Integer(1)("lanes", lanes)
  batch.check_size(lanes or spec.chunk_size, "lanes" if lanes else "chunk_size")  # before anything is built
  trials.check_devices(spec.protocol)
  with locked(out):
    return _run_study(spec, out, progress, lanes)


def _run_study(spec: StudySpec, out: pathlib.Path, progress: bool, lanes: int | None = None) -> pathlib.Path:
  (out / "chunks").mkdir(parents=True, exist_ok=True)
  _check_manifest(out, spec)
  n_chunks = _n_chunks(spec)
  todo = [i for i in range(n_chunks) if not _verified(out, spec, i)]
  if lanes is not None:
    if todo:
      stream_chunks([(out, spec)], [(0, i) for i in todo], lanes, progress)
    return assemble(spec, out)
  bar = progress_lib.study_bar(progress and bool(todo), n_chunks, n_chunks - len(todo))
  for i in todo:
    data = run_chunk(spec, i, bar)
    _finish_chunk(out, data, spec, i)
    if bar is not None:
      bar.chunk_done()
  if bar is not None:
    bar.close()
  return assemble(spec, out)


def assemble(spec: StudySpec, out: pathlib.Path) -> pathlib.Path:
  """Joins the chunk files into one xarray dataset, written atomically as study.nc, its content's
  `digest` as the attribute `data_sha256` (so that `stored` can trust the file without its chunks)."""
  ds = _dataset(spec, out, _n_chunks(spec))
  ds.attrs["data_sha256"] = digest(ds)
  return write_dataset(ds, out / "study.nc")


def finished_chunks(spec: StudySpec, out) -> int:
  """How many leading chunks of the study in `out` are finished, intact and this study's (a run
  may be writing the others). Read only: nothing is moved, written or recomputed."""
  out = pathlib.Path(out)
  _refuse_other_manifest(out, spec)
  k = 0
  for i in range(_n_chunks(spec)):
    c = out / "chunks" / f"chunk_{i:05d}.npz"
    data, _ = read_chunk(c) if c.exists() else (None, None)
    if data is None or str(data["_fingerprint"]) != fingerprint(spec, i):
      break
    k += 1
  return k


def partial_dataset(spec: StudySpec, out, chunks: int):
  """The dataset of the first `chunks` chunks of an unfinished study (in memory, never written as
  study.nc): its subjects are the first ones the finished study will have, bit for bit, and its
  attrs say how many (`partial`). `finished_chunks` says how many there are."""
  n = _n_chunks(spec)
  Integer(1, n)("chunks", chunks)
  ds = _dataset(spec, pathlib.Path(out), chunks)
  ds.attrs.update({"subjects": int(ds.sizes["subject"]),
                   "partial": f"the first {chunks} of {n} chunks: {ds.sizes['subject']} of {spec.subjects} subjects"})
  return ds


def _dataset(spec: StudySpec, out: pathlib.Path, n_chunks: int):
  import xarray as xr
  parts, commits = [], set()
  for i in range(n_chunks):
    path = out / "chunks" / f"chunk_{i:05d}.npz"
    data, problem = read_chunk(path)
    if data is None or not _matches(data, spec, i):
      raise ValueError(f"out={str(out)!r} is not allowed: {path.name}: {problem or 'another study'}; "
                       "rerun the study to recompute it")
    data.pop("_fingerprint")
    commits.add(str(data.pop("_git_commit", "unknown (a chunk from before chunks recorded it)")))
    parts.append(data)
  # Keys every chunk has (a chunk written by an earlier version may lack a later diagnostic).
  cat = {k: np.concatenate([p[k] for p in parts]) for k in parts[0] if all(k in p for p in parts)}
  sid = cat.pop("subject_id")
  data = {}
  for k, v in cat.items():
    if k.startswith("rec_"):
      data[k[4:]] = (("subject", "update"), v.astype(np.float32))
    elif k in METRICS:
      data[k] = (("subject",), v.astype(np.float32))
    elif k == "two_state":
      for j, name in enumerate(("a_fast", "b_fast", "a_slow", "b_slow")):
        data[f"adapt_{name}"] = (("subject",), v[:, j])
    elif k == "effort_fg":
      data["adapt_f"], data["adapt_g"] = (("subject",), v[:, 0]), (("subject",), v[:, 1])
    elif k == "adaptation_model":
      data[k] = (("subject",), v.astype(str))
    else:
      name = f"final_{k}" if k in ("t_peak", "t_offset") else k  # per-update t_peak is a record
      data[name] = (("subject",), v.astype(np.int32) if v.dtype == bool else v)
  ds = xr.Dataset(data, coords={"subject": sid.astype(np.int32),
                                "update": np.arange(1, cat["rec_eta"].shape[1] + 1, dtype=np.int32)})
  cfg = spec.protocol
  ds["failure_class"] = (("subject",), failures.classify(
      ds, cfg.eta_target, cfg.stop_tol, cfg.stop_count, (cfg.peak_bounds_pct, cfg.offset_bounds_pct)).astype(str))
  ds.attrs.update({"title": "hipexo_jax population study", "preset": spec.preset, "seed": spec.seed,
                   "subjects": spec.subjects, "config": json.dumps(spec.manifest()),
                   "version": hipexo_jax.__version__,
                   # The code that computed the chunks (several if a resumed study spans commits),
                   # and the one that joined them.
                   "git_commit": ",".join(sorted(commits)), "assembled_at_commit": git_commit(),
                   "units": "time s; timings % of gait cycle; power W; effort N·m (RMS hip extensor torque)"})
  return ds


def write_dataset(ds, path) -> pathlib.Path:
  """Writes an xarray dataset as NetCDF atomically (a temporary file, then `os.replace`)."""
  path = pathlib.Path(path)
  _atomic_write_bytes(path, lambda p: ds.to_netcdf(p, engine="scipy"))
  return path


def _study_file(path) -> pathlib.Path:
  """`path` (a study's `study.nc` or its folder) as the file, refused in one line if it is not there."""
  p = pathlib.Path(path)
  p = p / "study.nc" if p.is_dir() else p
  if not p.is_file():
    raise ValueError(f"path={str(path)!r} is not allowed: no study.nc there (run the study first)")
  return p


def load(path):
  """The dataset of a finished study: `path` is its `study.nc` or the study's folder."""
  import xarray as xr
  return xr.load_dataset(_study_file(path))


def stored(spec: StudySpec, out_dir):
  """The finished study in `out_dir` read from its `study.nc` alone, for a folder whose chunk files
  are gone (a committed result keeps only `study.nc` and `manifest.json`): nothing is computed or
  written. Refused in one line unless the file reads as NetCDF, its content matches the digest it
  was written with (`data_sha256`) and its `config` attribute is this spec's manifest (so a damaged
  file, or another study's, is never taken for it)."""
  import xarray as xr
  path = _study_file(out_dir)
  try:
    ds = xr.load_dataset(path)
  except Exception as e:  # a truncated or overwritten file: netCDF4/scipy raise several kinds
    raise ValueError(f"out_dir={str(out_dir)!r} is not allowed: study.nc is damaged ({type(e).__name__}); "
                     "run the study again") from None
  if "data_sha256" not in ds.attrs:
    raise ValueError(f"out_dir={str(out_dir)!r} is not allowed: its study.nc has no data_sha256 (assembled "
                     "before digests; run the study again)")
  if ds.attrs["data_sha256"] != digest(ds):
    raise ValueError(f"out_dir={str(out_dir)!r} is not allowed: study.nc is damaged (its content does not "
                     "match its data_sha256); run the study again")
  if json.loads(ds.attrs.get("config", "null")) != json.loads(json.dumps(spec.manifest())):
    raise ValueError(f"out_dir={str(out_dir)!r} is not allowed: its study.nc is a different study (config differs)")
  return ds


def lane_groups(settings, methods: bool = False) -> list:
  """The groups (of two or more) of named settings that differ only in traced protocol fields
  (same population, same compiled loop; a personalizer's per-subject parameters, e.g. a prior's
  initial timings, are traced too): each group runs as lanes of one loop. `methods`: the
  personalizer and the event (traced per subject) may differ too (`personalizers.Lanes`)."""
  groups = {}
  for name, sp in settings:
    st = sp.protocol.static()
    if methods:
      key = (tuple((f.name, getattr(sp, f.name)) for f in dataclasses.fields(sp)
                   if f.name != "protocol" and f.name not in population.EVENT_FIELDS),
             tuple((f.name, getattr(st, f.name)) for f in dataclasses.fields(st) if f.name != "personalizer"))
    else:
      key = dataclasses.replace(sp, protocol=st)
    groups.setdefault(key, []).append((name, sp))
  return [g for g in groups.values() if len(g) > 1]


def _run_as_lanes(group, progress: bool, lanes: int | None = None):
  """Every setting's chunk i in one call: lanes = settings × the chunk's subjects, each lane with
  its setting's traced parameters and its subject's own stream, so each setting's chunk file is the
  one its own study would write. `group`: (folder, spec) pairs. Resumable per chunk index."""
  batch.check_size(len(group) * group[0][1].chunk_size, f"settings × chunk_size ({len(group)} × "
                   f"{group[0][1].chunk_size})")
  with contextlib.ExitStack() as stack:
    for folder, _ in group:
      stack.enter_context(locked(folder))
    _run_lanes_locked(group, progress, lanes)


def _run_lanes_locked(group, progress: bool, lanes: int | None = None):
  specs = [s for _, s in group]
  base = specs[0]
  for folder, spec in group:
    (folder / "chunks").mkdir(parents=True, exist_ok=True)
    _check_manifest(folder, spec)
  n_chunks = _n_chunks(base)
  missing = [(s_i, i) for i in range(n_chunks) for s_i, (folder, sp) in enumerate(group) if not _verified(folder, sp, i)]
  if lanes is not None:  # settings × subjects streamed through `lanes` lanes: only the missing ones
    if missing:
      stream_chunks(group, set(missing), lanes, progress)
    return
  todo = sorted({i for _, i in missing})
  bar = progress_lib.study_bar(progress and bool(todo), n_chunks, n_chunks - len(todo),
                               desc=f"{len(specs)} settings as lanes")
  cfg, wrap, outputs = _lanes_protocol(specs)
  for i in todo:
    per = _lane_subjects(specs, i)  # the same subjects, but for a per-spec event
    k = len(per[0][0])
    pp = [wrap(j, q) for j, (sp, (subs, ids, _, _)) in enumerate(zip(specs, per)) for q in _own_params(sp, subs, ids)]
    if bar is not None:
      bar.chunk_started(k * len(specs))
    r = trials.run([x for subs, *_ in per for x in subs], cfg, seed=base.seed,
                   subject_ids=np.concatenate([ids for _, ids, _, _ in per]), protocol_params=pp, progress=bar)
    for j, ((folder, spec), (subs, _, meta, n)) in enumerate(zip(group, per)):
      data = _payload(outputs(j, {key: v[j * k:(j + 1) * k] for key, v in r.items()}), subs, meta, n)
      _finish_chunk(folder, data, spec, i)
    if bar is not None:
      bar.chunk_done()
  if bar is not None:
    bar.close()


def compute(studies: list, progress: bool = True, lanes: int | None = None, methods: bool = False) -> None:
  """Computes (or resumes) the chunks of many studies, given as (folder, StudySpec) pairs, in as few
  compiled loops as they allow: the studies that differ only in traced fields (`lane_groups`) run
  as lanes of one loop, in the order their groups first appear; the others one after another.
  `methods`: studies that differ in their personalizer or event too share a loop
  (`personalizers.Lanes`: every lane pays every method's per-window work; for a GPU).
  Each folder then holds what its own `run_study` would write there (which only assembles it)."""
  if lanes is not None:
    Integer(1)("lanes", lanes)
  pairs = [(pathlib.Path(f), sp) for f, sp in studies]
  for _, sp in pairs:  # every study's devices checked before the first computes
    trials.check_devices(sp.protocol)
  folders = [f.resolve() for f, _ in pairs]
  if len(set(folders)) != len(folders):
    raise ValueError("studies: two studies share a folder; each needs its own")
  groups = lane_groups([(j, sp) for j, (_, sp) in enumerate(pairs)], methods)
  group_of = {j: g for g in groups for j, _ in g}
  done = set()
  for j, (folder, spec) in enumerate(pairs):
    if j in done:
      continue
    if j in group_of:
      _run_as_lanes([pairs[i] for i, _ in group_of[j]], progress, lanes)
      done.update(i for i, _ in group_of[j])
    else:
      run_study(spec, folder, progress=progress, lanes=lanes)
      done.add(j)


def run_sweep(settings: list[tuple[str, StudySpec]], out_dir, progress: bool = True, lanes: int | None = None,
              partial: bool = False):
  """Runs (or resumes) one study per named setting into `out_dir/<name>/`, then writes
  `out_dir/sweep.nc`: the per-setting population summaries over a `setting` axis. Returns
  (sweep dataset, {name: study dataset}).

  `partial`: computes nothing and writes nothing; reads what another run has finished so far: the
  settings with at least one finished chunk, each on the leading chunks that all of them have
  finished (the same subjects, so the comparisons stay paired; `partial_dataset`). A setting with
  none is left out and named on stderr."""
  import xarray as xr
  from hipexo_jax import report
  out = pathlib.Path(out_dir)
  names = [n for n, _ in settings]
  if len(set(names)) != len(names) or any(not n or "/" in n for n in names):
    raise ValueError(f"settings={names!r} is not allowed: names must be unique, non-empty, without '/'")
  if partial:
    have = {name: finished_chunks(spec, out / name) for name, spec in settings}
    missing = [n for n, k in have.items() if k == 0]
    settings = [(n, sp) for n, sp in settings if have[n]]
    if not settings:
      raise ValueError(f"out_dir={str(out)!r} is not allowed with partial: no setting has a finished chunk yet")
    if missing:
      print(f"hipexo: partial: no finished chunk yet for {', '.join(missing)}; left out", file=sys.stderr)
    k = min(have[n] for n, _ in settings)
    studies = {name: partial_dataset(spec, out / name, k) for name, spec in settings}
  else:
    compute([(out / name, sp) for name, sp in settings], progress, lanes)  # traced-only differences: lanes of one loop
    studies = {name: xr.load_dataset(run_study(spec, out / name, progress=progress)) for name, spec in settings}
  names = list(studies)
  keys = ("success_rate", "median_action_updates", "median_assisted_time_s", "median_effort_reduction")
  rows = [report.summarize(ds) for ds in studies.values()]
  data = {k: (("setting",), np.array([np.nan if r[k] is None else r[k] for r in rows], float)) for k in keys}
  data["subjects"] = (("setting",), np.array([r["subjects"] for r in rows], np.int32))
  sweep = xr.Dataset(data, coords={"setting": np.array(names)})
  sweep.attrs.update({"title": "hipexo_jax sweep", "settings": json.dumps({n: s.manifest() for n, s in settings}),
                      "version": hipexo_jax.__version__, "git_commit": git_commit()})
  if partial:
    sweep.attrs["partial"] = next(iter(studies.values())).attrs["partial"]
  else:
    _atomic_write_bytes(out / "sweep.nc", lambda p: sweep.to_netcdf(p, engine="scipy"))
  return sweep, studies
