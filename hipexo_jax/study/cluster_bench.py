"""`hipexo bench --population N --workers W`: the real job (`hipexo run`'s study of N adults, seed
0, its default personalizer) in this process and then on a local cluster of W worker processes,
side by side in one run, into temporary folders: wall time of each, the cores each kept busy (CPU
time over wall), the cluster's start-up (s), each worker's peak memory (MB), and whether
`summary.json` (but its config's chunk size) and every per-subject array are the same.

The in-process run uses `hipexo run`'s chunks (min(N, 48)); the cluster run chunks of ceil(N / W)
subjects, one per worker (a subject's results do not depend on its chunk: the comparison checks it)."""

import json
import os
import resource
import tempfile
import time

import jax
import numpy as np

from hipexo_jax.core import limits, runtime
from hipexo_jax.experiment import protocol
from hipexo_jax.personalize import registry
from hipexo_jax.report import summary as summaries
from hipexo_jax.study import cluster, dataset, runner
from hipexo_jax.study.spec import StudySpec


def _cpu_s() -> float:
  t = os.times()
  return t.user + t.system + t.children_user + t.children_system


def _worker_stats():
  """Runs on a worker: (pid, peak resident memory in MB)."""
  return os.getpid(), resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _summary_text(ds) -> str:
  """`summary.json`'s content but for the config's chunk size (the two runs' chunks differ by design)."""
  s = summaries.summarize(ds)
  s["config"] = {k: v for k, v in s["config"].items() if k != "chunk_size"}
  return json.dumps(s, sort_keys=True, default=str)


def workers_throughput(n: int, workers: int, cfg: protocol.ProtocolConfig | None = None) -> dict:
  """The study of `n` adults in-process, then on `workers` local worker processes (module docstring)."""
  cluster.check_workers(workers)
  if workers < 2:
    raise ValueError(f"workers={workers} is not allowed with --population: at least 2 (1 is the in-process run it is "
                     "compared with)")
  cfg = cfg or protocol.ProtocolConfig(personalizer=registry.config(limits.RUN_PERSONALIZER))
  runtime.enable_compilation_cache()
  base = dict(preset="adults", subjects=n, seed=0, protocol=cfg)
  out = {"population": n, "workers": workers, "personalizer": cfg.personalizer.name, "cores": cluster.cores(),
         "device": str(jax.devices()[0].device_kind)}
  data = {}
  with tempfile.TemporaryDirectory(prefix="hipexo-bench-") as tmp:
    spec = StudySpec(chunk_size=min(n, limits.STUDY["chunk_size"]), **base)
    c0, t0 = _cpu_s(), time.perf_counter()
    path = runner.run_study(spec, os.path.join(tmp, "in_process"), progress=False, workers=1)
    wall = time.perf_counter() - t0
    out["in_process"] = {"chunk_size": spec.chunk_size, "wall_s": wall, "cores_busy": (_cpu_s() - c0) / wall}
    data["in_process"] = dataset.load(path)
    spec = StudySpec(chunk_size=-(-n // workers), **base)
    c0, t0 = _cpu_s(), time.perf_counter()
    with cluster.connect(workers=workers) as c:
      start = time.perf_counter() - t0
      path = runner.run_study(spec, os.path.join(tmp, "cluster"), progress=False, client=c)
      wall = time.perf_counter() - t0
      stats = list(c.run(_worker_stats).values())
    cpu = _cpu_s() - c0  # the workers' CPU time is counted once they exit (children of this process)
    out["cluster"] = {"chunk_size": spec.chunk_size, "wall_s": wall, "start_up_s": start,
                      "cores_busy": cpu / wall, "worker_peak_mb": [round(mb, 1) for _, mb in stats]}
    data["cluster"] = dataset.load(path)
  a, b = data["in_process"], data["cluster"]
  same = set(a.data_vars) == set(b.data_vars) and all(
      np.array_equal(a[v].values, b[v].values, equal_nan=a[v].dtype.kind == "f") for v in a.data_vars)
  out["same_per_subject_arrays"] = bool(same)
  out["same_summary"] = _summary_text(a) == _summary_text(b)
  out["speedup"] = out["in_process"]["wall_s"] / out["cluster"]["wall_s"]
  return out
