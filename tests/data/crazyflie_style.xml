<!-- A quadrotor written the way MuJoCo Menagerie writes bitcraze_crazyflie_2 (cf2.xml): the body sits at
     pos="0 0 0.1" in its file, an explicit <inertial> at the body origin with the Crazyflie 2's mass and
     inertia, a thrust motor and three moment motors on one site, RK4 and air drag in <option>. The
     collision meshes are replaced by boxes (the hull and the four motor pods), so the file needs no asset.
     Written for vtol-mj's tests; the torque ranges are wider than cf2.xml's 1e-5 N m, so that it can fly
     the paper's task. -->
<mujoco model="crazyflie-style quadrotor">
  <option integrator="RK4" density="1.225" viscosity="1.8e-5"/>
  <compiler inertiafromgeom="false" autolimits="true"/>

  <default>
    <default class="visual">
      <geom group="2" type="box" contype="0" conaffinity="0"/>
    </default>
    <default class="collision">
      <geom group="3" type="box"/>
    </default>
  </default>

  <worldbody>
    <body name="cf2" pos="0 0 0.1">
      <freejoint/>
      <inertial pos="0 0 0" mass="0.027" diaginertia="2.3951e-5 2.3951e-5 3.2347e-5"/>
      <geom class="visual" size=".015 .015 .008"/>
      <geom class="collision" size=".016 .016 .009" pos="0 0 .002"/>
      <geom class="collision" size=".006 .006 .012" pos=".0325 .0325 .004"/>
      <geom class="collision" size=".006 .006 .012" pos="-.0325 .0325 .004"/>
      <geom class="collision" size=".006 .006 .012" pos="-.0325 -.0325 .004"/>
      <geom class="collision" size=".006 .006 .012" pos=".0325 -.0325 .004"/>
      <site name="actuation" type="sphere" size="0.001" pos="0 0 0"/>
    </body>
  </worldbody>

  <actuator>
    <motor ctrlrange="0 0.35" gear="0 0 1 0 0 0" site="actuation" name="body_thrust"/>
    <motor ctrlrange="-0.001 0.001" gear="0 0 0 -1 0 0" site="actuation" name="x_moment"/>
    <motor ctrlrange="-0.001 0.001" gear="0 0 0 0 -1 0" site="actuation" name="y_moment"/>
    <motor ctrlrange="-0.001 0.001" gear="0 0 0 0 0 -1" site="actuation" name="z_moment"/>
  </actuator>

  <keyframe>
    <key name="hover" qpos="0 0 0.3 1 0 0 0" ctrl="0.26487 0.0 0.0 0.0"/>
  </keyframe>
</mujoco>
