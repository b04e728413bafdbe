"""A study's population summary (`summary.json`) from its dataset (`study.nc`)."""

import json

import numpy as np

from hipexo_jax.report import failures

# the walker's fall kinds, in the order of its `fall_kind` index (`physics.walker.sim.FALL_KINDS`;
# report/ sits beside physics/ and does not import it: tests/test_walker.py checks the two agree)
FALL_KINDS = ("none", "collapse", "trunk", "off_back", "off_front")


def _reduction(ds, name: str, mask):
  """Median over subjects of 1 − assisted / zero-torque `name` (None where the dataset has none)."""
  if f"assisted_{name}" not in ds:
    return None
  zt, asst = ds[f"zero_torque_{name}"].values[mask], ds[f"assisted_{name}"].values[mask]
  with np.errstate(all="ignore"):
    red = 1.0 - asst / zt
  red = red[np.isfinite(red)]
  return float(np.median(red)) if len(red) else None


def _median(ds, name: str, mask):
  if name not in ds:
    return None
  v = ds[name].values[mask]
  v = v[np.isfinite(v)]
  return float(np.median(v)) if len(v) else None


def summarize(ds) -> dict:
  """Per population and per adaptation model: success, time and updates to converge, and what the
  assistance (at the last cycles walked) did against zero-torque walking: the hip extensor effort
  (`human_effort_nm`), the metabolic power of the modelled muscles and the gluteus maximus
  activation (medians of the subjects' reductions), and the metabolic power in W/kg."""
  conv = ds["converged"].values.astype(bool)
  def stats(mask):
    c = conv[mask]
    upd = ds["action_updates"].values[mask][c]
    t = ds["assisted_time_s"].values[mask][c]
    return {
      "subjects": int(mask.sum()),
      "success_rate": float(c.mean()) if mask.any() else None,
      "median_action_updates": float(np.median(upd)) if len(upd) else None,
      "median_time_to_stop_s": _median(ds, "assisted_time_s", mask),  # every subject: the converged and the capped
      "median_assisted_time_s": float(np.median(t)) if len(t) else None,
      "p90_assisted_time_s": float(np.percentile(t, 90)) if len(t) else None,  # of those converged
      "median_effort_reduction": _reduction(ds, "human_effort_nm", mask),
      "median_metabolic_reduction": _reduction(ds, "metabolic_w", mask),
      "median_gluteus_reduction": _reduction(ds, "gluteus_rms", mask),
      "median_zero_torque_metabolic_w_kg": _median(ds, "zero_torque_metabolic_w_kg", mask),
      "median_assisted_metabolic_w_kg": _median(ds, "assisted_metabolic_w_kg", mask),
    }

  everyone = np.ones_like(conv)
  models = ds["adaptation_model"].values if "adaptation_model" in ds else np.array(["none"] * len(conv))
  out = stats(everyone)
  out["by_adaptation_model"] = {str(m): stats(models == m) for m in np.unique(models)}
  if "failure_class" in ds:  # why the others did not converge (`failures.py`), overall and per model
    out["failure_classes"] = failures.table(ds["failure_class"].values, models, walker="fell" in ds)
  if "fell" in ds:  # the walker: who fell, how and when (`walker.sim.FALL_KINDS`), never dropped
    out["falls"] = falls(ds)
  out["seed"] = int(ds.attrs["seed"])
  out["config"] = json.loads(ds.attrs["config"])
  out["git_commit"] = ds.attrs["git_commit"]
  return out


def falls(ds) -> dict:
  """A walker study's falls: how many of the subjects, of which kind, and when (simulated s)."""
  fell = ds["fell"].values.astype(bool)
  kinds = [FALL_KINDS[int(k)] for k in ds["fall_kind"].values[fell]]
  t = ds["fall_time_s"].values[fell]
  return {"fell": int(fell.sum()), "subjects": int(len(fell)), "kinds": {k: kinds.count(k) for k in sorted(set(kinds))},
          "median_fall_time_s": float(np.median(t)) if len(t) else None}


def title(ds) -> str:
  """What ran, for figure and table titles: the dataset's `description` (`StudySpec.describe`:
  size, population, seed, the personalizer and its non-default settings) for the subjects it holds;
  a dataset written before descriptions gets the method's name from its config."""
  cfg = json.loads(ds.attrs["config"])
  n = ds.sizes["subject"]
  if "description" in ds.attrs:
    text = str(ds.attrs["description"])
    return f"{n} subjects" + text[text.index(" ("):] if " (" in text else text
  method = cfg["protocol"].get("personalizer", {}).get("method", "?")
  return f"{n} subjects ({cfg['preset']}, seed {cfg['seed']}), personalizer {method}"


