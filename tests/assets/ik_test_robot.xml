<!-- A small coupled test robot for the IK tests: a 7-DoF arm and a six-actuator hand whose distal
     finger joints follow their proximal joints (as on an Inspire-like hand). Not a real robot. -->
<mujoco model="ik_test_robot">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002"/>
  <default>
    <joint damping="0.5" armature="0.01"/>
    <geom type="capsule" size="0.02" rgba="0.7 0.7 0.75 1"/>
    <default class="finger">
      <geom size="0.007" rgba="0.3 0.3 0.35 1"/>
    </default>
  </default>
  <worldbody>
    <light pos="0 0 2"/>
    <camera name="ego" pos="0.9 0 0.9" xyaxes="0 -1 0 0.6 0 0.8"/>
    <body name="base" pos="0 0 0.1">
      <geom type="cylinder" size="0.06 0.05"/>
      <body name="link1" pos="0 0 0.05">
        <joint name="arm1" axis="0 0 1" range="-2.8 2.8"/>
        <geom fromto="0 0 0 0 0 0.15"/>
        <body name="link2" pos="0 0 0.15">
          <joint name="arm2" axis="0 1 0" range="-1.8 1.8"/>
          <geom fromto="0 0 0 0 0 0.15"/>
          <body name="link3" pos="0 0 0.15">
            <joint name="arm3" axis="0 0 1" range="-2.8 2.8"/>
            <geom fromto="0 0 0 0 0 0.15"/>
            <body name="link4" pos="0 0 0.15">
              <joint name="arm4" axis="0 1 0" range="-0.2 2.6"/>
              <geom fromto="0 0 0 0 0 0.15"/>
              <body name="link5" pos="0 0 0.15">
                <joint name="arm5" axis="0 0 1" range="-2.8 2.8"/>
                <geom fromto="0 0 0 0 0 0.1"/>
                <body name="link6" pos="0 0 0.1">
                  <joint name="arm6" axis="0 1 0" range="-1.6 1.6"/>
                  <geom fromto="0 0 0 0 0 0.05"/>
                  <body name="link7" pos="0 0 0.05" quat="0.9659 0 0 0.2588">
                    <joint name="arm7" axis="1 0 0" range="-1.6 1.6" pos="0 0 0.01"/>
                    <body name="palm" pos="0 0 0.03">
                      <geom type="box" size="0.04 0.012 0.05" pos="0 0 0.05"/>
                      <site name="wrist" pos="0 0 0" size="0.005"/>
                      <!-- thumb: rotation + flexion actuated, distal coupled to flexion -->
                      <body name="thumb0" pos="0.03 0.015 0.02">
                        <joint name="thumb_rot" axis="0 0 1" range="0 1.3"/>
                        <geom class="finger" fromto="0 0 0 0.02 0.01 0"/>
                        <body name="thumb1" pos="0.02 0.01 0">
                          <joint name="thumb_flex" axis="0 -1 1" range="0 0.6"/>
                          <geom class="finger" fromto="0 0 0 0.035 0.01 0.02"/>
                          <body name="thumb2" pos="0.035 0.01 0.02">
                            <joint name="thumb_dist" axis="0 -1 1" range="0 1.2"/>
                            <geom class="finger" fromto="0 0 0 0.03 0 0.01"/>
                            <site name="thumb_tip" pos="0.03 0 0.01" size="0.004"/>
                          </body>
                        </body>
                      </body>
                      <body name="index1" pos="0.03 0 0.1">
                        <joint name="index_prox" axis="-1 0 0" range="0 1.6"/>
                        <geom class="finger" fromto="0 0 0 0 0 0.045"/>
                        <body name="index2" pos="0 0 0.045">
                          <joint name="index_dist" axis="-1 0 0" range="0 1.8" ref="0.05"/>
                          <geom class="finger" fromto="0 0 0 0 0 0.035"/>
                          <site name="index_tip" pos="0 0.002 0.035" size="0.004"/>
                        </body>
                      </body>
                      <body name="middle1" pos="0.01 0 0.105">
                        <joint name="middle_prox" axis="-1 0 0" range="0 1.6"/>
                        <geom class="finger" fromto="0 0 0 0 0 0.05"/>
                        <body name="middle2" pos="0 0 0.05">
                          <joint name="middle_dist" axis="-1 0 0" range="0 1.8"/>
                          <geom class="finger" fromto="0 0 0 0 0 0.037"/>
                          <site name="middle_tip" pos="0 0.002 0.037" size="0.004"/>
                        </body>
                      </body>
                      <body name="ring1" pos="-0.01 0 0.1">
                        <joint name="ring_prox" axis="-1 0 0" range="0 1.6"/>
                        <geom class="finger" fromto="0 0 0 0 0 0.045"/>
                        <body name="ring2" pos="0 0 0.045">
                          <joint name="ring_dist" axis="-1 0 0" range="0 1.8"/>
                          <geom class="finger" fromto="0 0 0 0 0 0.035"/>
                          <site name="ring_tip" pos="0 0.002 0.035" size="0.004"/>
                        </body>
                      </body>
                      <body name="pinky1" pos="-0.03 0 0.09" euler="0 0.1 0">
                        <joint name="pinky_prox" axis="-1 0 0" range="0 1.6"/>
                        <geom class="finger" fromto="0 0 0 0 0 0.038"/>
                        <body name="pinky2" pos="0 0 0.038">
                          <joint name="pinky_dist" axis="-1 0 0" range="0 1.8"/>
                          <geom class="finger" fromto="0 0 0 0 0 0.03"/>
                          <site name="pinky_tip" pos="0 0.002 0.03" size="0.004"/>
                        </body>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <equality>
    <joint joint1="thumb_dist" joint2="thumb_flex" polycoef="0 1.6 0 0 0"/>
    <joint joint1="index_dist" joint2="index_prox" polycoef="0.05 1.1 0 0 0"/>
    <joint joint1="middle_dist" joint2="middle_prox" polycoef="0 1.1 0 0 0"/>
    <joint joint1="ring_dist" joint2="ring_prox" polycoef="0 1.1 0 0 0"/>
    <joint joint1="pinky_dist" joint2="pinky_prox" polycoef="0 1.1 0 0 0"/>
  </equality>
  <actuator>
    <position name="a_arm1" joint="arm1" kp="200"/>
    <position name="a_arm2" joint="arm2" kp="200"/>
    <position name="a_arm3" joint="arm3" kp="200"/>
    <position name="a_arm4" joint="arm4" kp="200"/>
    <position name="a_arm5" joint="arm5" kp="100"/>
    <position name="a_arm6" joint="arm6" kp="100"/>
    <position name="a_arm7" joint="arm7" kp="100"/>
    <position name="a_thumb_rot" joint="thumb_rot" kp="5"/>
    <position name="a_thumb_flex" joint="thumb_flex" kp="5"/>
    <position name="a_index" joint="index_prox" kp="5"/>
    <position name="a_middle" joint="middle_prox" kp="5"/>
    <position name="a_ring" joint="ring_prox" kp="5"/>
    <position name="a_pinky" joint="pinky_prox" kp="5"/>
  </actuator>
</mujoco>
