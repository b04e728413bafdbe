"""What a population study is: `StudySpec`, a population (preset, size, seed, adaptation, an event
for everyone) and the protocol to run on it. Read once where a study enters (`runner`), which
hands its facets down: the chunk store gets a folder and each chunk's fingerprint, the population
slicer the population's fields, the dataset the protocol's stopping rule and the attributes."""

import dataclasses
import hashlib
import json
import math

from hipexo_jax.core import limits, runtime
from hipexo_jax.core.validation import SEED_MAX, Integer, OneOf, check_fields, field
from hipexo_jax.experiment.protocol import ProtocolConfig
from hipexo_jax.people import population


@dataclasses.dataclass(frozen=True)
class StudySpec:
  """A population and the protocol to run on it (each field with its allowed values)."""
  preset: str = field(limits.STUDY["preset"], OneOf(population.PRESETS))
  subjects: int = field(limits.STUDY["subjects"], Integer(1))
  seed: int = field(limits.STUDY["seed"], Integer(0, SEED_MAX))
  # subjects per compiled chunk (each written atomically)
  chunk_size: int = field(limits.STUDY["chunk_size"], Integer(1))
  adaptation: str = field("mixed", OneOf(population.ADAPTATION))  # "mixed": sampled per subject
  event_time_s: float = math.inf  # a treadmill-speed / load change for everyone (inf: none)
  event_speed_factor: float = 1.0
  event_load_kg: float = 0.0
  protocol: ProtocolConfig = ProtocolConfig()

  def __post_init__(self):
    check_fields(self)
    population.check(self.preset, self.adaptation, self.event)  # the event's fields, as a Subject's

  @property
  def event(self) -> dict:
    return {k: getattr(self, k) for k in population.EVENT_FIELDS}

  @property
  def n_chunks(self) -> int:
    return -(-self.subjects // self.chunk_size)

  def manifest(self) -> dict:
    """The study as plain JSON tables (`manifest.json`, the dataset's `config` attribute)."""
    return json.loads(json.dumps({
        "preset": self.preset, "subjects": self.subjects, "seed": self.seed,
        "adaptation": self.adaptation, **{k: str(v) for k, v in self.event.items()},
        "protocol": self.protocol.as_dict(), "chunk_size": self.chunk_size}))

  def fingerprint(self, index: int) -> str:
    """Which study and chunk a chunk file belongs to: SHA-256 of the manifest, index and version."""
    text = json.dumps({"manifest": self.manifest(), "chunk": index, "version": runtime.VERSION}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()

  def chunk_subjects(self, index: int):
    """Chunk `index`'s subjects, padded (`population.chunk`)."""
    return population.chunk(self.preset, self.subjects, self.chunk_size, index, self.seed, self.adaptation,
                            self.event)

  def settings(self) -> str:
    """The personalizer and every setting that is not its default, in words (e.g. "bayesopt";
    "lspi (update_period 3); protocol: zero_torque_s 2, max_assist_s 12")."""
    pz = self.protocol.personalizer
    fmt = lambda v: f"{v:g}" if isinstance(v, float) else str(v)
    own = (
      [
        f"{f.name} {fmt(getattr(pz, f.name))}"
        for f in dataclasses.fields(pz)
        if dataclasses.is_dataclass(pz) and getattr(pz, f.name) != getattr(type(pz)(), f.name)
      ]
      if dataclasses.is_dataclass(pz)
      else []
    )
    base = ProtocolConfig()
    proto = [f"{f.name} {fmt(getattr(self.protocol, f.name))}" for f in dataclasses.fields(self.protocol)
             if f.name != "personalizer" and getattr(self.protocol, f.name) != getattr(base, f.name)]
    pop = [f"{k} {fmt(v)}" for k, v in [("adaptation", self.adaptation)] + list(self.event.items())
           if v != dataclasses.fields(self)[[f.name for f in dataclasses.fields(self)].index(k)].default]
    text = pz.name + (f" ({', '.join(own)})" if own else "")
    return text + (f"; protocol: {', '.join(proto)}" if proto else "") + (f"; {', '.join(pop)}" if pop else "")

  def describe(self) -> str:
    """One line naming what ran: "48 subjects (adults, seed 0), personalizer bayesopt"."""
    return f"{self.subjects} subjects ({self.preset}, seed {self.seed}), personalizer {self.settings()}"

  def attrs(self) -> dict:
    """The dataset's attributes that name the study."""
    return {"preset": self.preset, "seed": self.seed, "subjects": self.subjects, "config": json.dumps(self.manifest()),
            "description": self.describe()}
