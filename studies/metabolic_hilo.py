"""The η proxy against metabolic human-in-the-loop optimization on the same simulated people
(issue 37): time to stop, and the metabolic cost the chosen timing leaves the wearer.

On the held-out adults of `heldout.py` (seed 0, every adaptation model), every method runs the
same subjects through the same protocol (`study.compare.method_protocol`): BO on η (`bayesopt`,
the project's best η method), the paper's LSPI, `lspi_all` (the held-out study's variant, with the
training population's prior `--prior`), the oracle (the η ceiling), `metabolic_bo` (Ding et al.
2018), `metabolic_cmaes` (Zhang et al. 2017) and `metabolic_refine` (the η proxy, then a few
metabolic conditions near its answer). The metabolic methods get the 40-min cap, the η methods keep
15 min; then every method walks its final timing for 2 min (`final_hold_s`), and the mean
metabolic power of the modelled muscles over that hold (`hold_metabolic_w`) is what the method
bought. Per subject:

- time to stop: assisted walking until the method's stop (converged) or the cap, s;
- benefit against zero torque: 1 − hold / the trial's own zero-torque walking (its last cycles);
- the timing's own benefit: 1 − the subject's landscape (adaptation off) at the final timing
  (`effort.at`, bilinear over the valid cells) / its zero torque: what the timing buys a wearer who does not adapt,
  apart from the minutes of
  adaptation a longer protocol gives an adapting one (the hold's benefit includes them);
- against the subject's own optimum: hold / the lowest metabolic power of the subject's landscape
  (`landscapes.population`, the 6 × 6 grid of the bounds, adaptation off, 20 cycles a cell) − 1,
  and the share of the optimum's benefit it got (1 − hold/zero) / (1 − optimum/zero).

Paired comparisons on the same subjects (Wilcoxon signed-rank, Holm over the methods): each method
against `metabolic_bo` (the HILO anchor) and against `bayesopt` (the proxy), on benefit and on
time to stop. OUT/hilo.json, OUT/hilo.png (benefit against time, one point per method, medians
with their 95 % intervals).

A long CPU run goes in parts (`--parts K`: the first K chunks of `--chunk-size` subjects, for every
method and the landscapes, part after part, so that every finished part holds the same subjects for
all; a run resumes from its finished chunks; `--only` without `--lanes`: the parts of just those
methods, or of "landscapes"). `--report` computes nothing: every method on the leading chunks it has
finished (its own n; the gap to the optimum on those whose landscapes are finished too), the paired
tests on the subjects both methods have.

  # 2 parts, ~1 h each here
  python studies/metabolic_hilo.py --subjects 256 --chunk-size 16 --parts 2 --out out/hilo256
  python studies/metabolic_hilo.py --subjects 256 --chunk-size 16 --parts 16 --only landscapes --out out/hilo256
  python studies/metabolic_hilo.py --subjects 256 --chunk-size 16 --report --out out/hilo256
  # a GPU
  python studies/metabolic_hilo.py --subjects 256 --chunk-size 16 --only metabolic_bo --lanes 256 --out out/hilo256

With `--lanes L` (a GPU: a step costs about the same at 16 lanes as at 256) the methods of `--only`
run whole, their subjects streamed through L lanes into the same chunk files the parts would write
(`runner.run_study`; a subject's row is kept as it finishes, so an interrupted run loses only the
subjects still running), and nothing else is done: no landscapes, no report.
"""

import dataclasses
import json
import pathlib
import sys
import time

import numpy as np

import _common
import heldout
from hipexo_jax.experiment import landscapes
from hipexo_jax.personalize import prior as prior_lib
from hipexo_jax.report import effort, plots, stats
from hipexo_jax.study import compare, dataset, runner

METHODS = ("bayesopt", "lspi", "lspi_all", "oracle", "metabolic_bo", "metabolic_cmaes", "metabolic_refine")
ANCHORS = ("metabolic_bo", "bayesopt")
BODY = ("body_mass_kg", "height_m", "speed_mps")  # for whom: the paired difference's rank correlation with each


def settings(base, prior, metabolic_cap_s: float = compare.METABOLIC_CAP_S) -> list:
  """(name, StudySpec) of every method (module docstring), in `METHODS` order."""
  named = dict(heldout.settings(base, heldout.DEFAULT_LEVELS, prior))
  out = []
  for m in METHODS:
    own = named[m].protocol.personalizer if m in named else None
    pm = m if m not in named else named[m].protocol.personalizer.name
    out.append((m, dataclasses.replace(base, protocol=compare.method_protocol(base.protocol, pm, own, compare.HOLD_S,
                                                                                   metabolic_cap_s))))
  return out


def land_spec_path(out: pathlib.Path, part: int) -> pathlib.Path:
  return out / "landscapes" / f"part{part:03d}.nc"


def run_parts(named: list, base, args, out: pathlib.Path, only=None) -> None:
  """The first `args.parts` chunks of every method, and their subjects' landscapes, part-major
  (`only`: just these names of `METHODS` and "landscapes")."""
  n_chunks = named[0][1].n_chunks
  for part in range(min(args.parts, n_chunks)):
    first = part * base.chunk_size
    n = min(base.chunk_size, base.subjects - first)
    for name, spec in named:
      if only and name not in only:
        continue
      t0 = time.time()
      runner.run_study(spec, out / "test" / name, progress=False, upto=part + 1)
      print(f"part {part}: {name} done ({time.time() - t0:.0f} s)", flush=True)
    path = land_spec_path(out, part)
    if not path.exists() and (not only or "landscapes" in only):
      t0 = time.time()
      ds = landscapes.population(base.preset, n, base.seed, chunk_size=min(8, n), progress=False, first=first)
      path.parent.mkdir(parents=True, exist_ok=True)
      dataset.write(ds, path)
      print(f"part {part}: landscapes done ({time.time() - t0:.0f} s)", flush=True)


def _ci(x) -> dict:
  x = np.asarray(x, float)
  x = x[np.isfinite(x)]
  if not len(x):
    return {"median": None, "ci95": [None, None], "n": 0}
  m, lo, hi = stats.median_ci(x)
  nan = lambda v: None if not np.isfinite(v) else float(v)
  return {"median": m, "ci95": [nan(lo), nan(hi)], "n": int(len(x))}


def per_subject(ds, land) -> dict:
  """Per-subject arrays of one method's study and the subjects' landscapes (module docstring). The
  landscapes may cover fewer subjects (the leading ones): the others' gap and share are NaN."""
  hold = ds["hold_metabolic_w"].values.astype(float)
  zero = ds["zero_torque_metabolic_w"].values.astype(float)
  n, k = len(hold), min(len(hold), land.sizes["subject"])
  best, zero_land = np.full(n, np.nan), np.full(n, np.nan)
  best[:k] = [effort.optimum(land["metabolic_w"].values[i], land["peak"].values, land["offset"].values)["grid_value"]
              for i in range(k)]
  zero_land[:k] = land["zero_metabolic_w"].values[:k].astype(float)
  at_timing = np.full(n, np.nan)
  if "final_t_peak" in ds:
    t = np.stack([ds["final_t_peak"].values, ds["final_t_offset"].values], -1).astype(float)
    at_timing[:k] = [effort.at(land["metabolic_w"].values[i], land["peak"].values, land["offset"].values, t[i])
                     for i in range(k)]
  with np.errstate(all="ignore"):
    benefit = 1.0 - hold / zero
    best_benefit = 1.0 - best / zero_land
    return {"time_s": ds["assisted_time_s"].values.astype(float), "converged": ds["converged"].values.astype(bool),
            "benefit": benefit, "timing_benefit": 1.0 - at_timing / zero_land, "gap_to_optimum": hold / best - 1.0,
            "share_of_optimum": np.where(best_benefit > 0.002, benefit / best_benefit, np.nan),
            "adaptation_model": ds["adaptation_model"].values,
            **{k: ds[k].values.astype(float) for k in BODY if k in ds}}


def _wilcoxon(a, b) -> dict:
  """Paired on the subjects both have (the leading ones: every method's subjects are in one order)."""
  from scipy.stats import wilcoxon
  k = min(len(a), len(b))
  a, b = a[:k], b[:k]
  ok = np.isfinite(a) & np.isfinite(b)
  d = b[ok] - a[ok]
  if ok.sum() < 2 or np.all(d == 0):
    return {"n": int(ok.sum()), "median_difference": float(np.median(d)) if ok.any() else None, "p": 1.0}
  return {"n": int(ok.sum()), "median_difference": float(np.median(d)), "p": float(wilcoxon(a[ok], b[ok]).pvalue)}


def analyze(rows: dict) -> dict:
  """Per method: n, stopped by its own rule, time to stop, benefit, gap and share of the optimum,
  per adaptation model too; each method against each anchor (Holm over the methods)."""
  res = {}
  for m, r in rows.items():
    models = r["adaptation_model"]
    res[m] = {
      "subjects": int(len(r["time_s"])),
      "converged": int(r["converged"].sum()),
      "time_to_stop_s": _ci(r["time_s"]),
      "benefit": _ci(r["benefit"]),
      "timing_benefit": _ci(r["timing_benefit"]),
      "gap_to_optimum": _ci(r["gap_to_optimum"]),
      "share_of_optimum": _ci(r["share_of_optimum"]),
      "by_adaptation_model": {
        str(g): {
          "benefit": _ci(r["benefit"][models == g]),
          "timing_benefit": _ci(r["timing_benefit"][models == g]),
          "time_to_stop_s": _ci(r["time_s"][models == g]),
        }
        for g in np.unique(models)
      },
    }
  for ref in ANCHORS:
    if ref not in rows:
      continue
    others = [m for m in rows if m != ref]
    for key in ("benefit", "timing_benefit", "time_s"):
      tests = [_wilcoxon(rows[ref][key], rows[m][key]) for m in others]
      for t, p in zip(tests, stats.holm([t["p"] for t in tests])):
        t["p_holm"] = p
      for m, t in zip(others, tests):
        res[m].setdefault(f"vs_{ref}", {})[key] = t
    for m in others:  # for whom: the paired differences within each adaptation model (Holm over them)
      k = min(len(rows[ref]["benefit"]), len(rows[m]["benefit"]))
      models = rows[ref]["adaptation_model"][:k]
      groups = [str(g) for g in np.unique(models)]
      for key in ("benefit", "timing_benefit"):
        tests = [_wilcoxon(rows[ref][key][:k][models == g], rows[m][key][:k][models == g]) for g in groups]
        for t, p in zip(tests, stats.holm([t["p"] for t in tests])):
          t["p_holm"] = p
        res[m][f"vs_{ref}"][f"{key}_by_adaptation_model"] = dict(zip(groups, tests))
      res[m][f"vs_{ref}"]["benefit_spearman"] = {
        b: _spearman(rows[m]["benefit"][:k] - rows[ref]["benefit"][:k], rows[ref][b][:k])
        for b in BODY
        if b in rows[ref]
      }
  return res


def _spearman(d, x) -> dict:
  """Spearman's rank correlation of the paired differences `d` with a body feature `x` (SciPy)."""
  from scipy.stats import spearmanr
  ok = np.isfinite(d) & np.isfinite(x)
  if ok.sum() < 3:
    return {"n": int(ok.sum()), "rho": None, "p": None}
  r = spearmanr(d[ok], x[ok])
  return {"n": int(ok.sum()), "rho": float(r.statistic), "p": float(r.pvalue)}


def figure(res: dict, path: pathlib.Path):
  plt = plots.pyplot()
  fig, ax = plt.subplots(figsize=(9.0, 6.0))
  for m, r in res.items():
    t, b = r["time_to_stop_s"], r["benefit"]
    if t["median"] is None or b["median"] is None:
      continue
    x, y = t["median"] / 60.0, 100.0 * b["median"]
    lo_hi = lambda d, k, c: (c - k * (d["ci95"][0] if d["ci95"][0] is not None else d["median"]),
                             k * (d["ci95"][1] if d["ci95"][1] is not None else d["median"]) - c)
    xerr = np.array(lo_hi(t, 1 / 60.0, x)).reshape(2, 1)
    yerr = np.array(lo_hi(b, 100.0, y)).reshape(2, 1)
    metabolic = m.startswith("metabolic")
    ax.errorbar(x, y, xerr=xerr, yerr=yerr, fmt="s" if metabolic else "o", capsize=3,
                label=f"{m} (n = {r['subjects']}; {r['converged']} stopped by its rule)")
  ax.set_xlabel("assisted walking until the method stopped, min (median, 95 % CI)")
  ax.set_ylabel("metabolic benefit vs zero torque, % (median, 95 % CI)")
  ax.set_title("The η proxy against metabolic HILO on the same held-out adults (the first n of each method)\n"
               "(benefit: modelled muscles' metabolic power over a 2-min hold at the final timing)", fontsize=9)
  ax.axhline(0.0, color="0.6", lw=0.8)
  ax.legend(fontsize=7.5, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2)
  fig.subplots_adjust(left=0.08, right=0.97, top=0.9, bottom=0.3)
  return plots.save(fig, path)


def _finished(spec, folder: pathlib.Path) -> int:
  """A method's finished leading chunks; a committed result keeps only its sealed study.nc (the
  chunk files are not in git: results/README.md), which counts as all of them once trusted."""
  if (folder / "study.nc").is_file() and not (folder / "chunks").is_dir():
    runner.stored(spec, folder)  # refused in one line unless intact and this spec's
    return spec.n_chunks
  return runner.finished_chunks(spec, folder)


def report(named: list, base, out: pathlib.Path, prior) -> dict:
  """Every method on the leading chunks it has finished (its own n), the gap and share of the
  optimum on those of them whose landscapes are finished, paired tests on the subjects both have."""
  import xarray as xr
  have = {n: _finished(sp, out / "test" / n) for n, sp in named}
  land_parts = 0
  while land_parts < named[0][1].n_chunks and land_spec_path(out, land_parts).exists():
    land_parts += 1
  if max(have.values()) == 0 or land_parts == 0:
    raise ValueError(
      f"out={str(out)!r} is not allowed with --report: no part is finished by a method and its landscapes yet"
    )
  studies = {n: runner.partial_dataset(sp, out / "test" / n, have[n]) if have[n] < sp.n_chunks
             else runner.stored(sp, out / "test" / n) for n, sp in named if have[n]}
  land = xr.concat([xr.load_dataset(land_spec_path(out, k)) for k in range(land_parts)], "subject")
  for ds in studies.values():
    k = min(ds.sizes["subject"], land.sizes["subject"])
    if not np.array_equal(land["subject"].values[:k], ds["subject"].values[:k]):
      raise ValueError(
        "landscapes: their subjects are not the studies' (a part's landscapes belong to another population)"
      )
  rows = {m: per_subject(ds, land) for m, ds in studies.items()}
  res = {"held_out": {"preset": base.preset, "seed": base.seed, "of": base.subjects,
                      "subjects": {m: int(ds.sizes["subject"]) for m, ds in studies.items()},
                      "landscape_subjects": int(land.sizes["subject"]),
                      "not_started": [m for m in have if not have[m]]},
         "prior": prior.as_dict(), "methods": analyze(rows),
         "caps_s": {m: float(sp.protocol.max_assist_s) for m, sp in named}, "hold_s": compare.HOLD_S,
         "git_commit": ",".join(sorted({c for ds in studies.values() for c in ds.attrs["git_commit"].split(",")}))}
  if (out / "provenance.json").is_file():  # which machine computed which subjects (the chunks record only the commit)
    res["provenance"] = json.loads((out / "provenance.json").read_text())
  _common.write_json(out / "hilo.json", res)
  figure(res["methods"], out / "hilo.png")
  return res


LABELS = {"bayesopt": " (η)", "lspi": " (the paper)", "oracle": " (η ceiling)"}


def interval(d: dict, k: float = 100.0, fmt: str = ".1f") -> str:
  """A report's median [95 % CI] (`d`), scaled by `k`; a missing value as a dash."""
  if d["median"] is None:
    return "—"
  num = lambda v: f"{k * v:{fmt}}".replace("-", "−")
  return f"{num(d['median'])} [" + ", ".join("—" if v is None else num(v) for v in d["ci95"]) + "]"


def markdown_table(methods: dict) -> str:
  """docs/hilo.md's table of a report's `methods` (hilo.json): medians [95 % CI]; time in min,
  benefits and gap in %, share as a fraction; paired differences (method − reference) of time /
  benefit / the timing's own benefit, with their Holm p."""
  def vs(r, ref):
    c = r.get(f"vs_{ref}")
    if not c:
      return "—"
    pv = lambda p: f"{p:.2f}".rstrip("0").rstrip(".") if p >= 0.01 else f"{p:.2g}"
    one = lambda d, k: f"{k * d['median_difference']:+.1f}".replace("-", "−") + f" (p {pv(d['p_holm'])})"
    return f"{one(c['time_s'], 1 / 60)} / {one(c['benefit'], 100)} / {one(c['timing_benefit'], 100)}"

  head = (
    "| method | n | stopped by its rule | time (min) | benefit (%) | timing's own benefit (%) | gap to optimum (%) "
    "| share of optimum | vs `bayesopt`: time (min) / benefit / timing's (points) | vs `metabolic_bo`: time / "
    "benefit / timing's |\n"
    "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"
  )
  rows = [
    f"| `{m}`{LABELS.get(m, '')} | {r['subjects']} | {r['converged']}/{r['subjects']} | "
    f"{interval(r['time_to_stop_s'], 1 / 60)} "
    f"| {interval(r['benefit'])} | {interval(r['timing_benefit'])} | {interval(r['gap_to_optimum'])} | "
    f"{interval(r['share_of_optimum'], 1.0, '.2f')} "
    f"| {vs(r, 'bayesopt')} | {vs(r, 'metabolic_bo')} |"
    for m, r in methods.items()
  ]
  return "\n".join([head] + rows)


def main(argv=None):
  ap = _common.parser(__doc__, subjects=256, out="out/hilo")
  ap.add_argument("--parts", type=int, default=1, help="compute the first PARTS chunks of every method (default 1)")
  ap.add_argument("--report", action="store_true", help="compute nothing: report the parts every method has finished")
  ap.add_argument("--markdown", action="store_true", help="with --report: also print docs/hilo.md's table")
  ap.add_argument("--prior", default="results/heldout256/prior.json",
                  help="the training population's prior for lspi_all (heldout.py's; default the committed one)")
  ap.add_argument("--only", nargs="+", choices=METHODS + ("landscapes",),
                  help="with --lanes: the methods to run whole; without: the parts of just these (and 'landscapes')")
  ap.add_argument("--metabolic-cap", type=float, default=compare.METABOLIC_CAP_S,
                  help=f"the metabolic methods' cap on assisted walking, s (default {compare.METABOLIC_CAP_S:g})")
  args = ap.parse_args(argv)
  if args.parts < 1:
    raise ValueError(f"parts={args.parts!r} is not allowed: must be an integer >= 1")
  if not 0.0 < args.metabolic_cap <= 7200.0:
    raise ValueError(f"metabolic_cap={args.metabolic_cap!r} is not allowed: must be in (0, 7200] s")
  if not pathlib.Path(args.prior).is_file():
    raise ValueError(f"prior={args.prior!r} is not allowed: no such file (heldout.py writes OUT/prior.json)")
  if args.lanes is not None and (args.report or not args.only or "landscapes" in args.only):
    raise ValueError("lanes is not allowed here: --lanes runs the methods of --only whole (no landscapes, no --report)")
  if args.markdown and not args.report:
    raise ValueError("markdown is not allowed without --report: it prints the report's table")
  if args.report and args.only:
    raise ValueError("only is not allowed with --report: the report reads every method")
  base = _common.base_spec(args)
  prior = prior_lib.load(args.prior)
  named = settings(base, prior, args.metabolic_cap)
  out = pathlib.Path(args.out)
  if args.lanes is not None:
    for name, spec in named:
      if name in args.only:
        t0 = time.time()
        runner.run_study(spec, out / "test" / name, progress=not args.quiet, lanes=args.lanes)
        print(f"{name}: {spec.subjects} subjects through {args.lanes} lanes ({time.time() - t0:.0f} s)", flush=True)
    return 0
  if not args.report:
    run_parts(named, base, args, out, args.only)
  res = report(named, base, out, prior)
  h = res["held_out"]
  print(f"of {h['of']} held-out adults (seed {h['seed']}; landscapes of the first {h['landscape_subjects']}); "
        f"hold {compare.HOLD_S:g} s" + (f"; not started: {', '.join(h['not_started'])}" if h["not_started"] else ""))
  for m, r in res["methods"].items():
    t, b, g = r["time_to_stop_s"], r["benefit"], r["share_of_optimum"]
    print(
      f"  {m:16s} n {r['subjects']:3d}  stopped {r['converged']:3d}  time {interval(t, 1 / 60)} min  benefit "
      f"{interval(b)} %  "
      f"share of optimum {interval(g, 1.0, '.2f')}"
    )
  if args.markdown:
    print(markdown_table(res["methods"]))
  print(f"wrote {out / 'hilo.json'}, {out / 'hilo.png'}")
  return 0


if __name__ == "__main__":
  sys.exit(_common.run(main))
