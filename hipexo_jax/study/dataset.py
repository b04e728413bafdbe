"""A study's dataset: the chunk files' arrays joined into one self-describing xarray dataset over
(subject, action update), written as NetCDF (`study.nc`) with its content's digest.

`payload` turns a batch's protocol results into a chunk file's arrays; `build` joins chunks into
the dataset (records as (subject, update), the cycle metrics, each subject's body and adaptation
model, why it did not converge); `digest` is the content's SHA-256, stored as the attribute
`data_sha256` so that a finished study can be trusted from its file alone (`read_trusted`).
"""

import dataclasses
import hashlib
import json
import pathlib

import numpy as np

from hipexo_jax.core import runtime, storage
from hipexo_jax.experiment import trials
from hipexo_jax.physics import metrics
from hipexo_jax.report import failures

# Kept per subject: these, the cycle metrics (`assisted_*`, `zero_torque_*`) and every scalar the
# personalizer reports (e.g. LSPI's policy-update counts).
PER_SUBJECT = ("converged", "action_updates", "assisted_time_s", "t_peak", "t_offset", "eta_final", "sim_time_s",
               "hold_metabolic_w", "t_assist_start_s")
PER_UPDATE = ("rec_time_s", "rec_eta", "rec_x", "rec_t_peak", "rec_t_offset", "rec_metabolic_w", "rec_gluteus_rms")
METRICS = tuple(
  f"{part}_{f.name}" for part in ("assisted", "zero_torque") for f in dataclasses.fields(metrics.CycleMetrics)
)
UNITS = (
  "time s; timings % of gait cycle; power W (metabolic_w: of the modelled muscles, both legs); human_effort_nm "
  "N·m (RMS hip extensor torque), flexor_rms_nm and reserve_rms_nm N·m; gluteus_* and activation_sq: activations"
)


def payload(r: dict, subs, meta, n: int) -> dict:
  """A chunk file's arrays: the kept outputs of `trials.run` (flat, per lane) for the first `n`
  lanes, and the subjects' metadata."""
  reported = set(r) - set(trials.flatten_fields())  # the personalizer's own diagnostics
  keep = set(PER_SUBJECT + PER_UPDATE + METRICS) | {k for k in reported if np.ndim(r[k]) == 1}
  out = {k: np.asarray(v)[:n] for k, v in r.items() if k in keep}
  out["initial_t_peak"], out["initial_t_offset"] = (np.asarray(r["initial_timing"])[:n, j] for j in (0, 1))
  out["subject_id"] = meta["subject_id"]
  out["male"] = meta["male"]
  for k in ("body_mass_kg", "height_m", "speed_mps", "stride_cv"):
    out[k] = np.array([getattr(s, k) for s in subs[:n]])
  out["adaptation_model"] = np.array([s.adaptation for s in subs[:n]])
  for k in ("assisted", "zero_torque"):  # per kilogram of body mass: the unit metabolic studies compare in
    out[f"{k}_metabolic_w_kg"] = (np.asarray(r[f"{k}_metabolic_w"])[:n] / out["body_mass_kg"]).astype(np.float32)
  out["two_state"] = np.array([s.two_state for s in subs[:n]])
  out["effort_fg"] = np.array([s.effort_fg for s in subs[:n]])
  return out


def build(parts: list, commits: set, attrs: dict, cfg):
  """The dataset of chunk arrays `parts` (in subject order), computed by `commits`, named by
  `attrs` (`StudySpec.attrs`); `cfg`, the ProtocolConfig, gives the stopping rule behind each
  subject's failure class."""
  import xarray as xr
  # Keys every chunk has (a chunk written by an earlier version may lack a later diagnostic).
  cat = {k: np.concatenate([p[k] for p in parts]) for k in parts[0] if all(k in p for p in parts)}
  sid = cat.pop("subject_id")
  data = {}
  for k, v in cat.items():
    if k.startswith("rec_"):
      data[k[4:]] = (("subject", "update"), v.astype(np.float32))
    elif k in METRICS or k.endswith("_metabolic_w_kg"):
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
  ds["failure_class"] = (("subject",), failures.classify(
      ds, cfg.eta_target, cfg.stop_tol, cfg.stop_count, (cfg.peak_bounds_pct, cfg.offset_bounds_pct)).astype(str))
  ds.attrs.update({"title": "hipexo_jax population study", **attrs, "version": runtime.VERSION,
                   # The code that computed the chunks (several if a resumed study spans commits),
                   # and the one that joined them.
                   "git_commit": ",".join(sorted(commits)), "assembled_at_commit": runtime.git_commit(),
                   "units": UNITS})
  return ds


def digest(ds) -> str:
  """SHA-256 of a study dataset's content, as it reads back from its NetCDF file: every variable
  and coordinate (name, dims, shape, values; numbers as float64 with one NaN, text as UTF-8, so the
  file's narrower dtypes and its string encoding give the same digest) and every attribute but
  `data_sha256` itself."""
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


# NetCDF-4 with zlib (level 4) and the shuffle filter on every numeric variable: lossless, read by
# any NetCDF-4 tool, and 2.5-3.7x smaller than the NetCDF-3 files written before (issue 51: a
# checkout that travels; measured on results/hilo256's LSPI and metabolic BO datasets). Files
# written before as NetCDF-3 still read (xarray picks the engine by the file's magic number), and
# `digest` is of the content, so a file re-encoded keeps its `data_sha256`.
COMPRESSION = {"zlib": True, "complevel": 4, "shuffle": True}


def write(ds, path, sealed: bool = False) -> pathlib.Path:
  """Writes an xarray dataset as compressed NetCDF-4 (`COMPRESSION`) atomically (a temporary file,
  then `os.replace`); `sealed`: with its `digest` as the attribute `data_sha256` first."""
  import h5netcdf  # noqa: F401  -- xarray's engine below; imported here so its absence reads plainly
  path = pathlib.Path(path)
  if sealed:
    ds.attrs["data_sha256"] = digest(ds)
  encoding = {k: dict(COMPRESSION) for k in ds.variables if np.asarray(ds[k].values).dtype.kind in "fiub"}
  # Encoded in memory, then written as plain bytes: HDF5 writing into a full disk left its library in
  # a state that killed the process at exit (SIGSEGV after the error was reported; measured in
  # tests/test_faults.py::test_a_really_full_filesystem), and its message spanned lines. So HDF5
  # never sees the disk; the cost is the file's size in memory for a moment. The scheduler is named:
  # with a Dask client active (a study on the cluster), xarray takes a distributed lock named after
  # its target, and an in-memory target's name is unknown to the scheduler ("Semaphore or Lock
  # `<_io.BytesIO ...>` not known"; the cluster's slow tests in CI). The arrays are NumPy, so no
  # task graph runs; only the lock changes.
  import dask
  with dask.config.set(scheduler="synchronous"):
    data = ds.to_netcdf(None, engine="h5netcdf", encoding=encoding)
  return storage.atomic_write(path, lambda p: p.write_bytes(data))


def study_file(path) -> pathlib.Path:
  """`path` (a study's `study.nc` or its folder) as the file, refused in one line if it is not there."""
  p = pathlib.Path(path)
  p = p / "study.nc" if p.is_dir() else p
  if not p.is_file():
    raise ValueError(f"path={str(path)!r} is not allowed: no study.nc there (run the study first)")
  return p


def load(path):
  """The dataset of a finished study: `path` is its `study.nc` or the study's folder."""
  import xarray as xr
  return xr.load_dataset(study_file(path))


def read_trusted(out_dir, manifest: dict):
  """The study.nc in `out_dir`, trusted only if it reads as NetCDF, its content matches the digest it
  was written with (`data_sha256`) and its `config` attribute is `manifest`: refused in one line
  otherwise (so a damaged file, or another study's, is never taken for it)."""
  import xarray as xr
  path = study_file(out_dir)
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
  if json.loads(ds.attrs.get("config", "null")) != manifest:
    raise ValueError(f"out_dir={str(out_dir)!r} is not allowed: its study.nc is a different study (config differs)")
  return ds
