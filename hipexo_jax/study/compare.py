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

Each method is a resumable study in OUT/<method>/ (`runner.run_sweep`); `compare.json` holds per
method: success rate, median walking time to reach and hold the tolerance (assisted time at the
stop, converged subjects), median effort reduction against zero-torque walking, and the same per
adaptation model.
"""

import dataclasses
import pathlib

from hipexo_jax.personalize import registry
from hipexo_jax.report import plots, summary
from hipexo_jax.study import runner
from hipexo_jax.study.spec import StudySpec

METHODS = registry.NAMES


def method_summary(ds) -> dict:
  s = summary.summarize(ds)
  pick = lambda d: {"subjects": d["subjects"], "success_rate": d["success_rate"],
                    "median_time_to_converge_s": d["median_assisted_time_s"],
                    "median_action_updates": d["median_action_updates"],
                    "effort_reduction": d["median_effort_reduction"]}
  out = pick(s)
  out["by_adaptation_model"] = {m: pick(v) for m, v in s["by_adaptation_model"].items()}
  if "failure_classes" in s:
    out["failure_classes"] = s["failure_classes"]
  return out


def run(base: StudySpec, out_dir, methods=METHODS, progress: bool = True, lanes: int | None = None,
        **where) -> dict:
  """Runs (or resumes) every method on `base`'s population; returns {method: summary} (`where`:
  `runner.run_sweep`'s workers, scheduler, client, security)."""
  for m in methods:
    if m not in METHODS:
      raise ValueError(f"methods={m!r} is not allowed: must be among {', '.join(METHODS)}")
  own = base.protocol.personalizer
  settings = [(m, dataclasses.replace(base, protocol=base.protocol.replace(
      personalizer=own if own.name == m else registry.config(m)))) for m in methods]
  _, studies = runner.run_sweep(settings, out_dir, progress=progress, lanes=lanes, **where)
  plots.compare(studies, pathlib.Path(out_dir), base.protocol)
  return {m: method_summary(ds) for m, ds in studies.items()}
