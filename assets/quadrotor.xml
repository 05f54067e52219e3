<!--
  Crazyflie-scale quadrotor (published Crazyflie 2.x figures), one free body with four rotor
  thrusts.  Body frame: x forward, y left, z up, origin at the centre of mass.

  * mass 0.027 kg, inertia diag(2.3951, 2.3951, 3.2347)e-5 kg m^2
  * rotors on an X at (+-0.0325, +-0.0325) m, 0.046 m from the centre
  * each motor is a first-order lag, tau = 0.02 s (dyntype filterexact): thrust = act,
    d act/dt = (ctrl - act) / tau, ctrl in [0, 0.18] N.  0.18 N is the thrust-upgrade figure
    (stock props give about 0.11 N); hover needs 0.066 N per motor, so thrust-to-weight is 2.7.
  * the gear's last entry is the propeller's reaction torque about the body z axis,
    0.006 m times the thrust, opposite to the rotor's spin.  Diagonal rotors spin the same
    way: 1 (front right) and 3 (back left) counter-clockwise seen from above, so their
    reaction torque is -z; 2 (back right) and 4 (front left) clockwise, +z.
  The tracking controller reads mass, inertia, rotor positions, gears, thrust range and
  motor time constant from the compiled model, so this file is their only source.
  The visual mesh is written by scripts/make_quadrotor_mesh.py.
-->
<mujoco model="quadrotor">
  <compiler angle="radian"/>

  <default>
    <default class="quadrotor">
      <site group="5" size="0.004"/>
      <general dyntype="filterexact" dynprm="0.02" gaintype="fixed" gainprm="1" biastype="none"
               ctrllimited="true" ctrlrange="0 0.18"/>
      <default class="visual">
        <geom type="mesh" group="2" contype="0" conaffinity="0" density="0"/>
      </default>
      <default class="collision">
        <geom type="box" group="3" density="0"/>
      </default>
    </default>
  </default>

  <asset>
    <material name="airframe" rgba="0.15 0.35 0.85 1"/>
    <mesh name="airframe" file="quadrotor.obj"/>
  </asset>

  <worldbody>
    <body name="quadrotor" childclass="quadrotor">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="0.027" diaginertia="2.3951e-5 2.3951e-5 3.2347e-5"/>
      <geom name="visual" class="visual" mesh="airframe" material="airframe"/>
      <geom name="collision" class="collision" size="0.055 0.055 0.008"/>
      <site name="rotor1" pos="0.0325 -0.0325 0"/>
      <site name="rotor2" pos="-0.0325 -0.0325 0"/>
      <site name="rotor3" pos="-0.0325 0.0325 0"/>
      <site name="rotor4" pos="0.0325 0.0325 0"/>
    </body>
  </worldbody>

  <actuator>
    <general name="motor1" class="quadrotor" site="rotor1" gear="0 0 1 0 0 -0.006"/>
    <general name="motor2" class="quadrotor" site="rotor2" gear="0 0 1 0 0 0.006"/>
    <general name="motor3" class="quadrotor" site="rotor3" gear="0 0 1 0 0 -0.006"/>
    <general name="motor4" class="quadrotor" site="rotor4" gear="0 0 1 0 0 0.006"/>
  </actuator>
</mujoco>
