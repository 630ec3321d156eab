<!-- vtol-mj x4: an X-configuration quadrotor with four rotor motors, in MuJoCo Menagerie's
     conventions (a free body, collision and visual geom classes, motors on rotor sites with
     gear="0 0 1 0 0 +-k", per-rotor ctrlrange, a hover keyframe). Its mass and inertia come from
     the parts' masses and shapes (MuJoCo computes them from the collision geoms); the battery,
     camera and radio sit off the frame's centre, so the centre of mass is offset from the body
     origin and the principal axes are rotated from the body axes. Where every number comes from:
     models/README.md. -->
<mujoco model="x4">
  <compiler angle="radian" autolimits="true"/>

  <default>
    <default class="x4">
      <geom mass="0"/>
      <motor ctrlrange="0 5"/>
      <site group="5" size="0.005"/>
      <default class="visual">
        <geom group="2" contype="0" conaffinity="0" rgba="0.25 0.3 0.35 1"/>
        <default class="visual_arm">
          <geom type="capsule" size="0.01" rgba="0.15 0.15 0.15 1"/>
        </default>
        <default class="visual_motor">
          <geom type="cylinder" size="0.018 0.0075" rgba="0.5 0.5 0.55 1"/>
        </default>
        <default class="visual_rotor">
          <geom type="cylinder" size="0.1 0.004" rgba="0.6 0.6 0.65 0.6"/>
        </default>
      </default>
      <default class="collision">
        <geom group="3"/>
        <default class="arm">
          <geom type="capsule" size="0.01" mass="0.02"/>
        </default>
        <default class="motor">
          <geom type="cylinder" size="0.018 0.0075" mass="0.05"/>
        </default>
        <default class="rotor">
          <geom type="cylinder" size="0.1 0.004" mass="0.01"/>
        </default>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="x4" childclass="x4">
      <freejoint name="root"/>
      <geom name="hull" class="collision" type="box" size="0.08 0.05 0.025" mass="0.3"/>
      <geom name="battery" class="collision" type="box" size="0.06 0.025 0.015" pos="-0.02 0 -0.04" mass="0.2"/>
      <geom name="camera" class="collision" type="sphere" size="0.025" pos="0.12 0 -0.05" mass="0.1"/>
      <geom name="radio" class="collision" type="box" size="0.02 0.015 0.01" pos="-0.05 0.04 0.035" mass="0.03"/>
      <geom name="arm_fl" class="arm" fromto="0 0 0 0.13 0.13 0"/>
      <geom name="motor_fl" class="motor" pos="0.13 0.13 0.01"/>
      <geom name="rotor_fl" class="rotor" pos="0.13 0.13 0.025"/>
      <geom name="arm_rl" class="arm" fromto="0 0 0 -0.13 0.13 0"/>
      <geom name="motor_rl" class="motor" pos="-0.13 0.13 0.01"/>
      <geom name="rotor_rl" class="rotor" pos="-0.13 0.13 0.025"/>
      <geom name="arm_rr" class="arm" fromto="0 0 0 -0.13 -0.13 0"/>
      <geom name="motor_rr" class="motor" pos="-0.13 -0.13 0.01"/>
      <geom name="rotor_rr" class="rotor" pos="-0.13 -0.13 0.025"/>
      <geom name="arm_fr" class="arm" fromto="0 0 0 0.13 -0.13 0"/>
      <geom name="motor_fr" class="motor" pos="0.13 -0.13 0.01"/>
      <geom name="rotor_fr" class="rotor" pos="0.13 -0.13 0.025"/>
      <!-- Visual twins of the collision geoms (what a viewer shows), and the nose. -->
      <geom name="hull_visual" class="visual" type="box" size="0.08 0.05 0.025"/>
      <geom name="battery_visual" class="visual" type="box" size="0.06 0.025 0.015" pos="-0.02 0 -0.04"
        rgba="0.2 0.2 0.6 1"/>
      <geom name="camera_visual" class="visual" type="sphere" size="0.025" pos="0.12 0 -0.05" rgba="0.1 0.1 0.1 1"/>
      <geom name="radio_visual" class="visual" type="box" size="0.02 0.015 0.01" pos="-0.05 0.04 0.035"
        rgba="0.2 0.6 0.2 1"/>
      <geom name="arm_fl_visual" class="visual_arm" fromto="0 0 0 0.13 0.13 0"/>
      <geom name="motor_fl_visual" class="visual_motor" pos="0.13 0.13 0.01"/>
      <geom name="rotor_fl_visual" class="visual_rotor" pos="0.13 0.13 0.025"/>
      <geom name="arm_rl_visual" class="visual_arm" fromto="0 0 0 -0.13 0.13 0"/>
      <geom name="motor_rl_visual" class="visual_motor" pos="-0.13 0.13 0.01"/>
      <geom name="rotor_rl_visual" class="visual_rotor" pos="-0.13 0.13 0.025"/>
      <geom name="arm_rr_visual" class="visual_arm" fromto="0 0 0 -0.13 -0.13 0"/>
      <geom name="motor_rr_visual" class="visual_motor" pos="-0.13 -0.13 0.01"/>
      <geom name="rotor_rr_visual" class="visual_rotor" pos="-0.13 -0.13 0.025"/>
      <geom name="arm_fr_visual" class="visual_arm" fromto="0 0 0 0.13 -0.13 0"/>
      <geom name="motor_fr_visual" class="visual_motor" pos="0.13 -0.13 0.01"/>
      <geom name="rotor_fr_visual" class="visual_rotor" pos="0.13 -0.13 0.025"/>
      <site name="thrust_fl" pos="0.13 0.13 0.025"/>
      <site name="thrust_rl" pos="-0.13 0.13 0.025"/>
      <site name="thrust_rr" pos="-0.13 -0.13 0.025"/>
      <site name="thrust_fr" pos="0.13 -0.13 0.025"/>
    </body>
  </worldbody>

  <!-- Thrust along body z at each rotor, up to 5 N; the rotor's drag torque about body z is
       k = 0.016 m times its thrust, against its spin (fl, rr counter-clockwise seen from above:
       -k; rl, fr clockwise: +k; diagonal pairs spin alike). -->
  <actuator>
    <motor name="thrust_fl" class="x4" site="thrust_fl" gear="0 0 1 0 0 -0.016"/>
    <motor name="thrust_rl" class="x4" site="thrust_rl" gear="0 0 1 0 0 0.016"/>
    <motor name="thrust_rr" class="x4" site="thrust_rr" gear="0 0 1 0 0 -0.016"/>
    <motor name="thrust_fr" class="x4" site="thrust_fr" gear="0 0 1 0 0 0.016"/>
  </actuator>

  <keyframe>
    <key name="hover" qpos="0 0 0 1 0 0 0" ctrl="2.47514 2.22989 2.18461 2.42986"/>
  </keyframe>
</mujoco>
