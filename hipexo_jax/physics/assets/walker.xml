<!--
  Sagittal walker wearing a 2-DOF hip exoskeleton (template; hipexo_jax.physics.walker.body).

  The trunk-pelvis (HAT: head, arms, trunk) is free in the plane: slide x (forward), slide z (up)
  and a pitch hinge about +y (forward lean +), with the hip centre at the body's origin. Per leg a
  thigh, a shank and a foot, hinges at hip (flexion +), knee (flexion +) and ankle (dorsiflexion +);
  per foot a heel and a toe site, where the compliant ground contact (computed in JAX,
  walker/contact.py) acts. The exoskeleton links ride on the HAT on the hip axis, each with its own
  hinge, coupled to the thigh by a compliant cuff (a fixed tendon exo - hip), as in subject.xml.

  Segment values here are placeholders: walker.body.build_walker_model overwrites them per subject
  from Winter's table and MuJoCo derives the rest. MuJoCo's contacts and constraints stay off: the
  ground force and the joints' soft limits are applied as generalized forces.
-->
<mujoco model="hipexo_walker">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="Euler" gravity="0 0 -9.81">
    <flag contact="disable" constraint="disable"/>
  </option>
  <default>
    <geom contype="0" conaffinity="0" rgba="0.8 0.6 0.5 1"/>
    <joint damping="0" armature="0"/>
  </default>
  <worldbody>
    <body name="hat" pos="0 0 0">
      <joint name="root_x" type="slide" axis="1 0 0"/>
      <joint name="root_z" type="slide" axis="0 0 1"/>
      <joint name="root_pitch" type="hinge" axis="0 1 0"/>
      <inertial pos="0 0 0.3" mass="54" diaginertia="3 3 1"/>
      <geom name="hat" type="capsule" fromto="0 0 0 0 0 0.5" size="0.12" mass="0"/>
      <body name="thigh_l" pos="0 0.09 0">
        <joint name="hip_l" type="hinge" axis="0 -1 0"/>
        <inertial pos="0 0 -0.18" mass="8" diaginertia="0.13 0.13 0.03"/>
        <geom name="thigh_l" type="capsule" fromto="0 0 0 0 0 -0.42" size="0.06" mass="0"/>
        <body name="shank_l" pos="0 0 -0.42">
          <joint name="knee_l" type="hinge" axis="0 1 0"/>
          <inertial pos="0 0 -0.18" mass="3.7" diaginertia="0.05 0.05 0.005"/>
          <geom name="shank_l" type="capsule" fromto="0 0 0 0 0 -0.42" size="0.045" mass="0"/>
          <body name="foot_l" pos="0 0 -0.42">
            <joint name="ankle_l" type="hinge" axis="0 -1 0"/>
            <inertial pos="0.06 0 -0.03" mass="1.2" diaginertia="0.004 0.004 0.001"/>
            <geom name="foot_l" type="box" pos="0.05 0 -0.03" size="0.13 0.045 0.03" mass="0"/>
            <site name="heel_l" pos="-0.06 0 -0.07"/>
            <site name="toe_l" pos="0.18 0 -0.07"/>
          </body>
        </body>
      </body>
      <body name="thigh_r" pos="0 -0.09 0">
        <joint name="hip_r" type="hinge" axis="0 -1 0"/>
        <inertial pos="0 0 -0.18" mass="8" diaginertia="0.13 0.13 0.03"/>
        <geom name="thigh_r" type="capsule" fromto="0 0 0 0 0 -0.42" size="0.06" mass="0"/>
        <body name="shank_r" pos="0 0 -0.42">
          <joint name="knee_r" type="hinge" axis="0 1 0"/>
          <inertial pos="0 0 -0.18" mass="3.7" diaginertia="0.05 0.05 0.005"/>
          <geom name="shank_r" type="capsule" fromto="0 0 0 0 0 -0.42" size="0.045" mass="0"/>
          <body name="foot_r" pos="0 0 -0.42">
            <joint name="ankle_r" type="hinge" axis="0 -1 0"/>
            <inertial pos="0.06 0 -0.03" mass="1.2" diaginertia="0.004 0.004 0.001"/>
            <geom name="foot_r" type="box" pos="0.05 0 -0.03" size="0.13 0.045 0.03" mass="0"/>
            <site name="heel_r" pos="-0.06 0 -0.07"/>
            <site name="toe_r" pos="0.18 0 -0.07"/>
          </body>
        </body>
      </body>
      <body name="exo_l" pos="0 0.2 0">
        <joint name="exo_l" type="hinge" axis="0 -1 0" armature="0.11" damping="0.5"/>
        <inertial pos="0 0 -0.12" mass="0.6" diaginertia="0.01 0.01 0.001"/>
        <geom name="exo_l" type="box" pos="0 0 -0.12" size="0.02 0.02 0.12" mass="0" rgba="0.2 0.2 0.25 1"/>
      </body>
      <body name="exo_r" pos="0 -0.2 0">
        <joint name="exo_r" type="hinge" axis="0 -1 0" armature="0.11" damping="0.5"/>
        <inertial pos="0 0 -0.12" mass="0.6" diaginertia="0.01 0.01 0.001"/>
        <geom name="exo_r" type="box" pos="0 0 -0.12" size="0.02 0.02 0.12" mass="0" rgba="0.2 0.2 0.25 1"/>
      </body>
    </body>
  </worldbody>
  <tendon>
    <!-- cuff: length = q_exo - q_hip; spring at zero length, so its force is the interaction torque -->
    <fixed name="cuff_l" stiffness="300" damping="2" springlength="0">
      <joint joint="exo_l" coef="1"/>
      <joint joint="hip_l" coef="-1"/>
    </fixed>
    <fixed name="cuff_r" stiffness="300" damping="2" springlength="0">
      <joint joint="exo_r" coef="1"/>
      <joint joint="hip_r" coef="-1"/>
    </fixed>
  </tendon>
  <actuator>
    <!-- the exo motors only: the muscles, the ground and the joints' limits act as qfrc_applied -->
    <motor name="exo_l" joint="exo_l" ctrlrange="-105.9 105.9"/>
    <motor name="exo_r" joint="exo_r" ctrlrange="-105.9 105.9"/>
  </actuator>
</mujoco>
