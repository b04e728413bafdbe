"""Study configuration files (TOML): validated into the library's frozen config dataclasses.

A file may hold a `[protocol]` table (fields of `protocol.ProtocolConfig`) with its
personalizer either named (`personalizer = "bayesopt"`: that method's defaults) or given as a
`[protocol.personalizer]` table (`method = "lspi"` and that method's fields, e.g. `gamma`), the
lab's metabolic measurement as a `[protocol.respirometry]` table (`respirometry.RespirometryParams`:
`tau_s`, `breath_s`, `two_min_sd`, `window_s`), and,
for population studies, a `[study]` table read by the study runner. Unknown tables or fields, wrong types and
out-of-range values raise ValueError naming the field, before anything is built or compiled.
"""

import contextlib
import dataclasses
import pathlib
import sys
import tomllib

from hipexo_jax.core import limits
from hipexo_jax.experiment.protocol import ProtocolConfig
from hipexo_jax.personalize import registry as personalizers
from hipexo_jax.physics.respirometry import RespirometryParams
from hipexo_jax.study.spec import StudySpec


def read_toml(path) -> dict:
  """The tables of a TOML file; an empty file means all defaults (said on stderr)."""
  p = pathlib.Path(path)
  if not p.is_file():
    raise ValueError(f"config={str(path)!r} is not allowed: no such file")
  raw = p.read_bytes()
  try:
    text = raw.decode("utf-8")
  except UnicodeDecodeError as e:
    raise ValueError(f"config={str(path)!r} is not allowed: not UTF-8 text (byte {raw[e.start]:#04x} at "
                     f"offset {e.start}); a TOML file is UTF-8") from None
  try:
    data = tomllib.loads(text)
  except tomllib.TOMLDecodeError as e:
    raise ValueError(f"config={str(path)!r} is not valid TOML: {e}") from None
  if not data:
    print(f"hipexo: config {path} is empty: all defaults", file=sys.stderr)
  return data


@contextlib.contextmanager
def naming(path):
  """Errors raised while reading `path`'s tables name the file first."""
  try:
    yield
  except ValueError as e:
    if path is None or str(e).startswith(f"config={str(path)!r}"):
      raise
    raise ValueError(f"{path}: {e}") from None


def _coerce(name, value, default):
  """Converts TOML values to the type of the field's default (lists → tuples)."""
  if isinstance(default, tuple):
    if not isinstance(value, (list, tuple)):
      raise ValueError(f"{name}={value!r} is not allowed: must be a list like {list(default)!r}")
    if len(value) != len(default):
      raise ValueError(f"{name}={value!r} is not allowed: must be a list of {len(default)} like {list(default)!r}")
    out = []
    for i, (v, d) in enumerate(zip(value, default)):
      try:
        out.append(_coerce(name, v, d))
      except ValueError:
        kind = "a list" if isinstance(d, tuple) else "a number" if isinstance(d, (int, float)) else type(d).__name__
        raise ValueError(f"{name}={value!r} is not allowed: element {i} ({v!r}) must be {kind}, "
                         f"like {list(default)!r}") from None
    return tuple(out)
  if isinstance(default, bool):
    if not isinstance(value, bool):
      raise ValueError(f"{name}={value!r} is not allowed: must be true or false")
    return value
  if isinstance(default, int):
    if isinstance(value, bool) or not isinstance(value, int):
      raise ValueError(f"{name}={value!r} is not allowed: must be an integer")
    return value
  if isinstance(default, float):
    if isinstance(value, bool) or not isinstance(value, (int, float)):
      raise ValueError(f"{name}={value!r} is not allowed: must be a number")
    return float(value)
  if isinstance(default, str) and not isinstance(value, str):
    raise ValueError(f"{name}={value!r} is not allowed: must be a string")
  return value


def build_dataclass(cls, table: dict, section: str):
  """cls(**table) with unknown-field and type checks; messages name `section.field`."""
  if not isinstance(table, dict):
    raise ValueError(f"[{section}] is not allowed: must be a table")
  fields = {f.name: f for f in dataclasses.fields(cls)}
  defaults = cls()
  kw = {}
  for k, v in table.items():
    if k not in fields:
      raise ValueError(f"{section}.{k} is not allowed: unknown field (allowed: {', '.join(fields)})")
    kw[k] = _coerce(f"{section}.{k}", v, getattr(defaults, k))
  try:
    return cls(**kw)
  except ValueError as e:
    raise ValueError(f"{section}.{e}") from None


def personalizer_config(value, section: str = "protocol.personalizer"):
  """A personalizer config from a method name or a table {"method": name, **fields}."""
  if isinstance(value, str):
    return personalizers.config(value) if value in personalizers.METHODS else _unknown_method(section, value)
  if not isinstance(value, dict):
    raise ValueError(f"{section}={value!r} is not allowed: a method name or a table with `method`")
  table = dict(value)
  method = table.pop("method", "lspi")
  if method not in personalizers.METHODS:
    _unknown_method(f"{section}.method", method)
  return build_dataclass(personalizers.METHODS[method], table, section)


def _unknown_method(name, value):
  raise ValueError(f"{name}={value!r} is not allowed: must be one of {', '.join(personalizers.NAMES)}")


def protocol_config(data: dict, personalizer=None) -> ProtocolConfig:
  """The [protocol] table's ProtocolConfig; `personalizer` (a method name) where the table names
  none (None: ProtocolConfig's default, the paper's LSPI)."""
  table = dict(data.get("protocol", {}))
  if not isinstance(table, dict):
    raise ValueError("[protocol] is not allowed: must be a table")
  fields = {f.name for f in dataclasses.fields(ProtocolConfig)}
  owners = {f.name: c.name for c in personalizers.METHODS.values() for f in dataclasses.fields(c)}
  for k in table:
    if k not in fields and k in owners:
      raise ValueError(f"protocol.{k} is not allowed here: it is a setting of the {owners[k]!r} "
                       "personalizer; put it in a [protocol.personalizer] table with method = "
                       f"{owners[k]!r}")
  pz = table.pop("personalizer", personalizer)
  pz = None if pz is None else personalizer_config(pz)
  if "respirometry" in table:
    table["respirometry"] = build_dataclass(RespirometryParams, table["respirometry"], "protocol.respirometry")
  cfg = build_dataclass(ProtocolConfig, table, "protocol")
  if pz is None:
    return cfg
  try:
    return dataclasses.replace(cfg, personalizer=pz)
  except ValueError as e:
    raise ValueError(f"protocol.{e}") from None


def check_sections(data: dict, allowed: tuple[str, ...]):
  for k, v in data.items():
    if not isinstance(v, dict):
      raise ValueError(f"{k} = {v!r} is not allowed at the top level: put it in a table "
                       f"({', '.join(f'[{a}]' for a in allowed)})")
    if k not in allowed:
      raise ValueError(f"[{k}] is not allowed: unknown table (allowed: {', '.join(allowed)})")


def study_spec(path, defaults: dict | None = None, overrides: dict | None = None, personalizer=None):
  """The StudySpec of a config file (`[study]` and `[protocol]` tables; `path` may be None):
  `defaults` < the file's `[study]` < `overrides` (entries that are None are skipped); the
  personalizer the file's `[protocol]` names, else `personalizer` (a method name; None: the
  paper's LSPI). Validated with one-line errors naming `study.field` / `protocol.field`, before
  anything is built."""
  with naming(path):
    data = read_toml(path) if path else {}
    check_sections(data, ("study", "protocol"))
    table = {**(defaults or {}), **data.get("study", {})}
    table.update({k: v for k, v in (overrides or {}).items() if v is not None})
    asked = "chunk_size" in data.get("study", {}) or (overrides or {}).get("chunk_size") is not None
    n = table.get("subjects", limits.STUDY["subjects"])
    if not asked and isinstance(n, int) and not isinstance(n, bool) and n >= 1:
      # a chunk is never larger than the population unless asked: padding costs a whole chunk
      table["chunk_size"] = min(table.get("chunk_size", limits.STUDY["chunk_size"]), n)
    if "protocol" in table:
      raise ValueError("study.protocol is not allowed: use a [protocol] table")
    spec = build_dataclass(StudySpec, table, "study")
    return dataclasses.replace(spec, protocol=protocol_config(data, personalizer))
