<!-- vtol-mj quadrotor: X frame, thrust along body z and body torques at the centre of mass.
     The numbers here are the `paper` preset (vtol_mj/sim/identify.py identifies them from the
     compiled model: m = 0.7 kg, Ix = Iy = Iz = 1.241 kg m^2 as printed by Ali, Hashim, Shen, ACC 2024;
     arm length d = 0.3 m = the torque gears; thrust up to 4 m g; rotor radius 0.12 m).
     The scene composer writes other presets into <inertial>, the arm and rotor geoms (collision
     and visual twins alike), the torque gears and the control ranges. See models/README.md. -->
<mujoco model="quadrotor">
  <compiler angle="radian" autolimits="true" inertiafromgeom="false"/>

  <default>
    <default class="quadrotor">
      <geom density="0"/>
      <default class="visual">
        <geom group="2" contype="0" conaffinity="0" rgba="0.25 0.3 0.35 1"/>
        <default class="visual_rotor">
          <geom type="cylinder" size="0.12 0.005" rgba="0.6 0.6 0.65 0.6"/>
        </default>
        <default class="visual_arm">
          <geom type="capsule" size="0.012" rgba="0.15 0.15 0.15 1"/>
        </default>
      </default>
      <default class="collision">
        <geom group="3" contype="1" conaffinity="1"/>
        <default class="rotor">
          <geom type="cylinder" size="0.12 0.005"/>
        </default>
        <default class="arm">
          <geom type="capsule" size="0.012"/>
        </default>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="base" childclass="quadrotor">
      <freejoint name="root"/>
      <!-- Explicit inertia of the preset; the geoms carry no mass. -->
      <inertial pos="0 0 0" mass="0.7" diaginertia="1.241 1.241 1.241"/>
      <site name="com" pos="0 0 0" size="0.01"/>
      <geom name="hull" class="collision" type="box" size="0.08 0.06 0.035"/>
      <geom name="arm_fl" class="arm" fromto="0 0 0  0.212132 0.212132 0"/>
      <geom name="arm_rl" class="arm" fromto="0 0 0 -0.212132 0.212132 0"/>
      <geom name="arm_rr" class="arm" fromto="0 0 0 -0.212132 -0.212132 0"/>
      <geom name="arm_fr" class="arm" fromto="0 0 0  0.212132 -0.212132 0"/>
      <geom name="rotor_fl" class="rotor" pos=" 0.212132  0.212132 0.02"/>
      <geom name="rotor_rl" class="rotor" pos="-0.212132  0.212132 0.02"/>
      <geom name="rotor_rr" class="rotor" pos="-0.212132 -0.212132 0.02"/>
      <geom name="rotor_fr" class="rotor" pos=" 0.212132 -0.212132 0.02"/>
      <!-- Visual twins of the collision geoms (what a viewer shows), and the nose. -->
      <geom name="hull_visual" class="visual" type="box" size="0.08 0.06 0.035"/>
      <geom name="arm_fl_visual" class="visual_arm" fromto="0 0 0  0.212132 0.212132 0"/>
      <geom name="arm_rl_visual" class="visual_arm" fromto="0 0 0 -0.212132 0.212132 0"/>
      <geom name="arm_rr_visual" class="visual_arm" fromto="0 0 0 -0.212132 -0.212132 0"/>
      <geom name="arm_fr_visual" class="visual_arm" fromto="0 0 0  0.212132 -0.212132 0"/>
      <geom name="rotor_fl_visual" class="visual_rotor" pos=" 0.212132  0.212132 0.02"/>
      <geom name="rotor_rl_visual" class="visual_rotor" pos="-0.212132  0.212132 0.02"/>
      <geom name="rotor_rr_visual" class="visual_rotor" pos="-0.212132 -0.212132 0.02"/>
      <geom name="rotor_fr_visual" class="visual_rotor" pos=" 0.212132 -0.212132 0.02"/>
      <geom name="nose" class="visual" type="sphere" size="0.02" pos="0.1 0 0" rgba="0.9 0.2 0.1 1"/>
    </body>
  </worldbody>

  <!-- u1: total thrust [N] along body z. u2..u4: torque about body x, y, z is d * u_i,
       so gear = d (the arm length) and ctrl u_i is in newtons, as in the paper. -->
  <actuator>
    <general name="thrust" site="com" gear="0 0 1 0 0 0" ctrlrange="0 27.468"/>
    <general name="roll" site="com" gear="0 0 0 0.3 0 0" ctrlrange="-100 100"/>
    <general name="pitch" site="com" gear="0 0 0 0 0.3 0" ctrlrange="-100 100"/>
    <general name="yaw" site="com" gear="0 0 0 0 0 0.3" ctrlrange="-100 100"/>
  </actuator>

  <keyframe>
    <key name="hover" qpos="0 0 0 1 0 0 0" ctrl="6.867 0 0 0"/>
  </keyframe>
</mujoco>
