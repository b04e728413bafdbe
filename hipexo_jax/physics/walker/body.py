"""The walker's skeleton: per-subject MuJoCo models from `assets/walker.xml`, and its planar
kinematics in JAX for the ground contact.

Segments (Winter 2009, Table 4.1, as `anthropometry`): thigh, shank and foot per leg; the HAT (head,
arms and trunk, greater trochanter to glenohumeral joint, 0.288 H long: Winter's Fig. 4.1 heights
0.818 H and 0.530 H) carries 0.678 of the body mass, its centre of mass 0.626 of its length above the
hip, its radius of gyration 0.496 of its length. The foot's sole lies `ANKLE_HEIGHT_FRACTION` H below
the ankle; its heel `FOOT_COM_AHEAD_OF_ANKLE` of the foot's length behind the ankle and its toe
(the ball of the foot, where the forefoot rolls off) `TOE_FRACTION` of the foot's length ahead of
the heel.

Generalized coordinates (qpos order of the template): root x, root z (the hip centre's height),
root pitch (forward lean +), then hip, knee, ankle of the left leg, of the right leg, then the two
exo joints. Angles as in the tracked model: hip flexion +, knee flexion +, ankle dorsiflexion +.
"""

import functools
from importlib import resources

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from hipexo_jax.core.pytrees import pytree
from hipexo_jax.physics import anthropometry

TEMPLATE = resources.files("hipexo_jax.physics") / "assets" / "walker.xml"
SIDES = ("l", "r")
ROOT_X, ROOT_Z, PITCH = 0, 1, 2
HIP, KNEE, ANKLE, EXO = (3, 6), (4, 7), (5, 8), (9, 10)
LEG_JOINTS = ((3, 4, 5), (6, 7, 8))  # (leg, hip/knee/ankle) qpos indices
NQ = 11
# HAT (Winter 2009, Table 4.1): mass fraction, COM from the hip / length, gyration / length; its
# length from Fig. 4.1's glenohumeral (0.818 H) and greater trochanter (0.530 H) heights.
HAT = (0.678, 0.626, 0.496)
HAT_LENGTH_FRACTION = 0.818 - 0.530
TOE_FRACTION = 0.75  # the ball of the foot, from the heel, / foot length (our choice; metatarsal heads)


@pytree
class WalkerBody:
  """What the contact needs of one subject's skeleton (m), array leaves."""
  thigh_m: jax.Array
  shank_m: jax.Array
  heel_m: jax.Array  # heel behind the ankle
  toe_m: jax.Array  # toe ahead of the ankle
  sole_m: jax.Array  # sole below the ankle
  mass_kg: jax.Array  # the whole body (exo links not included)
  leg_m: jax.Array  # hip height when standing (Winter: 0.530 H)


def body_values(body_mass_kg: float, height_m: float) -> WalkerBody:
  seg = anthropometry.leg_segments(body_mass_kg, height_m)
  foot = seg["foot"].length_m
  heel = anthropometry.FOOT_COM_AHEAD_OF_ANKLE * foot
  f = lambda x: np.float32(x)
  return WalkerBody(thigh_m=f(seg["thigh"].length_m), shank_m=f(seg["shank"].length_m), heel_m=f(heel),
                    toe_m=f(TOE_FRACTION * foot - heel), sole_m=f(anthropometry.ANKLE_HEIGHT_FRACTION * height_m),
                    mass_kg=f(body_mass_kg), leg_m=f(anthropometry.leg_length_m(height_m)))


def build_walker_model(body_mass_kg: float, height_m: float) -> mujoco.MjModel:
  """Compiles the template for one body (module docstring's segment values)."""
  return walker_spec(body_mass_kg, height_m).compile()


def walker_spec(body_mass_kg: float, height_m: float) -> mujoco.MjSpec:
  """The template as an MjSpec sized for one body (what `build_walker_model` compiles)."""
  spec = mujoco.MjSpec.from_file(str(TEMPLATE))
  seg = anthropometry.leg_segments(body_mass_kg, height_m)
  b = body_values(body_mass_kg, height_m)
  hat_len = HAT_LENGTH_FRACTION * height_m
  hat = spec.body("hat")
  hat.mass = HAT[0] * body_mass_kg
  hat.ipos = [0.0, 0.0, HAT[1] * hat_len]
  i_hat = hat.mass * (HAT[2] * hat_len) ** 2
  hat.inertia = [i_hat, i_hat, 0.2 * i_hat]
  spec.geom("hat").fromto = [0, 0, 0, 0, 0, hat_len]
  for s in SIDES:
    for name, child in (("thigh", "shank"), ("shank", "foot")):
      body = spec.body(f"{name}_{s}")
      g = seg[name]
      body.mass = g.mass_kg
      body.ipos = [0.0, 0.0, -g.com_from_proximal_m]
      body.inertia = [g.inertia_com_kgm2, g.inertia_com_kgm2, 0.2 * g.inertia_com_kgm2]
      spec.body(f"{child}_{s}").pos = [0.0, 0.0, -g.length_m]
      spec.geom(f"{name}_{s}").fromto = [0, 0, 0, 0, 0, -g.length_m]
    foot, g = spec.body(f"foot_{s}"), seg["foot"]
    foot.mass = g.mass_kg
    foot.ipos = [0.5 * g.length_m - float(b.heel_m), 0.0, -0.5 * float(b.sole_m)]
    foot.inertia = [g.inertia_com_kgm2, g.inertia_com_kgm2, 0.2 * g.inertia_com_kgm2]
    spec.site(f"heel_{s}").pos = [-float(b.heel_m), 0.0, -float(b.sole_m)]
    spec.site(f"toe_{s}").pos = [float(b.toe_m), 0.0, -float(b.sole_m)]
    spec.geom(f"foot_{s}").pos = [0.5 * (float(b.toe_m) - float(b.heel_m)), 0.0, -0.5 * float(b.sole_m)]
    spec.geom(f"foot_{s}").size = [0.5 * (float(b.toe_m) + float(b.heel_m)), 0.045, 0.5 * float(b.sole_m)]
  return spec


def _rot(theta, a, c):
  """The in-plane (x, z) vector (a, c) of a body rotated by θ about +y (MuJoCo's sense)."""
  ct, st = jnp.cos(theta), jnp.sin(theta)
  return jnp.stack([a * ct + c * st, -a * st + c * ct], -1)


def contact_points(body: WalkerBody, qpos):
  """World (x, z) of the heel and toe of each foot, (2 legs, 2 points, 2), m: the template's
  chain in closed form (checked against MuJoCo's site positions in tests/test_walker.py)."""
  def leg(j):
    hip, knee, ankle = qpos[j[0]], qpos[j[1]], qpos[j[2]]
    th_thigh = qpos[PITCH] - hip  # hip and ankle hinge about −y, the knee and the root about +y
    th_shank = th_thigh + knee
    th_foot = th_shank - ankle
    root = jnp.stack([qpos[ROOT_X], qpos[ROOT_Z]])
    ankle_p = root + _rot(th_thigh, 0.0, -body.thigh_m) + _rot(th_shank, 0.0, -body.shank_m)
    return jnp.stack([ankle_p + _rot(th_foot, -body.heel_m, -body.sole_m),
                      ankle_p + _rot(th_foot, body.toe_m, -body.sole_m)])
  return jnp.stack([leg(LEG_JOINTS[0]), leg(LEG_JOINTS[1])])


@functools.cache
def joint_ids() -> dict:
  m = build_walker_model(80.0, 1.72)
  return {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, i): int(m.jnt_qposadr[i]) for i in range(m.njnt)}
