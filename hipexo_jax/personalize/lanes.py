"""`Lanes`: several personalizers as lanes of one compiled loop (`study.runner.compute(...,
methods=True)`); no method of its own."""

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from hipexo_jax.core.pytrees import pytree
from hipexo_jax.personalize.base import MethodConfig, Personalizer, Problem, Window


@pytree
class LanesParams:
  """A lane of `Lanes`: the member it walks and every member's traced parameters."""
  which: jax.Array  # int32: index of the member whose timing this lane walks
  members: tuple  # each member's traced parameters (the lane's own member's; the others' defaults)


def refusal(m: MethodConfig) -> str:
  """Why `m` cannot be a member of `Lanes` ('' where it can): the hooks of its own that a lane
  would drop."""
  made = m.make()
  hooks = (("measures metabolic cost", m.measures_metabolic), ("has its own stop", made.stop is not None),
           ("has its own recommendation", made.recommend is not None))
  return ", ".join(h for h, on in hooks if on)


@dataclasses.dataclass(frozen=True)
class Lanes(MethodConfig):
  """Several personalizers (`members`, static configs) as lanes of one compiled loop.

  Every lane keeps every member's state, gives each member every window and the same keys, and
  walks the timing of its own member (`LanesParams.which`). The window a lane sees is made by the
  timings of its own member only, so member k's lanes compute exactly what member k's own run
  computes; the other members' proposals are computed and dropped. So every lane pays every
  member's per-window work: worth it where a loop's per-step latency, not its arithmetic, sets
  the time (a GPU, where each loop costs ~2.5 min of latency whatever its lanes), not on a CPU.

  Its report names member k's diagnostic `d` as `"k:d"`; `member_outputs` gives back member k's
  own names. A member with hooks of its own that a lane cannot pass on is refused, one line before
  anything compiles: one that measures metabolic cost (the loop would run no respirometry for it)
  and one with its own stopping rule or final recommendation (`Personalizer.stop`, `recommend`:
  the protocol would stop and answer by the η̄ rule instead); run those as studies of their own."""
  members: tuple

  name: ClassVar[str] = "lanes"
  TRACED: ClassVar[tuple] = ()

  def __post_init__(self):
    if not self.members or not all(isinstance(m, MethodConfig) for m in self.members):
      raise ValueError(f"members={self.members!r} is not allowed: must be one or more personalizer configs")
    for m in self.members:
      why = refusal(m)
      if why:
        raise ValueError(f"members: {m.name} is not allowed as a lane ({why}: a lane would drop it); "
                         "run it as a study of its own")

  @property
  def one_cpu_device(self) -> bool:
    return any(m.one_cpu_device for m in self.members)

  @property
  def gpu_only(self) -> bool:
    """Two or more members with batched LAPACK solves (`one_cpu_device`: Bayesian optimization,
    with and without the fit). Nothing orders one member's update after another's, so XLA:CPU may
    run their solves at once; such a loop hung on the 2-core CPU (one thread waiting in jaxlib
    0.10.2's `ParallelBatchMap` inside the triangular solve, the rest idle), as several CPU
    devices do (`trials.check_devices`). On a CPU these lanes buy nothing anyway: a CPU loop's
    time is its arithmetic, which every lane running every method only adds to."""
    return sum(bool(m.one_cpu_device) for m in self.members) > 1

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
