<!-- The paper's scene for a viewer: the quadrotor hovering at its start, the sphere obstacle, a
     floor for orientation (vtol-mj composes its own scenes from scenario files; this one is for
     `python -m mujoco.viewer --mjcf models/scene.xml`). -->
<mujoco model="quadrotor scene">
  <include file="quadrotor.xml"/>

  <option timestep="0.002" integrator="RK4" gravity="0 0 -9.81"/>

  <statistic center="3.5 3.5 0.5" extent="6"/>

  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <global azimuth="-135" elevation="-25"/>
  </visual>

  <asset>
    <texture type="skybox" builtin="gradient" rgb1="0.3 0.5 0.7" rgb2="0 0 0" width="512" height="3072"/>
    <texture type="2d" name="groundplane" builtin="checker" mark="edge" rgb1="0.2 0.3 0.4" rgb2="0.1 0.2 0.3"
      markrgb="0.8 0.8 0.8" width="300" height="300"/>
    <material name="groundplane" texture="groundplane" texuniform="true" texrepeat="5 5" reflectance="0.2"/>
  </asset>

  <worldbody>
    <light name="sun" pos="0 0 20" dir="0 0 -1" directional="true"/>
    <geom name="floor" size="0 0 0.05" pos="0 0 -1" type="plane" material="groundplane"/>
    <geom name="obstacle" type="sphere" size="1" pos="3.5 3.5 1" rgba="0.85 0.3 0.2 0.6"/>
  </worldbody>

  <keyframe>
    <key name="start" qpos="7 7 1 1 0 0 0" ctrl="6.867 0 0 0"/>
  </keyframe>
</mujoco>
