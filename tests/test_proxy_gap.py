"""studies/proxy_gap.py on synthetic landscape datasets with closed-form grids (no simulation): the
shares it reports are their definition, parts of one population join, and what cannot be joined or
trusted is refused in one line."""

import contextlib
import importlib
import io
import json
import pathlib
import sys

import numpy as np
import pytest

from hipexo_jax.experiment import landscapes
from hipexo_jax.report.contour import REFERENCE_PCT

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "studies"))

P, O = np.array(landscapes.PEAKS_PCT), np.array(landscapes.OFFSETS_PCT)
GP, GO = np.meshgrid(P, O, indexing="ij")
VALID = GO - GP >= 5.0


def fake_landscapes(ids, adapted=False):
  """A landscapes.nc as `landscapes.population` writes it, for subjects `ids`: metabolic power
  100 + (t_peak − 15) + (55 − t_offset) W (lowest at the corner), zero torque 140 W; extensor
  torque a bowl around (30, 45) %, zero torque 20 N·m; η a plane through 0.16 at (25, 35) %."""
  import xarray as xr
  n = len(ids)
  g = lambda f: np.broadcast_to(np.where(VALID, f(GP, GO), np.nan), (n, len(P), len(O))).astype(np.float32)
  grids = {k: g(lambda p, o: np.full_like(p, 0.5)) for k in landscapes.GRIDS}
  grids["metabolic_w"] = g(lambda p, o: 100.0 + (p - 15.0) + (55.0 - o))
  grids["human_effort_nm"] = g(lambda p, o: 10.0 + 0.01 * (p - 30.0) ** 2 + 0.01 * (o - 45.0) ** 2)
  grids["eta"] = g(lambda p, o: 0.16 + 0.004 * (p - 25.0) + 0.004 * (o - 35.0))
  data = {k: (("subject", "peak", "offset"), v) for k, v in grids.items()}
  one = lambda v: (("subject",), np.full(n, v, np.float32))
  data.update(zero_metabolic_w=one(140.0), zero_human_effort_nm=one(20.0), zero_eta=one(0.1), reachable=one(1),
              body_mass_kg=(("subject",), np.linspace(50, 100, n)), height_m=(("subject",), np.linspace(1.5, 1.9, n)),
              speed_mps=(("subject",), np.linspace(1.0, 1.5, n)), stride_s=(("subject",), np.linspace(1.0, 1.2, n)),
              adaptation_model=(("subject",), np.array(["none", "error_based"] * n)[:n]))
  cfg = {"preset": "adults", "subjects": n, "first": int(min(ids)), "seed": 0, "adaptation": "mixed",
         "adapted": adapted, "warmup_cycles": 5, "n_cycles": 20, "window_cycles": 5, "eta_target": 0.16,
         "tol": 0.01, "count": 10, "reference_pct": list(REFERENCE_PCT), "ctrl": {}}
  return xr.Dataset(data, coords={"subject": np.asarray(ids, np.int32), "peak": P, "offset": O}).assign_attrs(
      preset="adults", seed=0, config=json.dumps(cfg), git_commit="test")


def run(tmp_path, *files):
  import _common
  mod = importlib.import_module("proxy_gap")
  err, out = io.StringIO(), io.StringIO()
  with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
    code = _common.run(lambda: mod.main([*map(str, files), "--out", str(tmp_path / "out")]), "proxy_gap.py")
  return code, err.getvalue()


def test_the_shares_are_their_definition_and_parts_join(tmp_path):
  a, b = tmp_path / "a.nc", tmp_path / "b.nc"
  fake_landscapes(range(0, 12)).to_netcdf(a)
  fake_landscapes(range(12, 24)).to_netcdf(b)
  code, err = run(tmp_path, b, a)
  assert code == 0, err
  r = json.loads((tmp_path / "out" / "proxy_gap.json").read_text())
  assert r["subjects"] == 24
  m = r["measures"]["metabolic"]
  # the optimum is the corner (100 W), the η_t point nearest (25, 35) % is (25, 35) itself (130 W)
  assert m["optimum_reduction"]["median"] == pytest.approx(1 - 100 / 140, abs=1e-5)
  assert m["share_contour"]["median"] == pytest.approx((140 - 130) / (140 - 100), abs=1e-5)
  assert m["optimum_at_bound_fraction"] == 1.0
  # the sweep at 0.16 is the contour point's share; no target does worse than its best
  sweep = m["target_sweep"]
  assert sweep["median_share_at_0.16"] == pytest.approx(0.25, abs=1e-5)
  assert sweep["median_share_at_best"] == max(sweep["median_share"]) >= 0.25
  e = r["measures"]["extensor"]
  assert e["optimum_t_peak"]["median"] == pytest.approx(30.0, abs=0.25)
  assert e["optimum_t_offset"]["median"] == pytest.approx(45.0, abs=0.25)
  for f in ("proxy_gap.png", "target_sweep.png"):
    assert (tmp_path / "out" / f).is_file()


def test_what_cannot_be_joined_or_read_is_one_line(tmp_path):
  a, b, c = tmp_path / "a.nc", tmp_path / "b.nc", tmp_path / "c.nc"
  fake_landscapes(range(0, 12)).to_netcdf(a)
  fake_landscapes(range(0, 12), adapted=True).to_netcdf(b)  # other settings
  fake_landscapes(range(6, 18)).to_netcdf(c)  # overlapping subjects
  for files, what in (((a, b), "settings differ"), ((a, c), "more than one part"),
                      ((tmp_path / "none.nc",), "no such file")):
    code, err = run(tmp_path, *files)
    assert code == 2 and what in err and err.count("\n") == 1, err
  assert not (tmp_path / "out").exists()


def test_metabolic_hilo_reports_each_method_on_its_own_leading_subjects():
  """studies/metabolic_hilo.py's report arithmetic on synthetic studies (no simulation): every
  method on the subjects it has (its own n), the gap to the optimum only where landscapes exist
  (NaN beyond), and paired tests on the leading subjects both methods have."""
  import importlib
  import xarray as xr
  hilo = importlib.import_module("metabolic_hilo")
  land = fake_landscapes(range(4))  # optimum: 100 + (15 − 15) + (55 − 55) = 100 W; zero torque 140 W
  rng = np.random.default_rng(0)

  def study(n, hold):
    models = np.array(["none", "error_based", "error_effort", "none"] * 3)[:n]
    return xr.Dataset(
      {
        "hold_metabolic_w": (("subject",), hold),
        "zero_torque_metabolic_w": (("subject",), np.full(n, 140.0)),
        "assisted_time_s": (("subject",), rng.uniform(60, 900, n)),
        "converged": (("subject",), np.ones(n, bool)),
        "adaptation_model": (("subject",), models),
        "body_mass_kg": (("subject",), np.linspace(40.0, 190.0, n)),
        "final_t_peak": (("subject",), np.full(n, 22.0)),
        "final_t_offset": (("subject",), np.full(n, 47.0)),
      },
      coords={"subject": np.arange(n)},
    )

  a = study(8, np.linspace(120.0, 134.0, 8))
  b = study(6, np.linspace(120.0, 134.0, 8)[:6] - np.arange(1.0, 7.0))  # 1..6 W lower than a on a's first 6
  rows = {m: hilo.per_subject(ds, land) for m, ds in (("bayesopt", a), ("metabolic_bo", b))}
  ra = rows["bayesopt"]
  np.testing.assert_allclose(ra["benefit"], 1.0 - a["hold_metabolic_w"].values / 140.0)
  np.testing.assert_allclose(ra["gap_to_optimum"][:4], a["hold_metabolic_w"].values[:4] / 100.0 - 1.0)
  np.testing.assert_allclose(ra["share_of_optimum"][:4], ra["benefit"][:4] / (1.0 - 100.0 / 140.0))
  assert np.all(np.isnan(ra["gap_to_optimum"][4:])) and np.all(np.isnan(ra["share_of_optimum"][4:]))
  res = hilo.analyze(rows)
  assert res["bayesopt"]["subjects"] == 8 and res["metabolic_bo"]["subjects"] == 6
  assert res["bayesopt"]["gap_to_optimum"]["n"] == 4 and res["bayesopt"]["benefit"]["n"] == 8
  t = res["metabolic_bo"]["vs_bayesopt"]["benefit"]
  assert t["n"] == 6
  np.testing.assert_allclose(t["median_difference"], np.median(np.arange(1.0, 7.0) / 140.0), rtol=1e-6)
  assert res["bayesopt"]["vs_metabolic_bo"]["benefit"]["median_difference"] == pytest.approx(-t["median_difference"])
  by = res["metabolic_bo"]["vs_bayesopt"]["benefit_by_adaptation_model"]
  assert sum(g["n"] for g in by.values()) == 6 and by["none"]["n"] == 3
  # the timing's own benefit: the landscape at the final timing, bilinear (exact on this plane)
  from hipexo_jax.report import effort
  assert effort.at(land["metabolic_w"].values[0], P, O, (22.0, 47.0)) == pytest.approx(115.0)
  assert np.isfinite(effort.at(land["metabolic_w"].values[0], P, O, (33.0, 38.0)))  # next to the gap
  for t, want in (((15.0, 30.0), 125.0), ((40.0, 55.0), 125.0), ((40.0, 45.0), 135.0), ((15.0, 55.0), 100.0)):
    assert effort.at(land["metabolic_w"].values[0], P, O, t) == pytest.approx(want)  # the bounds' corners, the steepest
  np.testing.assert_allclose(ra["timing_benefit"][:4], 1.0 - 115.0 / 140.0, rtol=1e-6)  # final timing (22, 47) %
  assert np.all(np.isnan(ra["timing_benefit"][4:]))
  rho = res["metabolic_bo"]["vs_bayesopt"]["benefit_spearman"][
    "body_mass_kg"
  ]  # d rises with the subject index, so does mass
  assert rho["n"] == 6 and rho["rho"] == pytest.approx(1.0)
