"""A streamed run's walking lanes, saved when it is interrupted and taken up again by the next run
(`stream.stream`'s `checkpoint`): the loop's state of every lane (`protocol.Loop`: the simulation,
the controller, the personalizer, the records so far), the blocks each lane has run and which job
each lane holds, by the job's key. Everything else a lane has (its model, its stream, its traced
parameters) is rebuilt from the job itself, as a refill builds it, so a resumed subject's result
is the one it gets alone, bit for bit.

The file is one `.npz`, written atomically, with a SHA-256 of its arrays and a signature of the
compiled loop (the static configuration and every leaf's shape and dtype): a file that is damaged,
or from another configuration, is named on stderr and not trusted (the run starts those subjects
afresh); a lane whose subject the run does not have (it finished since, its row kept) is dropped."""

import hashlib
import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np

from hipexo_jax.core import storage

VERSION = 1


def _is_key(x) -> bool:
  return jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def signature(static, loop) -> str:
  """What a saved state must match to be taken up: the static configuration (its repr) and the
  loop's leaves' shapes but the lanes' and dtypes (keys as their raw data)."""
  leaves = [jax.random.key_data(x) if _is_key(x) else x for x in jax.tree.leaves(loop)]
  text = repr(static) + "|" + ";".join(f"{tuple(x.shape[1:])}:{x.dtype}" for x in leaves)
  return hashlib.sha256(text.encode()).hexdigest()


def save(path, static, loop, lane_keys, blocks, total: int) -> pathlib.Path:
  """Writes the lanes' state: `lane_keys` one string per lane ("" for a lane whose subject has
  stopped), `blocks` the blocks each lane has run, `total` the loop's bound in blocks."""
  arrays = {f"leaf_{i:04d}": np.asarray(jax.random.key_data(x) if _is_key(x) else x)
            for i, x in enumerate(jax.tree.leaves(loop))}
  arrays.update(lane_keys=np.asarray(list(lane_keys), dtype=str), blocks=np.asarray(blocks, np.int64),
                total=np.asarray(int(total)), version=np.asarray(VERSION),
                signature=np.asarray(signature(static, loop)))
  arrays["digest"] = np.asarray(storage.checksum(arrays))

  def write(p):
    with open(p, "wb") as f:
      np.savez(f, **arrays)
  return storage.atomic_write(path, write)


def load(path, job_keys) -> dict | None:
  """The saved lanes of `path` if it exists and is intact, those whose jobs are not in `job_keys`
  marked stopped (""), if any is left:
  {"lane_keys", "blocks", "total", "leaves", "signature"}; else None (a reason on stderr when a
  file was there)."""
  path = pathlib.Path(path)
  if not path.exists():
    return None
  try:
    with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:  # the handle closed on a bad file too
      arrays = {k: z[k] for k in z.files}
    want = str(arrays.pop("digest"))
    problem = None if want == storage.checksum(arrays) else "damaged (checksum mismatch)"
  except Exception as e:  # a truncated or foreign file
    arrays, problem = {}, f"unreadable ({type(e).__name__})"
  if problem is None and int(arrays.get("version", -1)) != VERSION:
    problem = "another version"
  if problem is None:  # a lane whose subject this run does not have (finished since, or another study's) is dropped
    todo = set(job_keys)
    saved = [str(k) for k in arrays["lane_keys"]]
    keys = [k if k in todo else "" for k in saved]
    if not any(keys):
      problem = "none of its lanes' subjects is among this run's"
  if problem is not None:
    print(f"{path}: a saved in-flight state is not taken up: {problem}; those subjects start afresh",
          file=sys.stderr)
    return None
  dropped = sum(1 for a, b in zip(saved, keys) if a and not b)
  if dropped:
    print(f"{path}: {dropped} of its lanes' subjects are not among this run's (finished since, or another "
          "selection); the others are taken up", file=sys.stderr)
  leaves = [arrays[k] for k in sorted(k for k in arrays if k.startswith("leaf_"))]
  return {"lane_keys": keys, "blocks": arrays["blocks"].astype(np.int64), "total": int(arrays["total"]),
          "leaves": leaves, "signature": str(arrays["signature"])}


def restore(saved: dict, static, fresh_loop):
  """`fresh_loop` (a `start_batch` whose first lanes hold the saved lanes' jobs, as wide as the
  saved loop or wider) with those lanes' state replaced by `saved`'s, in its structure, key types
  and layout; None where the signature differs (named on stderr)."""
  leaves, treedef = jax.tree.flatten(fresh_loop)
  n = len(saved["blocks"])
  if signature(static, fresh_loop) != saved["signature"] or any(x.shape[0] < n for x in leaves):
    print("a saved in-flight state is not taken up: it was saved by another configuration; "
          "those subjects start afresh", file=sys.stderr)
    return None
  out = []
  for ref, a in zip(leaves, saved["leaves"]):
    raw = jax.random.key_data(ref) if _is_key(ref) else ref
    x = jnp.asarray(raw).at[:n].set(jnp.asarray(a))
    x = jax.random.wrap_key_data(x, impl=jax.random.key_impl(ref)) if _is_key(ref) else x
    out.append(jax.device_put(x, ref.sharding))
  return treedef.unflatten(out)


def remove(path) -> None:
  pathlib.Path(path).unlink(missing_ok=True)
