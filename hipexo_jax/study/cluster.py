"""Chunks as tasks on a Dask distributed cluster: every core of a machine, or many machines.

A study is embarrassingly parallel over its chunks. `connect` gives a `distributed.Client` for a
run: a local cluster of `workers` worker processes on this machine (127.0.0.1 only, no dashboard),
an existing scheduler (`scheduler`: a `dask scheduler` with `dask worker`s, dask-jobqueue on
SLURM/PBS, dask-kubernetes), or a client the caller made; none for one worker (the in-process
path). `run_tasks` submits one task per chunk (per chunk index for settings run as lanes of one
loop; per share of the chunks for a streamed study) and writes each result on the client through
the study's own `ChunkStore` (one writer, its lock, fingerprints and checksums unchanged), so
workers need no shared filesystem and finished chunks are kept whatever happens later.

Why the results are the same bit for bit: a task runs the in-process path's own function
(`execute.compute_chunk`, `execute.lanes_of_settings`, `execute.stream_chunks`) on the same chunk,
so the same compiled program on the same inputs; each worker's XLA and BLAS thread pools are
sized to its share of the cores (`worker_env`), which changes how a step is spread over threads,
not what it computes (tests/test_cluster.py compares every per-subject array).

A worker that dies mid-task (killed, out of memory) loses only that task: the scheduler runs it
again on another worker (Dask's `distributed.scheduler.allowed-failures`, 3 deaths), and the
dataset is unchanged. A task that fails for a reason in its data ends the run in one line naming
the chunk; finished chunks are kept. Progress: each task's segments are sent to the client as
Dask events (`Worker.log_event`) and shown by one `progress.ClusterBar`.
"""

import contextlib
import dataclasses
import logging
import os
import queue
import time
import uuid

import numpy as np

from hipexo_jax.core import progress as progress_lib
from hipexo_jax.core import runtime
from hipexo_jax.core.errors import ClusterError
from hipexo_jax.core.validation import Integer
from hipexo_jax.study import execute
from hipexo_jax.study import store as store_lib

TOPIC = "hipexo-progress"


class Unreachable(ClusterError):
  """A scheduler that cannot be reached (address, TLS settings): one line, exit 5."""


class TaskFailed(ClusterError):
  """A task that failed for a reason in its data (not a worker's death): one line naming the chunk."""


def cores() -> int:
  """The cores this process may run on (its affinity mask, else os.cpu_count)."""
  try:
    return len(os.sched_getaffinity(0))
  except AttributeError:
    return os.cpu_count() or 1


# Cores per worker by default. Measured on this project's 2-core CPU (docs/cluster.md): one
# process's loop of 48 lanes already keeps 1.61 of the 2 cores busy through XLA's intra-op threads,
# and a one-thread worker's 24-lane loop costs about what the two-thread 48-lane loop does per lane
# and core (0.035 against 0.040 core-s per lane and simulated s), so 2 workers ran the main job
# 1.06× faster (`hipexo bench --population 48 --workers 2`), not enough for a second compile to be
# worth a default. Two cores each, on a machine of many, keeps each loop's threads where they paid
# here (not measured on more than 2 cores).
CORES_PER_WORKER = 2


def accelerated() -> bool:
  """Whether JAX's default backend here is an accelerator (a GPU or TPU), not the CPU."""
  import jax  # the backend is read only when the default is asked for (keeps `--help` light)
  return jax.default_backend() != "cpu"


def default_workers() -> int:
  """`--workers`' default: $HIPEXO_WORKERS if set; on an accelerator 1, this process alone, which
  runs on all of its devices (local CPU workers would each start a JAX of their own on the same
  GPU and take its memory: `hipexo run` on one H100 of 16 cores ended in CUDA_ERROR_OUT_OF_MEMORY
  with 8 of them); else one worker per `CORES_PER_WORKER` cores (1 on a machine of 2 or 3)."""
  env = os.environ.get("HIPEXO_WORKERS")
  if not env and accelerated():
    return 1
  return runtime.env_count("HIPEXO_WORKERS", max(cores() // CORES_PER_WORKER, 1))


def check_workers(workers) -> int:
  """`workers` (None: the default) as an integer >= 1, or a one-line error."""
  if workers is None:
    return default_workers()
  Integer(1)("workers", workers)
  return int(workers)


def worker_env(threads: int) -> dict:
  """Environment of a worker process given `threads` cores: XLA's intra-op pool and the BLAS
  pools at that size, so that N workers do not run N × cores threads on N cores. Set before the
  process starts (Dask's `distributed.nanny.pre-spawn-environ`): numpy reads the BLAS ones at
  import, XLA its flags when the backend starts. A flag of $XLA_FLAGS is kept."""
  own = os.environ.get("XLA_FLAGS", "")
  xla = f"--xla_cpu_multi_thread_eigen={'true' if threads > 1 else 'false'} intra_op_parallelism_threads={threads}"
  env = {k: str(threads) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
  env["XLA_FLAGS"] = f"{own} {xla}".strip()
  env["HIPEXO_WORKERS"] = "1"  # a worker never starts a cluster of its own
  return env


@contextlib.contextmanager
def connect(workers=None, scheduler: str | None = None, client=None, security=None, n_tasks: int | None = None):
  """The client a run submits to (None: one worker, the in-process path). `client`: the caller's;
  `scheduler`: an address (tcp:// or tls://, with `security` a `distributed.Security`; None: Dask's
  configured settings); else a local cluster of `workers` processes (default: `default_workers`;
  more than `n_tasks` are not started, as they would have nothing to do), each with its share of
  the cores' threads. Closed at exit, the local cluster with it (its workers are daemonic: they end
  with this process)."""
  if client is not None:
    yield client
    return
  if scheduler is not None:
    import dask
    from distributed import Client
    timeout = dask.config.get("distributed.comm.timeouts.connect")  # Dask's own setting (30 s)
    try:
      c = Client(scheduler, timeout=timeout, security=security)
    except (OSError, TimeoutError, ValueError) as e:
      raise Unreachable(f"scheduler={scheduler!r} cannot be reached in {timeout}: {e}") from None
    try:
      yield c
    finally:
      c.close()
    return
  n = check_workers(workers)
  if n_tasks is not None:
    n = min(n, max(int(n_tasks), 1))
  if n <= 1:
    yield None
    return
  import dask
  from distributed import Client, LocalCluster
  threads = max(cores() // n, 1)
  # the scheduler runs in this process: its INFO lines are noise
  logging.getLogger("distributed").setLevel(logging.ERROR)
  with dask.config.set({"distributed.nanny.pre-spawn-environ": worker_env(threads),
                        "distributed.admin.system-monitor.gil.enabled": False}):
    # no dashboard; the scheduler's own HTTP routes (health, metrics) on a free port of 127.0.0.1
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address=None, scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                           silence_logs=logging.CRITICAL)
  try:
    with Client(cluster) as c:
      yield c
  finally:
    cluster.close()


class _Remote(progress_lib.Bar):
  """A bar on a worker: what `execute`'s functions tell their bar, sent to the client as events."""

  def __init__(self, tag: str):
    self.tag = tag  # "run:task": a shared scheduler's events are every run's

  def _send(self, msg: dict):
    from distributed import get_worker
    get_worker().log_event(TOPIC, {"tag": self.tag, **msg})

  def chunk_started(self, lanes: int):
    self._send({"started": int(lanes)})

  def __call__(self, p):
    d = dataclasses.asdict(p.as_progress())
    d["sim_time_s"] = [float(x) for x in d["sim_time_s"]]
    d["running"] = [bool(x) for x in d["running"]]
    self._send({"progress": {k: (v.item() if isinstance(v, np.generic) else v) for k, v in d.items()}})


class _Collect(store_lib.Store):
  """A chunk store on a worker: keeps what a task finishes (the client writes it); a streamed
  task recomputes a chunk's rows kept by an earlier run (the same results). It keeps nothing on
  the worker's disk (no in-flight lanes, no kept per-subject parameters), which another machine's
  worker may not share."""

  inflight_folder = None

  def __init__(self):
    self.done = {}

  def own(self, index, fingerprint):
    return None

  def write_own(self, index, arrays, fingerprint):
    pass

  def pending_rows(self, index, fingerprint, n):
    return [None] * n

  def write_row(self, index, row, data, fingerprint):
    pass

  def finish(self, index, data, fingerprint):
    self.done[index] = data


def _task(kind: str, specs: list, indices: list, lanes, tag: str) -> dict:
  """Runs on a worker: {(study, chunk index): chunk arrays}, by the in-process path's function."""
  runtime.enable_compilation_cache()  # shared by the workers of one machine (one cache folder)
  bar = _Remote(tag)
  if kind == "chunk":
    return {(0, indices[0]): execute.compute_chunk(specs[0], indices[0], bar)}
  stores = [_Collect() for _ in specs]
  if kind == "lanes":
    execute.lanes_of_settings(list(zip(stores, specs)), indices, False, bar=bar)
  else:
    execute.stream_chunks(list(zip(stores, specs)), [tuple(x) for x in indices], lanes, bar=bar)
  return {(s_i, i): data for s_i, st in enumerate(stores) for i, data in st.done.items()}


@dataclasses.dataclass
class Task:
  """One task: `kind` ("chunk", "lanes", "stream") over `specs`' chunks `indices` (for a stream,
  (study, chunk) pairs), its results written to `stores` (the client's, one per spec), `subjects`
  the subject runs it holds (for the bar), `label` what an error names."""
  kind: str
  specs: list
  stores: list
  indices: list
  subjects: int
  label: str
  lanes: int | None = None


def run_tasks(client, tasks: list, progress: bool, desc: str, sched=None, prior=None, finish_s: float = 0.0):
  """Submits `tasks` to `client` and writes each result through its stores as it comes; one bar.
  Ctrl-C cancels the tasks not finished (finished chunks are kept); a task's own error ends the
  run in one line naming it, after the others are cancelled."""
  if not tasks:
    return
  events = queue.Queue()
  bar = progress_lib.cluster_bar(progress, [t.subjects for t in tasks], desc, len(client.scheduler_info()["workers"]),
                                 sched=sched, prior=prior, finish_s=finish_s)
  run = uuid.uuid4().hex[:8]
  if bar is not None:
    client.subscribe_topic(TOPIC, lambda ev: events.put(ev[1]))
  workers = client.scheduler_info()["workers"].values()
  gpu = {"GPU": 1} if any(w.get("resources", {}).get("GPU") for w in workers) else None  # one chunk per GPU
  futures = {client.submit(_task, t.kind, t.specs, t.indices, t.lanes, f"{run}:{j}", key=f"hipexo-{run}-{j}",
                           pure=False, resources=gpu): (j, t) for j, t in enumerate(tasks)}
  pending = set(futures)
  try:
    while pending:
      time.sleep(0.2)
      done = {f for f in pending if f.done()}
      pending -= done
      _drain(events, bar, run)
      for f in done:
        j, t = futures[f]
        if f.status != "finished":
          exc = f.exception()
          client.cancel(list(pending))
          pending = set()
          raise TaskFailed(f"{t.label} failed on a worker: {type(exc).__name__}: {exc}") from None
        for (s_i, i), data in f.result().items():
          t.stores[s_i].finish(i, data, t.specs[s_i].fingerprint(i))
        if bar is not None:
          bar.task_done(j)
  except BaseException:
    if pending:
      client.cancel(list(pending))
    raise
  finally:
    if bar is not None:
      client.unsubscribe_topic(TOPIC)
      bar.close()


def _drain(events: queue.Queue, bar, run: str):
  """The events of this run's tasks, to the bar."""
  while bar is not None:
    try:
      msg = events.get_nowait()
    except queue.Empty:
      return
    owner, _, j = str(msg.get("tag", "")).partition(":")
    if owner != run:
      continue
    if "started" in msg:
      bar.task_started(int(j), msg["started"])
    elif "progress" in msg:
      bar.task_progress(int(j), progress_lib.Progress(**msg["progress"]))
