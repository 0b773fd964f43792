<!--
  A uFactory xArm6 (6-DoF) with a simple parallel gripper, written for mfjax from the
  arm's published kinematics (standard Denavit-Hartenberg, uFactory's "Kinematic and
  Dynamic Parameters of UFACTORY xArm Series"), lengths in metres:

    joint  theta offset    d        a           alpha
    1      0               0.267    0           -pi/2
    2      -1.3849179      0        0.28948866  0
    3      +1.3849179      0        0.0775      -pi/2
    4      0               0.3425   0           +pi/2
    5      0               0        0.076       -pi/2
    6      0               0.097    0           0

  a2 = sqrt(0.2845^2 + 0.0535^2); offset2 = -atan(284.5 / 53.5). Body i sits at the DH
  frame i-1 turned by Rx(alpha_{i-1}) Rz(offset_i) (euler "alpha 0 offset", intrinsic xyz),
  so its hinge is its local z axis and the MJCF joint angle is the published joint angle.
  Joint limits as published (degrees): J1, J4, J6 +-360; J2 -118..120; J3 -225..11;
  J5 -97..180. Joint speed limit 180 deg/s. Links are capsules along the DH segments
  (radii from the arm's outer dimensions, rounded); masses are the published link masses.
  The base frame is the arm's mount; mfjax places it in the table frame (mfjax.robot.Mount).
  The TCP site "fingertip" is 0.172 m beyond the flange (the xArm gripper's TCP offset).
-->
<mujoco model="xarm6">
  <compiler angle="radian" eulerseq="xyz" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast"/>
  <default>
    <joint damping="10" armature="0.1"/>
    <geom type="capsule" contype="0" conaffinity="0" rgba="0.85 0.85 0.88 1"/>
    <position kp="2000" kv="100" forcerange="-150 150"/>
  </default>
  <worldbody>
    <body name="link_base">
      <geom name="base" type="cylinder" size="0.075 0.04" pos="0 0 0.04" mass="2.7" rgba="0.3 0.3 0.32 1"/>
      <body name="link1" gravcomp="1">
        <joint name="joint1" axis="0 0 1" range="-6.2831853 6.2831853"/>
        <geom name="link1" fromto="0 0 0 0 0 0.267" size="0.06" mass="2.177"/>
        <body name="link2" pos="0 0 0.267" euler="-1.5707963 0 -1.3849179" gravcomp="1">
          <joint name="joint2" axis="0 0 1" range="-2.0594885 2.0943951"/>
          <geom name="link2" fromto="0 0 0 0.28948866 0 0" size="0.05" mass="2.011"/>
          <body name="link3" pos="0.28948866 0 0" euler="0 0 1.3849179" gravcomp="1">
            <joint name="joint3" axis="0 0 1" range="-3.9269908 0.1919862"/>
            <geom name="link3" fromto="0 0 0 0.0775 0 0" size="0.05" mass="1.725"/>
            <body name="link4" pos="0.0775 0 0" euler="-1.5707963 0 0" gravcomp="1">
              <joint name="joint4" axis="0 0 1" range="-6.2831853 6.2831853"/>
              <geom name="link4" fromto="0 0 0.03 0 0 0.3425" size="0.045" mass="1.211"/>
              <body name="link5" pos="0 0 0.3425" euler="1.5707963 0 0" gravcomp="1">
                <joint name="joint5" axis="0 0 1" range="-1.6929694 3.1415927"/>
                <geom name="link5" fromto="0 0 0 0.076 0 0" size="0.045" mass="1.206"/>
                <body name="link6" pos="0.076 0 0" euler="-1.5707963 0 0" gravcomp="1">
                  <joint name="joint6" axis="0 0 1" range="-6.2831853 6.2831853"/>
                  <geom name="link6" fromto="0 0 0 0 0 0.097" size="0.04" mass="0.17"/>
                  <site name="flange" pos="0 0 0.097" size="0.01" rgba="0 0 1 1"/>
                  <body name="gripper" pos="0 0 0.097" gravcomp="1">
                    <geom name="palm" fromto="0 0 0 0 0 0.09" size="0.035" mass="0.6" rgba="0.3 0.3 0.32 1"/>
                    <body name="finger_left" pos="0 0.03 0.09" gravcomp="1">
                      <joint name="finger_left" type="slide" axis="0 -1 0" range="-0.005 0.035" damping="2"/>
                      <geom name="finger_left" fromto="0 0 0 0 0 0.08" size="0.008" mass="0.05"/>
                    </body>
                    <body name="finger_right" pos="0 -0.03 0.09" gravcomp="1">
                      <joint name="finger_right" type="slide" axis="0 1 0" range="-0.005 0.035" damping="2"/>
                      <geom name="finger_right" fromto="0 0 0 0 0 0.08" size="0.008" mass="0.05"/>
                    </body>
                    <site name="fingertip" pos="0 0 0.172" size="0.008" rgba="1 0 0 1"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position name="joint1" joint="joint1" ctrlrange="-6.2831853 6.2831853"/>
    <position name="joint2" joint="joint2" ctrlrange="-2.0594885 2.0943951"/>
    <position name="joint3" joint="joint3" ctrlrange="-3.9269908 0.1919862"/>
    <position name="joint4" joint="joint4" ctrlrange="-6.2831853 6.2831853" kp="1000" kv="50"/>
    <position name="joint5" joint="joint5" ctrlrange="-1.6929694 3.1415927" kp="1000" kv="50"/>
    <position name="joint6" joint="joint6" ctrlrange="-6.2831853 6.2831853" kp="500" kv="25"/>
    <position name="finger_left" joint="finger_left" ctrlrange="0 0.03" kp="200" kv="10" forcerange="-20 20"/>
    <position name="finger_right" joint="finger_right" ctrlrange="0 0.03" kp="200" kv="10" forcerange="-20 20"/>
  </actuator>
</mujoco>
