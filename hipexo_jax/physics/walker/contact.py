"""Compliant ground contact of the feet, computed in JAX and applied as generalized forces.

Each foot touches the ground (z = 0, a treadmill belt moving backwards at `belt_mps`) at two points,
heel and toe. Per point, with penetration δ = −z and its rate δ̇ = −ż:

- normal force, Hunt & Crossley (1975, J Appl Mech 42:440, eq. 11, the form of OpenSim's
  HuntCrossleyForce and Hyfydy's contact): F_n = k δ^{3/2} (1 + 3/2 c δ̇), zero when δ <= 0, never
  pulling (F_n >= 0);
- tangential force, stiction as a spring-damper from the point where the contact stuck, sliding
  friction when it exceeds μ F_n (the ground model of Geyer & Herr 2010, IEEE TNSRE 18:263,
  Sec. II.A, after Gerritsen et al. 1995): F_t = −k_t (x − x₀) − b_t v (v relative to the belt),
  |F_t| <= μ F_n; when it slides, x₀ moves so that the spring holds μ F_n. Off the ground x₀ follows
  the point.

Stiffnesses scale with body mass so a heavier body sinks as deep: k is set so that a point carries
half the body weight at `SINK_M` (1 cm), c = 2 s/m (De Groote et al. 2016's dissipation for walking
contacts, in the same equation), μ = 0.8. The tangential spring is k_t = 2.5 × 10³ N/m per kg of body
mass (a stuck foot gives under ~4 mm before it slides at 1 BW), damped with b_t = 40 N·s/m per kg
(well inside the 1 ms step's explicit-damping limit for a leg's effective mass). Our choices; the
resulting vertical ground reaction force is checked against walking data (docs/walker.md).

The contact points and their velocities come from `body.contact_points` and its linearization;
the forces map to generalized forces by its transpose, so MuJoCo's solver stays off.
"""

import jax
import jax.numpy as jnp

from hipexo_jax.core.pytrees import pytree
from hipexo_jax.physics.walker import body as B

SINK_M = 0.01
DISSIPATION_S_M = 2.0
FRICTION = 0.8
TANGENT_N_M_KG = 2.5e3
TANGENT_NS_M_KG = 40.0
GRAVITY = 9.81


@pytree
class ContactParams:
  stiffness: jax.Array  # k, N/m^1.5
  dissipation_s_m: jax.Array  # c
  friction: jax.Array  # μ
  tangent_n_m: jax.Array  # k_t
  tangent_ns_m: jax.Array  # b_t


def params(body_mass_kg) -> ContactParams:
  m = jnp.asarray(body_mass_kg, jnp.float32)
  return ContactParams(stiffness=0.5 * m * GRAVITY / SINK_M ** 1.5, dissipation_s_m=jnp.float32(DISSIPATION_S_M),
                       friction=jnp.float32(FRICTION), tangent_n_m=TANGENT_N_M_KG * m, tangent_ns_m=TANGENT_NS_M_KG * m)


@pytree
class ContactOut:
  force: jax.Array  # (2 legs, 2 points, 2) ground force on each point (x, z), N
  qfrc: jax.Array  # (nq,) the generalized forces of those forces
  anchor: jax.Array  # (2, 2) the stuck points' x, m (the next step's state)
  slip_w: jax.Array  # power the tangential forces dissipate, Σ |F_t v|, W (≈ 0 for a foot that sticks)


def forces(p: ContactParams, body: B.WalkerBody, qpos, qvel, anchor, belt_mps, dt) -> ContactOut:
  """The ground's forces on the four points at (qpos, qvel), given last step's stuck points
  `anchor` (2 legs, 2 points) and the belt speed."""
  points, tangent = jax.linearize(lambda q: B.contact_points(body, q), qpos)
  vel = tangent(qvel)
  x, z = points[..., 0], points[..., 1]
  vx, vz = vel[..., 0] + belt_mps, vel[..., 1]  # relative to the belt, which moves at −belt_mps
  depth = jnp.maximum(-z, 0.0)
  on = z < 0.0
  fn = p.stiffness * depth ** 1.5 * (1.0 + 1.5 * p.dissipation_s_m * (-vz))
  fn = jnp.where(on, jnp.maximum(fn, 0.0), 0.0)
  anchor = anchor - belt_mps * dt  # the stuck point rides on the belt
  ft = -p.tangent_n_m * (x - anchor) - p.tangent_ns_m * vx
  limit = p.friction * fn
  slide = jnp.abs(ft) > limit
  ft_c = jnp.clip(ft, -limit, limit)
  # sliding: move the anchor so the spring alone holds the friction force (the damper's share left
  # out: with it the spring would be stretched by b v / k and, once the slide stops, push the point
  # on in the direction it slid)
  anchor_slide = x + ft_c / p.tangent_n_m
  anchor = jnp.where(on, jnp.where(slide, anchor_slide, anchor), x)
  ft = jnp.where(on, ft_c, 0.0)
  force = jnp.stack([ft, fn], -1)
  (qfrc,) = jax.linear_transpose(tangent, qpos)(force)
  return ContactOut(force=force, qfrc=qfrc, anchor=anchor, slip_w=jnp.sum(jnp.abs(ft * vx)))
