<!-- Ball-in-a-cup scene (Kober & Peters, NIPS 2008; MLJ 2011): the parts of the scene that are not the robot.
     MJCF cannot <include> a URDF, so mpskills.sim.ball_in_cup.build_ball_in_cup_model assembles the scene with
     mujoco.MjSpec: this file is the root spec, urdf/arm7.urdf is attached at the world origin, and the body "cup"
     below is moved onto the arm's tool flange "ee_link" (cup axis = flange z axis, the opening along +z).
     Sizes (the toy of Kober's experiments, as the issue states them): ball radius 2 cm, string 40 cm, cup inner
     radius 4 cm; the cup's inner depth (8 cm), the wall thickness and the masses are this scene's choice.
     The cup is an open cylinder of primitive geoms: a bottom disc and 16 wall boxes replicated around its axis.
     The string is a spatial tendon from the site "anchor" under the cup to the ball's centre with a length limit:
     a unilateral constraint, so the string is slack (no force) while shorter than 40 cm and taut when it pulls
     (stretching by about 2.5 mm at most with the ball at 9 m/s: the constraint's 2 ms time constant, which the 1 ms
     timestep allows). It has no mass and does not collide (a real
     string of a few grams against a ball of 20 g; it passes through the cup's rim and bottom, which only matters
     once the ball is inside the cup, where the string is slack).
     Contacts only between the ball and the cup (contype/conaffinity bit 2), damped (solref damping ratio 1) so
     that a ball landing in the cup does not bounce out as if the cup were steel. -->
<mujoco model="ball_in_cup">
  <option timestep="0.001" gravity="0 0 -9.81"/>
  <visual>
    <global offwidth="640" offheight="480"/>
  </visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" width="256" height="256" rgb1="0.82 0.84 0.78" rgb2="0.7 0.74 0.66"/>
    <material name="grid" texture="grid" texrepeat="8 8"/>
  </asset>
  <worldbody>
    <light name="sun" pos="0 0 5" dir="0 0 -1" directional="true"/>
    <camera name="side" pos="0.6 -2.0 1.5" xyaxes="1 0 0 0 0 1"/>
    <geom name="ground" type="plane" size="4 4 0.1" material="grid" contype="0" conaffinity="0"/>
    <body name="ball" pos="0.616 0 1.047">
      <freejoint name="ball"/>
      <geom name="ball" type="sphere" size="0.02" mass="0.02" rgba="0.85 0.2 0.15 1" contype="0" conaffinity="2"
            solref="0.004 1" friction="0.5 0.005 0.0001"/>
      <site name="ball" size="0.004"/>
    </body>
    <body name="cup">
      <geom name="cup_bottom" type="cylinder" pos="0 0 0.005" size="0.048 0.005" mass="0.02" rgba="0.9 0.75 0.3 1"
            contype="2" conaffinity="0"/>
      <replicate count="16" euler="0 0 22.5">
        <geom name="cup_wall" type="box" pos="0.044 0 0.05" size="0.004 0.0099 0.04" mass="0.005"
              rgba="0.9 0.75 0.3 1" contype="2" conaffinity="0"/>
      </replicate>
      <site name="rim" pos="0 0 0.09" type="cylinder" size="0.04 0.0005" rgba="0.2 0.6 0.2 0.3"/>
      <site name="anchor" pos="0 0 0" size="0.004"/>
    </body>
  </worldbody>
  <tendon>
    <spatial name="string" limited="true" range="0 0.4" width="0.0015" rgba="0.3 0.3 0.3 1" solreflimit="0.002 1" solimplimit="0.99 0.999 0.001">
      <site site="cup/anchor"/>
      <site site="ball"/>
    </spatial>
  </tendon>
</mujoco>
