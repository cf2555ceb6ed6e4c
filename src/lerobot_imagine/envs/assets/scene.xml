<!--
  The workcell shared by every task: floor, a 1.2 m x 0.8 m table whose top is the
  plane z = 0, lights without shadows (shadow maps dominate software rendering cost)
  and the fixed top camera.  The scene builder attaches two PIPER arms at the mounts
  below and each task adds its own objects.
-->
<mujoco model="piper_workcell">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.0016666666666666668" integrator="implicitfast" cone="elliptic"
          impratio="10" gravity="0 0 -9.81"/>
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <global offwidth="640" offheight="480"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.4 0.4 0.4" specular="0 0 0"/>
  </visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.33 0.35 0.38" rgb2="0.28 0.3 0.33"
             width="256" height="256"/>
    <material name="floor" texture="grid" texrepeat="6 6"/>
    <material name="table" rgba="0.62 0.52 0.40 1"/>
  </asset>
  <worldbody>
    <light name="key" pos="0.3 0 1.6" dir="0 0 -1" diffuse="0.6 0.6 0.6" castshadow="false"/>
    <geom name="floor" type="plane" size="2 2 0.05" pos="0 0 -0.75" material="floor"/>
    <body name="table">
      <geom name="table_top" type="box" size="0.6 0.4 0.02" pos="0.25 0 -0.02" material="table"
            friction="0.6 0.01 0.001"/>
      <geom name="table_leg" type="box" size="0.05 0.05 0.36" pos="0.25 0 -0.40" material="table"
            contype="0" conaffinity="0"/>
    </body>
    <frame name="left_mount" pos="0 0.22 0"/>
    <frame name="right_mount" pos="0 -0.22 0"/>
    <camera name="top" pos="0.2 0 0.7" xyaxes="0 -1 0 0.986 0 0.169" fovy="52"/>
    <camera name="overview" pos="0.75 -0.45 0.45" xyaxes="0.6 0.8 0 -0.4 0.3 0.866" fovy="45"/>
  </worldbody>
</mujoco>
