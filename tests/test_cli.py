"""Command line: JSON keys, and bad input rejected in one line with exit status 2, in-process
(`main(argv)`; only what needs a fresh interpreter, the imports behind --help, runs in one)."""

import json
import subprocess
import sys

import numpy as np
import pytest

from hipexo_jax.cli import main as cli
from hipexo_jax.core import limits
from hipexo_jax.personalize import registry

from short import CHUNK, SHORT_TOML, SIM_CYCLES, SIM_LANES  # noqa: E402


@pytest.mark.sim
def test_simulate_json_keys(capsys):
  """`hipexo simulate --json` in the suite's fixed-mode shape (SIM_LANES copies, SIM_CYCLES cycles)."""
  assert cli.main(["simulate", "--mode", "zero-torque", "--cycles", str(SIM_CYCLES), "--subjects", str(SIM_LANES),
                   "--json"]) == 0
  out = json.loads(capsys.readouterr().out)
  for k in ("mode", "subjects", "cycles", "eta_mean", "w_pos_j", "w_neg_j",
            "peak_positive_power_w", "human_effort", "stride_s"):
    assert k in out, k
  assert out["mode"] == "zero-torque" and out["cycles"] == SIM_CYCLES and len(out["per_cycle"]) == SIM_CYCLES
  assert 0 <= out["eta_mean"] <= 1 and 0.9 < out["stride_s"] < 1.3
  # The device's measured η sits below η from the true torque and velocity (the 40 Hz filter).
  assert out["eta_mean"] < out["eta_true_mean"] < out["eta_mean"] + 0.05


@pytest.mark.sim
def test_simulate_assists_the_sides_asked(capsys):
  """`--sides both` assists the right hip too: the left side's η and power stay those of the same
  left-side profile (within 5 %: the right exo's push changes the gait's coupling only through the
  cuffs' noise-free sensors), and the muscles of both legs, which the tracked human costs, cost less
  than with the left alone (the right hip's extensors get the same help as the left's)."""
  out = {}
  for sides in ("left", "both"):
    assert cli.main(["simulate", "--mode", "assist", "--sides", sides, "--cycles", str(SIM_CYCLES),
                     "--subjects", str(SIM_LANES), "--json"]) == 0
    out[sides] = json.loads(capsys.readouterr().out)
    assert out[sides]["assisted_sides"] == sides
  assert out["both"]["metabolic_w_kg"] < out["left"]["metabolic_w_kg"]
  assert abs(out["both"]["eta_mean"] / out["left"]["eta_mean"] - 1) < 0.05


@pytest.mark.parametrize("args,field", [
    (["--mass", "0"], "body_mass_kg"),
    (["--mass", "nan"], "body_mass_kg"),
    (["--height", "3.0"], "height_m"),
    (["--speed", "5"], "speed_mps"),
    (["--mode", "assist", "--peak", "30", "--offset", "30"], "t_offset"),
    (["--mode", "assist", "--peak", "10"], "t_peak"),
    (["--mode", "assist", "--offset", "60"], "t_offset"),
    (["--subjects", "0"], "subjects"),
    (["--cycles", "0"], "cycles"),
    (["--velocity-cutoff-hz", "0"], "velocity_cutoff_hz"),
    (["--velocity-cutoff-hz", "5"], "velocity_cutoff_hz"),
    (["--velocity-cutoff-hz", "1e4"], "velocity_cutoff_hz"),
    (["--mode", "assist", "--sides", "right"], "sides"),
])
def test_bad_input_exit_2(args, field, capsys, monkeypatch):
  # In-process: validation must fail before any model is built or anything compiled.
  from hipexo_jax.experiment import evaluate
  from hipexo_jax.people import subjects
  def no_build(*a, **k):
    raise AssertionError("built a model before validating the input")
  monkeypatch.setattr(subjects, "build", no_build)
  cache = evaluate.run_batch.cache_size()
  assert cli.main(["simulate", *args]) == 2
  assert evaluate.run_batch.cache_size() == cache
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and err[0].startswith("hipexo: error: ") and field in err[0]


@pytest.mark.parametrize("toml,field", [
    ("[protocol.personalizer]\ngamma = 1.5\n", "protocol.personalizer.gamma"),
    ("[protocol.personalizer]\ngamma = 0.0\n", "protocol.personalizer.gamma"),
    ("[protocol.personalizer]\nr_u = [[1.0, 0.0], [0.0, -2.0]]\n", "protocol.personalizer.r_u"),
    ("[protocol]\nwindow_cycles = 0\n", "protocol.window_cycles"),
    ("[protocol.personalizer]\nupdate_period = 0\n", "protocol.personalizer.update_period"),
    ("[protocol]\nupdate_period = 15\n", "protocol.update_period"),  # LSPI's, not the protocol's
    ("[protocol]\neta_target = 1.2\n", "protocol.eta_target"),
    ("[protocol]\npeak_bounds_pct = [50.0, 60.0]\noffset_bounds_pct = [30.0, 52.0]\n", "protocol.offset_bounds_pct"),
    ("[protocol]\nwindow_cycles = 2.5\n", "protocol.window_cycles"),
    ("[protocol]\nbogus = 1\n", "protocol.bogus"),
    ("[elsewhere]\nx = 1\n", "[elsewhere]"),
    ("not toml = = 1\n", "config"),
])
def test_paper_bad_config_exit_2(toml, field, tmp_path, capsys, monkeypatch):
  from hipexo_jax.experiment import trials
  def no_run(*a, **k):
    raise AssertionError("ran the protocol before validating the config")
  monkeypatch.setattr(trials, "run", no_run)
  f = tmp_path / "c.toml"
  f.write_text(toml)
  assert cli.main(["paper", "--config", str(f), "--out", ""]) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and field in err[0], err


def test_paper_trials_zero_exit_2(capsys):
  assert cli.main(["paper", "--trials", "0", "--out", ""]) == 2
  assert "trials" in capsys.readouterr().err


@pytest.mark.parametrize("toml,field", [
    ("[protocol]\npersonalizer = 'random'\n", "protocol.personalizer"),
    ("[study]\nsubjects = -1\n", "study.subjects"),
    ("[protocol.personalizer]\nmethod = 'bayesopt'\nnoise = -1.0\n", "protocol.personalizer.noise"),
    ("[protocol]\npersonalizer = 'fixed'\npeak_bounds_pct = [30.0, 40.0]\n", "protocol.personalizer.timing_pct"),
])
def test_compare_bad_config_exit_2(toml, field, tmp_path, capsys):
  cfg = tmp_path / "c.toml"
  cfg.write_text(toml)
  assert cli.main(["compare", "--config", str(cfg), "--out", str(tmp_path / "o")]) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and field in err[0], err
  assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_compare_json_has_every_method(tmp_path, capsys):
  cfg = tmp_path / "c.toml"
  cfg.write_text(f"[study]\nsubjects = {CHUNK}\nchunk_size = {CHUNK}\n" + SHORT_TOML)
  assert cli.main(["compare", "--config", str(cfg), "--out", str(tmp_path / "o"), "--json"]) == 0
  import json
  res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
  assert set(res) == {"lspi", "bayesopt", "cmaes", "fixed", "oracle"}
  for r in res.values():
    for k in ("success_rate", "median_time_to_converge_s", "effort_reduction", "by_adaptation_model"):
      assert k in r
  assert (tmp_path / "o" / "compare.json").exists() and (tmp_path / "o" / "compare.png").exists()


@pytest.mark.slow
def test_compare_runs_metabolic_methods_beside_the_eta_ones(tmp_path, capsys):
  """`hipexo compare --methods bayesopt metabolic_bo`: both on the same subjects, the metabolic one
  under its own cap (here 30 s) and both walking their answer 120 s after it; the table reports
  each method's time to stop and metabolic benefit."""
  cfg = tmp_path / "c.toml"
  cfg.write_text("[study]\nsubjects = 2\nchunk_size = 2\n" + SHORT_TOML)
  assert cli.main(["compare", "--config", str(cfg), "--out", str(tmp_path / "o"), "--methods", "bayesopt",
                   "metabolic_bo", "--no-oracle", "--metabolic-cap", "30", "--quiet"]) == 0
  out = capsys.readouterr().out
  assert "time to stop (s)" in out and "metab. red. (%)" in out
  from hipexo_jax.study import dataset
  bo, met = (dataset.load(tmp_path / "o" / m / "study.nc") for m in ("bayesopt", "metabolic_bo"))
  assert np.array_equal(bo["subject"].values, met["subject"].values)
  np.testing.assert_allclose(met["assisted_time_s"].values, 30.0, atol=0.06)
  assert np.all(bo["assisted_time_s"].values <= 12.0 + 0.06)
  for ds in (bo, met):
    assert np.all(np.isfinite(ds["hold_metabolic_w"].values))
    np.testing.assert_allclose(ds["sim_time_s"].values - ds["t_assist_start_s"].values - ds["assisted_time_s"].values,
                               120.0, atol=1.5)


def test_compare_refuses_a_bad_metabolic_cap(tmp_path, capsys):
  assert cli.main(["compare", "--out", str(tmp_path / "o"), "--metabolic-cap", "0"]) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and "metabolic_cap=0.0 is not allowed" in err[0]


@pytest.mark.slow  # a corner sweep; the cut-off's range and one-line errors stay in the default run
@pytest.mark.sim
def test_velocity_cutoff_corners_work():
  """The accepted cut-offs' ends (10 and 500 Hz) on the nominal body and two corners of the body
  range: one detected cycle per stride, η a ratio, and the measured η closer to the true-power
  η at 500 Hz than at 10 Hz (the filter's bias). In the suite's fixed-mode shape."""
  from short import simulate
  from hipexo_jax.people import subjects
  bodies = [subjects.Subject(), subjects.Subject(30.0, 1.2, 2.0), subjects.Subject(200.0, 2.2, 0.4)]
  lo, hi = limits.VELOCITY_CUTOFF_HZ
  r = simulate(
    bodies * 2, "assist", timing_pct=(40.0, 45.0), ctrl=[{"velocity_cutoff_hz": c} for c in (lo, lo, lo, hi, hi, hi)]
  )
  eta, true = r["eta"][:, 0], r["eta_true"][:, 0]
  assert np.all(r["recorded"] == SIM_CYCLES)
  stride = np.array([b.stride_s for b in bodies * 2])[:, None]
  np.testing.assert_allclose(r["duration_s"][:, 0], np.broadcast_to(stride, (6, SIM_CYCLES)), rtol=0.08)
  assert np.all((eta >= 0) & (eta <= 1)) and np.all(np.isfinite(true))
  bias = np.abs(np.mean(eta - true, axis=1))
  assert np.all(bias[3:] < bias[:3])


def test_help_imports_no_heavy_library():
  """`hipexo --help` and every command's help come without importing JAX or MuJoCo (the reason it
  takes ~0.15 s, not seconds)."""
  code = ("import sys, contextlib, io\nfrom hipexo_jax.cli import main\nap = main.parser()\n"
          "for a in ([], ['simulate'], ['landscape'], ['paper'], ['run'], ['compare'], ['bench']):\n"
          "  with contextlib.redirect_stdout(io.StringIO()):\n"
          "    try: ap.parse_args(a + ['--help'])\n"
          "    except SystemExit: pass\n"
          "print(sorted(m for m in ('jax', 'mujoco', 'xarray', 'matplotlib') if m in sys.modules))")
  r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
  assert r.returncode == 0 and r.stdout.strip() == "[]", (r.stdout, r.stderr)


def test_every_option_has_help_and_the_ranges_are_stated():
  from hipexo_jax.core import limits
  ap = cli.parser()
  subs = next(a for a in ap._actions if isinstance(a, __import__("argparse")._SubParsersAction)).choices
  for name, p in subs.items():
    for a in p._actions:
      assert a.help, (name, a.dest)
  m, h, v = (limits.SUBJECT_RANGES[k] for k in ("body_mass_kg", "height_m", "speed_mps"))
  text = subs["simulate"].format_help()
  for lo, hi in (m, h, v, limits.PEAK_BOUNDS_PCT, limits.OFFSET_BOUNDS_PCT):
    assert f"{lo:g}-{hi:g}" in text
  assert "greater than t_peak" in text
  run = subs["run"].format_help()
  assert f"else {limits.STUDY['subjects']}" in run and "out/run" in run and f"min({limits.STUDY['chunk_size']}" in run


@pytest.mark.parametrize("defaults,overrides,study_table,chunk", [
    ({}, {"subjects": 8}, "", 8),  # never padded above the population
    ({}, {"subjects": 100}, "", 48),  # the default chunk (limits.STUDY)
    ({}, {"subjects": 8, "chunk_size": 24}, "", 24),  # unless asked
    ({"chunk_size": 64}, {"subjects": 48}, "", 48),  # compare's default
    ({}, {}, "[study]\nsubjects = 5\n", 5),
    ({}, {}, "[study]\nsubjects = 5\nchunk_size = 16\n", 16)])
def test_chunk_never_larger_than_population_unless_asked(tmp_path, defaults, overrides, study_table, chunk):
  from hipexo_jax.study import config
  path = None
  if study_table:
    path = tmp_path / "c.toml"
    path.write_text(study_table)
  assert config.study_spec(path, defaults, overrides).chunk_size == chunk


@pytest.mark.parametrize("toml,method,gamma", [
    ("", limits.RUN_PERSONALIZER, None),  # no config: the held-out population's winner
    ("[protocol]\nwindow_cycles = 4\n", limits.RUN_PERSONALIZER, None),  # a [protocol] naming none
    ("[protocol]\npersonalizer = 'lspi'\n", "lspi", None),  # the paper's LSPI, by name
    ("[protocol.personalizer]\nmethod = 'lspi'\ngamma = 0.8\n", "lspi", 0.8),
    ("[protocol]\npersonalizer = 'cmaes'\n", "cmaes", None)])
def test_run_uses_its_default_personalizer_only_where_the_config_names_none(tmp_path, monkeypatch, toml, method, gamma):
  """`hipexo run` walks `limits.RUN_PERSONALIZER` (with that method's defaults) unless the config
  names a personalizer; the library's own default (ProtocolConfig, every study's base) stays the
  paper's LSPI."""
  import dataclasses
  from hipexo_jax.study import config, runner as study
  seen = {}
  def no_run(spec, *a, **k):
    seen["spec"] = spec
    raise ValueError("stop here")
  monkeypatch.setattr(study, "run_study", no_run)
  cfg = tmp_path / "c.toml"
  cfg.write_text(toml)
  assert cli.main(["run", "--config", str(cfg), "--out", str(tmp_path / "o")]) == 2
  want = registry.config(method)
  want = want if gamma is None else dataclasses.replace(want, gamma=gamma)
  assert seen["spec"].protocol.personalizer == want
  assert seen["spec"].protocol.window_cycles == (
    4 if "window_cycles" in toml else config.ProtocolConfig().window_cycles
  )
  assert config.study_spec(None).protocol.personalizer == registry.config("lspi")


@pytest.mark.parametrize("accelerated,subjects,lanes,chunk", [
    (True, 100_000, 32768, 1024),  # the population: the widest measured width pays
    (True, 2_000, 2_000, 1024),  # fewer than the widths' tail would cost: everyone at once
    (True, 48, 48, 48),  # the main job: one pass, a chunk no larger than the population
    (False, 48, None, 48)])  # the CPU: chunked as before (limits.STUDY)
def test_run_on_an_accelerator_streams_at_the_measured_width_and_says_so(monkeypatch, tmp_path, capsys,
                                                                         accelerated, subjects, lanes, chunk):
  """With no --lanes on an accelerator, `hipexo run` streams through the width its measured step cost
  (`stream.STEP_US['gpu']`) and the protocol's end times make fastest, in this one process (no
  worker on the GPU), and its first line says so; on a CPU nothing changes. For 100,000 adults the
  model (`stream.modelled_wall_s`) gives 32,768 lanes ~28.6 min against 8,192 lanes ~33 min."""
  import jax
  from hipexo_jax.experiment import stream
  from hipexo_jax.study import cluster, runner
  seen = {}

  def no_run(spec, out, progress=True, lanes=None, **where):
    seen.update(spec=spec, lanes=lanes, where=where)
    raise ValueError("stop here")
  monkeypatch.setattr(runner, "run_study", no_run)
  monkeypatch.setattr(cluster, "accelerated", lambda: accelerated)
  monkeypatch.setattr(cluster, "cores", lambda: 16)
  monkeypatch.delenv("HIPEXO_WORKERS", raising=False)
  if accelerated:
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    stream.relative_cost.cache_clear()
  try:
    assert cli.main(["run", "--subjects", str(subjects), "--out", str(tmp_path / "o")]) == 2
  finally:
    stream.relative_cost.cache_clear()
  assert seen["lanes"] == lanes and seen["spec"].chunk_size == chunk
  assert seen["where"]["workers"] == (1 if accelerated else 16 // cluster.CORES_PER_WORKER)
  assert seen["where"]["scheduler"] is None
  err = capsys.readouterr().err.splitlines()
  if accelerated:
    assert err[0].startswith(f"hipexo run: {subjects} subjects streamed through {lanes} lanes, chunks of {chunk}")
  else:
    assert not any("streamed through" in line for line in err)


def test_the_stream_model_is_its_stated_arithmetic(monkeypatch):
  """`modelled_wall_s` against its docstring's sum by hand, on the GPU row of `STEP_US`: 100,000
  subjects of mean 330 s and longest 1,000 s through 8,192 lanes cost 421.1 µs a step for
  100,000 / 8,192 × 330 + 670 simulated s; 48 subjects walk once, for the longest, at the first
  row's cost."""
  import jax
  from hipexo_jax.experiment import stream
  monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
  stream.relative_cost.cache_clear()
  try:
    by_hand = 421.1e-3 * (100_000 / 8192 * 330 + 670)
    assert stream.modelled_wall_s(8192, 100_000, 330.0, 1000.0) == pytest.approx(by_hand)
    assert stream.modelled_wall_s(64, 48, 330.0, 1000.0) == pytest.approx(247.6e-3 * 1000.0)
    assert stream.best_width(48, 330.0, 1000.0) == 48
  finally:
    stream.relative_cost.cache_clear()


@pytest.mark.p1
def test_cli_run_writes_dataset_summary_and_plots(tmp_path):
  cfg = tmp_path / "study.toml"
  cfg.write_text(f"[study]\npreset = 'adults'\nsubjects = 3\nchunk_size = {CHUNK}\nseed = 4\n" + SHORT_TOML)
  out = tmp_path / "out"
  assert cli.main(["run", "--config", str(cfg), "--out", str(out), "--json"]) == 0
  s = json.loads((out / "summary.json").read_text())
  for k in ("subjects", "success_rate", "median_action_updates", "median_assisted_time_s", "by_adaptation_model"):
    assert k in s
  by = s["by_adaptation_model"]
  assert s["subjects"] == 3 and set(by) <= {"none", "error_based", "error_effort"}
  assert sum(v["subjects"] for v in by.values()) == 3
  assert (out / "study.nc").exists() and (out / "convergence.png").exists() and (out / "population.png").exists()
  # the muscles everywhere a study reports η (issue 36): per window, per subject and in the summary
  import xarray as xr
  ds = xr.load_dataset(out / "study.nc")
  for k in ("metabolic_w", "gluteus_rms", "assisted_metabolic_w", "zero_torque_metabolic_w_kg",
            "assisted_gluteus_rms", "zero_torque_reserve_rms_nm", "assisted_activation_sq", "assisted_flexor_rms_nm"):
    assert k in ds, k
  w = ds["metabolic_w"].values  # per window (rec_metabolic_w in the chunk files)
  assert np.all(w[np.isfinite(w)] > 50) and np.isfinite(w).any()  # W: above the 12 muscles' heat floor
  assert np.all((ds["zero_torque_metabolic_w_kg"].values > 0.5) & (ds["zero_torque_metabolic_w_kg"].values < 10))
  for k in ("median_metabolic_reduction", "median_gluteus_reduction", "median_zero_torque_metabolic_w_kg"):
    assert s[k] is not None and np.isfinite(s[k]), k


@pytest.mark.parametrize("toml,field", [
    ("[study]\nsubjects = 0\n", "study.subjects"),
    ("[study]\npreset = 'kids'\n", "study.preset"),
    ("[study]\nchunk = 3\n", "study.chunk"),
    ("[protocol]\ngamma = 0.5\n", "protocol.gamma"),  # LSPI's: belongs in [protocol.personalizer]
    ("[protocol.personalizer]\ngamma = 2.0\n", "protocol.personalizer.gamma"),
    ("[protocol.personalizer]\nmethod = 'sgd'\n", "protocol.personalizer.method"),
    ("[protocol.personalizer]\nmethod = 'cmaes'\nsigma0 = 0.0\n", "protocol.personalizer.sigma0"),
    ("[study]\nadaptation = 'lazy'\n", "study.adaptation"),
    ("[study]\nevent_speed_factor = 3.0\n", "study.event_speed_factor"),
])
def test_cli_run_bad_config(toml, field, tmp_path, capsys):
  cfg = tmp_path / "c.toml"
  cfg.write_text(toml)
  assert cli.main(["run", "--config", str(cfg), "--out", str(tmp_path / "o")]) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and field in err[0], err
