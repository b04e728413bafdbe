"""A study's physics does not depend on how it is run: chunk size, streamed against chunked,
settings as lanes of one loop, a SIGKILL and its resume. One equivalence of each kind, on the
suite's short protocol and its one 4-lane loop (chunks of another size are streamed through 4
lanes, so their files differ and their loop does not; the storage logic is test_store.py's, on a
runner without physics)."""

import dataclasses
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from hipexo_jax.experiment import trials
from hipexo_jax.study import dataset, runner
from hipexo_jax.study.spec import StudySpec

from short import CHUNK, SHORT  # noqa: E402  (the suite's shared short protocol)

pytestmark = pytest.mark.p1


def spec(chunk):
  return StudySpec(preset="adults", subjects=5, seed=4, chunk_size=chunk, protocol=SHORT)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
  return dataset.load(runner.run_study(spec(CHUNK), tmp_path_factory.mktemp("ref"), progress=False))


def _same(ds, ref):
  assert set(ds.data_vars) == set(ref.data_vars), set(ds.data_vars) ^ set(ref.data_vars)
  for v in ref.data_vars:
    np.testing.assert_array_equal(ds[v].values, ref[v].values, err_msg=v)


def test_streamed_study_is_the_chunked_study(reference, tmp_path):
  """The 5 subjects streamed through 4 lanes (the fifth takes the first lane that frees): the same
  chunk files, so the same dataset, and the chunked run's loop (no new loop compiled)."""
  before = trials.advance_batch.cache_size()
  _same(dataset.load(runner.run_study(spec(CHUNK), tmp_path, progress=False, lanes=CHUNK)), reference)
  assert trials.advance_batch.cache_size() == before


def test_a_streamed_study_interrupted_mid_walk_resumes_its_walking_lanes(reference, tmp_path, monkeypatch):
  """Interrupted after its second segment (as a Ctrl-C held to the segment's end), a streamed study
  leaves its walking lanes in chunks/inflight.npz; the rerun takes them up and writes the chunked
  study's dataset, and removes the file."""
  from hipexo_jax.core import interrupt, progress as progress_lib
  class Stop:
    def __init__(self, *a, **k):
      self.n = 0
    def __call__(self, p):
      self.n += 1
      interrupt.STATE.pending = self.n == 1 or interrupt.STATE.pending
    def close(self):
      pass
  monkeypatch.setattr(progress_lib, "stream_bar", Stop)
  with pytest.raises(KeyboardInterrupt):
    runner.run_study(spec(CHUNK), tmp_path, progress=False, lanes=CHUNK)
  saved = tmp_path / "chunks" / "inflight.npz"
  assert saved.exists() and not list((tmp_path / "chunks").glob("chunk_*.npz"))
  monkeypatch.undo()
  _same(dataset.load(runner.run_study(spec(CHUNK), tmp_path, progress=False, lanes=CHUNK)), reference)
  assert not saved.exists()


@pytest.mark.slow  # 7 s on the p1 worker; the streamed study's equivalence stays in the default run
def test_chunk_size_invariance(reference, tmp_path):
  """Chunks of 2 (3 files, the last padded) give the chunks-of-4 dataset, each subject in other
  company: streamed through the 4 lanes, they need no other loop."""
  before = trials.advance_batch.cache_size()
  _same(dataset.load(runner.run_study(spec(2), tmp_path, progress=False, lanes=CHUNK)), reference)
  assert trials.advance_batch.cache_size() == before


# 15 s; lanes of one loop against separate studies stay in the default run for methods
# (test_methods_as_lanes_equal_separate_studies)
@pytest.mark.slow
def test_settings_as_lanes_equal_separate_studies(tmp_path):
  """A sweep over traced fields runs its settings as lanes of one loop (2 settings × 2 subjects of
  each chunk: the suite's 4-lane shape); each setting's dataset equals its own study's (its 4
  subjects in chunks of 2, streamed through the same 4 lanes). The
  varied setting changes every kind of traced field: a float (γ), the window length, the update
  period, the two rules (samples, out of bounds) and the variants (shrinking exploration,
  forgetting, a population prior: per-subject initial timings)."""
  from hipexo_jax.personalize import prior
  pr = prior.Prior(feature_mean=(75.0, 1.75, 1.1), feature_scale=(15.0, 0.1, 0.1),
                   timing_coef=((26.0, 1.5, -1.0, 2.0), (44.0, 1.0, 0.5, -1.5)), gain=(-8.0, -4.0), alpha=7.0)
  base = StudySpec(preset="adults", subjects=4, seed=4, chunk_size=2, protocol=SHORT)
  varied = SHORT.replace(gamma=0.8, window_cycles=3, update_period=2, samples="window", out_of_bounds="clip",
                        explore_floor=0.2, forget=0.9, prior=pr)
  settings = [("default", base), ("varied", dataclasses.replace(base, protocol=varied))]
  assert [len(g) for g in runner.lane_groups(settings)] == [2]
  _, lanes = runner.run_sweep(settings, tmp_path / "sweep", progress=False)
  for name, sp in settings:  # each alone, its 2 subjects in the 4-lane loop (streamed)
    _same(lanes[name], dataset.load(runner.run_study(sp, tmp_path / name, progress=False, lanes=CHUNK)))
  # The varied window length reaches the loop: fewer windows fit the same 12 s.
  assert lanes["varied"]["action_updates"].values.sum() < lanes["default"]["action_updates"].values.sum()


@pytest.mark.slow
def test_resume_after_sigkill(reference, tmp_path):
  """Killed (SIGKILL, its process group) after its first chunk file, a chunked run leaves that
  file and nothing else; resumed, the dataset is the uninterrupted one (the child loads the loop
  from the suite's compile cache)."""
  code = (f"import sys; sys.path.insert(0, {str(pathlib.Path(__file__).parent)!r}); "
          "from hipexo_jax.study import runner; import test_study as t; "
          f"runner.run_study(t.spec(t.CHUNK), {str(tmp_path)!r}, progress=False)")
  proc = subprocess.Popen([sys.executable, "-c", code], start_new_session=True, stderr=subprocess.PIPE, text=True)
  chunks = tmp_path / "chunks"
  deadline = time.time() + 300
  finished = lambda: sorted(chunks.glob("chunk_*.npz")) if chunks.exists() else []
  while time.time() < deadline and not finished() and proc.poll() is None:
    time.sleep(0.05)
  os.killpg(proc.pid, signal.SIGKILL)
  proc.wait()
  assert proc.returncode == -signal.SIGKILL, proc.stderr.read()[-2000:]
  proc.stderr.close()
  assert len(finished()) == 1 and not (tmp_path / "study.nc").exists()
  _same(dataset.load(runner.run_study(spec(CHUNK), tmp_path, progress=False)), reference)


def _methods_settings(oracle: bool):
  base = StudySpec(preset="adults", subjects=2, seed=4, chunk_size=2, protocol=SHORT)
  return [("lspi", base),
          ("bo_speed", dataclasses.replace(base, event_time_s=6.0, event_speed_factor=1.2,
                                           protocol=SHORT.replace(personalizer="bayesopt")))] + (
      [("oracle", dataclasses.replace(base, protocol=SHORT.replace(personalizer="oracle")))] if oracle else [])


def _assert_methods_equal_alone(tmp_path, settings, way, lanes=None):
  runner.compute([(tmp_path / way / n, s) for n, s in settings], progress=False, lanes=lanes, methods=True)
  for name, sp in settings:
    alone = dataset.load(runner.run_study(sp, tmp_path / "alone" / name, progress=False))
    got = dataset.load(runner.run_study(sp, tmp_path / way / name, progress=False))  # only assembles
    assert set(got.data_vars) == set(alone.data_vars), (way, name, set(got.data_vars) ^ set(alone.data_vars))
    for v in alone.data_vars:
      assert got[v].equals(alone[v]), (way, name, v)
    own = {"bayesopt": "observations", "oracle": "oracle_t_peak"}.get(sp.protocol.personalizer.name)
    assert own is None or own in got.data_vars, (name, own)  # its own diagnostics, under its own names


@pytest.mark.slow
def test_methods_as_lanes_equal_separate_studies(tmp_path):
  """Studies that differ in their personalizer and event (`compute(methods=True)`): the paper's
  LSPI and Bayesian optimization with a speed change run as lanes of one loop (2 × 2 subjects);
  every study's dataset equals its own run's, variable by variable and bit for bit (NaNs equal)."""
  settings = _methods_settings(oracle=False)
  assert runner.lane_groups(settings) == [] and [len(g) for g in runner.lane_groups(settings, methods=True)] == [2]
  _assert_methods_equal_alone(tmp_path, settings, "lanes")


@pytest.mark.slow
def test_methods_with_the_oracle_chunked_and_streamed_equal_separate_studies(tmp_path):
  """With the oracle too (per-subject parameters from its landscape run): as lanes of one loop
  (3 × 2 subjects) and streamed together through 3 lanes (jobs: studies × subjects)."""
  settings = _methods_settings(oracle=True)
  _assert_methods_equal_alone(tmp_path, settings, "lanes")
  _assert_methods_equal_alone(tmp_path, settings, "streamed", lanes=3)


def test_methods_as_lanes_leave_the_metabolic_methods_to_their_own_loops():
  """`lane_groups(methods=True)` groups η methods into one loop of `Lanes` but never a method that
  `Lanes` refuses (a metabolic one: its stop, recommendation and respirometry would be dropped); two
  settings of one metabolic method that differ only in traced fields still share a loop."""
  from hipexo_jax.personalize import registry
  base = spec(CHUNK)
  settings = [(m, dataclasses.replace(base, protocol=base.protocol.replace(personalizer=registry.config(m))))
              for m in ("lspi", "cmaes", "metabolic_bo")]
  settings.append(("metabolic_bo_late", dataclasses.replace(base, protocol=base.protocol.replace(
      personalizer=registry.config("metabolic_bo"), zero_torque_s=base.protocol.zero_torque_s + 1.0))))
  groups = [[n for n, _ in g] for g in runner.lane_groups(settings, methods=True)]
  assert sorted(map(sorted, groups)) == [["cmaes", "lspi"], ["metabolic_bo", "metabolic_bo_late"]]
