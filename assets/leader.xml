<!--
  Leader: a mocap body that the simulation moves along x_r(t) exactly.  Visual only
  (contype = conaffinity = 0): nothing collides with it and no sensor sees it.
-->
<mujoco model="leader">
  <default>
    <default class="leader">
      <default class="visual">
        <geom type="sphere" group="2" contype="0" conaffinity="0" density="0"/>
      </default>
    </default>
  </default>

  <asset>
    <material name="leader" rgba="0.95 0.45 0.05 1"/>
  </asset>

  <worldbody>
    <body name="leader" mocap="true" childclass="leader">
      <geom name="visual" class="visual" size="0.06" material="leader"/>
    </body>
  </worldbody>
</mujoco>
