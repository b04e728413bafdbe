"""Chunks as tasks on a Dask cluster (`study.cluster`): a local cluster of 2 worker processes gives
the in-process dataset bit for bit (chunked, streamed, a sweep's settings as lanes), a worker
killed mid-chunk changes nothing, and bad cluster settings are one line before any work. On the
suite's short protocol and its 4-lane loop; the workers share the suite's compile cache."""

import os
import signal
import threading
import time

import numpy as np
import pytest

from hipexo_jax.core.errors import EXIT_BAD_INPUT, EXIT_CLUSTER
from hipexo_jax.study import cluster, dataset, runner
from hipexo_jax.study.spec import StudySpec

from short import CHUNK, SHORT  # noqa: E402  (the suite's shared short protocol)

pytestmark = pytest.mark.p1


def spec(subjects=8, **kw):
  return StudySpec(preset="adults", subjects=subjects, seed=4, chunk_size=CHUNK, protocol=SHORT, **kw)


def _same(ds, ref):
  assert set(ds.data_vars) == set(ref.data_vars), set(ds.data_vars) ^ set(ref.data_vars)
  for v in ref.data_vars:
    np.testing.assert_array_equal(ds[v].values, ref[v].values, err_msg=v)


@pytest.fixture(scope="module")
def local_cluster():
  from distributed import Client
  with cluster.connect(workers=2) as c:
    assert isinstance(c, Client) and len(c.scheduler_info()["workers"]) == 2
    yield c


@pytest.mark.slow
def test_two_workers_give_the_in_process_dataset(local_cluster, tmp_path):
  """8 subjects in 2 chunks, one on each worker: every array of study.nc equals the in-process
  run's, bit for bit (the workers' one-thread XLA and BLAS pools change how a step is spread, not
  what it computes)."""
  ref = dataset.load(runner.run_study(spec(), tmp_path / "ref", progress=False))
  got = dataset.load(runner.run_study(spec(), tmp_path / "cluster", progress=False, client=local_cluster))
  _same(got, ref)


def test_worker_threads_are_sized_to_their_share():
  env = cluster.worker_env(1)
  assert env["OMP_NUM_THREADS"] == env["OPENBLAS_NUM_THREADS"] == "1"
  assert "intra_op_parallelism_threads=1" in env["XLA_FLAGS"] and "multi_thread_eigen=false" in env["XLA_FLAGS"]
  assert "intra_op_parallelism_threads=3" in cluster.worker_env(3)["XLA_FLAGS"]


def test_a_gpu_machine_of_many_cores_starts_no_second_process_by_default(monkeypatch):
  """On an accelerator the default is this process alone (each local worker would start its own
  JAX on the GPU and take its memory): 16 cores and a GPU give 1 worker and no cluster; the same
  cores without a GPU give one per 2 cores; an explicit $HIPEXO_WORKERS still stands."""
  monkeypatch.delenv("HIPEXO_WORKERS", raising=False)
  monkeypatch.setattr(cluster, "cores", lambda: 16)
  monkeypatch.setattr(cluster, "accelerated", lambda: True)
  assert cluster.default_workers() == 1
  with cluster.connect(n_tasks=8) as c:
    assert c is None  # the in-process path: no LocalCluster, no worker process
  monkeypatch.setattr(cluster, "accelerated", lambda: False)
  assert cluster.default_workers() == 16 // cluster.CORES_PER_WORKER
  monkeypatch.setattr(cluster, "accelerated", lambda: True)
  monkeypatch.setenv("HIPEXO_WORKERS", "3")
  assert cluster.default_workers() == 3


@pytest.mark.slow
def test_streamed_study_and_sweep_on_the_cluster(local_cluster, tmp_path):
  """A streamed study (its chunks in one share per worker, each streamed through 4 lanes) and a
  sweep whose two settings run as lanes of one loop: the in-process datasets bit for bit."""
  ref = dataset.load(runner.run_study(spec(), tmp_path / "ref", progress=False))
  got = dataset.load(runner.run_study(spec(), tmp_path / "streamed", progress=False, lanes=CHUNK, client=local_cluster))
  _same(got, ref)
  import dataclasses
  base = dataclasses.replace(spec(subjects=4), chunk_size=2)  # 2 settings × 2 subjects: the suite's 4 lanes
  settings = [("default", base), ("gamma", dataclasses.replace(base, protocol=SHORT.replace(gamma=0.8)))]
  assert [len(g) for g in runner.lane_groups(settings)] == [2]
  _, alone = runner.run_sweep(settings, tmp_path / "alone", progress=False)
  _, on_cluster = runner.run_sweep(settings, tmp_path / "sweep", progress=False, client=local_cluster)
  for name in alone:
    _same(on_cluster[name], alone[name])


@pytest.mark.slow
def test_a_worker_killed_mid_chunk_changes_nothing(tmp_path):
  """SIGKILL to one worker process while its chunk runs: the scheduler runs the chunk again on a
  worker (the nanny restarts the dead one) and the dataset is the in-process one."""
  import psutil
  ref = dataset.load(runner.run_study(spec(), tmp_path / "ref", progress=False))
  with cluster.connect(workers=2) as c:
    pids = list(c.run(os.getpid).values())

    def kill_when_running():
      deadline = time.time() + 120
      while time.time() < deadline:
        if c.processing() and any(c.processing().values()):
          time.sleep(1.0)
          os.kill(pids[0], signal.SIGKILL)
          return
        time.sleep(0.1)
    killer = threading.Thread(target=kill_when_running)
    killer.start()
    got = dataset.load(runner.run_study(spec(), tmp_path / "cluster", progress=False, client=c))
    killer.join()
    assert not psutil.pid_exists(pids[0]) or psutil.Process(pids[0]).status() == psutil.STATUS_ZOMBIE
  _same(got, ref)


def test_bad_cluster_settings_are_one_line(tmp_path, capsys, monkeypatch):
  """--workers 0 and an unreachable scheduler: one line each, nothing written; more workers than
  chunks are clamped (`cluster.connect`)."""
  from hipexo_jax.cli import main
  monkeypatch.setenv("DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT", "1s")
  monkeypatch.delenv("HIPEXO_DEBUG", raising=False)
  import dask
  dask.config.refresh()
  assert main.main(["run", "--workers", "0", "--out", str(tmp_path / "a")]) == EXIT_BAD_INPUT
  err = capsys.readouterr().err
  assert err.strip().count("\n") == 0 and "workers=0 is not allowed" in err, err
  code = main.main(["run", "--subjects", "2", "--scheduler", "tcp://127.0.0.1:9", "--out", str(tmp_path / "b")])
  err = capsys.readouterr().err
  assert code == EXIT_CLUSTER and err.strip().count("\n") == 0, err
  assert "scheduler='tcp://127.0.0.1:9' cannot be reached in 1s" in err
  assert not (tmp_path / "b" / "study.nc").exists()
  dask.config.refresh()
  with cluster.connect(workers=8, n_tasks=1) as c:
    assert c is None  # one task: this process, no cluster started


@pytest.mark.slow
def test_a_separately_started_scheduler_and_workers(tmp_path):
  """`dask scheduler` and `dask worker` started by the user (as on a cluster), `hipexo run
  --scheduler`: the in-process dataset bit for bit."""
  import subprocess
  import sys
  from short import SHORT_TOML
  cfg = tmp_path / "short.toml"
  cfg.write_text(SHORT_TOML)
  bindir = os.path.dirname(sys.executable)
  sched_file = tmp_path / "scheduler.json"
  procs = [subprocess.Popen([os.path.join(bindir, "dask"), "scheduler", "--host", "127.0.0.1", "--port", "0",
                             "--no-dashboard", "--scheduler-file", str(sched_file)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
  try:
    deadline = time.time() + 60
    while not sched_file.exists() and time.time() < deadline:
      time.sleep(0.2)
    import json
    address = json.loads(sched_file.read_text())["address"]
    procs.append(
      subprocess.Popen(
        [
          os.path.join(bindir, "dask"),
          "worker",
          address,
          "--nworkers",
          "2",
          "--nthreads",
          "1",
          "--no-dashboard",
          "--host",
          "127.0.0.1",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ, **cluster.worker_env(1)},
      )
    )
    args = ["--config", str(cfg), "--subjects", "8", "--seed", "4", "--chunk-size", str(CHUNK), "--json"]
    run = lambda *a: subprocess.run([sys.executable, "-m", "hipexo_jax.cli", "run", *args, *a], capture_output=True,
                                    text=True, timeout=600)
    r = run("--scheduler", address, "--out", str(tmp_path / "remote"))
    assert r.returncode == 0, r.stderr[-2000:]
    r = run("--workers", "1", "--out", str(tmp_path / "local"))
    assert r.returncode == 0, r.stderr[-2000:]
    _same(dataset.load(tmp_path / "remote" / "study.nc"), dataset.load(tmp_path / "local" / "study.nc"))
  finally:
    for p in procs[::-1]:
      p.terminate()
      p.wait(timeout=30)
