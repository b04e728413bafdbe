"""The personalizers this package provides, by name, and the `fixed` floor.

Each method is a frozen, validated config dataclass (its fields are its settings, with their
rules declared once) whose `make()` returns its `personalizer.Personalizer` and whose `traced()`
returns its traced parameters. A new method is a config class with `name`, `TRACED`,
`traced()` and `make()`, added to `METHODS`; the protocol needs no change.

- `lspi`: the paper's LSPI (`lspi.LSPIConfig`);
- `bayesopt`: Gaussian-process Bayesian optimization (`bayesopt.BOConfig`);
- `cmaes`: CMA-ES (`cmaes.CMAESConfig`);
- `fixed`: no personalization, `timing_pct` throughout (`FixedConfig`): the floor.
"""

import dataclasses
from typing import ClassVar

import numpy as np

from hipexo_jax import bayesopt, cmaes, lspi
from hipexo_jax.personalizer import Personalizer, Problem, StaticConfig, Window
from hipexo_jax.validation import Numbers, field


@dataclasses.dataclass(frozen=True)
class FixedConfig(StaticConfig):
  """Walks one generic timing throughout and never adapts (the floor of any personalizer)."""
  timing_pct: tuple = field((25.0, 35.0), Numbers(2))  # the nominal subject's η ≈ η_t point

  name: ClassVar[str] = "fixed"

  def check_box(self, peak_bounds, offset_bounds, min_gap):
    """The timing must lie inside the protocol's box."""
    t = np.asarray(self.timing_pct, float)
    if not (peak_bounds[0] <= t[0] <= peak_bounds[1] and offset_bounds[0] <= t[1] <= offset_bounds[1]
            and t[1] - t[0] >= min_gap):
      raise ValueError(f"timing_pct={self.timing_pct!r} is not allowed: must be (t_peak, t_offset) "
                       "inside the bounds with t_offset - t_peak >= min_gap_pct")

  def make(self) -> Personalizer:
    import jax.numpy as jnp
    timing = tuple(self.timing_pct)

    def init_fn(params, problem: Problem, timing0, key):
      return (), jnp.asarray(timing, jnp.float32)

    def tell_ask_fn(params, problem: Problem, s, w: Window, key):
      return s, w.timing

    return Personalizer(self.name, init_fn, tell_ask_fn, lambda s: {})


METHODS = {c.name: c for c in (lspi.LSPIConfig, bayesopt.BOConfig, cmaes.CMAESConfig, FixedConfig)}
NAMES = tuple(METHODS)


def config(method: str, **fields):
  """The config of `method` (one of `NAMES`) with `fields` set; ValueError naming the field."""
  if method not in METHODS:
    raise ValueError(f"personalizer={method!r} is not allowed: must be one of {', '.join(NAMES)}")
  return METHODS[method](**fields)


def as_dict(cfg) -> dict:
  """{"method": name, **fields}: the config as a plain table (TOML, manifests)."""
  fields = dataclasses.asdict(cfg) if dataclasses.is_dataclass(cfg) else {}
  return {"method": cfg.name, **fields}
