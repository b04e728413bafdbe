"""LSPI against Bayesian optimization, CMA-ES and a fixed timing, on the same subjects.

Every method runs the same population (same subjects, adaptation models, PRNG streams and shared
initial timing) through the same protocol: the same windows of η̄, the same bounds, the same
stopping rule (|η̄ − η_t| <= tol for `stop_count` consecutive windows) and the same 15-min cap;
only `ProtocolConfig.personalizer` differs (the base config's own where it is that method, else the
method's default config, `personalizers.config`). Why this is fair to each method:

- one window (5 cycles) per decision for all: LSPI's sample and action update, one BO candidate,
  one CMA-ES candidate (Ding et al. 2018 walked 2 min per candidate, but their metabolic cost
  needed it; η is measured per cycle, so a window is the same measurement budget for all);
- BO and CMA-ES optimize ((η̄ − η_t)/tol)², whose minimizer is the set LSPI drives to, and may
  hold a timing that measured inside the tolerance (`bayesopt.py`, `cmaes.py`);
- `fixed` walks its `timing_pct` (the nominal subject's η ≈ η_t timing) and never adapts.

The metabolic methods (`personalize.metabolic`) optimize the lab's measured metabolic cost, whose
conditions are minutes long: they keep their own stopping rule and get a cap of
`METABOLIC_CAP_S` (40 min, room for Ding et al. 2018's 21.4 ± 1.0 min; the η methods keep the
protocol's 15 min) and room for its windows' records. Whenever one of them is compared, every
method walks its final timing for `HOLD_S` (2 min) after it stops (`final_hold_s`), so that the
assisted cycle means measure, for every method alike, what its chosen timing costs the wearer.

Each method is a resumable study in OUT/<method>/ (`runner.run_sweep`); `compare.json` holds per
method: success rate, median walking time to reach and hold the tolerance (assisted time at the
stop, converged subjects), median effort reduction against zero-torque walking, and the same per
adaptation model.
"""

import dataclasses
import pathlib

from hipexo_jax.core import limits
from hipexo_jax.personalize import registry
from hipexo_jax.report import plots, summary
from hipexo_jax.study import runner
from hipexo_jax.study.spec import StudySpec

METHODS = registry.NAMES
DEFAULT_METHODS = limits.COMPARE_DEFAULT  # the η methods
METABOLIC_CAP_S = 2400.0
METABOLIC_CAPACITY = 768  # windows recorded: 40 min of 5-cycle windows at strides down to 0.63 s
HOLD_S = 120.0


def measures_metabolic(method: str) -> bool:
  return bool(registry.METHODS[method].measures_metabolic)


def method_protocol(
  base_protocol, method: str, own=None, hold_s: float = 0.0, metabolic_cap_s: float = METABOLIC_CAP_S
):
  """The protocol `method` runs under in a comparison (module docstring): its personalizer (`own`
  where given), the metabolic cap (at least the protocol's) and record room for a metabolic
  method, and the final hold."""
  cfg = base_protocol.replace(personalizer=own or registry.config(method), final_hold_s=hold_s)
  if measures_metabolic(method):
    cfg = cfg.replace(max_assist_s=max(cfg.max_assist_s, metabolic_cap_s),
                      capacity=max(cfg.capacity, METABOLIC_CAPACITY))
  return cfg


def method_summary(ds) -> dict:
  s = summary.summarize(ds)
  pick = lambda d: {"subjects": d["subjects"], "success_rate": d["success_rate"],
                    "median_time_to_converge_s": d["median_assisted_time_s"],
                    "median_action_updates": d["median_action_updates"],
                    "effort_reduction": d["median_effort_reduction"],
                    "metabolic_reduction": d["median_metabolic_reduction"],
                    "median_time_to_stop_s": d["median_time_to_stop_s"]}
  out = pick(s)
  out["by_adaptation_model"] = {m: pick(v) for m, v in s["by_adaptation_model"].items()}
  if "failure_classes" in s:
    out["failure_classes"] = s["failure_classes"]
  return out


def run(base: StudySpec, out_dir, methods=DEFAULT_METHODS, progress: bool = True, lanes: int | None = None,
        metabolic_cap_s: float = METABOLIC_CAP_S, **where) -> dict:
  """Runs (or resumes) every method on `base`'s population; returns {method: summary} (`where`:
  `runner.run_sweep`'s workers, scheduler, client, security; `metabolic_cap_s`: the metabolic
  methods' cap, at least the protocol's)."""
  for m in methods:
    if m not in METHODS:
      raise ValueError(f"methods={m!r} is not allowed: must be among {', '.join(METHODS)}")
  own = base.protocol.personalizer
  hold = HOLD_S if any(measures_metabolic(m) for m in methods) else base.protocol.final_hold_s
  settings = [(m, dataclasses.replace(base, protocol=method_protocol(
      base.protocol, m, own if own.name == m else None, hold, metabolic_cap_s))) for m in methods]
  _, studies = runner.run_sweep(settings, out_dir, progress=progress, lanes=lanes, **where)
  plots.compare(studies, pathlib.Path(out_dir), base.protocol)
  return {m: method_summary(ds) for m, ds in studies.items()}
