<!-- mbrl/BallPaddle-v0: a 3-DOF SCARA arm (shoulder and elbow about z, a vertical lift) carrying a
     horizontal paddle, and a free table-tennis-like ball. See envs/ball_paddle.py and
     /work/shared/specs/ball_paddle.md. The arm is defined first, so qpos[0:3] / qvel[0:3] are the
     arm's joints and qpos[3:10] / qvel[3:9] the ball's free joint.

     Bounce: MuJoCo has no restitution coefficient; the ball-paddle <pair> has its own spring-damper
     in the direct format solref = (-k, -b) = (-omega^2, -2 zeta omega), omega = 500 rad/s,
     zeta = -ln e / sqrt(pi^2 + ln^2 e) = 0.0517 for e = 0.85 (contact spans >= 6 physics steps of
     1 ms). The paddle has its own contype/conaffinity bit (2) so the automatic contact does not
     duplicate the pair. -->
<mujoco model="ball_paddle">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="implicitfast" cone="elliptic" gravity="0 0 -9.81"/>
  <visual>
    <global offwidth="640" offheight="480" azimuth="135" elevation="-25"/>
    <quality shadowsize="1024"/>
  </visual>
  <default>
    <geom contype="0" conaffinity="0" density="0"/>
    <joint armature="0.01" damping="0.05"/>
  </default>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.55 0.65 0.8" rgb2="0.1 0.1 0.15"
             width="64" height="64"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.85 0.85 0.85" rgb2="0.75 0.75 0.75"
             width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="8 8"/>
  </asset>
  <worldbody>
    <light pos="0.4 -0.4 2.5" dir="0 0 -1" diffuse="0.8 0.8 0.8"/>
    <geom name="floor" type="plane" size="2 2 0.05" material="grid" contype="1" conaffinity="1"/>
    <geom name="pedestal" type="cylinder" fromto="0 0 0 0 0 0.38" size="0.06" rgba="0.3 0.3 0.35 1"/>
    <body name="upper_arm" pos="0 0 0.40">
      <joint name="shoulder" type="hinge" axis="0 0 1" range="-2.6 2.6"/>
      <geom name="upper_arm" type="capsule" fromto="0 0 0 0.35 0 0" size="0.03" mass="2.0"
            rgba="0.35 0.45 0.7 1"/>
      <body name="forearm" pos="0.35 0 0">
        <joint name="elbow" type="hinge" axis="0 0 1" range="0.3 2.6"/>
        <geom name="forearm" type="capsule" fromto="0 0 0 0.30 0 0" size="0.025" mass="1.2"
              rgba="0.45 0.55 0.8 1"/>
        <body name="quill" pos="0.30 0 0">
          <joint name="lift" type="slide" axis="0 0 1" range="-0.2 0.2" damping="0.5"/>
          <geom name="quill" type="cylinder" fromto="0 0 -0.10 0 0 0.094" size="0.012" mass="0.3"
                rgba="0.6 0.6 0.6 1"/>
          <geom name="paddle" type="cylinder" pos="0 0 0.10" size="0.075 0.006" mass="0.12"
                contype="2" conaffinity="2" rgba="0.8 0.2 0.2 1"/>
          <site name="paddle_top" pos="0 0 0.106" size="0.005" rgba="1 1 1 1"/>
        </body>
      </body>
    </body>
    <body name="ball" pos="0.4756 -0.034 0.8">
      <freejoint name="ball"/>
      <geom name="ball" type="sphere" size="0.02" mass="0.0027" shellinertia="true"
            contype="1" conaffinity="1" rgba="0.95 0.95 0.95 1"/>
    </body>
  </worldbody>
  <contact>
    <pair name="ball_paddle" geom1="paddle" geom2="ball" condim="3" friction="0.6 0.6 0.005 0.0001 0.0001"
          solref="-250000 -51.7" solimp="0.99 0.99 0.001" solreffriction="0 -400"/>
  </contact>
  <actuator>
    <motor name="shoulder" joint="shoulder" gear="40" ctrlrange="-1 1"/>
    <motor name="elbow" joint="elbow" gear="20" ctrlrange="-1 1"/>
    <motor name="lift" joint="lift" gear="60" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
