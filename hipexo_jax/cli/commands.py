"""The `hipexo` commands, one function each (`cmd_<name>`): a thin layer over the library. This
module imports JAX and MuJoCo; `main.py` imports it only once the arguments are parsed."""

import dataclasses
import json
import os
import pathlib
import sys
import time

import numpy as np

from hipexo_jax.core import limits, runtime, sharding, storage
from hipexo_jax.core.validation import SEED_MAX, Integer, check_range
from hipexo_jax.experiment import batch, bench, evaluate, landscapes, paper, profiling, stream, walker_tune
from hipexo_jax.experiment.protocol import ProtocolConfig
from hipexo_jax.people.subjects import Subject
from hipexo_jax.physics import metrics, model
from hipexo_jax.report import effort, plots, stats
from hipexo_jax.report import summary as summaries
from hipexo_jax.study import cluster, cluster_bench, compare, config, dataset, runner


def _mean(x):
  x = np.asarray(x, float)
  return float(np.nanmean(x)) if np.isfinite(x).any() else float("nan")


def _json_safe(obj):
  return storage.json_safe(obj)


def _subject(args):
  return Subject(body_mass_kg=args.mass, height_m=args.height, speed_mps=args.speed)


def cmd_simulate(args):
  subject = _subject(args)
  if args.subjects < 1:
    raise ValueError(f"subjects={args.subjects!r} is not allowed: must be an integer >= 1")
  batch.check_size(args.subjects)
  evaluate.check_timing(args.peak, args.offset)
  if args.human == "walker":
    return _simulate_walker(args, subject)
  r = evaluate.simulate([subject] * args.subjects, args.mode, timing_pct=(args.peak, args.offset),
                        n_cycles=args.cycles, seed=args.seed, ctrl=_ctrl_overrides(args),
                        true_power=True, assist_sides=limits.SIDES[args.sides])
  worn = args.mode != "free"
  left = {k: v[:, 0] for k, v in r.items() if k != "recorded"}  # (subjects, cycles), assisted side
  muscle_keys = metrics.MUSCLE_FIELDS
  per_cycle = [
      {"cycle": c + 1, "stride_s": _mean(left["duration_s"][:, c]),
       "eta": _mean(left["eta"][:, c]) if worn else None,
       "w_pos_j": _mean(left["w_pos_j"][:, c]) if worn else None,
       "w_neg_j": _mean(left["w_neg_j"][:, c]) if worn else None,
       "peak_positive_power_w": _mean(left["peak_power_w"][:, c]) if worn else None,
       "human_effort": _mean(left["effort_rms_nm"][:, c]),
       "extensor_rms_nm": _mean(left["effort_rms_nm"][:, c]),
       **{k: _mean(left[k][:, c]) for k in muscle_keys},
       "metabolic_w_kg": _mean(left["metabolic_w"][:, c]) / subject.body_mass_kg}
      for c in range(args.cycles)]
  out = {
      "mode": args.mode, "subjects": args.subjects, "cycles": args.cycles, **_assistance(args),
      "cycles_recorded_min": int(r["recorded"][:, 0].min()),
      "eta_mean": _mean(left["eta"]) if worn else None,
      "eta_true_mean": _mean(left["eta_true"]) if worn else None,
      "velocity_cutoff_hz": args.velocity_cutoff_hz,
      "w_pos_j": _mean(left["w_pos_j"]) if worn else None,
      "w_neg_j": _mean(left["w_neg_j"]) if worn else None,
      "peak_positive_power_w": _mean(left["peak_power_w"]) if worn else None,
      "human_effort": _mean(left["effort_rms_nm"]),
      "human_effort_units": "N·m, RMS of the left hip's human extensor torque over a cycle",
      "extensor_rms_nm": _mean(left["effort_rms_nm"]),
      **{k: _mean(left[k]) for k in muscle_keys},
      "metabolic_w_kg": _mean(left["metabolic_w"]) / subject.body_mass_kg,
      "muscle_units": ("metabolic_w: the modelled muscles of both legs (Umberger 2010), W; gluteus_*: the left "
                       "gluteus maximus activation over a cycle; activation_sq: Σa² of both legs' muscles; "
                       "flexor/extensor/reserve: RMS N·m"),
      "stride_s": _mean(left["duration_s"]),
      "per_cycle": per_cycle,
  }
  if args.json:
    print(json.dumps(_json_safe(out)))
    return
  print(f"mode={args.mode} subjects={args.subjects} (mean over subjects, left side)")
  print(" cycle  stride_s    eta    W+ (J)   W- (J)  Ppos_pk (W)  extensor (N·m)  metabolic (W)  gluteus RMS")
  for c in per_cycle + [dict(out, cycle=None, eta=out["eta_mean"])]:
    label = f"{c['cycle']:5d}" if c["cycle"] is not None else " mean"
    print(f" {label}  {c['stride_s']:8.3f}  {_fmt(c['eta'], '6.3f')}  {_fmt(c['w_pos_j'], '7.3f')}"
          f"  {_fmt(c['w_neg_j'], '7.3f')}  {_fmt(c['peak_positive_power_w'], '11.1f')}  {c['human_effort']:14.2f}"
          f"  {c['metabolic_w']:13.1f}  {c['gluteus_rms']:11.3f}")
  print(
    "  metabolic: the modelled muscles of both legs (docs/muscles.md); gluteus: the left gluteus maximus activation"
  )


def _assistance(args) -> dict:
  """What `simulate` reports of the assistance: its sides and timing with --mode assist, else None."""
  on = args.mode == "assist"
  return {"assisted_sides": args.sides if on else None, "t_peak_pct": args.peak if on else None,
          "t_offset_pct": args.offset if on else None}


def _simulate_walker(args, subject):
  check_range("seconds", args.seconds, *limits.WALK_SECONDS)
  if args.velocity_cutoff_hz is not None:
    raise ValueError("velocity_cutoff_hz is not allowed with --human walker: the walker runs the device's defaults")
  body = (subject.body_mass_kg, subject.height_m, subject.speed_mps)
  r = walker_tune.simulate([body] * args.subjects, args.mode, (args.peak, args.offset), args.seconds, args.seed,
                           assist_sides=limits.SIDES[args.sides])
  out = {"human": "walker", "mode": args.mode, "subjects": args.subjects, "seconds": args.seconds, **_assistance(args),
         **walker_tune.summary(r, subject.body_mass_kg, worn=args.mode != "free")}
  if args.json:
    print(json.dumps(_json_safe(out)))
    return
  print(f"human=walker mode={args.mode} subjects={args.subjects} {args.seconds:g} s (second half measured)")
  for k, v in out.items():
    if k not in ("human", "mode", "subjects", "seconds"):
      print(f"  {k}: {v}")


def _ctrl_overrides(args) -> dict:
  """Controller settings given on the command line (validated before anything is built)."""
  if args.velocity_cutoff_hz is None:
    return {}
  check_range("velocity_cutoff_hz", args.velocity_cutoff_hz, *limits.VELOCITY_CUTOFF_HZ)
  return {"velocity_cutoff_hz": args.velocity_cutoff_hz}


def cmd_population_landscape(args):
  if args.cycles < 10:
    raise ValueError(f"cycles={args.cycles!r} is not allowed: must be >= 10 (two 5-cycle windows) for a population")
  warmup = args.warmup if args.warmup is not None else (150 if args.adapted else 5)
  out = pathlib.Path(args.out or "out/landscapes")
  ds = landscapes.population(args.preset, args.subjects, args.seed, chunk_size=args.chunk_size or min(args.subjects, 8),
                             n_cycles=args.cycles, progress=not (args.json or args.quiet), ctrl=_ctrl_overrides(args),
                             adapted=args.adapted, warmup_cycles=warmup, first=args.first)
  out.mkdir(parents=True, exist_ok=True)
  dataset.write(ds, out / "landscapes.nc")
  plots.landscapes(ds, out / "landscapes.png")
  plots.proxy_gap(ds, out / "proxy_gap.png")
  summary = {**effort.population_summary(ds, landscapes.EFFORTS), "adapted": bool(args.adapted),
             "warmup_cycles": warmup}
  reach = ds["reachable"].values.astype(bool)
  if _write_result(args, "landscapes.json", summary):
    return
  print(f"{summary['subjects']} subjects ({args.preset}, seed {args.seed}, adaptation "
        f"{'on, ' + str(warmup) + ' cycles at each timing first' if args.adapted else 'off'}): eta_t reachable inside "
        f"the bounds for {summary['reachable_fraction']:.0%}")
  if reach.any():
    print(f"  reachable: median window SD {summary['median_window_sd_reachable']:.4f}, median P(10 windows in "
          f"tolerance on the contour) {summary['median_p_hold_reachable']:.2f}, median distance of the contour "
          f"from (25, 35) % {summary['median_distance_from_generic_pct']:.1f} %")
  for measure, what in (
    ("metabolic", "metabolic power of the modelled muscles"),
    ("extensor", "hip extensor torque RMS"),
  ):
    g = summary[measure]
    fmt = lambda v, f: "-" if v is None else format(v, f)
    print(f"  {what}: the optimum in the bounds saves {fmt(g['median_optimum_reduction'], '.1%')} against zero torque "
          f"(median), the eta_t point nearest (25, 35) % saves {fmt(g['median_contour_reduction'], '.1%')}, "
          f"{fmt(g['median_share_at_contour'], '.0%')} of what is available; the optimum lies on a bound for "
          f"{fmt(g['optimum_at_bound_fraction'], '.0%')}")
  print(f"wrote {out}/landscapes.nc, landscapes.png, proxy_gap.png, landscapes.json")


def cmd_landscape(args):
  if args.cycles is None:
    args.cycles = 20 if args.preset else 10
  if args.preset:
    return cmd_population_landscape(args)
  if args.adapted or args.warmup is not None or args.first:
    raise ValueError("adapted, warmup, first: allowed only with --preset")
  subject = _subject(args)
  land = evaluate.landscape(subject, n_cycles=args.cycles, seed=args.seed, ctrl=_ctrl_overrides(args))
  gap = effort.landscape_effort(land)
  out = {
    k: (np.asarray(v).tolist() if k not in ("peak_pct", "offset_pct", "zero_torque") else v) for k, v in land.items()
  }
  out["effort"] = gap
  if args.out:
    with open(args.out, "w") as f:
      json.dump(_json_safe(out), f, indent=1)
  if args.json:
    print(json.dumps(_json_safe(out)))
    return
  for key, title in (
    ("eta", "eta: what the controller measures (torque sensor × filtered encoder velocity) and drives"),
    ("eta_true", "eta_true: from the true torque and velocity (scoring only; the controller never sees it)"),
    ("peak_positive_power_w", "peak positive power (W)"),
    ("human_effort", "human hip extensor effort, torque RMS (N·m)"),
    ("metabolic_w", "metabolic power of the modelled muscles, both legs (W)"),
    ("gluteus_rms", "gluteus maximus activation RMS (assisted leg)"),
  ):
    print(f"{title}: rows t_peak %, columns t_offset %")
    print("        " + "".join(f"{o:8.0f}" for o in land["offset_pct"]))
    for p, row in zip(land["peak_pct"], land[key]):
      print(f"  {p:5.0f} " + "".join("       -" if not np.isfinite(v) else f"{v:8.3f}" for v in row))
  z = land["zero_torque"]
  print(f"zero torque: metabolic {z['metabolic_w']:.1f} W ({z['metabolic_w'] / subject.body_mass_kg:.2f} W/kg), "
        f"gluteus maximus RMS {z['gluteus_rms']:.3f}, extensor effort {z['human_effort']:.2f} N·m")
  for measure, unit in (("metabolic", "W"), ("extensor", "N·m")):
    g = gap[measure]
    line = (f"{measure}: lowest at ({g['optimum_t_peak']:.2f}, {g['optimum_t_offset']:.2f}) % "
            f"(refined; {g['optimum']:.2f} {unit}, {1 - g['optimum'] / g['zero']:.1%} below zero torque"
            f"{', on a bound' if g['optimum_at_bound'] else ''})")
    if np.isfinite(g["contour"]):
      line += (f"; at the eta_t point nearest (25, 35) % ({g['contour_t_peak']:.1f}, {g['contour_t_offset']:.1f}) %: "
               f"{g['contour']:.2f} {unit}, {g['share_contour']:.0%} of the reduction available")
    else:
      line += "; eta_t is not reachable inside the bounds"
    print(line)


def cmd_paper(args):
  cfg = ProtocolConfig()
  if args.config:
    with config.naming(args.config):
      data = config.read_toml(args.config)
      config.check_sections(data, ("protocol",))
      cfg = config.protocol_config(data)
  if args.trials < 1:
    raise ValueError(f"trials={args.trials!r} is not allowed: must be an integer >= 1")
  r = paper.run(args.trials, args.seed, cfg, progress=not (args.json or args.quiet))
  summary = paper.summarize(r, args.seed, cfg)
  if args.out:
    paper.write(summary, r, args.out, cfg)
  if args.json:
    print(json.dumps(_json_safe(summary)))
    return
  print(f"The paper's experiment: nominal subject, {args.trials} trials, seed {args.seed}")
  print(paper.table(summary))
  if args.out:
    print(f"wrote {args.out}/summary.json and {args.trials} trial plots")


def cmd_bench(args):
  if args.population is None and (args.lanes is not None or args.config or args.out or args.workers is not None):
    raise ValueError("lanes, workers, config and out are not allowed without --population")
  if args.population is not None and args.workers is not None:
    _bench_workers(args)
    return
  if args.population is not None:
    cfg = _bench_config(args)
    lanes = args.lanes or min(args.population, limits.STUDY["chunk_size"])
    r = bench.population_throughput(args.population, lanes, tuple(args.modes), cfg=cfg)
    if _emit_bench(args, r):
      return
    print(f"the whole protocol for {r['population']} {r['preset']} ({r['personalizer']}) through {r['lanes']} lanes "
          f"on {r['device']}")
    for m in args.modes:
      x = r[m]
      print(f"  {m:18s} wall {x['wall_s']:7.1f} s (start-up {x['start_up_s']:.1f} s)  {x['subjects_per_min']:7.2f} "
            f"subjects/min  {x['subject_steps_per_s']:.3e} subject-steps/s  work efficiency {x['work_efficiency']:.2f} "
            f"({x['lane_steps_needed']:.3g} of {x['lane_steps_computed']:.3g} lane-steps)")
    for m in args.modes[1:]:
      print(f"  {m} / {args.modes[0]}: {r['speedup_' + m]:.2f}x as run ({args.modes[0]} first, paying the compile), "
            f"{r['speedup_' + m + '_running']:.2f}x after each one's start-up")
    if "same_results" in r:
      print(f"  same per-subject results in every mode: {r['same_results']}")
    return
  if args.walker:
    check_range("seconds", args.seconds, 0.01, 60.0)
    Integer(1)("subjects", args.subjects)
    r = walker_tune.bench_steps(args.subjects, args.seconds)
    print(
      json.dumps(r)
      if args.json
      else f"{r['lanes']} lanes on {r['backend']}: walker {r['walker_steps_per_s']:.3e} subject-steps/s (compile "
      f"{r['walker_compile_s']:.1f} s), tracked {r['tracked_steps_per_s']:.3e} (compile {r['tracked_compile_s']:.1f} "
      "s): "
      f"the walker at {r['walker_over_tracked']:.2f}x"
    )
    return
  if args.protocol:
    r = bench.protocol_walltime(args.subjects, args.impl)
    print(json.dumps(r) if args.json else
          f"whole paper protocol, {r['subjects']} subjects on {r['device']}: {r['protocol_wall_s']:.1f} s wall "
          f"after {r['protocol_compile_s']:.1f} s compile; {r['max_simulated_s']:.0f} s simulated; "
          f"success {r['success_rate']:.2f}")
    return
  if args.kernels or args.profile:
    if model.resolve_impl(args.impl) != "jax":
      raise ValueError("impl='warp' is not allowed with --kernels/--profile: they read XLA's own "
                       "kernels, so only impl='jax'")
    r = profiling.kernel_counts(args.subjects) if args.kernels else profiling.trace_profile(args.subjects, args.seconds)
    if args.json:
      print(json.dumps(r))
    elif args.kernels:
      print(f"work items per loop iteration, {r['subjects']} subjects on {r['device']}, scan unroll {r['scan_unroll']}")
      for kind in ("bare", "full"):
        for row in r[f"{kind}_loops"]:
          print(f"  {kind:4s} {row['body']:32s} {row['items']:5d}  {row['ops']}")
    else:
      print(f"full stack, {r['subjects']} subjects x {r['steps']} steps on {r['device']}: {r['leaf_time_s']:.2f} s "
            f"of leaf operations, {100 * r['mjx_share']:.1f} % in MJX")
      for key in ("by_file", "by_line"):
        for row in r[key][:15]:
          print(f"  {100 * row['share']:5.1f} %  {row['where']}")
    return
  r = bench.bench(args.subjects, args.seconds, impl=args.impl)
  if args.json:
    print(json.dumps(r))
    return
  print(
    f"device {r['device']} ({r['platform']}, {r['devices']} device(s)), MJX impl {r['impl']}, {r['subjects']} "
    "subjects, "
    f"{r['steps_per_subject']} steps each"
  )
  print(f"  bare MJX step   {r['bare_steps_per_s']:.3e} steps/s")
  print(f"  full stack      {r['full_steps_per_s']:.3e} steps/s   ratio {r['ratio']:.2f}")
  print(f"  compile         {r['compile_s']:.1f} s (bare {r['bare_compile_s']:.1f}, full {r['full_compile_s']:.1f});"
        f" building subjects {r['build_subjects_s']:.1f} s")
  print(f"  peak memory     {r['peak_memory_per_subject_bytes'] / 1024:.1f} KiB per subject ({r['peak_memory_kind']})")


def _provenance(device: str) -> dict:
  return {"git_commit": runtime.git_commit(), "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
          "command": "hipexo " + " ".join(sys.argv[1:]) if sys.argv[1:2] == ["bench"] else "hipexo bench",
          "machine": f"{os.cpu_count()} cores, {device}"}


def _emit_bench(args, r: dict) -> bool:
  """A population bench's result with its provenance: to --out, and printed as JSON with --json
  (then True: nothing else is printed)."""
  r["provenance"] = _provenance(r["device"])
  if args.out:
    storage.write_json(pathlib.Path(args.out), r)
  if args.json:
    print(json.dumps(r))
  return bool(args.json)


def _bench_config(args):
  """--config's ProtocolConfig for the population benches (None: the bench's default)."""
  if not args.config:
    return None
  with config.naming(args.config):
    data = config.read_toml(args.config)
    config.check_sections(data, ("protocol",))
    return config.protocol_config(data)


def _bench_workers(args):
  Integer(1)("population", args.population)
  if args.lanes is not None:
    raise ValueError("lanes is not allowed with --workers: each run uses its own chunks (cluster_bench)")
  r = cluster_bench.workers_throughput(args.population, args.workers, _bench_config(args))
  if _emit_bench(args, r):
    return
  a, b = r["in_process"], r["cluster"]
  print(f"hipexo run's study of {r['population']} adults ({r['personalizer']}) on {r['cores']} cores")
  print(
    f"  in this process      chunks of {a['chunk_size']:3d}  wall {a['wall_s']:7.1f} s  cores busy "
    f"{a['cores_busy']:.2f}"
  )
  print(f"  {r['workers']} worker processes  chunks of {b['chunk_size']:3d}  wall {b['wall_s']:7.1f} s  cores busy "
        f"{b['cores_busy']:.2f}  (cluster start-up {b['start_up_s']:.1f} s; peak memory per worker "
        f"{', '.join(f'{x:.0f}' for x in b['worker_peak_mb'])} MB)")
  print(f"  speed-up {r['speedup']:.2f}x; same summary.json: {r['same_summary']}; same per-subject arrays: "
        f"{r['same_per_subject_arrays']}")


def _where(args) -> dict:
  """Where a study's chunks run: --workers (default `cluster.default_workers`) or --scheduler."""
  if args.scheduler is not None and args.workers is not None:
    raise ValueError("workers is not allowed with scheduler: the cluster's own workers run the chunks")
  return {"workers": cluster.check_workers(args.workers), "scheduler": args.scheduler}


def _study_spec(args, personalizer=None, **defaults):
  """The StudySpec of --config and the command-line overrides (`personalizer`: the method where
  the config names none)."""
  spec = config.study_spec(args.config, defaults,
                           {k: getattr(args, k, None) for k in ("subjects", "seed", "chunk_size")}, personalizer)
  human = getattr(args, "human", None)
  return spec if human is None else dataclasses.replace(spec, protocol=spec.protocol.replace(human=human))


def _fmt(v, spec: str) -> str:
  """format(v, spec), or "-" at the same width for a missing value."""
  if v is None:
    width = spec.split(".")[0]
    return "-".rjust(int(width)) if width.isdigit() else "-"
  return format(v, spec)


def _write_result(args, name: str, result: dict) -> bool:
  """Writes `result` to --out/name atomically; with --json also prints it (returns True)."""
  storage.write_json(pathlib.Path(args.out) / name, result)
  if args.json:
    print(json.dumps(_json_safe(result)))
  return bool(args.json)


def _table_note(cfg) -> str:
  return (
    f"converged (a success): {cfg.stop_count} consecutive windows within η_t ± {cfg.stop_tol:g} inside the "
    f"{cfg.max_assist_s:g} s cap; median time: assisted walking to converge, of the converged subjects only; "
    "effort red.: the drop of the hip extensor effort from zero-torque to assisted walking, % (median over subjects)"
  )


def _pct(v):
  return None if v is None else 100.0 * v


def cmd_compare(args):
  if not 0.0 < args.metabolic_cap <= 7200.0:
    raise ValueError(f"metabolic_cap={args.metabolic_cap!r} is not allowed: must be in (0, 7200] s")
  spec = _study_spec(args, chunk_size=64)
  methods = list(dict.fromkeys(args.methods + ([] if args.no_oracle else ["oracle"])))
  res = compare.run(spec, args.out, methods, progress=not (args.json or args.quiet), lanes=args.lanes,
                    metabolic_cap_s=args.metabolic_cap, **_where(args))
  if _write_result(args, "compare.json", res):
    return
  print(
    f"{spec.subjects} subjects ({spec.preset}, seed {spec.seed}, adaptation {spec.adaptation}), each method on all "
    "of them"
  )
  metabolic = any(compare.measures_metabolic(m) for m in res)
  w = max(9, *(len(m) for m in res))
  print(
    f"  {'method':{w}s} {'converged':>9s} {'success [95 % CI]':>19s} {'median time (s)':>15s} {'effort red. (%)':>15s}"
    + (f" {'time to stop (s)':>16s} {'metab. red. (%)':>15s}" if metabolic else "")
  )
  for m, r in res.items():
    n = r["subjects"]
    k = int(round(r["success_rate"] * n)) if r["success_rate"] is not None else 0
    lo, hi = stats.wilson(k, n)
    print(
      f"  {m:{w}s} {f'{k}/{n}':>9s} "
      f"{_fmt(r['success_rate'], '5.2f')} [{lo:.2f}, {hi:.2f}] {_fmt(r['median_time_to_converge_s'], '15.0f')} "
      f"{_fmt(_pct(r['effort_reduction']), '15.1f')}"
      + (
        f" {_fmt(r['median_time_to_stop_s'], '16.0f')} {_fmt(_pct(r['metabolic_reduction']), '15.1f')}"
        if metabolic
        else ""
      )
    )
  print(f"  {_table_note(spec.protocol)}")
  if metabolic:
    print(
      f"  the metabolic methods: their own stopping rule, a {max(args.metabolic_cap, spec.protocol.max_assist_s):g} "
      "s cap; every method then "
      f"walked its final timing {compare.HOLD_S:g} s; time to stop: every subject's assisted walking to its stop or "
      "cap; metab. red.: the drop of the modelled muscles' metabolic power from zero-torque walking to the hold's "
      "last cycles, % (median)"
    )
  files = [f"{args.out}/compare.json", f"{args.out}/compare.png"] + [f"{args.out}/{m}/study.nc" for m in res]
  print(f"wrote {', '.join(files)}")


def cmd_run(args):
  where = _where(args)
  lanes = args.lanes
  if lanes is None and cluster.accelerated() and where["scheduler"] is None and where["workers"] == 1:
    # On an accelerator, by default: streamed, at the width its measured step cost makes fastest
    # (one process on the device; `cluster.default_workers`), said in the run's first line.
    spec = _study_spec(args, limits.RUN_PERSONALIZER, chunk_size=runner.ACCELERATOR_CHUNK)
    lanes, why = runner.stream_lanes(spec)
    if lanes is not None:
      print(f"hipexo run: {why} (--lanes, --chunk-size to choose)", file=sys.stderr, flush=True)
  else:
    spec = _study_spec(args, limits.RUN_PERSONALIZER)
  path = runner.run_study(spec, args.out, progress=not (args.json or args.quiet), lanes=lanes, **where)
  ds = dataset.load(path)
  summary = summaries.summarize(ds)
  figures = plots.study(ds, args.out)
  if _write_result(args, "summary.json", summary):
    return
  print(spec.describe())
  print(f"  {'adaptation':13s} {'n':>4s} {'converged':>9s} {'success [95 % CI]':>19s} {'median updates':>14s} "
        f"{'median time (s)':>15s} {'effort red. (%)':>15s}")
  for m, st in [("all", summary)] + list(summary["by_adaptation_model"].items()):
    n = st["subjects"]
    k = int(round((st["success_rate"] or 0.0) * n))
    lo, hi = stats.wilson(k, n)
    print(f"  {m:13s} {n:4d} {f'{k}/{n}':>9s} "
          f"{_fmt(st['success_rate'], '5.2f')} [{lo:.2f}, {hi:.2f}] {_fmt(st['median_action_updates'], '14.1f')} "
          f"{_fmt(st['median_assisted_time_s'], '15.1f')} {_fmt(_pct(st['median_effort_reduction']), '15.1f')}")
  print(f"  {_table_note(spec.protocol)}; updates: action updates to converge, median of the converged")
  if "falls" in summary:
    f = summary["falls"]
    kinds = ", ".join(f"{k} {v}" for k, v in f["kinds"].items())
    print(
      f"  the walker fell: {f['fell']} of {f['subjects']}"
      + (f" ({kinds}; median at {f['median_fall_time_s']:.1f} s)" if f["fell"] else "")
    )
  print(f"wrote {', '.join(str(x) for x in [path, pathlib.Path(args.out) / 'summary.json', *figures])}")


def _out_folder(args):
  """The folder a command writes into (None: it writes nothing)."""
  if args.command in ("run", "compare"):
    return args.out
  if args.command == "paper":
    return args.out or None
  if args.command == "landscape":
    if args.preset:
      return args.out or "out/landscapes"
    return str(pathlib.Path(args.out).parent) if args.out else None
  if args.command == "bench" and getattr(args, "out", None):
    return str(pathlib.Path(args.out).parent)
  return None


def run(args):
  """Runs the parsed command: the compile cache and the run's provenance first, then every check
  that needs no work (the MJX implementation, the seed, the output folder), then the command."""
  runtime.enable_compilation_cache()
  runtime.git_commit()  # the code this run starts with labels its results
  sharding.initialize_distributed()
  model.default_impl()  # a bad $HIPEXO_IMPL fails here, before anything is built or written
  stream.compact_default()  # and a bad $HIPEXO_COMPACT_AT
  if getattr(args, "seed", None) is not None:
    Integer(0, SEED_MAX)("seed", args.seed)
  out = _out_folder(args)
  if out is not None:
    storage.check_out_dir(out)
  globals()[f"cmd_{args.fn}"](args)
