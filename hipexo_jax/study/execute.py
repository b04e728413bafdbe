"""How a study's chunks are computed: chunk after chunk (`compute_chunk`), several settings'
chunks as lanes of one loop (`lanes_of_settings`), or subjects streamed through lanes
(`stream_chunks`). Each writes, through the chunk store, exactly the chunk files a plain run of
each study would write; which chunks to compute is the runner's decision (`runner`)."""

import dataclasses

import jax
import numpy as np

from hipexo_jax.core import progress as progress_lib
from hipexo_jax.experiment import inflight, stream, trials
from hipexo_jax.personalize.lanes import Lanes
from hipexo_jax.study import dataset, eta_prior

INFLIGHT = "inflight.npz"  # a streamed run's walking lanes, saved when it is interrupted (`stream_chunks`)


def own_params(spec, subs, ids, store=None, index: int | None = None) -> list:
  """Each subject's traced ProtocolParams of `spec`: its protocol's, with the personalizer's
  per-subject parameters where it has them (`trials.subject_params`, e.g. the oracle's landscape).
  With `store` and chunk `index`, those per-subject parameters are kept there (`ChunkStore.own`)
  until the chunk is written, so that a streamed run interrupted before the chunk's last subject
  finished does not compute them again (the oracle's measured landscapes: minutes of simulation per
  chunk); a kept file whose leaves do not fit the protocol's parameters is recomputed."""
  return own_params_of_chunks(spec, [(index, subs, ids)], store)[index]


def own_params_of_chunks(spec, chunks, store=None, width: int = 0) -> dict:
  """`own_params` of several chunks of `spec` ((index, subjects, ids) each; {index: list}): the
  chunks with no kept parameters are computed together, as many whole chunks a call as `width`
  subjects hold (at least one chunk a call; 0: one chunk a call), and each chunk's are kept
  (`store`) as soon as its call returns. One call for many subjects is what an accelerator wants
  (the oracle's landscapes on one H100: 48 subjects in one call walked in ~34 s, in three calls of
  16 in ~72 s, after the same ~65-s compile; docs/throughput.md); a chunk a call keeps a CPU's
  landscapes as they come (~10 min a chunk of 16 on 2 cores)."""
  base = spec.protocol.traced()
  leaves, treedef = jax.tree.flatten(base)
  out, batch = {}, []

  def kept(i, n):
    got = store.own(i, spec.fingerprint(i)) if store is not None else None
    if got is None or len(got) != len(leaves) or not all(
        got[f"leaf_{k:03d}"].shape == (n,) + np.shape(x) for k, x in enumerate(leaves)):
      return None
    return [treedef.unflatten([got[f"leaf_{k:03d}"][j] for k in range(len(leaves))]) for j in range(n)]

  def compute():
    own = trials.subject_params(spec.protocol.personalizer, [s for _, subs, _ in batch for s in subs],
                                [int(x) for _, _, ids in batch for x in ids], spec.seed, spec.protocol)
    at = 0
    for i, subs, _ in batch:
      if own is None:
        out[i] = [base] * len(subs)
        continue
      out[i] = [base.replace(personalizer=q) for q in own[at:at + len(subs)]]
      at += len(subs)
      if store is not None:
        per = [jax.tree.leaves(q) for q in out[i]]
        store.write_own(i, {f"leaf_{k:03d}": np.stack([np.asarray(q[k]) for q in per]) for k in range(len(leaves))},
                        spec.fingerprint(i))
    batch.clear()

  for i, subs, ids in chunks:
    have = kept(i, len(subs))
    if have is not None:
      out[i] = have
      continue
    if batch and sum(len(s) for _, s, _ in batch) + len(subs) > width:
      compute()
    batch.append((i, list(subs), list(ids)))
  if batch:
    compute()
  return out


def params_width(lanes: int) -> int:
  """How many subjects' per-subject parameters a streamed run computes a call
  (`own_params_of_chunks`): its lanes on an accelerator; on a CPU a chunk a call (0), so that each
  chunk's measured landscapes (~10 min of 2 cores for 16) are kept as they come, where a wider call
  could not be cut short (an interrupt waits for the call to end)."""
  return 0 if jax.default_backend() == "cpu" else int(lanes)


def compute_chunk(spec, index: int, bar=None, compact: float | None | str = "default") -> dict:
  """The protocol for chunk `index` of `spec`: a chunk file's arrays over its real subjects (`bar`:
  a `progress.StudyBar` told of every segment). The chunk's subjects are one loop of as many lanes
  (`stream.stream` with nothing queued), which compacts as its subjects stop (`compact`: the
  threshold, None for never); every subject's results are the ones `trials.run` gives the chunk."""
  subs, ids, meta, n = spec.chunk_subjects(index)
  if bar is not None:
    bar.chunk_started(len(subs))
  rows = [None] * len(subs)

  def on_done(idx, r):
    for j, i in enumerate(idx):
      rows[i] = {k: v[j] for k, v in r.items()}
  jobs = [(s, int(i), q) for s, i, q in zip(subs, ids, own_params(spec, subs, ids))]
  stream.stream(jobs, spec.protocol, len(jobs), seed=spec.seed, on_done=on_done, compact=compact,
                progress=None if bar is None else (lambda p: bar(p.as_progress())))
  return dataset.payload({k: np.stack([row[k] for row in rows]) for k in rows[0]}, subs, meta, n)


def lane_subjects(specs, index: int) -> list:
  """`spec.chunk_subjects(index)` for each spec of a lane group, sampled once per distinct event
  (the only population field in which a group's specs may differ; 256 subjects take ~2 s)."""
  memo = {}
  for sp in specs:
    key = tuple(sp.event.items())
    if key not in memo:
      memo[key] = sp.chunk_subjects(index)
  return [memo[tuple(sp.event.items())] for sp in specs]


def lanes_protocol(specs):
  """(the loop's ProtocolConfig, wrap(j, params), outputs(j, results)) for specs that run as lanes
  of one loop. Where their personalizers differ (`runner.compute(methods=True)`), the loop runs
  them all (`personalize.lanes.Lanes`): `wrap` makes spec j's lane parameters, `outputs` gives back
  spec j's results under its own method's names."""
  members = []
  for sp in specs:
    m = sp.protocol.static().personalizer
    if m not in members:
      members.append(m)
  if len(members) == 1:
    return specs[0].protocol, lambda j, q: q, lambda j, r: r
  lanes = Lanes(tuple(members))
  which = [members.index(sp.protocol.static().personalizer) for sp in specs]
  cfg = dataclasses.replace(specs[0].protocol, personalizer=lanes)
  return (cfg, lambda j, q: q.replace(personalizer=lanes.params(which[j], q.personalizer)),
          lambda j, r: lanes.member_outputs(r, which[j]))


def lanes_of_settings(group, todo, progress: bool, bar=None):
  """Chunks `todo` of every study in `group` ((ChunkStore, spec) pairs of one population and
  compiled loop), one call per chunk index: lanes = settings × the chunk's subjects, each lane with
  its setting's traced parameters and its subject's own stream, so each setting's chunk file is
  the one its own study would write (`bar`: told of every segment instead of a bar of its own)."""
  specs = [s for _, s in group]
  base = specs[0]
  if bar is None:
    bar = progress_lib.study_bar(progress and bool(todo), base.n_chunks, base.n_chunks - len(todo),
                                 desc=f"{len(specs)} settings as lanes", subjects=base.subjects * len(specs),
                                 chunk_size=base.chunk_size * len(specs))
  cfg, wrap, outputs = lanes_protocol(specs)
  for i in todo:
    per = lane_subjects(specs, i)  # the same subjects, but for a per-spec event
    k = len(per[0][0])
    pp = [wrap(j, q) for j, (sp, (subs, ids, _, _)) in enumerate(zip(specs, per)) for q in own_params(sp, subs, ids)]
    if bar is not None:
      bar.chunk_started(k * len(specs))
    r = trials.run([x for subs, *_ in per for x in subs], cfg, seed=base.seed,
                   subject_ids=np.concatenate([ids for _, ids, _, _ in per]), protocol_params=pp, progress=bar)
    for j, ((store, spec), (subs, _, meta, n)) in enumerate(zip(group, per)):
      data = dataset.payload(outputs(j, {key: v[j * k:(j + 1) * k] for key, v in r.items()}), subs, meta, n)
      store.finish(i, data, spec.fingerprint(i))
    if bar is not None:
      bar.chunk_done()
  if bar is not None:
    bar.close()


def stream_chunks(studies, todo, lanes: int, progress: bool = False, bar=None) -> stream.StreamStats | None:
  """The chunks `todo` ((study index, chunk index) pairs) of `studies` ((ChunkStore, spec) pairs of
  one population and compiled loop: the same spec but for traced fields) streamed through `lanes`
  lanes: jobs are settings × subjects in chunk order, and each setting's chunk file is written
  (atomically) once its last subject finishes, the file its chunked run writes. Until then each
  finished subject's row is kept in the store's pending rows, so a rerun after an interruption
  streams only the subjects not yet finished. Returns the run's `stream.StreamStats` (None when
  nothing was left to run; `bar`: told of every segment instead of a bar of its own). An
  interrupted run also leaves its walking lanes' state in the first study's chunks/inflight.npz
  (`experiment.inflight`), which the next run takes up, so a subject longer than a sitting is not
  restarted (not for a store without a `chunks` folder)."""
  base, todo = studies[0][1], set(todo)
  cfg, wrap, outputs = lanes_protocol([sp for _, sp in studies])
  jobs, where, keys, chunks = [], [], [], {}

  def write_if_complete(s_i, i):
    c = chunks[(s_i, i)]
    if any(x is None for x in c["rows"]):
      return
    store, sp = studies[s_i]
    data = {k: np.stack([x[k] for x in c["rows"]]) for k in c["rows"][0]}
    store.finish(i, dataset.payload(data, c["subs"], c["meta"], c["n"]), sp.fingerprint(i))
    del chunks[(s_i, i)]

  order, need = [], {s_i: [] for s_i in range(len(studies))}
  for i in sorted({i for _, i in todo}):
    for s_i, ((store, sp), (subs, ids, meta, n)) in enumerate(
      zip(studies, lane_subjects([sp for _, sp in studies], i))
    ):
      if (s_i, i) not in todo:
        continue
      rows = store.pending_rows(i, sp.fingerprint(i), n)
      chunks[(s_i, i)] = {"subs": subs, "ids": ids, "meta": meta, "n": n, "rows": rows}
      order.append((s_i, i))
      if any(r is None for r in rows):  # none left: no parameters needed
        need[s_i].append((i, subs[:n], ids[:n]))
  own = {(s_i, i): q for s_i, (store, sp) in enumerate(studies) if need[s_i]
         for i, q in own_params_of_chunks(sp, need[s_i], store, params_width(lanes)).items()}
  for s_i, i in order:
    c, sp = chunks[(s_i, i)], studies[s_i][1]
    for j in range(c["n"]):
      if c["rows"][j] is None:
        jobs.append((c["subs"][j], int(c["ids"][j]), wrap(s_i, own[(s_i, i)][j])))
        where.append((s_i, i, j))
        keys.append(f"{sp.fingerprint(i)}:{j}")
    write_if_complete(s_i, i)
  folder = studies[0][0].inflight_folder  # None: a store that keeps nothing on disk (a cluster worker's)
  checkpoint = None if folder is None else folder / INFLIGHT
  if not jobs:
    if checkpoint is not None:
      inflight.remove(checkpoint)
    return None
  prior = eta_prior.for_protocols([sp.protocol for _, sp in studies])
  if bar is None:
    bar = progress_lib.stream_bar(
      progress,
      len(jobs),
      desc=f"{len(jobs)} subject runs through {min(lanes, len(jobs))} lanes",
      sched=stream.schedule(cfg=studies[0][1].protocol),
      prior=prior,
    )

  def on_done(idx, r):
    for row, job in enumerate(idx):
      s_i, i, j = where[job]
      c = chunks[(s_i, i)]
      c["rows"][j] = outputs(s_i, {k: v[row] for k, v in r.items()})
      store, sp = studies[s_i]
      store.write_row(i, j, c["rows"][j], sp.fingerprint(i))
      write_if_complete(s_i, i)
  try:
    return stream.stream(jobs, cfg, lanes, seed=base.seed, on_done=on_done, progress=bar, checkpoint=checkpoint,
                         job_keys=keys)
  finally:
    if bar is not None:
      bar.close()
