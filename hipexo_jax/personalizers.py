"""The personalizers this package provides, by name, and the `fixed` floor.

Each method is a frozen, validated config dataclass (its fields are its settings, with their
rules declared once) whose `make()` returns its `personalizer.Personalizer` and whose `traced()`
returns its traced parameters. A new method is a config class with `name`, `TRACED`,
`traced()` and `make()`, added to `METHODS`; the protocol needs no change.

- `lspi`: the paper's LSPI (`lspi.LSPIConfig`);
- `bayesopt`: Gaussian-process Bayesian optimization (`bayesopt.BOConfig`);
- `cmaes`: CMA-ES (`cmaes.CMAESConfig`);
- `fixed`: no personalization, `timing_pct` throughout (`FixedConfig`): the floor;
- `oracle`: knows the subject's measured η landscape and walks straight to the η_t contour point
  nearest its initial timing, then holds it (`OracleConfig`): the ceiling of what the timing alone
  can do for that subject (a human who adapts or an event moves the contour after it was measured).

A config whose traced parameters differ per subject (the oracle's landscape) also has
`subject_params(subjects, subject_ids, seed, cfg)`, which the study runner calls per chunk.

`Lanes` is no method of its own: it runs several methods as lanes of one compiled loop
(`study.compute(..., methods=True)`).
"""

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from hipexo_jax import bayesopt, cmaes, limits, lspi
from hipexo_jax.personalizer import Personalizer, Problem, StaticConfig, Window
from hipexo_jax.pytrees import pytree
from hipexo_jax.validation import Integer, Numbers, field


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
    timing = tuple(self.timing_pct)

    def init_fn(params, problem: Problem, timing0, key):
      return (), jnp.asarray(timing, jnp.float32)

    def tell_ask_fn(params, problem: Problem, s, w: Window, key):
      return s, w.timing

    return Personalizer(self.name, init_fn, tell_ask_fn, lambda s: {})


@pytree
class OracleParams:
  """One subject's measured η_t contour (`landscapes.py`)."""
  points: jax.Array  # (K, 2) contour timings, %; NaN rows: none
  closest: jax.Array  # (2,) the grid timing with η nearest η_t (used where the contour is empty)


@dataclasses.dataclass(frozen=True)
class OracleConfig:
  """The landscape-knowing ceiling (module docstring). Its landscape is measured per subject over
  `landscapes.PEAKS_PCT × OFFSETS_PCT`, `n_cycles` cycles a cell, with the subject's own adaptation
  model on after `warmup_cycles` of walking at the cell (a slacking human raises η by ~0.02 at a
  timing: the landscape without adaptation would send the oracle to the wrong contour)."""
  n_cycles: int = field(20, Integer(10))
  warmup_cycles: int = field(60, Integer(3))

  name: ClassVar[str] = "oracle"
  TRACED: ClassVar[tuple] = ()
  N_POINTS: ClassVar[int] = 72  # 2 × the grid's cells: every edge crossing fits

  def __post_init__(self):
    from hipexo_jax.validation import check_fields
    check_fields(self)

  def traced(self) -> OracleParams:
    """No landscape (every subject falls back to the generic timing); `subject_params` has it."""
    return OracleParams(points=np.full((self.N_POINTS, 2), np.nan, np.float32),
                        closest=np.asarray(FixedConfig().timing_pct, np.float32))

  def subject_params(self, subjects, subject_ids, seed: int, cfg) -> list:
    """Each subject's OracleParams from its measured landscape (η_t and the box of `cfg`, a
    ProtocolConfig). One batched landscape run for all of them."""
    from hipexo_jax import landscapes
    land = landscapes.run(list(subjects), subject_ids, seed=seed, n_cycles=self.n_cycles,
                          warmup_cycles=self.warmup_cycles, min_gap_pct=cfg.min_gap_pct, adapted=True)
    return self.from_landscapes(land, cfg)

  def from_landscapes(self, land: dict, cfg) -> list:
    """OracleParams per subject of a `landscapes.run` result: the η_t contour's points inside the
    box of `cfg` (with its minimum gap), and the grid timing whose η is nearest η_t."""
    from hipexo_jax import landscapes
    out = []
    for s in range(land["eta"].shape[0]):
      eta = land["eta"][s]
      pts = landscapes.contour_points(eta, land["peak_pct"], land["offset_pct"], cfg.eta_target)
      lo, hi = np.array([cfg.peak_bounds_pct, cfg.offset_bounds_pct]).T
      pts = pts[np.all((pts >= lo) & (pts <= hi), 1) & (pts[:, 1] - pts[:, 0] >= cfg.min_gap_pct - 1e-6)]
      padded = np.full((self.N_POINTS, 2), np.nan, np.float32)
      padded[:len(pts)] = pts[:self.N_POINTS]
      i, k = np.unravel_index(np.nanargmin(np.abs(eta - cfg.eta_target)), eta.shape)
      out.append(OracleParams(points=padded, closest=np.array([land["peak_pct"][i], land["offset_pct"][k]], np.float32)))
    return out

  def make(self) -> Personalizer:
    def init_fn(params: OracleParams, problem: Problem, timing0, key):
      pts, closest = jnp.asarray(params.points), jnp.asarray(params.closest)
      d = jnp.where(jnp.isnan(pts[:, 0]), jnp.inf, jnp.sum((pts - timing0) ** 2, -1))
      target = jnp.where(jnp.isfinite(jnp.min(d)), pts[jnp.argmin(d)], closest)
      return target, target

    def tell_ask_fn(params, problem: Problem, target, w: Window, key):
      return target, target

    return Personalizer(self.name, init_fn, tell_ask_fn,
                        lambda target: {"oracle_t_peak": target[0], "oracle_t_offset": target[1]})


@pytree
class LanesParams:
  """A lane of `Lanes`: the member it walks and every member's traced parameters."""
  which: jax.Array  # int32: index of the member whose timing this lane walks
  members: tuple  # each member's traced parameters (the lane's own member's; the others' defaults)


@dataclasses.dataclass(frozen=True)
class Lanes:
  """Several personalizers (`members`, static configs) as lanes of one compiled loop.

  Every lane keeps every member's state, gives each member every window and the same keys, and
  walks the timing of its own member (`LanesParams.which`). The window a lane sees is made by the
  timings of its own member only, so member k's lanes compute exactly what member k's own run
  computes; the other members' proposals are computed and dropped. So every lane pays every
  member's per-window work: worth it where a loop's per-step latency, not its arithmetic, sets
  the time (a GPU, where each loop costs ~2.5 min of latency whatever its lanes), not on a CPU.

  Its report names member k's diagnostic `d` as `"k:d"`; `member_outputs` gives back member k's
  own names."""
  members: tuple

  name: ClassVar[str] = "lanes"
  TRACED: ClassVar[tuple] = ()

  def __post_init__(self):
    if not self.members or not all(hasattr(m, a) for m in self.members for a in ("name", "traced", "make")):
      raise ValueError(f"members={self.members!r} is not allowed: must be one or more personalizer configs")

  @property
  def one_cpu_device(self) -> bool:
    return any(getattr(m, "one_cpu_device", False) for m in self.members)

  @property
  def gpu_only(self) -> bool:
    """Two or more members with batched LAPACK solves (`one_cpu_device`: Bayesian optimization,
    with and without the fit). Nothing orders one member's update after another's, so XLA:CPU may
    run their solves at once; such a loop hung on the 2-core CPU (one thread waiting in jaxlib
    0.10.2's `ParallelBatchMap` inside the triangular solve, the rest idle), as several CPU
    devices do (`trials.check_devices`). On a CPU these lanes buy nothing anyway: a CPU loop's
    time is its arithmetic, which every lane running every method only adds to."""
    return sum(bool(getattr(m, "one_cpu_device", False)) for m in self.members) > 1

  def params(self, k: int, own) -> LanesParams:
    """A lane of member `k` with that member's traced parameters `own`."""
    return LanesParams(which=np.int32(k), members=tuple(
        own if i == k else m.traced() for i, m in enumerate(self.members)))

  def traced(self) -> LanesParams:
    return self.params(0, self.members[0].traced())

  def make(self) -> Personalizer:
    made = tuple(m.make() for m in self.members)

    def pick(which, timings):
      return jnp.stack([jnp.asarray(t, jnp.float32) for t in timings])[which]

    def init_fn(params: LanesParams, problem: Problem, timing0, key):
      out = [p.init(q, problem, timing0, key) for p, q in zip(made, params.members)]
      return tuple(s for s, _ in out), pick(params.which, [t for _, t in out])

    def tell_ask_fn(params: LanesParams, problem: Problem, states, w: Window, key):
      out = [p.tell_ask(q, problem, s, w, key) for p, q, s in zip(made, params.members, states)]
      return tuple(s for s, _ in out), pick(params.which, [t for _, t in out])

    def report_fn(states):
      return {f"{i}:{k}": v for i, (p, s) in enumerate(zip(made, states)) for k, v in p.report(s).items()}

    return Personalizer(self.name, init_fn, tell_ask_fn, report_fn)

  @staticmethod
  def member_outputs(r: dict, k: int) -> dict:
    """The outputs `r` (flat, `trials.flatten`'s names) as member `k`'s own run names them: the
    protocol's, and member k's diagnostics without the prefix; the other members' dropped."""
    pre = f"{k}:"
    return {(n[len(pre):] if n.startswith(pre) else n): v for n, v in r.items() if ":" not in n or n.startswith(pre)}


METHODS = {c.name: c for c in (lspi.LSPIConfig, bayesopt.BOConfig, cmaes.CMAESConfig, FixedConfig, OracleConfig)}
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
