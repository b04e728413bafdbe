"""Streaming lanes (issue 18): subjects through a fixed set of lanes give the chunked results."""

import json
import subprocess
import sys

import numpy as np
import pytest
import xarray as xr

from hipexo_jax import population, study, trials

from short import CHUNK, SHORT, SHORT_TOML  # noqa: E402  (the suite's shared short protocol)


def test_streamed_subjects_equal_their_runs_alone_at_the_corners():
  """The corners of the accepted bodies and speeds, queued through 2 lanes (each subject's lane
  is refilled mid-run): every result bit-identical to the same subjects' run as one batch, and the
  refills compile nothing new."""
  from hipexo_jax.subjects import RANGES, Subject
  m, h, v = RANGES["body_mass_kg"], RANGES["height_m"], RANGES["speed_mps"]
  subs = [Subject(body_mass_kg=m[0], height_m=h[0], speed_mps=v[1]), Subject(body_mass_kg=m[1], height_m=h[1], speed_mps=v[0]),
          Subject(), Subject(body_mass_kg=m[1], height_m=h[0], speed_mps=v[1], adaptation="error_effort")]
  ref = trials.run(subs, SHORT, seed=5)
  got, groups = {}, []
  def on_done(idx, r):
    groups.append(list(idx))
    for j, i in enumerate(idx):
      got[int(i)] = {k: x[j] for k, x in r.items()}
  compiled = trials.advance_batch.cache_size(), trials._put_lanes.cache_size()
  st = trials.stream([(s, i, None) for i, s in enumerate(subs)], SHORT, lanes=2, seed=5, on_done=on_done, refill=1)
  # one loop signature for the first batch and every refilled one (a refill is not a recompile; 0
  # new where an earlier test in this worker streamed the same shapes)
  assert trials.advance_batch.cache_size() - compiled[0] <= 1 and trials._put_lanes.cache_size() - compiled[1] <= 1
  # and a chunked run of as many lanes reuses it (its batch is committed as the stream's is)
  alone = trials.run(subs[:2], SHORT, seed=5)
  assert trials.advance_batch.cache_size() - compiled[0] <= 1
  np.testing.assert_array_equal(alone["converged"], ref["converged"][:2])
  assert sorted(got) == [0, 1, 2, 3] and st.lanes == 2 and st.segments > 1
  for k in ref:
    for i in range(4):
      np.testing.assert_array_equal(got[i][k], ref[k][i], err_msg=f"{k}[{i}]")
  assert 0 < st.occupancy <= 1


def test_streamed_study_is_the_chunked_study(tmp_path):
  spec = study.StudySpec(subjects=CHUNK + 2, seed=4, chunk_size=CHUNK, protocol=SHORT)
  a = xr.load_dataset(study.run_study(spec, tmp_path / "chunked", progress=False))
  b = xr.load_dataset(study.run_study(spec, tmp_path / "streamed", progress=False, lanes=3))
  for k in a.data_vars:
    assert a[k].equals(b[k]), k
  assert a.attrs["config"] == b.attrs["config"]
  with pytest.raises(ValueError, match="lanes"):
    study.run_study(spec, tmp_path / "bad", progress=False, lanes=0)


def test_bench_population_reports_both_ways(tmp_path):
  cfg = tmp_path / "short.toml"
  cfg.write_text(SHORT_TOML)
  r = subprocess.run([sys.executable, "-m", "hipexo_jax.cli", "bench", "--population", "5", "--lanes", "2",
                      "--config", str(cfg), "--json"], capture_output=True, text=True, timeout=900)
  assert r.returncode == 0, r.stderr
  out = json.loads(r.stdout)
  assert out["same_results"] is True and out["population"] == 5 and out["lanes"] == 2
  for m in ("chunked", "streamed"):
    x = out[m]
    assert x["wall_s"] > 0 and 0 < x["occupancy"] <= 1 and x["subjects_per_min"] == pytest.approx(300 / x["wall_s"])
  bad = subprocess.run([sys.executable, "-m", "hipexo_jax.cli", "bench", "--population", "0"], capture_output=True, text=True)
  assert bad.returncode == 2 and "subjects" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1


def test_sweep_streams_settings_by_subjects(tmp_path):
  """Two settings that differ in traced fields, streamed together through 3 lanes (settings ×
  subjects as jobs): each setting's dataset is its chunked lane group's."""
  base = study.StudySpec(subjects=CHUNK, seed=6, chunk_size=CHUNK, protocol=SHORT)
  settings = [("a", base), ("b", base.__class__(**{**base.__dict__, "protocol": SHORT.replace(alpha=14.0)}))]
  _, chunked = study.run_sweep(settings, tmp_path / "chunked", progress=False)
  _, streamed = study.run_sweep(settings, tmp_path / "streamed", progress=False, lanes=3)
  for name in ("a", "b"):
    for k in chunked[name].data_vars:
      assert chunked[name][k].equals(streamed[name][k]), (name, k)
  assert not chunked["a"]["eta"].equals(chunked["b"]["eta"])  # the settings differ
