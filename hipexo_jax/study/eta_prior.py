"""The ETA's prior of when a study's subjects stop (`core.progress.EndTimes`): quantiles of the
simulated end times of other subjects run under the same protocol and personalizer, measured in
a stored study and kept in `assets/end_times.json` (`sims/end_time_prior.py`; for the paper's
protocol with every held-out method, from subjects 48-255 of the held-out 256 adults, so that the
main job's 48 are not estimated from themselves). A protocol that no entry holds has no prior:
its ETA starts at the bound and learns from its own subjects."""

import functools
import json
import pathlib

import numpy as np

ASSET = pathlib.Path(__file__).resolve().parent / "assets" / "end_times.json"


@functools.lru_cache(maxsize=1)
def _entries() -> tuple:
  if not ASSET.exists():
    return ()
  data = json.loads(ASSET.read_text())
  return tuple((json.dumps(e["protocol"], sort_keys=True), tuple(e["quantiles_s"])) for e in data["entries"])


def for_protocol(cfg) -> np.ndarray | None:
  """The prior end times (s) for a `ProtocolConfig`, or None where none was measured: an entry
  whose protocol table (`as_dict`, the personalizer's settings included) is this one's."""
  key = json.dumps(json.loads(json.dumps(cfg.as_dict())), sort_keys=True)
  for k, q in _entries():
    if k == key:
      return np.asarray(q, float)
  return None


def for_protocols(cfgs) -> np.ndarray | None:
  """`for_protocol` of the one protocol that all of `cfgs` share; None where they differ (studies
  of several settings in one run have no one prior)."""
  keys = {json.dumps(c.as_dict(), sort_keys=True, default=str) for c in cfgs}
  return for_protocol(cfgs[0]) if len(keys) == 1 else None
