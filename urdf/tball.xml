<!-- T-ball scene (Peters & Schaal 2007, Fig. 3): the parts of the scene that are not the robot.
     MJCF cannot <include> a URDF, so mpskills.sim.tball.build_tball_model assembles the scene with mujoco.MjSpec:
     this file is the root spec, urdf/arm7.urdf is attached at the world origin, and the body "bat" below is moved
     onto the arm's tool flange "ee_link" (bat axis = flange z axis = forearm axis).
     Contacts only where they matter (contype/conaffinity bit 2): ball-bat and ball-tee. The arm's own geoms, the
     ground and the tee-bat pair do not collide; the ball falls through the ground, and its landing point is
     predicted ballistically (the ball is in free flight once it has left bat and tee).
     The tee is a mocap body, so each simulation of a batch can have its own tee position (mocap_pos is per-MjData):
     the start-perturbation distribution of the task moves it. -->
<mujoco model="tball">
  <option timestep="0.002" gravity="0 0 -9.81"/>
  <visual>
    <global offwidth="640" offheight="480"/>
  </visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" width="256" height="256" rgb1="0.82 0.84 0.78" rgb2="0.7 0.74 0.66"/>
    <material name="grid" texture="grid" texrepeat="8 8"/>
  </asset>
  <worldbody>
    <light name="sun" pos="0 0 5" dir="0 0 -1" directional="true"/>
    <camera name="side" pos="3.2 -1.2 1.5" xyaxes="0.35 0.94 0 -0.25 0.09 0.96"/>
    <geom name="ground" type="plane" size="6 6 0.1" material="grid" contype="0" conaffinity="0"/>
    <!-- the target direction (+y) as a line on the ground -->
    <geom name="target_line" type="box" pos="1.25 2.5 0.001" size="0.01 2.5 0.001" rgba="0.2 0.6 0.2 1"
          contype="0" conaffinity="0"/>
    <body name="tee" mocap="true" pos="1.25 0 0">
      <geom name="tee" type="cylinder" fromto="0 0 0 0 0 0.745" size="0.012" rgba="0.9 0.5 0.1 1"
            contype="2" conaffinity="0"/>
    </body>
    <body name="ball" pos="1.25 0 0.78">
      <freejoint name="ball"/>
      <geom name="ball" type="sphere" size="0.035" mass="0.06" rgba="1 1 1 1" contype="0" conaffinity="2"
            solref="0.004 0.4" friction="0.4 0.005 0.0001"/>
    </body>
    <body name="bat">
      <geom name="bat" type="capsule" fromto="0 0 0 0 0 0.5" size="0.03" mass="0.2" rgba="0.55 0.35 0.2 1"
            contype="2" conaffinity="0"/>
    </body>
  </worldbody>
</mujoco>
