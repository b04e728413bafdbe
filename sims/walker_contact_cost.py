"""The walker's ground contact, two ways, measured (docs/walker.md, "Choices, and why"):

    python sims/walker_contact_cost.py --lanes 1 16 64 --seconds 1 --out results/walker_contact_cost.json

- `jax`: the shipped way. MuJoCo's contacts and constraints off; the Hunt–Crossley force law of
  `walker/contact.py` at the four heel and toe points, applied as generalized forces.
- `mjx`: MJX's own contacts. The same body with a floor plane and a 1-cm sphere at each heel and toe
  site (its bottom at the site; only sphere–floor pairs collide; friction `contact.FRICTION`),
  contacts on, MJX's default solver and its default soft-contact parameters; no JAX force.

Neither walks: the body stands with its leg joints held straight by stiff joint springs, for `--seconds`
of 1 kHz steps (bodies spread over the accepted box, one vmapped scan per width), so both laws
carry the same load and reach rest. Reported per way and width: subject-steps/s (best of
`--repeats`, compile apart), and at rest (the last 0.2 s) the deepest point's sink below the floor
and the hip's vertical speed.
"""

import argparse
import json
import sys
import time

import numpy as np

SPHERE_M = 0.01


def held_spec(body_mass_kg: float, height_m: float):
  """The walker's spec with its six leg joints held straight by joint springs and dampers (MuJoCo's
  Euler integrates the damping implicitly): 20 N·m/rad and 0.1 N·m·s/rad per kg of body mass."""
  from hipexo_jax.physics.walker import body as B
  spec = B.walker_spec(body_mass_kg, height_m)
  for s in B.SIDES:
    for j in ("hip", "knee", "ankle"):
      spec.joint(f"{j}_{s}").stiffness = [20.0 * body_mass_kg, 0.0, 0.0]
      spec.joint(f"{j}_{s}").damping = [0.1 * body_mass_kg, 0.0, 0.0]
  return spec


def jax_contact_model(body_mass_kg: float, height_m: float):
  """The shipped walker (MuJoCo's contacts off), held."""
  return held_spec(body_mass_kg, height_m).compile()


def mjx_contact_model(body_mass_kg: float, height_m: float):
  """The held walker with MuJoCo's contacts: a floor plane and spheres at the heel and toe sites."""
  import mujoco
  from hipexo_jax.physics.walker import body as B
  from hipexo_jax.physics.walker import contact
  spec = held_spec(body_mass_kg, height_m)
  spec.option.disableflags = 0
  mu = [float(contact.FRICTION), 0.005, 0.0001]
  floor = spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[5, 5, 0.1], contype=0, conaffinity=1,
                                  friction=mu)
  del floor
  for s in B.SIDES:
    for name in ("heel", "toe"):
      site = spec.site(f"{name}_{s}")
      spec.body(f"foot_{s}").add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[SPHERE_M, 0, 0], contype=1,
                                      conaffinity=0, pos=np.asarray(site.pos) + [0.0, 0.0, SPHERE_M], mass=0.0,
                                      friction=mu)
  return spec.compile()


def run(way: str, bodies, seconds: float, repeats: int) -> dict:
  import jax
  import jax.numpy as jnp
  from hipexo_jax.physics import model
  from hipexo_jax.physics.model import mjx
  from hipexo_jax.physics.walker import body as B
  from hipexo_jax.physics.walker import build, contact
  n = int(round(seconds / 1e-3))
  builder = jax_contact_model if way == "jax" else mjx_contact_model
  models = [builder(b[0], b[1]) for b in bodies]
  m, axes = model.stack_models(models, None, builder)
  p = jax.tree.map(lambda *x: jnp.stack(x), *[build.walker_params(*b) for b in bodies])

  def one(mb, pb):
    q = jnp.zeros(B.NQ)
    q = q.at[B.ROOT_Z].set(-jnp.min(B.contact_points(pb.body, q)[..., 1]))
    d = mjx.make_data(mb).replace(qpos=q)
    anchor = B.contact_points(pb.body, q)[..., 0]

    def body(carry, i):
      d, anchor, sums = carry
      if way == "jax":
        g = contact.forces(pb.contact, pb.body, d.qpos, d.qvel, anchor, 0.0, 1e-3)
        d, anchor = mjx.step(mb, d.replace(qfrc_applied=g.qfrc)), g.anchor
      else:
        d = mjx.step(mb, d)
      sink = -jnp.min(B.contact_points(pb.body, d.qpos)[..., 1])
      sums = sums + jnp.where(i >= n - 200, jnp.stack([sink, jnp.abs(d.qvel[B.ROOT_Z])]), 0.0)
      return (d, anchor, sums), None
    (_, _, sums), _ = jax.lax.scan(body, (d, anchor, jnp.zeros(2)), jnp.arange(n))
    return sums / 200.0

  f = jax.jit(jax.vmap(one, in_axes=(axes, 0)))
  t0 = time.time()
  c = f.lower(m, p).compile()
  compile_s = time.time() - t0
  best = np.inf
  for _ in range(repeats):
    t0 = time.time()
    out = np.asarray(jax.block_until_ready(c(m, p)))
    best = min(best, time.time() - t0)
  return {"way": way, "lanes": len(bodies), "steps_per_s": len(bodies) * n / best, "compile_s": round(compile_s, 1),
          "rest_sink_mm_median": float(1e3 * np.median(out[:, 0])),
          "rest_sink_mm_range": [float(1e3 * out[:, 0].min()), float(1e3 * out[:, 0].max())],
          "rest_hip_speed_mm_s_max": float(1e3 * out[:, 1].max())}


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--lanes", type=int, nargs="+", default=[1, 16, 64])
  ap.add_argument("--seconds", type=float, default=1.0)
  ap.add_argument("--repeats", type=int, default=2)
  ap.add_argument("--out")
  args = ap.parse_args(argv)
  from hipexo_jax.core import runtime, storage
  rows = []
  for lanes in args.lanes:
    bodies = [(30 + 170 * ((i * 0.618) % 1), 1.2 + 1.0 * ((i * 0.382) % 1), 1.3) for i in range(lanes)]
    for way in ("jax", "mjx"):
      rows.append(run(way, bodies, args.seconds, args.repeats))
      print(json.dumps(rows[-1]), flush=True)
  for lanes in args.lanes:
    a, b = (next(r for r in rows if r["lanes"] == lanes and r["way"] == w) for w in ("jax", "mjx"))
    print(f"{lanes} lanes: MJX contacts {b['steps_per_s'] / a['steps_per_s']:.2f}x the JAX law's steps/s", flush=True)
  if args.out:
    storage.write_json(args.out, {"rows": rows, "provenance": runtime.provenance(sys.argv)})
  return 0


if __name__ == "__main__":
  sys.exit(main())
