<!-- hybridmech dof10: palletizing arm with a five-bar wrist. Base yaw, a shoulder parallelogram,
     a five-bar on the forearm tip driven by two cranks (two closed loops) and a tool roll.
     10 joints, mobility 6. -->
<mujoco model="hybridmech_dof10">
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
            <body name="fivebar_l" pos="0.45 0.04 0">
              <joint name="fivebar_l" range="-0.5 0.5"/>
              <geom name="fivebar_l" class="loop" fromto="0 0 0 0 0 0.1" size="0.015"/>
              <body name="distal_l" pos="0 0 0.1">
                <joint name="distal_l_p" class="passive" range="-1.4 1.4"/>
                <geom name="distal_l" class="loop" fromto="0 0 0 0.075 0 0.1" size="0.012"/>
                <site name="loop2_a" pos="0.075 -0.04 0.1"/>
                <body name="tool" pos="0.075 -0.04 0.1">
                  <joint name="wrist_roll" axis="0.6 0 0.8" range="-3 3"/>
                  <geom name="tool" fromto="0 0 0 0.06 0 0.08" size="0.016"/>
                  <site name="ee" pos="0.072 0 0.096"/>
                </body>
              </body>
            </body>
            <body name="fivebar_r" pos="0.6 -0.04 0">
              <joint name="fivebar_r" range="-0.5 0.5"/>
              <geom name="fivebar_r" class="loop" fromto="0 0 0 0 0 0.1" size="0.015"/>
              <body name="distal_r" pos="0 0 0.1">
                <joint name="distal_r_p" class="passive" range="-1.4 1.4"/>
                <geom name="distal_r" class="loop" fromto="0 0 0 -0.075 0 0.1" size="0.012"/>
                <site name="loop2_b" pos="-0.075 0.04 0.1"/>
              </body>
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
    <connect name="five_bar" site1="loop2_a" site2="loop2_b"/>
  </equality>
  <actuator>
    <motor name="base_yaw" joint="base_yaw" ctrlrange="-30 30"/>
    <motor name="shoulder" joint="shoulder" ctrlrange="-60 60"/>
    <motor name="crank" joint="crank" ctrlrange="-60 60"/>
    <motor name="fivebar_l" joint="fivebar_l" ctrlrange="-6 6"/>
    <motor name="fivebar_r" joint="fivebar_r" ctrlrange="-6 6"/>
    <motor name="wrist_roll" joint="wrist_roll" ctrlrange="-4 4"/>
  </actuator>
</mujoco>
