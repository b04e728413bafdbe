"""Walker parameters for a body, and batches of them for MJX (`model.stack_models` on the walker's
template), from plain numbers: body mass, height, speed and a reflex parameter set."""

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from hipexo_jax.physics import defaults, model
from hipexo_jax.physics.model import mjx
from hipexo_jax.physics.walker import body as B
from hipexo_jax.physics.walker import contact, mtu, reflex
from hipexo_jax.physics.walker.sim import WalkerParams, adapt_params


def walker_params(body_mass_kg: float, height_m: float, speed_mps: float, reflex_params=None,
                  start=None, exo=None, ctrl=None, adapt=None) -> WalkerParams:
  """One walker's parameters (NumPy/JAX leaves), the exo and its controller as the tracked human's
  (`defaults`, with the override dicts `exo`, `ctrl`); `reflex_params` default: the published
  gains; `start`: the start posture's offsets (`sim.START` order), default none; `adapt`: the
  keywords of `sim.adapt_params` (default: no adaptation)."""
  rp = reflex.published() if reflex_params is None else reflex_params
  return WalkerParams(
      body=jax.tree.map(jnp.asarray, B.body_values(body_mass_kg, height_m)), contact=contact.params(body_mass_kg),
      muscles=jax.tree.map(jnp.asarray, mtu.params(body_mass_kg, height_m)), reflex=rp,
      exo=defaults.exo_params(**(exo or {})), ctrl=defaults.controller_params(body_mass_kg, **(ctrl or {})),
      belt_mps=jnp.float32(speed_mps),
      start=jnp.zeros(7, jnp.float32) if start is None else jnp.asarray(start, jnp.float32),
      adapt=adapt_params(**(adapt or {})))


def gathered(items: Sequence, key, make):
  """One batched pytree (a leading axis over `items`) whose entry i is `make(items[i])`, with
  `make` called once per distinct `key(item)` and its leaves stacked on the host, then gathered to
  the items' places: a walker batch repeats a few bodies, gains or conditions over thousands of
  lanes, and building or moving one device array per lane and leaf took minutes on a GPU."""
  index, uniq = [], {}
  for it in items:
    k = key(it)
    if k not in uniq:
      uniq[k] = (len(uniq), make(it))
    index.append(uniq[k][0])
  at = np.asarray(index, np.int32)
  return jax.tree.map(lambda *x: jnp.asarray(np.stack([np.asarray(v) for v in x])[at]), *[t for _, t in uniq.values()])


def batch(bodies: Sequence[tuple[float, float, float]], reflex_params=None, start=None, impl=None, exo=None,
          ctrl=None, adapt=None):
  """(mjx.Model batch, its in_axes, stacked WalkerParams) for bodies (mass kg, height m, speed m/s);
  `reflex_params`, `start`: one for all, or batched along a leading axis (one per body); `exo`,
  `ctrl`, `adapt`: override dicts, one per body (default none). Each distinct body is compiled once."""
  models = {}
  for b in bodies:
    if (b[0], b[1]) not in models:
      models[(b[0], b[1])] = B.build_walker_model(b[0], b[1])
  m, axes = model.stack_models([models[(b[0], b[1])] for b in bodies], impl, B.build_walker_model)
  exo, ctrl, adapt = exo or [None] * len(bodies), ctrl or [None] * len(bodies), adapt or [None] * len(bodies)
  # One WalkerParams per distinct (body, overrides), built on the host's CPU device (on a GPU,
  # thousands of small per-leaf transfers each way would cost more than the walk's compile).
  over = lambda d: repr(sorted((d or {}).items()))
  with jax.default_device(jax.devices("cpu")[0]):
    p = gathered(list(zip(bodies, exo, ctrl, adapt)), lambda it: (tuple(it[0]),) + tuple(over(d) for d in it[1:]),
                 lambda it: walker_params(*it[0], exo=it[1], ctrl=it[2], adapt=it[3]))
  if reflex_params is not None:
    n = len(bodies)
    p = p.replace(reflex=jax.tree.map(lambda x: jnp.broadcast_to(jnp.asarray(x, jnp.float32), (n,))
                                      if jnp.ndim(x) == 0 else jnp.asarray(x, jnp.float32), reflex_params))
  if start is not None:
    p = p.replace(start=jnp.broadcast_to(jnp.asarray(start, jnp.float32), (len(bodies), 7)))
  return m, axes, p


def single(body_mass_kg: float, height_m: float) -> mjx.Model:
  return mjx.put_model(B.build_walker_model(body_mass_kg, height_m))
