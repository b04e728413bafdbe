"""Per-subject MuJoCo models from the packaged MJCF template, and their batch for MJX.

Each subject's `mujoco.MjModel` is compiled by MuJoCo from the template with Winter's segment
values (so derived constants such as subtree masses and inverse weights are MuJoCo's own). The
batch for MJX is one `mjx.Model` whose body-dependent fields carry a leading subject axis; the
returned `in_axes` tree says which (Brax's `domain_randomize` pattern), so a one-subject step is
vmapped over the batch.
"""

import contextlib
import functools
import io
import os
from importlib import resources
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

# mujoco.mjx prints "Failed to import warp" to stdout when the optional Warp backend is absent;
# keep stdout clean for `--json` output: every module takes mjx from here (`from hipexo_jax.model import mjx`).
with contextlib.redirect_stdout(io.StringIO()):
  from mujoco import mjx

from hipexo_jax.physics import anthropometry
from hipexo_jax.core import limits

TEMPLATE = resources.files("hipexo_jax.physics") / "assets" / "subject.xml"
SIDES = ("l", "r")

# Indices into qpos/qvel (joint order of the template) and ctrl (actuator order).
HIP = (0, 3)
KNEE = (1, 4)
EXO = (2, 5)
CTRL_EXO = (0, 1)
CTRL_HIP = (2, 4)
CTRL_KNEE = (3, 5)
TORQUE_LIMIT_NM = 105.9  # UTO-52 motor through 100:1 harmonic drive, peak (paper, Sec. II.A)


def build_subject_model(body_mass_kg: float, height_m: float) -> mujoco.MjModel:
  """Compiles the template for one body (Winter 2009, Table 4.1 segment values)."""
  spec = mujoco.MjSpec.from_file(str(TEMPLATE))
  seg = anthropometry.leg_segments(body_mass_kg, height_m)
  spec.body("pelvis").pos = [0.0, 0.0, anthropometry.leg_length_m(height_m)]
  foot_drop = 0.5 * anthropometry.ANKLE_HEIGHT_FRACTION * height_m
  for s in SIDES:
    for name, child in (("thigh", "shank"), ("shank", "foot")):
      b = spec.body(f"{name}_{s}")
      g = seg[name]
      b.mass = g.mass_kg
      b.ipos = [0.0, 0.0, -g.com_from_proximal_m]
      # Hinge-axis (y) inertia from the radius of gyration; x equal, long axis a fifth of it.
      b.inertia = [g.inertia_com_kgm2, g.inertia_com_kgm2, 0.2 * g.inertia_com_kgm2]
      spec.body(f"{child}_{s}").pos = [0.0, 0.0, -g.length_m]
      spec.geom(f"{name}_{s}").fromto = [0, 0, 0, 0, 0, -g.length_m]
    f = spec.body(f"foot_{s}")
    g = seg["foot"]
    f.mass = g.mass_kg
    f.ipos = [anthropometry.FOOT_COM_AHEAD_OF_ANKLE * g.length_m, 0.0, -foot_drop]
    f.inertia = [g.inertia_com_kgm2, g.inertia_com_kgm2, 0.2 * g.inertia_com_kgm2]
  return spec.compile()


@functools.cache
def varying_fields(builder=build_subject_model) -> tuple[str, ...]:
  """mjx.Model leaves that depend on the body, found by comparing two very different bodies
  (`builder(mass_kg, height_m)`: the tracked template's, or the walker's).

  Fixed for every population, so the batch's tree structure (and the compiled step) never
  depends on which subjects happen to be in it.
  """
  a = jax.tree_util.tree_flatten_with_path(mjx.put_model(builder(45.0, 1.45)))[0]
  b = jax.tree_util.tree_flatten_with_path(mjx.put_model(builder(120.0, 2.05)))[0]
  names = []
  for (path, x), (_, y) in zip(a, b):
    if isinstance(x, (np.ndarray, jax.Array)) and not np.array_equal(x, y):
      names.append(jax.tree_util.keystr(path))
  return tuple(names)


def _mj_field(m: mujoco.MjModel, name: str) -> np.ndarray:
  """The MjModel array behind an mjx.Model leaf named like '.stat.center'."""
  obj = m
  for attr in name.strip(".").split("."):
    obj = getattr(obj, attr)
  return np.asarray(obj)


IMPLS = limits.IMPLS


def default_impl() -> str:
  """MJX implementation used where none is named: $HIPEXO_IMPL, else "jax"."""
  impl = os.environ.get("HIPEXO_IMPL") or "jax"
  if impl not in IMPLS:
    raise ValueError(f"HIPEXO_IMPL={impl!r} is not allowed: must be one of {', '.join(IMPLS)}")
  return impl


def resolve_impl(impl: str | None = None) -> str:
  """The MJX implementation to use (`impl`, else `default_impl()`), checked: a one-line error
  for an unknown one, or for 'warp' without warp-lang installed."""
  impl = impl or default_impl()
  if impl not in IMPLS:
    raise ValueError(f"impl={impl!r} is not allowed: must be one of {', '.join(IMPLS)}")
  if impl == "warp":
    from mujoco.mjx import warp as mjx_warp
    if not mjx_warp.WARP_INSTALLED:
      raise ValueError("impl='warp' is not available: MJX's warp backend needs warp-lang "
                       "(pip install 'mujoco-mjx[warp]')")
    import warp
    # Warp logs its start-up and every module load on stdout at info level (breaks --json).
    warp.config.log_level = max(warp.config.log_level, warp.LOG_WARNING)
  return impl


SHARED_BODY = (80.0, 1.72)  # kg, m: the paper's subject (`subjects.Subject()`)


@functools.cache
def shared_template(impl: str, builder=build_subject_model) -> mjx.Model:
  """The mjx.Model (of SHARED_BODY) whose body-independent leaves and static metadata every
  batch takes (`stack_models`); cached per MJX implementation and template."""
  return mjx.put_model(builder(*SHARED_BODY), impl=impl)


def stack_models(models: Sequence[mujoco.MjModel], impl: str | None = None,
                 builder=build_subject_model) -> tuple[mjx.Model, mjx.Model]:
  """One mjx.Model for a batch of subject models (compiled from `builder`'s template), and its
  vmap `in_axes` tree.

  `impl` is MJX's implementation: "jax" or "warp" (MuJoCo Warp kernels called through XLA's
  FFI; batched model fields become its per-world arrays); None: `default_impl()`.

  Body-dependent leaves (see `varying_fields`) get a leading subject axis, read straight from
  each compiled MjModel; the rest, and the tree's static metadata, are the paper's subject's
  (`shared_template`), whoever is in the batch. (MJX keeps a few NumPy arrays as static metadata;
  of those only `geom_rbound_hfield` depends on the body, and it is read only by collision
  detection, which the template disables.) So every batch of one size has one jit signature: a
  study's later chunks and a stream's refills reuse the first one's trace and compile.
  """
  if not models:
    raise ValueError("models: need at least one subject model")
  impl = resolve_impl(impl)
  varying = set(varying_fields(builder))
  leaves0, treedef = jax.tree_util.tree_flatten_with_path(shared_template(impl, builder))
  leaves, axes = [], []
  for path, leaf in leaves0:
    name = jax.tree_util.keystr(path)
    if name in varying:
      stacked = np.stack([_mj_field(m, name) for m in models]).astype(leaf.dtype)
      leaves.append(jnp.asarray(stacked.reshape((len(models),) + leaf.shape)))
      axes.append(0)
    else:
      leaves.append(leaf)
      axes.append(None)
  return treedef.unflatten(leaves), treedef.unflatten(axes)


@functools.cache
def _warp_blank_host() -> mjx.Data:
  # MJX's warp Data can only be made from a MuJoCo model, outside any trace; its shapes depend on
  # the template's structure alone, so one serves every subject. Kept as NumPy on the host.
  with jax.ensure_compile_time_eval():  # first call may come from inside a trace
    d = mjx.make_data(build_subject_model(70.0, 1.75), impl="warp")
    return jax.tree.map(np.asarray, d)


def _warp_blank_data() -> mjx.Data:
  # Rebuilt inside each trace (fills, a few small literals) rather than closing over cached
  # device arrays, which jit would lift into extra inputs of an ahead-of-time compiled call.
  def rebuild(a):
    if a.size and (a == a.flat[0]).all():
      return jnp.full(a.shape, a.flat[0], a.dtype)
    return jnp.asarray(a)
  return jax.tree.map(rebuild, _warp_blank_host())


def blank_data(m: mjx.Model) -> mjx.Data:
  """Zeroed `mjx.Data` for a subject model of either implementation (usable under jit/vmap)."""
  if m.impl == mjx.Impl.WARP:
    return _warp_blank_data()
  return mjx.make_data(m)


# Warp Data leaves shared by all worlds (no per-world axis): the contact buffer and its counters.
# Contacts are disabled, so they keep their blank values.
_WARP_SHARED = ("plugin_state", "cdof_tri_col", "cdof_tri_row", "nacon", "ncollision")


def unbatch_shared(d: mjx.Data) -> mjx.Data:
  """`d` with warp's all-worlds leaves reset to the blank Data's (unbatched) values.

  A `lax.while_loop` under vmap batches its whole carry, so those leaves come back with a
  subject axis, which the warp step refuses. For the jax implementation this is the identity."""
  if d.impl != mjx.Impl.WARP:
    return d
  blank = _warp_blank_data()
  def pick(path, x, b):
    leaf = jax.tree_util.keystr(path, simple=True, separator=".").split(".")[-1]
    return b if leaf in _WARP_SHARED or leaf.startswith("contact__") else x
  return jax.tree_util.tree_map_with_path(pick, d, blank)


def flatten_axes(in_axes: mjx.Model) -> tuple:
  """The `in_axes` tree as a hashable tuple (for a static jit argument)."""
  return tuple(jax.tree.leaves(in_axes, is_leaf=lambda x: x is None))


def unflatten_axes(m: mjx.Model, axes: tuple) -> mjx.Model:
  """Inverse of `flatten_axes`, on the structure of model `m`."""
  return jax.tree.unflatten(jax.tree.structure(m), axes)
