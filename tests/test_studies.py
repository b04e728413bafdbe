"""The study scripts and the notebook: bad input in-process through each script's `main(argv)`
(one line, exit 2, nothing written); end to end on tiny populations and the short protocol under
`slow`."""

import importlib
import json
import os
import pathlib
import subprocess
import sys
import types

import numpy as np
import pytest

from hipexo_jax.study import runner
from hipexo_jax.study.spec import StudySpec

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "studies"))
from short import CHUNK, SHORT, SHORT_TOML  # noqa: E402  (the suite's shared short protocol)


def script(name, tmp_path, *args):
  """`studies/<name> --config <short protocol> --quiet --out TMP/out ARGS` in this process, as its
  `__main__` runs it (`_common.run`: the one-line errors and exit codes): (returncode, stderr)."""
  import contextlib
  import io
  import _common
  cfg = tmp_path / "short.toml"
  cfg.write_text(SHORT_TOML)
  mod = importlib.import_module(name.removesuffix(".py"))
  argv = ["--config", str(cfg), "--quiet", "--out", str(tmp_path / "out"), *args]
  err = io.StringIO()
  with contextlib.redirect_stderr(err):
    code = _common.run(lambda: mod.main(argv), name)
  return types.SimpleNamespace(returncode=code, stderr=err.getvalue())


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
  out = tmp_path_factory.mktemp("tiny")
  return runner.run_study(StudySpec(subjects=CHUNK, seed=2, chunk_size=CHUNK, protocol=SHORT), out, progress=False)


@pytest.mark.slow
def test_notebook_runs_as_the_readme_says(tiny_dataset, tmp_path):
  """`jupyter execute notebooks/convergence.ipynb` from the project's root (the README's line), and
  from notebooks/ with a root-relative HIPEXO_STUDY (the path is resolved from the root)."""
  import nbformat
  jupyter = pathlib.Path(sys.executable).parent / "jupyter"
  (ROOT / "out").mkdir(exist_ok=True)
  link = ROOT / "out" / f"nbtest_{os.getpid()}.nc"
  link.symlink_to(tiny_dataset)
  try:
    for cwd, target in ((ROOT, str(tiny_dataset)), (ROOT / "notebooks", str(link.relative_to(ROOT)))):
      out = tmp_path / f"{cwd.name}.ipynb"
      r = subprocess.run(
        [
          str(jupyter),
          "execute",
          "notebooks/convergence.ipynb" if cwd == ROOT else "convergence.ipynb",
          "--output",
          str(out),
        ],
        cwd=cwd,
        env={**os.environ, "HIPEXO_STUDY": target},
        capture_output=True,
        text=True,
        timeout=600,
      )
      assert r.returncode == 0, r.stderr[-2000:]
      nb = nbformat.read(out, as_version=4)
      text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))
      assert '"success_rate"' in text and '"by_adaptation_model"' in text
      assert sum(o.get("output_type") == "display_data" for c in nb.cells for o in c.get("outputs", [])) >= 3
  finally:
    link.unlink()


@pytest.mark.slow
def test_adaptation_study(tmp_path):
  import xarray as xr
  r = script("adaptation.py", tmp_path, "--subjects", "4")
  assert r.returncode == 0, r.stderr
  out = tmp_path / "out"
  sweep = xr.load_dataset(out / "sweep.nc")
  assert list(sweep.setting.values) == ["none", "error_based", "error_effort"]
  assert (out / "adaptation.png").exists() and (out / "eta_by_model.png").exists()
  # The same subjects (bodies) under each model.
  bodies = [xr.load_dataset(out / m / "study.nc")["body_mass_kg"].values for m in sweep.setting.values]
  np.testing.assert_array_equal(bodies[0], bodies[1])
  assert set(xr.load_dataset(out / "error_effort" / "study.nc")["adaptation_model"].values) == {"error_effort"}


def test_study_bad_input_is_one_line(tmp_path):
  r = script("sensitivity.py", tmp_path, "--subjects", "0")
  assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "subjects" in r.stderr


@pytest.mark.slow
@pytest.mark.parametrize("name,args,files", [
    ("convergence.py", ("--subjects", "4"), ("study.nc", "summary.json", "convergence.png", "converged_fraction.png")),
    ("sensitivity.py", ("--subjects", "4", "--only", "gamma"), ("sweep.nc", "sensitivity.png")),
    ("reconvergence.py", ("--subjects", "4", "--event-after", "4"), ("reconvergence.json", "reconvergence.png")),
])
def test_other_studies(tmp_path, name, args, files):
  r = script(name, tmp_path, *args)
  assert r.returncode == 0, r.stderr
  for f in files:
    assert (tmp_path / "out" / f).exists(), f


@pytest.mark.slow
def test_heldout_study(tmp_path):
  """The held-out study end to end (about 7 min on 2 cores): a prior from 8 training subjects,
  every method on 4 others, the changes; each method's study on the same held-out subjects."""
  import json
  import xarray as xr
  r = script("heldout.py", tmp_path, "--train-subjects", "8", "--subjects", str(CHUNK), "--chunk-size", str(CHUNK),
             "--changes", "--change-after", "4")
  assert r.returncode == 0, r.stderr
  out = tmp_path / "out"
  res = json.loads((out / "heldout.json").read_text())
  assert res["tuned_on"]["seed"] != res["held_out"]["seed"]
  assert set(res["methods"]) == {"lspi", "lspi_shrink", "lspi_forget", "lspi_prior", "lspi_all", "bayesopt",
                                 "bayesopt_fit", "cmaes", "cmaes_prior", "oracle"}
  ids = {m: xr.load_dataset(out / "test" / m / "study.nc")["subject"].values.tolist() for m in res["methods"]}
  assert len({tuple(v) for v in ids.values()}) == 1
  for row in res["methods"].values():
    lo, hi = row["success_ci95"]
    assert lo <= row["success_rate"] <= hi and row["share_of_ceiling"] is not None
  assert set(res["changes"]) == {"speed", "load"} and (out / "compare.png").exists()
  # The leader: the learner of the highest success (then the shortest median); every other method
  # against it on the same subjects, counted from the studies' own outcomes.
  lead, rows = res["leader"], res["methods"]
  assert lead != "oracle" and rows[lead]["success_rate"] == max(
    r["success_rate"] for m, r in rows.items() if m != "oracle"
  )
  conv = {m: xr.load_dataset(out / "test" / m / "study.nc")["converged"].values.astype(bool) for m in rows}
  assert "vs_leader" not in rows[lead]
  for m, row in rows.items():
    if m != lead:
      v = row["vs_leader"]
      assert v["leader"] == lead and 0 <= v["p_mcnemar"] <= v["p_holm"] <= 1
      assert (v["gained"], v["lost"]) == (int((conv[m] & ~conv[lead]).sum()), int((conv[lead] & ~conv[m]).sum()))
  # The prior's subjects start at their predicted timings.
  pri, plain = (xr.load_dataset(out / "test" / m / "study.nc") for m in ("lspi_prior", "lspi"))
  assert not np.array_equal(pri["initial_t_peak"].values, plain["initial_t_peak"].values)
  # --partial on the same folder, one method's chunk gone as if still running: computes nothing,
  # leaves that method out (named), the others' rows as the finished study's, into OUT/partial/.
  (out / "test" / "bayesopt_fit" / "chunks" / "chunk_00000.npz").unlink()
  stamp = (out / "heldout.json").stat().st_mtime_ns
  r = script("heldout.py", tmp_path, "--train-subjects", "8", "--subjects", str(CHUNK), "--chunk-size", str(CHUNK),
             "--changes", "--change-after", "4", "--partial")
  assert r.returncode == 0 and "bayesopt_fit" in r.stderr, r.stderr
  part = json.loads((out / "partial" / "heldout.json").read_text())
  assert part["partial"] == f"the first 1 of 1 chunks: {CHUNK} of {CHUNK} subjects"
  assert set(part["methods"]) == set(res["methods"]) - {"bayesopt_fit"} and part["changes"] == res["changes"]
  for m, row in part["methods"].items():
    for k in ("success_rate", "success_ci95", "median_time_to_converge_s", "failure_classes"):
      assert row.get(k) == res["methods"][m].get(k), (m, k)
  assert (out / "heldout.json").stat().st_mtime_ns == stamp  # the finished study's report untouched
  # --stored: every method's chunks gone (as in results/), the report from their study.nc alone
  # gives the finished study's rows; a method whose study.nc is damaged is refused in one line.
  import shutil
  for m in res["methods"]:
    shutil.rmtree(out / "test" / m / "chunks")
  r = script(
    "heldout.py", tmp_path, "--train-subjects", "8", "--subjects", str(CHUNK), "--chunk-size", str(CHUNK), "--stored"
  )
  assert r.returncode == 0, r.stderr
  again = json.loads((out / "heldout.json").read_text())
  assert again["methods"] == res["methods"] and again["leader"] == res["leader"]
  nc = out / "test" / "cmaes" / "study.nc"
  nc.write_bytes(nc.read_bytes()[:-64])
  r = script(
    "heldout.py", tmp_path, "--train-subjects", "8", "--subjects", str(CHUNK), "--chunk-size", str(CHUNK), "--stored"
  )
  assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "damaged" in r.stderr, r.stderr


@pytest.mark.slow
def test_at_scale_methods_group_equals_each_study_alone(tmp_path):
  """The held-out study's non-LSPI methods and change runs as at_scale.py groups them on a GPU
  (`compute(methods=True)`; on 2 held-out subjects, the short protocol, about 5 min on 2 cores):
  the oracle, BO, CMA-ES with and without the prior, LSPI with the prior, and three speed-change
  runs (`heldout.change_spec`: the rule counting from the change, a traced `stop_after_s`) in one loop; every study
  equals its own
  run: outcomes and η bit for bit, other float records within 2 ulp (two different programs). BO with the fit is left
  out: two BO members in one loop are refused on a CPU."""
  import xarray as xr
  sys.path.insert(0, str(ROOT / "studies"))
  import _common
  import heldout
  from hipexo_jax.personalize import prior as prior_lib
  cfg = tmp_path / "short.toml"
  cfg.write_text(SHORT_TOML)
  args = _common.parser("x", subjects=2, out=str(tmp_path)).parse_args(
    ["--subjects", "2", "--chunk-size", "2", "--config", str(cfg)]
  )
  base = _common.base_spec(args)
  named = dict(
    heldout.settings(
      base, dict(heldout.DEFAULT_LEVELS), prior_lib.load(str(ROOT / "results" / "landscapes256_seed1" / "prior.json"))
    )
  )
  runs = [(n, named[n]) for n in ("oracle", "bayesopt", "cmaes", "cmaes_prior", "lspi_prior")]
  for m in ("lspi", "lspi_all", "cmaes"):
    runs.append(
      (f"speed_{m}", heldout.change_spec(named[m], base.protocol.zero_torque_s + 4.0, event_speed_factor=1.2))
    )
  assert [len(g) for g in runner.lane_groups(runs, methods=True)] == [len(runs)]
  runner.compute([(tmp_path / "lanes" / n, sp) for n, sp in runs], progress=False, methods=True)
  for n, sp in runs:
    got = xr.load_dataset(runner.run_study(sp, tmp_path / "lanes" / n, progress=False))
    alone = xr.load_dataset(runner.run_study(sp, tmp_path / "alone" / n, progress=False))
    assert set(got.data_vars) == set(alone.data_vars), n
    for v in alone.data_vars:
      a, g = alone[v].values, got[v].values
      if a.dtype.kind == "f":  # one program of every method, or the method alone: XLA:CPU may round
        # one float32 operation of a record differently (measured: one t_offset record 1 ulp apart)
        assert np.array_equal(np.isnan(a), np.isnan(g)), (n, v)
        np.testing.assert_array_max_ulp(np.nan_to_num(g), np.nan_to_num(a), maxulp=2)
      else:
        assert got[v].equals(alone[v]), (n, v)
    for v in ("converged", "eta", "failure_class", "action_updates"):  # what the comparison reads: bit for bit
      if v in alone:
        assert got[v].equals(alone[v]), (n, v)


@pytest.mark.parametrize(
  "args,field",
  [
    (["--train-seed", "0"], "train_seed"),
    (["--train-subjects", "3"], "train_subjects"),
    (["--change-methods", "nope"], "change_methods"),
    (["--only", "lspi", "nope"], "only"),
    (["--changes", "--speed-factor", "9"], "speed_factor"),
    (["--changes", "--load-kg", "-500"], "load_kg"),
    (["--partial", "--tune"], "tune"),
    (["--partial"], "prior.json"),
    (["--stored"], "prior.json"),
    (["--stored", "--changes"], "changes"),
  ],
)
def test_heldout_bad_input_is_one_line(tmp_path, args, field):
  r = script("heldout.py", tmp_path, *args)
  assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and field in r.stderr, r.stderr
  assert not (tmp_path / "out" / "test").exists()
  if field.startswith("train"):  # at_scale.py checks its training population the same way
    r = script("at_scale.py", tmp_path, *args)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and field in r.stderr, r.stderr
    assert not (tmp_path / "out" / "heldout").exists()


@pytest.mark.parametrize(
  "args,field",
  [
    (["--parts", "0"], "parts=0"),
    (["--metabolic-cap", "-1"], "metabolic_cap=-1.0"),
    (["--lanes", "4"], "lanes is not allowed"),
    (["--only", "landscapes", "--lanes", "4"], "lanes is not allowed"),
    (["--report", "--only", "bayesopt"], "only is not allowed"),
    (["--prior", "nope.json"], "prior='nope.json'"),
    (["--report"], "no part is finished"),
    (["--markdown"], "markdown is not allowed"),
  ],
)
def test_metabolic_hilo_bad_input_is_one_line(tmp_path, args, field):
  prior = [] if "--prior" in args else ["--prior", str(ROOT / "results" / "heldout256" / "prior.json")]
  r = script("metabolic_hilo.py", tmp_path, "--subjects", "4", "--chunk-size", "2", *prior, *args)
  assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and field in r.stderr, r.stderr
  assert not (tmp_path / "out" / "test").exists()


def test_metabolic_hilo_table_is_the_reports_numbers():
  """`--report --markdown`: docs/hilo.md's table from hilo.json's numbers (no physics): medians and
  intervals in their units, the paired differences signed with their Holm p, a method's missing
  comparison and a missing interval end as a dash; the committed table is this function's output
  of the committed hilo.json."""
  import json

  import metabolic_hilo  # studies/ is on the path (the module's top)
  st = lambda m, lo, hi: {"median": m, "ci95": [lo, hi], "n": 2}
  diff = lambda d, p: {"median_difference": d, "p_holm": p, "p": p, "n": 2}
  r = {
    "subjects": 2,
    "converged": 1,
    "time_to_stop_s": st(90.0, 60.0, 120.0),
    "benefit": st(0.017, -0.004, 0.02),
    "timing_benefit": st(0.015, 0.01, None),
    "gap_to_optimum": st(None, None, None),
    "share_of_optimum": st(0.5, 0.25, 0.75),
    "vs_metabolic_bo": {
      "time_s": diff(-1530.0, 5.8e-43),
      "benefit": diff(-0.005, 0.0451),
      "timing_benefit": diff(0.0, 1.0),
    },
  }
  row = metabolic_hilo.markdown_table({"bayesopt": r}).splitlines()[2]
  assert row == (
    "| `bayesopt` (η) | 2 | 1/2 | 1.5 [1.0, 2.0] | 1.7 [−0.4, 2.0] | 1.5 [1.0, —] | — | 0.50 [0.25, 0.75] | — "
    "| −25.5 (p 5.8e-43) / −0.5 (p 0.05) / +0.0 (p 1) |"
  ), row
  table = metabolic_hilo.markdown_table(json.loads((ROOT / "results" / "hilo256" / "hilo.json").read_text())["methods"])
  doc = (ROOT / "docs" / "hilo.md").read_text()
  assert all(line in doc for line in table.splitlines()), "docs/hilo.md's table is not the committed hilo.json's"


@pytest.mark.slow
def test_the_hilo_report_from_what_is_kept(tmp_path):
  """results/hilo256 keeps each method's sealed study.nc, not its chunk files: `--report` on a copy
  of what is committed gives the committed hilo.json's methods and subjects exactly."""
  import shutil
  src = ROOT / "results" / "hilo256"
  out = tmp_path / "hilo256"
  shutil.copytree(src, out)
  assert not list(out.glob("test/*/chunks"))
  subprocess.run(
    [
      sys.executable,
      str(ROOT / "studies" / "metabolic_hilo.py"),
      "--subjects",
      "256",
      "--chunk-size",
      "16",
      "--report",
      "--out",
      str(out),
    ],
    check=True,
    capture_output=True,
  )
  got, want = (json.loads((d / "hilo.json").read_text()) for d in (out, src))
  assert got["methods"] == want["methods"] and got["held_out"] == want["held_out"]
