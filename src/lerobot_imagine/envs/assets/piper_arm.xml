<!--
  One AgileX PIPER arm in primitive geometry (capsules and boxes).

  Kinematic chain (body frames, joint axes and ranges, masses) follows the published
  PIPER model; collision capsules are fitted to its meshes.  Every hinge turns about its
  local z axis.  The two fingers slide symmetrically in the link6 frame and are coupled
  by an equality constraint, so the gripper is one actuator: 0 = closed, 0.035 = 70 mm
  open.

  Effort signal: bodies carry gravcomp="1" and every actuated joint sets
  actuatorgravcomp="true", so gravity compensation is produced *by the actuator*
  (as on the real arm, whose joint controllers hold the arm up).  The actuator force
  therefore contains the gravity holding torque plus the servo's PD term plus whatever
  contact forces the servo resists, and it is clamped at the joint's force limit.

  The scene builder attaches this file twice, with the prefixes "left_" and "right_".
-->
<mujoco model="piper_arm">
  <compiler angle="radian" autolimits="true"/>

  <default>
    <default class="piper">
      <joint armature="0.005" frictionloss="0.3" damping="0.5" actuatorgravcomp="true"/>
      <geom type="capsule" rgba="0.82 0.82 0.85 1" condim="3" friction="0.8 0.02 0.001"
            contype="1" conaffinity="1" group="0"/>
      <default class="big_joint">
        <joint actuatorfrcrange="-12 12"/>
        <position kp="150" kv="8" forcerange="-12 12"/>
      </default>
      <default class="mid_joint">
        <joint actuatorfrcrange="-8 8"/>
        <position kp="60" kv="3" forcerange="-8 8"/>
      </default>
      <default class="wrist_joint">
        <joint actuatorfrcrange="-4 4"/>
        <position kp="30" kv="1.5" forcerange="-4 4"/>
      </default>
      <default class="finger">
        <joint type="slide" range="0 0.035" armature="0.1" damping="5" frictionloss="0.5"
               actuatorfrcrange="-40 40"/>
        <geom type="box" rgba="0.15 0.15 0.17 1" condim="4" friction="1.5 0.05 0.002"
              solref="0.004 1" solimp="0.95 0.99 0.001"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="base_link" childclass="piper" gravcomp="1">
      <geom size="0.03577 0.02407" pos="-0.01074 0 0.03953" quat="0.53673 0.4609 0.46026 0.53633" mass="0.1625"/>
      <body name="link1" pos="0 0 0.123" quat="0.707105 0 0 -0.707108" gravcomp="1">
        <joint name="joint1" class="big_joint" range="-2.618 2.618"/>
        <geom size="0.02716 0.01829" pos="0.00101 -0.00019 -0.00563" quat="0.51914 0.4841 0.49951 0.49662" mass="0.0979"/>
        <body name="link2" quat="0.499998 0.5 -0.500002 -0.5" gravcomp="1">
          <joint name="joint2" class="big_joint" range="0 3.14"/>
          <geom size="0.03545 0.13666" pos="0.15218 -0.00041 0.00031" quat="0.48672 0.48382 0.51694 0.51167" mass="0.2909"/>
          <body name="link3" pos="0.28358 0.028726 0" quat="0.998726 0 0 0.0504536" gravcomp="1">
            <joint name="joint3" class="big_joint" range="-2.697 0"/>
            <geom size="0.02464 0.10243" pos="-0.07675 0.02843 0.00054" quat="0.56952 0.57274 0.41003 0.42367" mass="0.2908"/>
            <body name="link4" pos="-0.24221 0.068514 0" quat="0.544767 -0.544769 -0.450809 0.450808" gravcomp="1">
              <joint name="joint4" class="mid_joint" range="-1.832 1.832"/>
              <geom size="0.02389 0.01691" pos="0.00076 -0.00691 -0.00824" quat="0.95536 0.28717 -0.06124 0.03258" mass="0.1271"/>
              <body name="link5" quat="0.707105 0.707108 0 0" gravcomp="1">
                <joint name="joint5" class="wrist_joint" range="-1.22 1.22"/>
                <geom size="0.02243 0.03376" pos="0.00017 0.04353 -0.00464" quat="0.35192 0.54433 -0.63834 0.41519" mass="0.1447"/>
                <body name="link6" pos="0 0.091 0.0014165" quat="0 0 -0.707105 -0.707108" gravcomp="1">
                  <joint name="joint6" class="wrist_joint" range="-3.14 3.14"/>
                  <geom size="0.02641 0.02963" pos="-0.00032 0 0.03329" quat="0.0076 -0.00727 0.70707 0.70706" mass="1.2"/>
                  <!-- gripper palm, between the wrist capsule and the fingers -->
                  <geom type="box" size="0.02 0.045 0.012" pos="0 0 0.072" rgba="0.25 0.25 0.28 1" mass="0.001"/>
                  <!-- tool centre point: between the finger pads, 15 mm behind the tips -->
                  <site name="tcp" pos="0 0 0.12" size="0.004" rgba="1 0.2 0.2 1" group="3"/>
                  <camera name="wrist" pos="0.075 0 0.07" xyaxes="0 1 0 0.906 0 0.423" fovy="80"/>
                  <body name="finger_a" pos="0 0 0.135" gravcomp="1">
                    <joint name="gripper" class="finger" axis="0 -1 0"/>
                    <geom class="finger" size="0.012 0.0025 0.015" pos="0 -0.0025 -0.015" mass="0.0132"/>
                    <geom class="finger" size="0.015 0.0025 0.015" pos="0 -0.0025 -0.045" mass="0.0133"/>
                  </body>
                  <body name="finger_b" pos="0 0 0.135" gravcomp="1">
                    <joint name="gripper_mirror" class="finger" axis="0 1 0"/>
                    <geom class="finger" size="0.012 0.0025 0.015" pos="0 0.0025 -0.015" mass="0.0132"/>
                    <geom class="finger" size="0.015 0.0025 0.015" pos="0 0.0025 -0.045" mass="0.0133"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <contact>
    <exclude body1="base_link" body2="link1"/>
  </contact>

  <equality>
    <joint joint1="gripper_mirror" joint2="gripper" polycoef="0 1 0 0 0" solref="0.005 1"/>
  </equality>

  <actuator>
    <position name="joint1" joint="joint1" class="big_joint" ctrlrange="-2.618 2.618"/>
    <position name="joint2" joint="joint2" class="big_joint" ctrlrange="0 3.14"/>
    <position name="joint3" joint="joint3" class="big_joint" ctrlrange="-2.697 0"/>
    <position name="joint4" joint="joint4" class="mid_joint" ctrlrange="-1.832 1.832"/>
    <position name="joint5" joint="joint5" class="wrist_joint" ctrlrange="-1.22 1.22"/>
    <position name="joint6" joint="joint6" class="wrist_joint" ctrlrange="-3.14 3.14"/>
    <position name="gripper" joint="gripper" kp="3000" kv="60" forcerange="-40 40" ctrlrange="0 0.035"/>
  </actuator>
</mujoco>
