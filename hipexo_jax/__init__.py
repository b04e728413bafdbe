"""hipexo_jax: population studies of hip-exoskeleton personalization in MuJoCo MJX.

The public API (everything else is reachable through its module):

- people: `Subject`, `sample_population` (`population.sample`);
- one batch of them, with every per-subject parameter: `build_batch` (`batch.build`);
- the experiment: `ProtocolConfig`, with its personalizer `LSPIConfig` (the paper),
  `BOConfig`, `CMAESConfig`, `FixedConfig`, `OracleConfig` (the ceiling) or your own (`Personalizer`, `personalizer.py`);
  `run_protocol` (`trials.run`: the protocol for a list of subjects);
- fixed-mode simulation: `simulate` (`evaluate.simulate`);
- studies: `StudySpec`, `run_study`, `load_study`, `summarize`, `plot_study`, `compare_personalizers`
  (`compare.run`);
- on a CPU: `use_host_cores()` before JAX starts (`runtime.use_host_cores`: $HIPEXO_HOST_DEVICES
  XLA devices, as the CLI does).
"""

__version__ = "0.1.0"

# name: (module, attribute), imported on first use so that `import hipexo_jax` stays light.
_API = {
    "Subject": ("subjects", "Subject"), "sample_population": ("population", "sample"),
    "build_batch": ("batch", "build"), "ProtocolConfig": ("protocol", "ProtocolConfig"),
    "LSPIConfig": ("lspi", "LSPIConfig"), "BOConfig": ("bayesopt", "BOConfig"),
    "CMAESConfig": ("cmaes", "CMAESConfig"), "FixedConfig": ("personalizers", "FixedConfig"),
    "OracleConfig": ("personalizers", "OracleConfig"),
    "Personalizer": ("personalizer", "Personalizer"), "run_protocol": ("trials", "run"),
    "simulate": ("evaluate", "simulate"), "StudySpec": ("study", "StudySpec"),
    "run_study": ("study", "run_study"), "load_study": ("study", "load"),
    "summarize": ("report", "summarize"), "plot_study": ("report", "plots"), "compare_personalizers": ("compare", "run"),
    "use_host_cores": ("runtime", "use_host_cores"),
}
__all__ = sorted(_API)


def __getattr__(name):
  if name in _API:
    import importlib
    module, attr = _API[name]
    value = getattr(importlib.import_module(f"hipexo_jax.{module}"), attr)
    globals()[name] = value
    return value
  raise AttributeError(f"module 'hipexo_jax' has no attribute {name!r}")


def __dir__():
  return sorted(set(globals()) | set(__all__))
