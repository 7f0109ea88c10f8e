<!-- hybridmech dof6: palletizing arm. Base yaw, a shoulder parallelogram (upper arm, forearm
     rear extension, coupler, crank: one closed loop), wrist pitch. 6 joints, mobility 4. -->
<mujoco model="hybridmech_dof6">
  <include file="common.xml"/>
  <worldbody>
    <body name="base">
      <geom name="pedestal" type="cylinder" size="0.09 0.15" pos="0 0 0.15" density="2000"/>
      <body name="column" pos="0 0 0.3">
        <joint name="base_yaw" axis="0 0 1" range="-2.6 2.6"/>
        <geom name="column" fromto="0 0 0 0 0 0.1" size="0.05"/>
        <body name="upper_arm" pos="0 0 0.1">
          <joint name="shoulder" range="-0.6 0.6"/>
          <geom name="upper_arm" class="loop" fromto="0 0 0 0 0 0.5"/>
          <body name="forearm" pos="0 0 0.5">
            <joint name="elbow_p" class="passive" range="-1.4 1.4"/>
            <geom name="forearm_rear" class="loop" fromto="0 0 0 -0.15 0 0"/>
            <geom name="forearm" fromto="0 0 0 0.6 0 0"/>
            <site name="loop1_b" pos="-0.15 0.06 0"/>
            <body name="wrist" pos="0.6 0 0">
              <joint name="wrist_pitch" range="-1.5 1.5"/>
              <geom name="wrist" fromto="0 0 0 0.12 0 0" size="0.018"/>
              <site name="ee" pos="0.14 0 0"/>
            </body>
          </body>
        </body>
        <body name="crank" pos="0 0.06 0.1">
          <joint name="crank" range="-0.6 0.6"/>
          <geom name="crank" class="loop" fromto="0 0 0 -0.15 0 0"/>
          <body name="coupler" pos="-0.15 0 0">
            <joint name="coupler_p" class="passive" range="-1.4 1.4"/>
            <geom name="coupler" class="loop" fromto="0 0 0 0 0 0.5" size="0.015"/>
            <site name="loop1_a" pos="0 0 0.5"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <equality>
    <connect name="parallelogram" site1="loop1_a" site2="loop1_b"/>
  </equality>
  <actuator>
    <motor name="base_yaw" joint="base_yaw" ctrlrange="-30 30"/>
    <motor name="shoulder" joint="shoulder" ctrlrange="-60 60"/>
    <motor name="crank" joint="crank" ctrlrange="-60 60"/>
    <motor name="wrist_pitch" joint="wrist_pitch" ctrlrange="-10 10"/>
  </actuator>
</mujoco>
