<!-- Shared defaults of the hybridmech mechanism family.
     Loops are closed by site-based <connect> equalities; the solver settings below keep the
     loop gap at micrometres at 1 ms steps (see SPEC §2). Links do not collide: contacts are
     disabled so that the only constraints are the loops and the joint limits. -->
<mujoco>
  <compiler angle="radian" autolimits="true" inertiafromgeom="true"/>
  <!-- tolerance 1e-12: the constraint solver converges far enough that the logged constraint
       forces satisfy the equation of motion to round-off (1e-8 or 1e-10 leave ~1e-4 N·m with friction loss or contacts) -->
  <option timestep="0.001" integrator="implicitfast" tolerance="1e-12">
    <flag contact="disable"/>
  </option>
  <visual>
    <global offwidth="800" offheight="600" azimuth="120" elevation="-20"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient=".4 .4 .4" diffuse=".6 .6 .6"/>
  </visual>
  <default>
    <joint type="hinge" axis="0 1 0" damping="0.05" armature="0.01"/>
    <geom type="capsule" size="0.022" density="1200" contype="0" conaffinity="0" rgba=".72 .74 .78 1"/>
    <site size="0.01" rgba="1 .35 .1 1" group="1"/>
    <equality solref="0.002 1" solimp="0.99 0.999 0.0001"/>
    <default class="loop">
      <geom rgba=".25 .5 .9 1"/>
    </default>
    <default class="passive">
      <joint damping="0.02"/>
    </default>
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1=".2 .22 .25" rgb2=".3 .32 .35" width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="4 4"/>
  </asset>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="1.5 1.5 0.1" material="grid" contype="0" conaffinity="0"/>
  </worldbody>
</mujoco>
