"""Hand-written MJCF for the user-model tests and the loops' oracle test."""

FOUR_BAR = """
<mujoco>
  <option timestep="0.001" integrator="implicitfast"><flag contact="disable"/></option>
  <default><equality solref="0.002 1" solimp="0.99 0.999 0.0001"/><geom type="capsule" size="0.02" density="1000"/></default>
  <worldbody>
    <body name="crank" pos="0 0 1"><joint name="a" axis="0 1 0" range="-0.4 0.4"/><geom fromto="0 0 0 0 0 0.1"/>
      <body name="coupler" pos="0 0 0.1"><joint name="b" axis="0 1 0"/><geom fromto="0 0 0 0.4 0 0"/><site name="s1" pos="0.4 0 0"/></body>
    </body>
    <body name="rocker" pos="0.4 0 1"><joint name="c" axis="0 1 0"/><geom fromto="0 0 0 0 0 0.1"/><site name="s2" pos="0 0 0.1"/></body>
  </worldbody>
  <equality><connect site1="s1" site2="s2"/></equality>
  <actuator><motor joint="a" ctrlrange="-20 20"/></actuator>
</mujoco>
"""
