"""What the controller sees: the exoskeleton's sensors, and nothing of the simulator's truth.

Per side: the joint encoder angle (rad, flexion +) and the interaction torque of the cuff's
torque sensor (N·m, the torque the exoskeleton applies to the thigh, flexion +), plus the
controller clock. The encoder (163840 ppr on the motor through a 100:1 drive, paper Sec. II.A)
is quantized to its count and carries a small white noise for vibration and mounting play; the
torque sensor carries white noise.
"""

import jax
import jax.numpy as jnp

from hipexo_jax.physics import model
from hipexo_jax.core.pytrees import pytree

ENCODER_RAD_PER_COUNT = 2 * jnp.pi / (163840 * 100)


@pytree
class Sensors:
  angle_rad: jax.Array  # (2,) exo encoder angle, left, right
  torque_nm: jax.Array  # (2,) measured interaction torque on the thigh, left, right
  time_s: jax.Array  # controller clock


def cuff_torque(m, qpos, qvel, exo=model.EXO, hip=model.HIP):
  """Torque the exo applies to each thigh through the cuff (2,), N·m, flexion +.

  The cuff is the fixed tendon exo - hip with spring length 0: tau = k (q_exo - q_hip) +
  b (qdot_exo - qdot_hip), the negative of the tendon's passive force. `exo`, `hip`: the joints'
  indices in qpos/qvel (the tracked model's by default; the walker passes its own).
  """
  exo, hip = jnp.array(exo), jnp.array(hip)
  return (m.tendon_stiffness * (qpos[exo] - qpos[hip])
          + m.tendon_damping * (qvel[exo] - qvel[hip]))


def read(m, d, time_s, angle_noise_rad, torque_noise_nm, noise, worn=True, exo=model.EXO, hip=model.HIP) -> Sensors:
  """Noisy, quantized sensor readings of the MJX state `d` of model `m`; `noise` holds four
  standard normals (angle left/right, torque left/right).

  When the exo is not worn (free walking) the angle is the thigh's own (as a thigh IMU would
  give it), so gait cycles are still detected; the cuff then carries no torque.
  """
  joints = jnp.where(worn, jnp.array(exo), jnp.array(hip))
  angle = d.qpos[joints] + angle_noise_rad * noise[:2]
  angle = jnp.round(angle / ENCODER_RAD_PER_COUNT) * ENCODER_RAD_PER_COUNT
  torque = cuff_torque(m, d.qpos, d.qvel, exo, hip) + torque_noise_nm * noise[2:4]
  return Sensors(angle_rad=angle, torque_nm=torque, time_s=time_s)
