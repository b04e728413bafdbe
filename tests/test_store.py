"""A study's folder: resume, damaged and foreign files, the manifest, partial reads, pending rows of
streamed runs, the stored dataset's digest, the lock. All on a chunk runner without physics
(`short.fake_chunk`, `short.fake_stream`): what is tested is the files, not the simulation (the
physics equivalences are test_study.py's)."""

import contextlib
import dataclasses
import pathlib
import shutil
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from hipexo_jax.core import errors, storage
from hipexo_jax.experiment import stream
from hipexo_jax.study import dataset, runner, store
from hipexo_jax.study.spec import StudySpec

from short import SHORT, fake_chunk, fake_stream  # noqa: E402

CHUNK = 4


def spec(chunk=CHUNK, **kw):
  return StudySpec(preset="adults", subjects=5, seed=4, chunk_size=chunk, protocol=SHORT, **kw)


def run(sp, out, **kw):
  return runner.run_study(sp, out, progress=False, compute_chunk=fake_chunk, **kw)


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
  out = tmp_path_factory.mktemp("ref")
  run(spec(), out)
  return out


@pytest.fixture(scope="module")
def reference(finished):
  return dataset.load(finished)


def _truncate(path):
  path.write_bytes(path.read_bytes()[:-100])


def _flip_byte(path):
  b = bytearray(path.read_bytes())
  b[len(b) // 2] ^= 0x01  # inside an array's data
  path.write_bytes(bytes(b))


def _foreign(path):  # chunk 0 of another study (another seed) put in its place
  other = path.parents[2] / "other"
  run(dataclasses.replace(spec(), seed=5), other)
  shutil.copy(other / "chunks" / path.name, path)


def _same(ds, ref, subjects=None):
  ref = ref if subjects is None else ref.isel(subject=subjects)
  assert set(ds.data_vars) == set(ref.data_vars)
  for v in ref.data_vars:
    np.testing.assert_array_equal(ds[v].values, ref[v].values, err_msg=v)


@pytest.mark.parametrize("damage,why", [(_truncate, "damaged"), (_flip_byte, "damaged"), (_foreign, "another study")])
def test_damaged_chunk_is_moved_aside_and_recomputed(finished, reference, tmp_path, capsys, damage, why):
  """A truncated, bit-flipped or foreign chunk is named in one line, kept in chunks/damaged/, and
  recomputed: the resumed dataset equals the uninterrupted one."""
  out = tmp_path / "s"
  shutil.copytree(finished, out)
  (out / "study.nc").unlink()
  damage(out / "chunks" / "chunk_00000.npz")
  capsys.readouterr()
  ds = dataset.load(run(spec(), out))
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and "chunk_00000.npz" in err[0] and why in err[0] and "moved to" in err[0], err
  assert len(list((out / "chunks" / "damaged").iterdir())) == 1
  _same(ds, reference)


def test_checksum_catches_what_zip_does_not(finished, tmp_path):
  """An array changed and the zip rewritten with valid CRCs (a chunk edited by hand or by another
  tool) fails the chunk's own checksum."""
  path = tmp_path / "chunk_00000.npz"
  shutil.copy(finished / "chunks" / path.name, path)
  with np.load(path) as z:
    data = {k: z[k] for k in z.files}
  data["converged"] = ~data["converged"]
  np.savez(path, **data)
  got, problem = store.read_chunk(path)
  assert got is None and problem == "damaged (checksum mismatch)"


def test_missing_manifest_is_rebuilt_only_for_the_same_study(finished, tmp_path):
  """Without manifest.json a rerun with another seed is refused (its chunks are never relabelled);
  with the same study the manifest is rebuilt from the chunks' fingerprints and nothing reruns."""
  out = tmp_path / "s"
  shutil.copytree(finished, out)
  (out / "manifest.json").unlink()
  with pytest.raises(ValueError, match="manifest.json is missing") as e:
    run(dataclasses.replace(spec(), seed=9), out)
  assert "\n" not in str(e.value) and not (out / "manifest.json").exists()
  before = {c.name: c.stat().st_mtime_ns for c in (out / "chunks").glob("*.npz")}
  run(spec(), out)
  assert (out / "manifest.json").exists()
  assert {c.name: c.stat().st_mtime_ns for c in (out / "chunks").glob("*.npz")} == before


def test_other_study_in_same_folder_refused(tmp_path):
  run(dataclasses.replace(spec(), subjects=1), tmp_path)
  with pytest.raises(ValueError, match="different study"):
    run(spec(), tmp_path)


def test_schema_and_attributes(reference):
  ds = reference
  assert ds.sizes["subject"] == 5 and ds.sizes["update"] == SHORT.capacity
  for v in ("eta", "x", "t_peak", "t_offset", "time_s"):
    assert ds[v].dims == ("subject", "update")
  for v in ("converged", "action_updates", "assisted_time_s", "body_mass_kg", "zero_torque_eta",
            "assisted_human_effort_nm", "policy_updates", "failure_class", "adapt_a_fast", "adapt_f"):
    assert ds[v].dims == ("subject",), v
  for a in ("config", "seed", "version", "git_commit", "assembled_at_commit", "preset", "data_sha256"):
    assert a in ds.attrs
  from hipexo_jax.core import runtime
  assert ds.attrs["git_commit"] == runtime.git_commit()  # every chunk computed by this process's code
  assert list(ds.subject.values) == [0, 1, 2, 3, 4]


def test_chunk_size_does_not_change_the_files_rows(reference, tmp_path):
  """The same study in chunks of 2 (3 files, the last padded) gives the chunks-of-4 dataset: the
  slicing and the joining keep every subject's row (its physics invariance is test_study.py's)."""
  _same(dataset.load(run(spec(chunk=2), tmp_path)), reference)


def _copy_chunks(finished, dst, chunks):
  (dst / "chunks").mkdir(parents=True)
  shutil.copy(finished / "manifest.json", dst / "manifest.json")
  for i in chunks:
    shutil.copy(finished / "chunks" / f"chunk_{i:05d}.npz", dst / "chunks" / f"chunk_{i:05d}.npz")


def test_partial_dataset_is_the_finished_prefix_read_only(finished, reference, tmp_path):
  """An unfinished study (chunk 1 of 2 missing, then chunk 0 damaged) reads as its leading
  finished chunks: the first 4 subjects of the finished dataset, bit for bit, labelled partial;
  nothing in the folder is written, moved or recomputed."""
  sp = spec()
  _copy_chunks(finished, tmp_path, [0])
  assert runner.finished_chunks(sp, tmp_path) == 1
  ds = runner.partial_dataset(sp, tmp_path, 1)
  assert ds.attrs["partial"] == "the first 1 of 2 chunks: 4 of 5 subjects" and ds.attrs["subjects"] == 4
  for v in reference.data_vars:
    if v != "failure_class":
      np.testing.assert_array_equal(ds[v].values, reference[v].values[:CHUNK], err_msg=v)
  with pytest.raises(ValueError, match="chunk_00001.npz"):  # a chunk not finished is not read as one
    runner.partial_dataset(sp, tmp_path, 2)
  with pytest.raises(ValueError, match="chunks=3"):
    runner.partial_dataset(sp, tmp_path, 3)
  _flip_byte(tmp_path / "chunks" / "chunk_00000.npz")
  before = sorted(p.name for p in tmp_path.rglob("*"))
  assert runner.finished_chunks(sp, tmp_path) == 0
  assert sorted(p.name for p in tmp_path.rglob("*")) == before  # the damaged file stays where the run will find it
  assert not (tmp_path / "study.nc").exists()
  with pytest.raises(ValueError, match="different study"):
    runner.finished_chunks(dataclasses.replace(sp, seed=5), tmp_path)


def test_partial_sweep_pairs_the_settings_on_their_common_prefix(finished, reference, tmp_path, capsys):
  """A partial sweep: a setting with both chunks and one with only the first are read on the first
  (the same 4 subjects), a setting with none is left out and named; no sweep.nc is written. With
  no finished chunk anywhere it is a clear error."""
  sp = spec()
  _copy_chunks(finished, tmp_path / "a", [0, 1])
  _copy_chunks(finished, tmp_path / "b", [0])
  sweep, studies = runner.run_sweep([("a", sp), ("b", sp), ("c", sp)], tmp_path, progress=False, partial=True)
  assert list(studies) == ["a", "b"] and list(sweep["setting"].values) == ["a", "b"]
  assert "no finished chunk yet for c" in capsys.readouterr().err
  for ds in studies.values():
    np.testing.assert_array_equal(ds["converged"].values, reference["converged"].values[:CHUNK])
  assert sweep.attrs["partial"].startswith("the first 1 of 2 chunks")
  assert not (tmp_path / "sweep.nc").exists() and not (tmp_path / "c").exists()
  with pytest.raises(ValueError, match="no setting has a finished chunk"):
    runner.run_sweep([("c", sp)], tmp_path, progress=False, partial=True)


def test_streamed_rerun_keeps_the_finished_subjects_of_an_unfinished_chunk(reference, tmp_path, monkeypatch, capsys):
  """A streamed run stopped after 2 of chunk 0's 4 subjects leaves their rows in chunks/pending/
  and no chunk file; with one row then damaged, the rerun streams only the 3 other subjects (and
  the damaged one's again, named on stderr, kept in chunks/damaged/), writes the uninterrupted
  dataset bit for bit, and drops the rows once chunk 0 is written."""
  runs = []
  monkeypatch.setattr(stream, "stream", fake_stream(stop_after=2, seen=runs))
  with pytest.raises(KeyboardInterrupt):
    run(spec(), tmp_path, lanes=1)
  pending = tmp_path / "chunks" / "pending" / "chunk_00000"
  rows = sorted(p.name for p in pending.glob("row_*.npz"))
  assert rows == ["row_00000.npz", "row_00001.npz"] and not list((tmp_path / "chunks").glob("chunk_*.npz"))
  _truncate(pending / "row_00001.npz")
  monkeypatch.setattr(stream, "stream", fake_stream(seen=runs))
  resumed = dataset.load(run(spec(), tmp_path, lanes=2))
  assert runs == [5, 5 - 1]  # the first run's 5 subjects; then all but the intact row's
  err = capsys.readouterr().err
  assert "row_00001.npz: damaged" in err and len(list((tmp_path / "chunks" / "damaged").iterdir())) == 1
  assert not pending.exists()
  _same(resumed, reference)


def test_a_streamed_group_reruns_only_its_missing_chunks(tmp_path, monkeypatch):
  """Two settings streamed together (`compute` with lanes): with one setting's chunk file deleted,
  the rerun streams only that chunk's subjects and writes the same file."""
  runs = []
  monkeypatch.setattr(stream, "stream", fake_stream(seen=runs))
  base = StudySpec(preset="adults", subjects=2, seed=4, chunk_size=2, protocol=SHORT)
  settings = [("default", base), ("varied", dataclasses.replace(base, protocol=SHORT.replace(gamma=0.8)))]
  runner.compute([(tmp_path / n, sp) for n, sp in settings], progress=False, lanes=4)
  assert runs == [4]
  chunk = tmp_path / "varied" / "chunks" / "chunk_00000.npz"
  before = dict(np.load(chunk))
  chunk.unlink()
  runner.compute([(tmp_path / n, sp) for n, sp in settings], progress=False, lanes=4)
  assert runs == [4, 2]
  after = dict(np.load(chunk))
  assert set(after) == set(before)
  for k in before:
    if k not in ("_git_commit", "_sha256"):
      np.testing.assert_array_equal(after[k], before[k], err_msg=k)


def _flip_data_byte(path, name):
  """One bit inside variable `name`'s stored (compressed) data, found through HDF5's own index of
  its chunks: the file still opens, and that variable reads as other numbers or not at all."""
  import h5py
  with h5py.File(path, "r") as f:
    info = f[name].id.get_chunk_info(0)
  b = bytearray(path.read_bytes())
  b[info.byte_offset + info.size // 2] ^= 0x01
  path.write_bytes(bytes(b))


def test_stored_study_is_trusted_only_if_intact_and_the_same(finished, reference, tmp_path):
  """`stored` reads a finished study from study.nc alone (its chunks gone, as in results/): the
  same dataset; a truncated or bit-flipped file, another study's, or one without a digest is
  refused in one line."""
  out = tmp_path / "s"
  shutil.copytree(finished, out)
  shutil.rmtree(out / "chunks")
  sp = spec()
  ds = runner.stored(sp, out)
  assert ds.attrs["data_sha256"] == dataset.digest(reference) == dataset.digest(ds)
  _same(ds, reference)
  with pytest.raises(ValueError, match="different study") as e:
    runner.stored(dataclasses.replace(sp, seed=9), out)
  assert "\n" not in str(e.value)
  for name, damage in (("truncated", _truncate), ("flipped", lambda p: _flip_data_byte(p, "body_mass_kg"))):
    bad = tmp_path / name
    shutil.copytree(out, bad)
    damage(bad / "study.nc")
    with pytest.raises(ValueError, match="damaged") as e:
      runner.stored(sp, bad)
    assert "\n" not in str(e.value)
  old = reference.copy()
  del old.attrs["data_sha256"]
  dataset.write(old, out / "study.nc")
  with pytest.raises(ValueError, match="no data_sha256"):
    runner.stored(sp, out)
  shutil.rmtree(out)
  with pytest.raises(ValueError, match="no study.nc"):
    runner.stored(sp, out)


def test_write_failure_mid_run_keeps_finished_chunks_and_leaves_no_temporary_file(tmp_path, monkeypatch):
  """A full disk while writing the second chunk: one-line OutputError naming the file, no
  temporary file left, the first chunk kept; a rerun with space resumes from it."""
  import errno
  real, calls = store.savez, []

  def full_disk(path, data):
    calls.append(path)
    if len(calls) == 2:
      with open(path, "wb") as f:
        f.write(b"partial")
      raise OSError(errno.ENOSPC, "No space left on device", str(path))
    real(path, data)
  monkeypatch.setattr(store, "savez", full_disk)
  with pytest.raises(errors.OutputError, match="chunk_00001.npz.*No space left") as e:
    run(spec(), tmp_path)
  assert "\n" not in str(e.value)
  assert sorted(p.name for p in (tmp_path / "chunks").iterdir()) == ["chunk_00000.npz"]
  first = (tmp_path / "chunks" / "chunk_00000.npz").stat().st_mtime_ns
  monkeypatch.setattr(store, "savez", real)
  run(spec(), tmp_path)
  assert (tmp_path / "chunks" / "chunk_00000.npz").stat().st_mtime_ns == first and (tmp_path / "study.nc").exists()


def test_the_lock_file_goes_with_a_clean_exit(tmp_path):
  """After a finished run the folder holds no .lock (the lock is the kernel's, on an open file;
  the file itself only names the holder while it runs)."""
  run(spec(), tmp_path)
  assert not (tmp_path / ".lock").exists()
  with storage.locked(tmp_path):
    assert (tmp_path / ".lock").read_text().strip() != ""
  assert not (tmp_path / ".lock").exists()


@contextlib.contextmanager
def holding(out, seconds: float):
  """Another process holding `out`'s lock for `seconds` (killed on exit): yields its Popen. It
  imports only the light storage module, so it starts in a fraction of a second."""
  code = (
    "import sys, time, pathlib; from hipexo_jax.core import storage\n"
    "with storage.locked(pathlib.Path(sys.argv[1])):\n  print('held', flush=True); time.sleep(float(sys.argv[2]))\n"
  )
  holder = subprocess.Popen([sys.executable, "-c", code, str(out), str(seconds)], stdout=subprocess.PIPE, text=True)
  try:
    assert holder.stdout.readline().strip() == "held"
    yield holder
  finally:
    holder.kill()
    holder.wait()
    holder.stdout.close()


def test_second_writer_is_refused_naming_the_holder(tmp_path, capsys):
  """While one process holds a study folder, `hipexo run` into it exits 3 with one line naming the
  holder's pid, before anything is computed; the lock goes with its holder, even killed."""
  from hipexo_jax.cli import main as cli
  from short import SHORT_TOML
  out = tmp_path / "o"
  with holding(out, 60) as holder:
    cfg = tmp_path / "c.toml"
    cfg.write_text("[study]\nsubjects = 1\nchunk_size = 1\n" + SHORT_TOML)
    assert cli.main(["run", "--config", str(cfg), "--out", str(out)]) == errors.EXIT_LOCKED
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"pid {holder.pid}" in err[0], err
    assert not (out / "chunks").exists()
  with storage.locked(out):  # released by the holder's death
    pass


def test_lock_waits_when_asked(tmp_path, monkeypatch):
  """With HIPEXO_LOCK_WAIT, a second writer waits for the holder instead of refusing; a bad value
  is refused in one line naming the variable."""
  out = tmp_path / "o"
  with holding(out, 2):
    monkeypatch.setenv("HIPEXO_LOCK_WAIT", "0.3")
    with pytest.raises(errors.Locked, match="after waiting 0.3 s"):
      with storage.locked(out):
        pass
    monkeypatch.setenv("HIPEXO_LOCK_WAIT", "120")
    t0 = time.time()
    with storage.locked(out):  # acquired once the holder exits
      assert 0.5 < time.time() - t0 < 60  # it waited for the holder (2 s of sleep)
  monkeypatch.setenv("HIPEXO_LOCK_WAIT", "soon")
  with pytest.raises(ValueError, match="HIPEXO_LOCK_WAIT"):
    with storage.locked(out):
      pass


def test_two_studies_may_not_share_a_folder(tmp_path):
  with pytest.raises(ValueError, match="share a folder"):
    runner.compute([(tmp_path / "x", spec()), (tmp_path / "x" / ".." / "x", dataclasses.replace(spec(), seed=9))])
  assert not pathlib.Path(tmp_path / "x").exists()


def _measured_oracle(monkeypatch, chunk=CHUNK):
  """An oracle study whose per-subject parameters (its measured landscapes) are a stand-in: each
  subject's its own function of its id, no physics; `calls` records each call's subject ids."""
  from hipexo_jax.experiment import trials
  from hipexo_jax.personalize.oracle import OracleConfig, OracleParams
  calls = []
  def measured(personalizer, subs, ids, seed, cfg):
    if not isinstance(personalizer, OracleConfig):
      return None
    calls.append(list(ids))
    rng = [np.random.default_rng(int(i)) for i in ids]
    return [OracleParams(points=r.uniform(10, 60, (OracleConfig.N_POINTS, 2)).astype(np.float32),
                         closest=r.uniform(10, 60, 2).astype(np.float32)) for r in rng]
  monkeypatch.setattr(trials, "subject_params", measured)
  return dataclasses.replace(spec(chunk), protocol=SHORT.replace(personalizer=OracleConfig())), calls


def test_per_subject_parameters_of_an_unfinished_chunk_are_computed_once(tmp_path, monkeypatch, capsys):
  """The oracle's per-subject parameters (its measured landscapes, minutes of simulation a chunk)
  are kept for an unfinished chunk: a second streamed run of it reads them, bit for bit, instead of
  measuring again; a damaged file is moved aside and they are measured again; the chunk's file
  drops them."""
  from hipexo_jax.study import execute
  from hipexo_jax.study.store import ChunkStore
  sp, calls = _measured_oracle(monkeypatch)
  store = ChunkStore(tmp_path)
  subs, ids, _, n = sp.chunk_subjects(0)
  first = execute.own_params(sp, subs[:n], ids[:n], store, 0)
  again = execute.own_params(sp, subs[:n], ids[:n], store, 0)
  assert len(calls) == 1 and store.own_path(0).exists()
  for a, b in zip(first, again):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
      np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
      assert np.asarray(x).dtype == np.asarray(y).dtype
  plain = ChunkStore(tmp_path / "plain")  # a personalizer with no per-subject parameters: the protocol's, nothing kept
  got = execute.own_params(spec(), subs[:n], ids[:n], plain, 0)
  assert len(got) == n and not plain.own_path(0).exists()
  for x, y in zip(jax.tree.leaves(got[0]), jax.tree.leaves(spec().protocol.traced())):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
  raw = bytearray(store.own_path(0).read_bytes())
  raw[-200] ^= 0xFF
  store.own_path(0).write_bytes(raw)
  execute.own_params(sp, subs[:n], ids[:n], store, 0)
  assert len(calls) == 2 and "moved to" in capsys.readouterr().err
  store.finish(0, {"x": np.zeros(n)}, sp.fingerprint(0))
  assert not store.own_path(0).exists()


def test_per_subject_parameters_of_several_chunks_are_computed_a_width_at_a_time(tmp_path, monkeypatch):
  """An accelerator's way (`execute.own_params_of_chunks` with a width, as a streamed run passes its
  lanes there): the chunks still without kept parameters are computed as many whole chunks a call
  as the width holds, a kept chunk is not computed again, and each chunk's kept file is the one
  the chunk-a-call way keeps, bit for bit; width 0 (a CPU's) is one chunk a call."""
  from hipexo_jax.study import execute
  from hipexo_jax.study.store import ChunkStore
  sp, calls = _measured_oracle(monkeypatch, chunk=2)  # 5 subjects: chunks of 2, 2 and 1
  chunks = [(i, s[:n], d[:n]) for i, (s, d, _, n) in ((i, sp.chunk_subjects(i)) for i in range(3))]
  one = ChunkStore(tmp_path / "one")
  execute.own_params_of_chunks(sp, chunks, one, width=0)
  assert calls == [[0, 1], [2, 3], [4]]
  calls.clear()
  many = ChunkStore(tmp_path / "many")
  many.open(sp.manifest(), sp.fingerprint)
  execute.own_params_of_chunks(sp, chunks[1:2], many, width=0)  # chunk 1 kept already
  calls.clear()
  got = execute.own_params_of_chunks(sp, chunks, many, width=4)
  assert calls == [[0, 1, 4]]  # chunks 0 and 2 in one call of 3 subjects; chunk 1 read back
  for i in range(3):
    a, b = np.load(one.own_path(i)), np.load(many.own_path(i))
    for k in a.files:
      if not k.startswith("_"):
        np.testing.assert_array_equal(a[k], b[k], err_msg=f"chunk {i} {k}")
    assert len(got[i]) == len(chunks[i][1])
  calls.clear()
  execute.own_params_of_chunks(sp, chunks, ChunkStore(tmp_path / "narrow"), width=1)  # narrower than a chunk
  assert calls == [[0, 1], [2, 3], [4]]  # still whole chunks, one a call


def test_a_streamed_run_computes_its_chunks_parameters_a_width_at_a_time(tmp_path, monkeypatch):
  """`stream_chunks` hands every unfinished chunk's parameters to `own_params_of_chunks` with
  `params_width(lanes)`: a CPU's one chunk a call, an accelerator's its lanes (stood in for here),
  and the study it writes is the same either way (no physics: `short.fake_stream`)."""
  from hipexo_jax.study import execute
  sp, calls = _measured_oracle(monkeypatch, chunk=2)
  monkeypatch.setattr(stream, "stream", fake_stream())
  assert execute.params_width(4) == (0 if jax.default_backend() == "cpu" else 4)
  monkeypatch.setattr(execute, "params_width", lambda lanes: 0)  # a CPU's, whatever runs the test
  cpu = dataset.load(run(sp, tmp_path / "cpu", lanes=4))
  assert calls == [[0, 1], [2, 3], [4]]
  calls.clear()
  monkeypatch.setattr(execute, "params_width", lambda lanes: lanes)  # an accelerator's
  _same(dataset.load(run(sp, tmp_path / "gpu", lanes=4)), cpu)
  assert calls == [[0, 1, 2, 3], [4]]


def test_the_executor_reads_a_store_only_through_the_declared_interface(tmp_path):
  """`study.execute` uses a store only through `store.Store` (every attribute it reads from one,
  found in its source, so a new one cannot be missed, is declared there), and both stores
  implement all of it (`abc` refuses to make one that lacks a member): the folder's `ChunkStore`
  and a cluster worker's `cluster._Collect`, which keeps nothing on the worker's disk (no
  in-flight folder, no kept parameters). CI's slow cluster test once failed on a member the
  worker's store lacked; this catches it without a cluster or physics."""
  import ast
  import inspect

  from hipexo_jax.study import cluster, execute
  from hipexo_jax.study import store as store_lib
  tree = ast.parse(inspect.getsource(execute))
  attrs = [n for n in ast.walk(tree) if isinstance(n, ast.Attribute)]
  used = {n.attr for n in attrs if isinstance(n.value, ast.Name) and n.value.id == "store"}  # store.X
  used |= {n.attr for n in attrs if ast.unparse(n.value) == "studies[0][0]"}  # the first study's store
  declared = set(store_lib.Store.__abstractmethods__)
  assert {"finish", "pending_rows", "write_row", "own", "write_own", "inflight_folder"} <= used <= declared, used
  worker, folder = cluster._Collect(), store_lib.ChunkStore(tmp_path)
  assert isinstance(worker, store_lib.Store) and isinstance(folder, store_lib.Store)
  assert worker.inflight_folder is None and folder.inflight_folder == tmp_path / "chunks"
  assert worker.own(0, "x") is None and worker.pending_rows(0, "x", 3) == [None] * 3
  worker.finish(2, {"a": 1}, "x")
  assert worker.done == {2: {"a": 1}}
  class Partial(store_lib.Store):
    inflight_folder = None
  with pytest.raises(TypeError, match="abstract"):
    Partial()


def test_a_library_error_over_lines_reads_as_one_line(tmp_path):
  """`storage.atomic_write`: an OSError whose message spans lines (HDF5's did, on a full disk)
  becomes a one-line OutputError naming the file, and the temporary file is gone."""
  import errno
  from hipexo_jax.core import storage

  def fails(p):
    p.write_bytes(b"partial")
    raise OSError(errno.ENOSPC, "Can't close file (time = Fri\n, errno = 28, 'No space left on device')")
  with pytest.raises(errors.OutputError, match=r"study.nc: could not be written \(Can't close.*No space left") as e:
    storage.atomic_write(tmp_path / "study.nc", fails)
  assert "\n" not in str(e.value) and not list(tmp_path.iterdir())


def test_a_dataset_is_written_while_a_dask_client_is_active(tmp_path):
  """A study on the cluster writes its `study.nc` in the client's process: xarray then picks a
  distributed lock, which must not be named after the in-memory target (CI's cluster tests failed
  with "Semaphore or Lock `<_io.BytesIO ...>` not known"). A TCP scheduler in this process, no
  worker processes: the lock's name goes over the wire as it does on a real cluster."""
  import xarray as xr
  from distributed import Client, LocalCluster
  ds = xr.Dataset({"a": ("x", np.arange(3.0))}, attrs={"name": "t"})
  with LocalCluster(n_workers=0, processes=False, protocol="tcp", dashboard_address=None) as cluster, \
       Client(cluster):
    path = dataset.write(ds, tmp_path / "study.nc")
  np.testing.assert_array_equal(xr.load_dataset(path)["a"].values, ds["a"].values)
