<!--
  skyline-gimbal: two-axis (roll, pitch) camera gimbal on a scripted vehicle base.
  Robot file in the MuJoCo Menagerie style; skyline_sim/scene.xml (or terrain.py) includes it.

  Servo model: ROBOTIS XM430-W350 at 12 V (e-Manual): stall torque 4.1 N·m, no-load speed
  46 rpm (4.8 rad/s), gear ratio 353.5:1. forcerange = stall torque; kv = stall torque /
  no-load speed (back-EMF damping, 0.85 N·m·s/rad); kp = default Position P gain 800
  (KPP = 800/128 PWM per pulse, 885 PWM = stall) ≈ 20 N·m/rad; armature = reflected rotor
  inertia ≈ 0.012 kg·m²; damping = gear-train viscous loss.

  Frames: the vehicle, roll_link and pitch_link bodies are FLU (x forward, y left, z up).
  The IMU site sits on the pitch link at the intersection of both axes, axes on FLU.
  MuJoCo cameras look along their −z with +y up: xyaxes "0 -1 0 0 0 1" puts the optical
  axis on body +x.
-->
<mujoco model="skyline_gimbal">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="implicitfast" gravity="0 0 -9.80665"/>

  <default>
    <default class="gimbal">
      <joint type="hinge" range="-0.785398 0.785398" damping="0.05" armature="0.012"/>
      <position kp="20" kv="0.85" forcerange="-4.1 4.1" ctrlrange="-0.785398 0.785398"/>
      <default class="visual">
        <geom type="box" contype="0" conaffinity="0" group="2" density="0"/>
      </default>
      <default class="collision">
        <geom type="box" group="3" contype="0" conaffinity="0" density="0"/>
      </default>
    </default>
    <default class="vehicle">
      <joint damping="0" armature="0" limited="false"/>
    </default>
  </default>

  <worldbody>
    <!-- Vehicle base: 3 slides (ENU) then yaw, pitch, roll hinges, so its attitude is
         Rz(yaw)·Ry(pitch)·Rx(roll). Driven by stiff PD actuators with velocity and
         acceleration feed-forward (skyline_sim/physics.py), so the IMU feels real accelerations. -->
    <body name="vehicle" gravcomp="1">
      <inertial pos="0 0 0" mass="2.0" diaginertia="0.05 0.05 0.05"/>
      <joint name="veh_x" class="vehicle" type="slide" axis="1 0 0"/>
      <joint name="veh_y" class="vehicle" type="slide" axis="0 1 0"/>
      <joint name="veh_z" class="vehicle" type="slide" axis="0 0 1"/>
      <joint name="veh_yaw" class="vehicle" type="hinge" axis="0 0 1"/>
      <joint name="veh_pitch" class="vehicle" type="hinge" axis="0 1 0"/>
      <joint name="veh_roll" class="vehicle" type="hinge" axis="1 0 0"/>
      <site name="vehicle" size="0.01"/>
      <body name="roll_link" childclass="gimbal" pos="0 0 0">
        <inertial pos="0 0 -0.01" mass="0.10" diaginertia="1.2e-4 1.0e-4 0.6e-4"/>
        <joint name="roll" axis="1 0 0"/>
        <geom class="visual" size="0.01 0.04 0.005" pos="-0.03 0 0.03" rgba="0.2 0.2 0.2 1"/>
        <body name="pitch_link" pos="0 0 0">
          <inertial pos="0.005 0 0" mass="0.12" diaginertia="2.5e-5 3.0e-5 3.0e-5"/>
          <joint name="pitch" axis="0 1 0"/>
          <geom class="visual" size="0.015 0.02 0.015" pos="-0.02 0 0" rgba="0.1 0.1 0.1 1"/>
          <geom class="collision" size="0.015 0.02 0.015" pos="-0.02 0 0"/>
          <site name="imu" pos="0 0 0" size="0.005"/>
          <camera name="cam" pos="0.02 0 0" xyaxes="0 -1 0 0 0 1" fovy="48.8"/>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <position name="roll" joint="roll" class="gimbal"/>
    <position name="pitch" joint="pitch" class="gimbal"/>
    <!-- Vehicle PD: force = kp (ctrl − q) − kv q̇; physics.py sets
         ctrl = q_ref + (kv q̇_ref + m q̈_ref)/kp. Bandwidth ≈ 15 Hz. -->
    <general name="veh_x" joint="veh_x" biastype="affine" gainprm="50000" biasprm="0 -50000 -1000"/>
    <general name="veh_y" joint="veh_y" biastype="affine" gainprm="50000" biasprm="0 -50000 -1000"/>
    <general name="veh_z" joint="veh_z" biastype="affine" gainprm="50000" biasprm="0 -50000 -1000"/>
    <general name="veh_yaw" joint="veh_yaw" biastype="affine" gainprm="1000" biasprm="0 -1000 -20"/>
    <general name="veh_pitch" joint="veh_pitch" biastype="affine" gainprm="1000" biasprm="0 -1000 -20"/>
    <general name="veh_roll" joint="veh_roll" biastype="affine" gainprm="1000" biasprm="0 -1000 -20"/>
  </actuator>

  <sensor>
    <gyro name="imu_gyro" site="imu"/>
    <!-- MuJoCo's accelerometer (and framelinacc) come from cacc; on this slide + hinge
         chain they disagree with the differentiated site trajectory by an ω×v term
         (1.6 m/s² at 25 m/s and 8 °/s, measured). skyline_sim/physics.py therefore takes the
         specific force from the finite difference of imu_vel; imu_accel is kept for
         comparison and static checks. -->
    <accelerometer name="imu_accel" site="imu"/>
    <framequat name="imu_quat" objtype="site" objname="imu"/>
    <framequat name="vehicle_quat" objtype="site" objname="vehicle"/>
    <framepos name="imu_pos" objtype="site" objname="imu"/>
    <framelinvel name="imu_vel" objtype="site" objname="imu"/>
    <jointpos name="roll_pos" joint="roll"/>
    <jointpos name="pitch_pos" joint="pitch"/>
    <jointvel name="roll_vel" joint="roll"/>
    <jointvel name="pitch_vel" joint="pitch"/>
  </sensor>

  <keyframe>
    <key name="home" qpos="0 0 0 0 0 0 0 0" ctrl="0 0 0 0 0 0 0 0"/>
  </keyframe>
</mujoco>
