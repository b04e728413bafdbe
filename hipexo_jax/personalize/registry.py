"""The personalizers this package provides, by name.

Each method is a frozen, validated config dataclass (its fields are its settings, with their
rules declared once) whose `make()` returns its `base.Personalizer` and whose `traced()`
returns its traced parameters. A new method is a config class with `name`, `TRACED`,
`traced()` and `make()`, added to `METHODS`; the protocol needs no change.

- `lspi`: the paper's LSPI (`lspi.LSPIConfig`);
- `bayesopt`: Gaussian-process Bayesian optimization (`bayesopt.BOConfig`);
- `cmaes`: CMA-ES (`cmaes.CMAESConfig`);
- `fixed`: no personalization, `timing_pct` throughout (`fixed.FixedConfig`): the floor;
- `oracle`: walks to the η_t contour point of the subject's measured landscape
  (`oracle.OracleConfig`): the ceiling of what the timing alone can do for that subject;
- `metabolic_bo`, `metabolic_cmaes`, `metabolic_refine`: optimize the lab's measured metabolic
  cost instead of η (`metabolic.py`: Ding et al. 2018's BO, Zhang et al. 2017's CMA-ES, and the
  η proxy refined on a few metabolic conditions).

A method whose traced parameters differ per subject (the oracle's landscape) gets them from the
layer that can measure them (`experiment.trials.subject_params`); a config of one's own may bring
a `subject_params(subjects, subject_ids, seed, cfg)` method instead.

`Lanes` is no method of its own: it runs several methods as lanes of one compiled loop
(`personalize.lanes`).
"""

import dataclasses

from hipexo_jax.core import limits
from hipexo_jax.personalize import bayesopt, cmaes, lspi, metabolic
from hipexo_jax.personalize.fixed import FixedConfig
from hipexo_jax.personalize.oracle import OracleConfig


METHODS = {c.name: c for c in (lspi.LSPIConfig, bayesopt.BOConfig, cmaes.CMAESConfig, FixedConfig, OracleConfig,
                                metabolic.MetabolicBOConfig, metabolic.MetabolicCMAESConfig,
                                metabolic.MetabolicRefineConfig)}
NAMES = tuple(METHODS)
assert NAMES == limits.PERSONALIZERS, NAMES  # the command line's choices (`limits.py`)


def config(method: str, **fields):
  """The config of `method` (one of `NAMES`) with `fields` set; ValueError naming the field."""
  if method not in METHODS:
    raise ValueError(f"personalizer={method!r} is not allowed: must be one of {', '.join(NAMES)}")
  return METHODS[method](**fields)


def as_dict(cfg) -> dict:
  """{"method": name, **fields}: the config as a plain table (TOML, manifests)."""
  fields = dataclasses.asdict(cfg) if dataclasses.is_dataclass(cfg) else {}
  return {"method": cfg.name, **fields}
