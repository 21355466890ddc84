<!-- A small hand-written biped for robots.import_mjcf: position servos, a 2 ms timestep, no
     floor, no keyframe, unnamed foot geoms, 6-DoF legs (flat feet) and one-joint arms. -->
<mujoco model="small_biped">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002"/>

  <default>
    <joint armature="0.01" damping="0.2" frictionloss="0.05"/>
    <geom rgba="0.6 0.6 0.65 1"/>
    <default class="hip">
      <joint actuatorfrcrange="-40 40"/>
      <position kp="200" kv="4"/>
    </default>
    <default class="knee">
      <joint actuatorfrcrange="-60 60" range="0 2.2"/>
      <position kp="200" kv="4"/>
    </default>
    <default class="ankle">
      <joint actuatorfrcrange="-25 25"/>
      <position kp="100" kv="2"/>
    </default>
    <default class="arm">
      <joint actuatorfrcrange="-10 10" range="-1.5 1.5"/>
      <position kp="20" kv="1"/>
    </default>
  </default>

  <worldbody>
    <body name="pelvis" pos="0 0 0.9">
      <freejoint name="root"/>
      <geom type="box" size="0.06 0.1 0.04" mass="3"/>
      <body name="torso" pos="0 0 0.05">
        <geom type="box" size="0.06 0.1 0.12" pos="0 0 0.12" mass="5"/>
        <geom type="sphere" size="0.06" pos="0 0 0.3" mass="0.5"/>
        <body name="left_arm" pos="0 0.13 0.2">
          <joint name="left_shoulder" class="arm" axis="0 1 0"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.25" size="0.025" mass="0.5"/>
        </body>
        <body name="right_arm" pos="0 -0.13 0.2">
          <joint name="right_shoulder" class="arm" axis="0 1 0"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.25" size="0.025" mass="0.5"/>
        </body>
      </body>
      <body name="left_hip" pos="0 0.08 -0.05">
        <joint name="left_hip_yaw" class="hip" axis="0 0 1" range="-0.5 0.5"/>
        <geom type="sphere" size="0.03" mass="0.3"/>
        <body name="left_hip_roll_link">
          <joint name="left_hip_roll" class="hip" axis="1 0 0" range="-0.4 0.5"/>
          <geom type="sphere" size="0.03" mass="0.3"/>
          <body name="left_thigh">
            <joint name="left_hip_pitch" class="hip" axis="0 1 0" range="-1.8 0.8"/>
            <geom type="capsule" fromto="0 0 0 0 0 -0.25" size="0.03" mass="1.2"/>
            <body name="left_shank" pos="0 0 -0.25">
              <joint name="left_knee" class="knee" axis="0 1 0"/>
              <geom type="capsule" fromto="0 0 0 0 0 -0.25" size="0.025" mass="0.6"/>
              <body name="left_ankle" pos="0 0 -0.25">
                <joint name="left_ankle_pitch" class="ankle" axis="0 1 0" range="-1 0.8"/>
                <geom type="sphere" size="0.02" mass="0.1"/>
                <body name="left_foot">
                  <joint name="left_ankle_roll" class="ankle" axis="1 0 0" range="-0.4 0.4"/>
                  <geom type="box" size="0.09 0.04 0.012" pos="0.02 0 -0.035" mass="0.4"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
      <body name="right_hip" pos="0 -0.08 -0.05">
        <joint name="right_hip_yaw" class="hip" axis="0 0 1" range="-0.5 0.5"/>
        <geom type="sphere" size="0.03" mass="0.3"/>
        <body name="right_hip_roll_link">
          <joint name="right_hip_roll" class="hip" axis="1 0 0" range="-0.5 0.4"/>
          <geom type="sphere" size="0.03" mass="0.3"/>
          <body name="right_thigh">
            <joint name="right_hip_pitch" class="hip" axis="0 1 0" range="-1.8 0.8"/>
            <geom type="capsule" fromto="0 0 0 0 0 -0.25" size="0.03" mass="1.2"/>
            <body name="right_shank" pos="0 0 -0.25">
              <joint name="right_knee" class="knee" axis="0 1 0"/>
              <geom type="capsule" fromto="0 0 0 0 0 -0.25" size="0.025" mass="0.6"/>
              <body name="right_ankle" pos="0 0 -0.25">
                <joint name="right_ankle_pitch" class="ankle" axis="0 1 0" range="-1 0.8"/>
                <geom type="sphere" size="0.02" mass="0.1"/>
                <body name="right_foot">
                  <joint name="right_ankle_roll" class="ankle" axis="1 0 0" range="-0.4 0.4"/>
                  <geom type="box" size="0.09 0.04 0.012" pos="0.02 0 -0.035" mass="0.4"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <position name="left_shoulder" joint="left_shoulder" class="arm"/>
    <position name="right_shoulder" joint="right_shoulder" class="arm"/>
    <position name="left_hip_yaw" joint="left_hip_yaw" class="hip"/>
    <position name="left_hip_roll" joint="left_hip_roll" class="hip"/>
    <position name="left_hip_pitch" joint="left_hip_pitch" class="hip"/>
    <position name="left_knee" joint="left_knee" class="knee"/>
    <position name="left_ankle_pitch" joint="left_ankle_pitch" class="ankle"/>
    <position name="left_ankle_roll" joint="left_ankle_roll" class="ankle"/>
    <position name="right_hip_yaw" joint="right_hip_yaw" class="hip"/>
    <position name="right_hip_roll" joint="right_hip_roll" class="hip"/>
    <position name="right_hip_pitch" joint="right_hip_pitch" class="hip"/>
    <position name="right_knee" joint="right_knee" class="knee"/>
    <position name="right_ankle_pitch" joint="right_ankle_pitch" class="ankle"/>
    <position name="right_ankle_roll" joint="right_ankle_roll" class="ankle"/>
  </actuator>
</mujoco>
