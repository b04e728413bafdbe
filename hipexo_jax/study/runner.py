"""Resumable population studies: a study into its folder, many studies in the fewest loops, sweeps.

`run_study(spec, out_dir)` runs the protocol for `spec.subjects` subjects of a preset population
in chunks of `spec.chunk_size` (the last chunk padded, so every chunk has one compiled shape).
Each finished chunk is written atomically (`store.ChunkStore`), so a killed run loses at most the
chunk in flight; a rerun into the same folder checks that the folder holds the same study and
skips finished chunks. Subject i always uses PRNG stream fold_in(key(seed), i), so the dataset
does not depend on the chunk size or on interruptions. At the end the chunks are joined into
`study.nc` (`dataset.build`), a self-describing xarray dataset over (subject, action update), with
the config, seed, package version and git commit as attributes and its content's digest.

The spec is read here, once: the store is given the folder, the manifest and each chunk's
fingerprint; the population slicer the population's fields; the dataset the protocol's stopping
rule and the study's attributes (`spec.py`).
"""

import contextlib
import dataclasses
import json
import pathlib
import sys

import numpy as np

from hipexo_jax.core import runtime, storage
from hipexo_jax.core import progress as progress_lib
from hipexo_jax.core.validation import Integer
from hipexo_jax.experiment import batch, stream, trials
from hipexo_jax.personalize import lanes as lanes_lib
from hipexo_jax.people import population
from hipexo_jax.report import summary
from hipexo_jax.study import cluster, dataset, eta_prior, execute
from hipexo_jax.study.spec import StudySpec
from hipexo_jax.study.store import ChunkStore


def _describe(spec: StudySpec) -> str:
  return f"{spec.preset}, {spec.protocol.personalizer.name}"


# The ETA's allowance for what follows a study's last chunk (assembling study.nc, the summary, the
# figures, the process's exit): measured on this 2-core CPU on the day `stream.STEP_US` was, 5.3 s
# after the main job's last segment (sims/eta_check.py's trace, 2026-12-21); a bar scales it by how
# much slower than the table the loop runs (`Schedule.finish_scale`).
ASSEMBLY_S = 5.3


def run_study(spec: StudySpec, out_dir, progress: bool = True, lanes: int | None = None,
              compute_chunk=execute.compute_chunk, workers: int | None = 1, scheduler: str | None = None,
              client=None, security=None, upto: int | None = None) -> pathlib.Path | None:
  """Runs (or resumes) a study into `out_dir`; returns the path of `study.nc`. One writer at a
  time (`storage.locked`). `lanes`: stream the subjects through this many lanes of one compiled
  loop (`stream.stream`) instead of running chunk after chunk; the chunk files, and so the
  dataset, are the same (each written when its last subject finishes). `compute_chunk(spec,
  index, bar) -> arrays`: how a chunk is computed when chunked (default: the protocol in MJX;
  tests of the storage logic pass a cheap one, always in this process). `workers`, `scheduler`,
  `client`, `security`: where the chunks run (`cluster.connect`: 1, the default here, is this
  process; None `cluster.default_workers`; the same dataset bit for bit either way). `upto`:
  compute only the chunks before this index, chunk after chunk in this process (a long study in
  parts, each part's chunks finished and kept; `partial_dataset` reads them); None is returned
  while chunks are left."""
  out = pathlib.Path(out_dir)
  if lanes is not None:
    Integer(1)("lanes", lanes)
  if upto is not None:
    Integer(1)("upto", upto)
  _check_unit_size([(out, spec)], lanes)  # before anything is built
  trials.check_devices(spec.protocol)
  if compute_chunk is not execute.compute_chunk:
    workers, scheduler, client = 1, None, None
  cluster.check_workers(workers)
  with contextlib.ExitStack() as stack:
    group, missing = _open_unit(stack, [(out, spec)])
    if upto is not None and any(i >= upto for _, i in missing):
      _in_process(group, [(s, i) for s, i in missing if i < upto], False, None, compute_chunk)
      return None
    _dispatch([(group, missing)], progress, lanes, (workers, scheduler, client, security), compute_chunk, ASSEMBLY_S)
    return assemble(spec, group[0][0])


# `hipexo run`'s chunk on an accelerator: the unit a chunk file holds. Streamed (`stream_lanes`), a
# chunk's file is written when its last subject finishes and every finished subject's row is kept
# before that, so the chunk bounds neither the loop's width nor what an interruption loses; 1,024
# keeps a 100,000-subject study at ~100 files.
ACCELERATOR_CHUNK = 1024


def stream_lanes(spec: StudySpec) -> tuple[int | None, str]:
  """The lanes to stream `spec`'s subjects through on this backend (`stream.best_width`: its
  measured step cost, `stream.STEP_US`, and the protocol's end times, `eta_prior`, else its cap)
  and a line that says so; None where the backend has no measured cost."""
  import jax
  q = eta_prior.for_protocol(spec.protocol)
  cfg = spec.protocol
  if q is not None:
    mean_s, longest_s, source = float(np.mean(q)), float(np.max(q)), "the protocol's measured end times"
  else:
    mean_s = longest_s = cfg.zero_torque_s + cfg.max_assist_s + cfg.final_hold_s
    source = "the protocol's cap (no measured end times)"
  w = stream.best_width(spec.subjects, mean_s, longest_s)
  if w is None:
    return None, ""
  t = stream.modelled_wall_s(w, spec.subjects, mean_s, longest_s)
  return w, (f"{spec.subjects} subjects streamed through {w} lanes, chunks of {spec.chunk_size}: the fastest width "
             f"modelled on {jax.default_backend()}'s measured step cost (stream.STEP_US) for {source} "
             f"(mean {mean_s:.0f} s, longest {longest_s:.0f} s); modelled wall {t / 60:.1f} min")


def _dispatch(plan: list, progress: bool, lanes: int | None, where: tuple, compute_chunk=execute.compute_chunk,
              finish_s: float = 0.0) -> None:
  """Computes the opened units of `plan` ((group, missing) pairs, `_open_unit`'s): the one place
  where a run chooses how. On a cluster (`where`: `cluster.connect`'s workers, scheduler, client,
  security), every unit's missing chunks are tasks of one run under one bar; where that is this
  process alone, each unit here (`_in_process`). `finish_s`: the ETA's allowance for what follows."""
  n_tasks = sum(len({i for _, i in missing}) for _, missing in plan)
  with cluster.connect(*where, n_tasks=n_tasks) as c:
    if c is not None:
      tasks = [t for group, missing in plan if missing
               for t in _tasks(group, sorted({i for _, i in missing}), lanes, c, set(missing))]
      specs = [sp for group, _ in plan for _, sp in group]
      cluster.run_tasks(c, tasks, progress, f"{len(specs)} studies" if len(specs) > 1 else _describe(specs[0]),
                        stream.schedule(cfg=specs[0].protocol), eta_prior.for_protocols([sp.protocol for sp in specs]),
                        finish_s)
      return
  for group, missing in plan:
    _in_process(group, missing, progress, lanes, compute_chunk, finish_s)


def _in_process(group: list, missing: list, progress: bool, lanes: int | None, compute_chunk=execute.compute_chunk,
                finish_s: float = 0.0) -> None:
  """One unit's missing (study, chunk) pairs in this process: streamed through `lanes` lanes; a
  lane group's chunk by chunk as lanes of one loop; a study's chunk after chunk (`compute_chunk`)
  under a study bar."""
  if not missing:
    return
  if lanes is not None:
    execute.stream_chunks(group, set(missing), lanes, progress)
    return
  todo = sorted({i for _, i in missing})
  if len(group) > 1:
    execute.lanes_of_settings(group, todo, progress)
    return
  store, spec = group[0]
  bar = progress_lib.study_bar(progress, spec.n_chunks, spec.n_chunks - len(todo), desc=_describe(spec),
                               subjects=spec.subjects, chunk_size=spec.chunk_size,
                               sched=stream.schedule(cfg=spec.protocol), prior=eta_prior.for_protocol(spec.protocol),
                               finish_s=finish_s)
  for i in todo:
    store.finish(i, compute_chunk(spec, i, bar), spec.fingerprint(i))
    if bar is not None:
      bar.chunk_done()
  if bar is not None:
    bar.close()


def _tasks(group: list, todo: list, lanes: int | None, client, missing=None) -> list:
  """The cluster tasks of `group` ((ChunkStore, spec) pairs: one study, or settings that run as
  lanes of one loop) for its chunk indices `todo`: one per chunk (per chunk index of the group),
  or, streamed (`lanes`), the chunks in one contiguous share per worker."""
  specs, stores = [sp for _, sp in group], [st for st, _ in group]
  real = lambda s_i, i: min(specs[s_i].chunk_size, specs[s_i].subjects - i * specs[s_i].chunk_size)
  name = specs[0].protocol.personalizer.name if len(specs) == 1 else f"{len(specs)} settings"
  if lanes is not None:
    n = max(min(len(client.scheduler_info()["workers"]), len(todo)), 1)
    shares = [todo[k * len(todo) // n:(k + 1) * len(todo) // n] for k in range(n)]
    tasks = []
    for share in filter(None, shares):
      pairs = [(s_i, i) for i in share for s_i in range(len(specs)) if missing is None or (s_i, i) in missing]
      tasks.append(cluster.Task("stream", specs, stores, pairs, sum(real(*x) for x in pairs),
                                f"{name}: chunks {share[0]}-{share[-1]} streamed", lanes))
    return tasks
  kind = "chunk" if len(specs) == 1 else "lanes"
  return [
    cluster.Task(
      kind,
      specs,
      stores,
      [i],
      sum(real(s_i, i) for s_i in range(len(specs))),
      f"{name}: chunk {i} (subjects {i * specs[0].chunk_size}-{i * specs[0].chunk_size + real(0, i) - 1})",
    )
    for i in todo
  ]


def assemble(spec: StudySpec, store: ChunkStore) -> pathlib.Path:
  """Joins the chunk files into one dataset, written atomically as study.nc with its content's
  digest (so that `stored` can trust the file without its chunks)."""
  parts, commits = store.load(spec.n_chunks, spec.fingerprint)
  return dataset.write(dataset.build(parts, commits, spec.attrs(), spec.protocol), store.folder / "study.nc",
                       sealed=True)


def stored(spec: StudySpec, out_dir):
  """The finished study in `out_dir` read from its `study.nc` alone, for a folder whose chunk files
  are gone (a committed result keeps only `study.nc` and `manifest.json`): nothing is computed or
  written; refused in one line unless the file is intact and this spec's (`dataset.read_trusted`)."""
  return dataset.read_trusted(out_dir, spec.manifest())


def finished_chunks(spec: StudySpec, out) -> int:
  """How many leading chunks of the study in `out` are finished, intact and this study's (a run
  may be writing the others). Read only: nothing is moved, written or recomputed."""
  store = ChunkStore(out)
  store.refuse_other(spec.manifest())
  return store.finished_prefix(spec.n_chunks, spec.fingerprint)


def partial_dataset(spec: StudySpec, out, chunks: int):
  """The dataset of the first `chunks` chunks of an unfinished study (in memory, never written as
  study.nc): its subjects are the first ones the finished study will have, bit for bit, and its
  attrs say how many (`partial`). `finished_chunks` says how many there are."""
  n = spec.n_chunks
  Integer(1, n)("chunks", chunks)
  parts, commits = ChunkStore(out).load(chunks, spec.fingerprint)
  ds = dataset.build(parts, commits, spec.attrs(), spec.protocol)
  ds.attrs.update({"subjects": int(ds.sizes["subject"]),
                   "partial": f"the first {chunks} of {n} chunks: {ds.sizes['subject']} of {spec.subjects} subjects"})
  return ds


def lane_groups(settings, methods: bool = False) -> list:
  """The groups (of two or more) of named settings that differ only in traced protocol fields
  (same population, same compiled loop; a personalizer's per-subject parameters, e.g. a prior's
  initial timings, are traced too): each group runs as lanes of one loop. `methods`: the
  personalizer and the event (traced per subject) may differ too (`personalize.lanes.Lanes`), but
  a method that `Lanes` refuses (`lanes.refusal`: a metabolic one) shares a loop only with its own
  method's settings."""
  groups = {}
  for name, sp in settings:
    st = sp.protocol.static()
    if methods and not lanes_lib.refusal(st.personalizer):
      key = (tuple((f.name, getattr(sp, f.name)) for f in dataclasses.fields(sp)
                   if f.name != "protocol" and f.name not in population.EVENT_FIELDS),
             tuple((f.name, getattr(st, f.name)) for f in dataclasses.fields(st) if f.name != "personalizer"))
    else:
      key = dataclasses.replace(sp, protocol=st)
    groups.setdefault(key, []).append((name, sp))
  return [g for g in groups.values() if len(g) > 1]


def _check_unit_size(unit: list, lanes: int | None):
  """A study's, or a lane group's, loop width within `batch.check_size`, before anything is built."""
  k, c = len(unit), unit[0][1].chunk_size
  if k > 1:
    batch.check_size(k * c, f"settings × chunk_size ({k} × {c})")
  else:
    batch.check_size(lanes or c, "lanes" if lanes else "chunk_size")


def _open_unit(stack: contextlib.ExitStack, unit: list):
  """Locks and opens each (folder, spec) of `unit` (in `stack`): ((ChunkStore, spec) pairs, the
  (study, chunk) pairs not yet finished intact, in chunk order)."""
  for folder, _ in unit:
    stack.enter_context(storage.locked(folder))
  stores = []
  for folder, spec in unit:
    store = ChunkStore(folder)
    store.open(spec.manifest(), spec.fingerprint)
    stores.append((store, spec))
  missing = [(s_i, i) for i in range(unit[0][1].n_chunks) for s_i, (store, sp) in enumerate(stores)
             if not store.verified(i, sp.fingerprint(i))]
  return stores, missing


def compute(studies: list, progress: bool = True, lanes: int | None = None, methods: bool = False,
            workers: int | None = 1, scheduler: str | None = None, client=None, security=None) -> None:
  """Computes (or resumes) the chunks of many studies, given as (folder, StudySpec) pairs, in as few
  compiled loops as they allow: the studies that differ only in traced fields (`lane_groups`) run
  as lanes of one loop, in the order their groups first appear; the others one after another.
  `methods`: studies that differ in their personalizer or event too share a loop
  (`personalize.lanes.Lanes`: every lane pays every method's per-window work; for a GPU).
  On a cluster (`workers`, `scheduler`, `client`: `run_study`'s) every study's and group's chunks
  are tasks of one run, so a sweep's settings run at once.
  Each folder then holds its finished chunk files (not `study.nc`: its own `run_study` assembles
  them, computing nothing). One dispatch (`_dispatch`) for this and `run_study`."""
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
  units, done = [], set()
  for j in range(len(pairs)):
    if j not in done:
      members = [i for i, _ in group_of[j]] if j in group_of else [j]
      units.append([pairs[i] for i in members])
      done.update(members)
  for unit in units:
    _check_unit_size(unit, lanes)
  with contextlib.ExitStack() as stack:
    _dispatch([_open_unit(stack, unit) for unit in units], progress, lanes, (workers, scheduler, client, security))


def run_sweep(settings: list[tuple[str, StudySpec]], out_dir, progress: bool = True, lanes: int | None = None,
              partial: bool = False, workers: int | None = 1, scheduler: str | None = None, client=None,
              security=None):
  """Runs (or resumes) one study per named setting into `out_dir/<name>/`, then writes
  `out_dir/sweep.nc`: the per-setting population summaries over a `setting` axis. Returns
  (sweep dataset, {name: study dataset}).

  `partial`: computes nothing and writes nothing; reads what another run has finished so far: the
  settings with at least one finished chunk, each on the leading chunks that all of them have
  finished (the same subjects, so the comparisons stay paired; `partial_dataset`). A setting with
  none is left out and named on stderr."""
  import xarray as xr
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
    compute([(out / name, sp) for name, sp in settings], progress, lanes, workers=workers, scheduler=scheduler,
            client=client, security=security)  # traced-only differences: lanes of one loop
    studies = {name: xr.load_dataset(run_study(spec, out / name, progress=progress)) for name, spec in settings}
  names = list(studies)
  keys = ("success_rate", "median_action_updates", "median_assisted_time_s", "median_effort_reduction")
  rows = [summary.summarize(ds) for ds in studies.values()]
  data = {k: (("setting",), np.array([np.nan if r[k] is None else r[k] for r in rows], float)) for k in keys}
  data["subjects"] = (("setting",), np.array([r["subjects"] for r in rows], np.int32))
  sweep = xr.Dataset(data, coords={"setting": np.array(names)})
  sweep.attrs.update({"title": "hipexo_jax sweep", "settings": json.dumps({n: s.manifest() for n, s in settings}),
                      "version": runtime.VERSION, "git_commit": runtime.git_commit()})
  if partial:
    sweep.attrs["partial"] = next(iter(studies.values())).attrs["partial"]
  else:
    dataset.write(sweep, out / "sweep.nc")
  return sweep, studies
