<!-- A quadrotor written the way MuJoCo Menagerie writes its vehicles (skydio_x2, bitcraze_crazyflie_2):
     a free body whose origin is not its centre of mass, mass from the collision geoms (so the
     principal axes are rotated from the body axes: the front rotors sit higher than the rear ones),
     four motor actuators on rotor sites with gear="0 0 1 0 0 +-k", per-rotor ctrlrange, air drag from
     <option density viscosity>, its own timestep, a camera, a targeted light, sensors and a hover
     keyframe. Written for vtol-mj's tests (not a real vehicle's numbers); it must fly unedited. -->
<mujoco model="menagerie-style quadrotor">
  <compiler autolimits="true"/>

  <option timestep="0.01" density="1.225" viscosity="1.8e-5"/>

  <default>
    <default class="quad">
      <geom mass="0"/>
      <motor ctrlrange="0 10"/>
      <default class="visual">
        <geom group="2" contype="0" conaffinity="0"/>
      </default>
      <default class="collision">
        <geom group="3" type="box"/>
        <default class="rotor">
          <geom type="ellipsoid" size=".12 .12 .01"/>
        </default>
      </default>
      <site group="5"/>
    </default>
  </default>

  <worldbody>
    <light name="spotlight" mode="targetbodycom" target="quad" pos="0 -1 2"/>
    <body name="quad" pos="0 0 0.05" childclass="quad">
      <freejoint/>
      <camera name="track" pos="-1 0 .5" xyaxes="0 -1 0 1 0 2" mode="trackcom"/>
      <site name="imu" pos="0 0 .02"/>
      <geom class="collision" size=".07 .03 .025" pos=".03 0 .02" mass=".4"/>
      <geom class="collision" size=".05 .03 .02" pos="-.06 0 .05" mass=".2"/>
      <geom class="collision" size=".02 .015 .01" pos="-.12 .01 .05" quat="1 0 0 1" mass=".05"/>
      <geom name="rotor1" class="rotor" pos="-.13 -.17 .04" mass=".12"/>
      <geom name="rotor2" class="rotor" pos="-.13 .17 .04" mass=".12"/>
      <geom name="rotor3" class="rotor" pos=".13 .17 .07" mass=".12"/>
      <geom name="rotor4" class="rotor" pos=".13 -.17 .07" mass=".12"/>
      <geom class="visual" type="ellipsoid" size=".15 .04 .03" pos="0 0 .03" rgba=".3 .3 .35 1"/>
      <site name="thrust1" pos="-.13 -.17 .04"/>
      <site name="thrust2" pos="-.13 .17 .04"/>
      <site name="thrust3" pos=".13 .17 .07"/>
      <site name="thrust4" pos=".13 -.17 .07"/>
    </body>
  </worldbody>

  <actuator>
    <motor class="quad" name="thrust1" site="thrust1" gear="0 0 1 0 0 -.02"/>
    <motor class="quad" name="thrust2" site="thrust2" gear="0 0 1 0 0 .02"/>
    <motor class="quad" name="thrust3" site="thrust3" gear="0 0 1 0 0 -.02"/>
    <motor class="quad" name="thrust4" site="thrust4" gear="0 0 1 0 0 .02"/>
  </actuator>

  <keyframe>
    <key name="hover" qpos="0 0 .3 1 0 0 0" ctrl="2.75 2.75 2.75 2.75"/>
  </keyframe>

  <sensor>
    <gyro name="body_gyro" site="imu"/>
    <accelerometer name="body_linacc" site="imu"/>
    <framequat name="body_quat" objtype="site" objname="imu"/>
  </sensor>
</mujoco>
