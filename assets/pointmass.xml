<!--
  Point-mass follower: one free body of the quadrotor's mass driven by three force actuators
  on its free joint (world-frame x, y, z forces, N, each limited to +-100 N).  The free joint, rather than
  three slide joints, gives it the same state layout as the quadrotor (qpos = position and
  quaternion), so every tool that places or renders followers treats both body types alike.
  No torque acts on it, so it keeps its initial orientation.
  The force limit (ctrlrange) is the body's stated actuator bound, read by the tracker and by the
  body certificate (its acceleration bound 100 / 0.027 - 9.81 = 3694 m/s^2).  It is an ideal
  body's bound, chosen above what tracking the paper scene asks for (84 N at most, at the attack
  onset), so the paper scene tracks exactly as with unbounded forces.
-->
<mujoco model="pointmass">
  <default>
    <default class="pointmass">
      <motor ctrllimited="true" ctrlrange="-100 100"/>
      <default class="visual">
        <geom type="sphere" group="2" contype="0" conaffinity="0" density="0"/>
      </default>
      <default class="collision">
        <geom type="sphere" group="3" density="0"/>
      </default>
    </default>
  </default>

  <asset>
    <material name="pointmass" rgba="0.15 0.35 0.85 1"/>
  </asset>

  <worldbody>
    <body name="pointmass" childclass="pointmass">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="0.027" diaginertia="1.1e-5 1.1e-5 1.1e-5"/>
      <geom name="visual" class="visual" size="0.04" material="pointmass"/>
      <geom name="collision" class="collision" size="0.03"/>
    </body>
  </worldbody>

  <actuator>
    <motor name="force_x" class="pointmass" joint="root" gear="1 0 0 0 0 0"/>
    <motor name="force_y" class="pointmass" joint="root" gear="0 1 0 0 0 0"/>
    <motor name="force_z" class="pointmass" joint="root" gear="0 0 1 0 0 0"/>
  </actuator>
</mujoco>
