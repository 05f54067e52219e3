<!--
  The arena every scene is built in: a floor, lights and cameras, nothing agent-specific.
  saar_mj.sim.scene.build_spec attaches the agents, sets the floor's contact bits and moves the
  frame "stage" to the scene's state origin, so the cameras inside it look at the leaders' hull
  centre wherever the scene puts it.  "swarm" frames a ball of about 4.5 m radius around that
  centre (followers reach about 4 m from it after the attack onset); "close" frames the hull.
-->
<mujoco model="arena">
  <visual>
    <global offwidth="1920" offheight="1080"/>
    <quality shadowsize="4096"/>
    <headlight ambient="0.3 0.3 0.3" diffuse="0.5 0.5 0.5" specular="0 0 0"/>
  </visual>

  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.55 0.7 0.9" rgb2="0.95 0.97 1"
             width="512" height="512"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.82 0.84 0.86" rgb2="0.7 0.72 0.75"
             width="512" height="512" mark="edge" markrgb="0.6 0.6 0.62"/>
    <material name="grid" texture="grid" texrepeat="1 1" texuniform="true" reflectance="0.05"/>
  </asset>

  <worldbody>
    <light name="sun" pos="0 0 30" dir="0 0 -1" directional="true" diffuse="0.6 0.6 0.6"/>
    <geom name="floor" type="plane" size="0 0 0.05" material="grid"/>
    <frame name="stage">
      <camera name="swarm" pos="9 -9 4" xyaxes="0.7071 0.7071 0 -0.212 0.212 0.954" fovy="45"/>
      <camera name="close" pos="0 -5.5 1.5" xyaxes="1 0 0 0 0.2631 0.9648" fovy="45"/>
      <camera name="top" pos="0 0 12" xyaxes="1 0 0 0 1 0" fovy="45"/>
    </frame>
  </worldbody>
</mujoco>
