<!--
  aerograsp UAM: a DJI F550-class hexacopter (550 mm wheelbase, hexa-X, 10-inch props) with the
  paper's 3-DoF arm (two planar links + wrist + two-finger gripper, 0.459 kg, 43 cm reach), the
  0.525 kg battery on the DCS slider, a D435-like forward camera and a downward TFmini site, plus
  the target: a ~120 g 10 cm cube with an empty 0.5 L PET bottle on it.

  Frames: MuJoCo's world here is ENU (x east, y north, z up) and the vehicle body is FLU.
  world.py is the one place that converts to the simulator's NED/FRD.

  Masses (kg) add up to the paper's 4.08 kg take-off mass: airframe + avionics 3.096, arm 0.459,
  battery 0.525 (see world.py for the budget). Inertia comes from the geoms' masses and shapes.
  Rotor thrust/torque are applied by six site actuators (ctrl = thrust in N, gear[5] = yaw
  reaction torque per newton = -CA_ROTORn_KM in FLU, i.e. +0.05 for PX4's CW rotors).
  Geom groups: 0 scene (what the rangefinder sees), 1 vehicle.
-->
<mujoco model="aerograsp_uam">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" gravity="0 0 -9.80665" integrator="implicitfast"/>
  <size memory="8M"/>
  <visual>
    <global offwidth="640" offheight="480"/>
    <quality shadowsize="1024"/>
    <map znear="0.01" zfar="50"/>
  </visual>

  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.55 0.65 0.8" rgb2="0.15 0.2 0.3"
             width="256" height="256"/>
    <texture name="floor" type="2d" builtin="checker" rgb1="0.42 0.40 0.36" rgb2="0.36 0.34 0.31"
             width="256" height="256" mark="edge" markrgb="0.3 0.3 0.3"/>
    <material name="floor" texture="floor" texrepeat="40 40"/>
    <material name="carbon" rgba="0.12 0.12 0.13 1"/>
    <material name="pla" rgba="0.85 0.85 0.82 1"/>
    <material name="red" rgba="0.75 0.12 0.1 1"/>
    <material name="prop" rgba="0.1 0.1 0.1 0.35"/>
    <material name="pet" rgba="0.55 0.78 0.95 0.9" specular="0.8" shininess="0.9"/>
    <material name="cap" rgba="0.1 0.35 0.85 1"/>
    <material name="label" rgba="0.9 0.2 0.15 1"/>
    <material name="cube" rgba="0.78 0.62 0.38 1"/>
  </asset>

  <default>
    <default class="scene">
      <geom group="0" contype="1" conaffinity="1" friction="0.8 0.01 0.001"/>
    </default>
    <default class="vehicle">
      <geom group="1" contype="2" conaffinity="1" material="carbon" friction="0.8 0.01 0.001"/>
      <default class="visual">
        <geom contype="0" conaffinity="0" mass="0"/>
      </default>
      <!-- PLA fingers on the PET bottle: plastic on plastic, mu 0.4 (MuJoCo takes the larger of
           the two geoms' values; the bottle's is 0.8 against the cube and floor, so the finger
           sets it by priority). condim 4 adds torsional friction: a pinched bottle does not spin
           about the fingers' normal. -->
      <default class="finger">
        <geom material="pla" friction="0.4 0.02 0.001" condim="4" solref="0.004 1" priority="1"/>
      </default>
      <default class="servo_hinge">
        <joint type="hinge" axis="0 1 0" armature="0.004" damping="0.08" frictionloss="0.01"/>
      </default>
    </default>
  </default>

  <worldbody>
    <light name="sun" directional="true" pos="0 0 6" dir="0.3 0.2 -1" diffuse="0.8 0.8 0.8"
           specular="0.2 0.2 0.2" castshadow="true"/>
    <light name="fill" directional="true" pos="0 0 6" dir="-0.3 -0.2 -1" diffuse="0.3 0.3 0.3"
           castshadow="false"/>
    <geom name="floor" class="scene" type="plane" size="30 30 0.1" material="floor"/>

    <!-- The vehicle. Body origin = the frame's geometric centre at the top of the centre plates
         (the paper's body frame); rotor discs 3 cm above it. -->
    <body name="uam" pos="0 0 0.262">
      <freejoint name="uam_free"/>
      <site name="imu" pos="0 0 0" size="0.005"/>
      <!-- centre plates (F550 hub) and the avionics stack (Pixhawk 4, TX2 + carrier, mono camera,
           3S 1500 mAh arm battery, PDB, wiring, mounts) -->
      <geom name="hub" class="vehicle" type="cylinder" size="0.09 0.012" pos="0 0 -0.01" mass="0.40"/>
      <geom name="avionics" class="vehicle" type="box" size="0.075 0.06 0.035" pos="-0.058 0 0.035"
            material="pla" mass="1.214"/>
      <!-- D435 at the front, facing forward (72 g) -->
      <geom name="d435" class="vehicle" type="box" size="0.0125 0.045 0.0125" pos="0.125 0 -0.01"
            material="carbon" mass="0.072"/>
      <camera name="d435" pos="0.14 0 -0.01" fovy="42.95" xyaxes="0 -1 0 0.3420 0 0.9397"/>
      <site name="rangefinder" pos="-0.06 0.06 -0.025" size="0.006" rgba="0 1 0 1"/>
      <!-- DCS rails + slider servo -->
      <geom name="dcs_rails" class="vehicle" type="box" size="0.16 0.035 0.006" pos="0 0 -0.028"
            material="pla" mass="0.12"/>
      <!-- landing gear: four legs and feet (0.30 kg in all) -->
      <geom name="leg_fl" class="vehicle" type="capsule" size="0.008" fromto="0.08 0.09 -0.02 0.13 0.17 -0.25" mass="0.06"/>
      <geom name="leg_fr" class="vehicle" type="capsule" size="0.008" fromto="0.08 -0.09 -0.02 0.13 -0.17 -0.25" mass="0.06"/>
      <geom name="leg_rl" class="vehicle" type="capsule" size="0.008" fromto="-0.08 0.09 -0.02 -0.13 0.17 -0.25" mass="0.06"/>
      <geom name="leg_rr" class="vehicle" type="capsule" size="0.008" fromto="-0.08 -0.09 -0.02 -0.13 -0.17 -0.25" mass="0.06"/>
      <geom name="foot_fl" class="vehicle" type="sphere" size="0.012" pos="0.13 0.17 -0.25" mass="0.015"/>
      <geom name="foot_fr" class="vehicle" type="sphere" size="0.012" pos="0.13 -0.17 -0.25" mass="0.015"/>
      <geom name="foot_rl" class="vehicle" type="sphere" size="0.012" pos="-0.13 0.17 -0.25" mass="0.015"/>
      <geom name="foot_rr" class="vehicle" type="sphere" size="0.012" pos="-0.13 -0.17 -0.25" mass="0.015"/>

      <!-- six arms (with ESCs, 70 g each) and motors + props (95 g each) at r = 0.275 m, hexa-X.
           Sites rotor1..6 follow PX4's motor numbering (6001_hexa_x), converted FRD -> FLU. -->
      <geom name="arm1" class="vehicle" type="capsule" size="0.011" fromto="0 -0.06 0 0 -0.265 0" mass="0.07"/>
      <geom name="arm2" class="vehicle" type="capsule" size="0.011" fromto="0 0.06 0 0 0.265 0" mass="0.07"/>
      <geom name="arm3" class="vehicle" type="capsule" size="0.011" fromto="0.052 0.03 0 0.2295 0.1325 0" material="red" mass="0.07"/>
      <geom name="arm4" class="vehicle" type="capsule" size="0.011" fromto="-0.052 -0.03 0 -0.2295 -0.1325 0" mass="0.07"/>
      <geom name="arm5" class="vehicle" type="capsule" size="0.011" fromto="0.052 -0.03 0 0.2295 -0.1325 0" material="red" mass="0.07"/>
      <geom name="arm6" class="vehicle" type="capsule" size="0.011" fromto="-0.052 0.03 0 -0.2295 0.1325 0" mass="0.07"/>
      <geom name="motor1" class="vehicle" type="cylinder" size="0.019 0.016" pos="0 -0.275 0.012" mass="0.095"/>
      <geom name="motor2" class="vehicle" type="cylinder" size="0.019 0.016" pos="0 0.275 0.012" mass="0.095"/>
      <geom name="motor3" class="vehicle" type="cylinder" size="0.019 0.016" pos="0.23816 0.1375 0.012" mass="0.095"/>
      <geom name="motor4" class="vehicle" type="cylinder" size="0.019 0.016" pos="-0.23816 -0.1375 0.012" mass="0.095"/>
      <geom name="motor5" class="vehicle" type="cylinder" size="0.019 0.016" pos="0.23816 -0.1375 0.012" mass="0.095"/>
      <geom name="motor6" class="vehicle" type="cylinder" size="0.019 0.016" pos="-0.23816 0.1375 0.012" mass="0.095"/>
      <geom name="prop1" class="visual" type="cylinder" size="0.127 0.002" pos="0 -0.275 0.03" material="prop"/>
      <geom name="prop2" class="visual" type="cylinder" size="0.127 0.002" pos="0 0.275 0.03" material="prop"/>
      <geom name="prop3" class="visual" type="cylinder" size="0.127 0.002" pos="0.23816 0.1375 0.03" material="prop"/>
      <geom name="prop4" class="visual" type="cylinder" size="0.127 0.002" pos="-0.23816 -0.1375 0.03" material="prop"/>
      <geom name="prop5" class="visual" type="cylinder" size="0.127 0.002" pos="0.23816 -0.1375 0.03" material="prop"/>
      <geom name="prop6" class="visual" type="cylinder" size="0.127 0.002" pos="-0.23816 0.1375 0.03" material="prop"/>
      <site name="rotor1" pos="0 -0.275 0.03" size="0.01"/>
      <site name="rotor2" pos="0 0.275 0.03" size="0.01"/>
      <site name="rotor3" pos="0.23816 0.1375 0.03" size="0.01"/>
      <site name="rotor4" pos="-0.23816 -0.1375 0.03" size="0.01"/>
      <site name="rotor5" pos="0.23816 -0.1375 0.03" size="0.01"/>
      <site name="rotor6" pos="-0.23816 0.1375 0.03" size="0.01"/>

      <!-- DCS: the 0.525 kg 4S 5200 mAh battery on a slider along body x -->
      <body name="battery" pos="0 0 -0.052">
        <joint name="slider" type="slide" axis="1 0 0" range="-0.14 0.14" armature="0.05" damping="2"/>
        <geom name="battery" class="vehicle" type="box" size="0.075 0.025 0.0175" material="red" mass="0.525"/>
      </body>

      <!-- The arm: fixed mount + shoulder servo (85 g) under the front of the hub; links in the
           body x-z plane; shoulder/elbow angles are about body +y (FLU), so positive angles point
           the arm from forward towards down (the paper's downward-elbow convention).
           L1 = 0.23 m (shoulder -> elbow), L2 = 0.20 m (elbow -> grasp point between the fingers). -->
      <body name="arm_base" pos="0.06 0 -0.075">
        <geom name="arm_mount" class="vehicle" type="box" size="0.02 0.025 0.035" pos="0 0 0.02" material="pla" mass="0.085"/>
        <body name="link1">
          <joint name="shoulder" class="servo_hinge" range="-0.6 2.3"/>
          <geom name="link1_bracket" class="vehicle" type="box" size="0.015 0.02 0.015" pos="0.01 0 0" material="pla" mass="0.025"/>
          <geom name="link1_tube" class="vehicle" type="capsule" size="0.008" fromto="0.02 0 0 0.21 0 0" mass="0.04"/>
          <geom name="elbow_servo" class="vehicle" type="box" size="0.016 0.012 0.02" pos="0.23 0 0" material="pla" mass="0.065"/>
          <body name="link2" pos="0.23 0 0">
            <joint name="elbow" class="servo_hinge" range="-2.9 2.9"/>
            <geom name="link2_bracket" class="vehicle" type="box" size="0.012 0.015 0.012" pos="0.02 0 0" material="pla" mass="0.015"/>
            <geom name="link2_tube" class="vehicle" type="capsule" size="0.007" fromto="0.03 0 0 0.125 0 0" mass="0.03"/>
            <geom name="wrist_servo" class="vehicle" type="box" size="0.016 0.02 0.012" pos="0.125 0 0" material="pla" mass="0.065"/>
            <body name="gripper" pos="0.14 0 0">
              <joint name="wrist" class="servo_hinge" axis="1 0 0" range="-1.6 1.6" armature="0.002"/>
              <geom name="palm" class="vehicle" type="box" size="0.012 0.055 0.015" pos="0.005 0 0" material="pla" mass="0.074"/>
              <site name="grasp" pos="0.06 0 0" size="0.006" rgba="1 0 1 1"/>
              <body name="finger_l" pos="0.06 0 0">
                <joint name="finger_l" type="slide" axis="0 1 0" range="0 0.05" armature="0.01" damping="1"/>
                <geom name="finger_l" class="finger" type="box" size="0.045 0.005 0.02" pos="-0.01 0.005 0" mass="0.03"/>
              </body>
              <body name="finger_r" pos="0.06 0 0">
                <joint name="finger_r" type="slide" axis="0 -1 0" range="0 0.05" armature="0.01" damping="1"/>
                <geom name="finger_r" class="finger" type="box" size="0.045 0.005 0.02" pos="-0.01 -0.005 0" mass="0.03"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>

    <!-- The target: a 10 cm cube of ~120 g and an empty 0.5 L PET bottle (20 g, d 6.5 cm,
         h 20 cm with shoulder, neck and cap). world.py places them from the scenario. -->
    <body name="cube" pos="2 0 0.05">
      <freejoint name="cube_free"/>
      <geom name="cube" class="scene" type="box" size="0.05 0.05 0.05" material="cube" mass="0.12"
            contype="4" conaffinity="3"/>
    </body>
    <body name="bottle" pos="2 0 0.1">
      <freejoint name="bottle_free"/>
      <!-- a thin PET shell: the inertia of a shell, not a solid -->
      <inertial pos="0 0 0.085" mass="0.02" diaginertia="8.3e-5 8.3e-5 2.1e-5"/>
      <!-- contact bits: the bottle's cylinders touch the floor and the vehicle but not the cube;
           on the cube it stands on an invisible flat base (box-box contacts cost a third of
           cylinder-box ones, and this is the simulation's hottest contact) -->
      <geom name="bottle_body" class="scene" type="cylinder" size="0.0325 0.07" pos="0 0 0.07" material="pet" mass="0"
            contype="8" conaffinity="3"/>
      <geom name="bottle_base" class="scene" type="box" size="0.029 0.029 0.004" pos="0 0 0.004" mass="0" group="3"
            contype="1" conaffinity="1"/>
      <geom name="bottle_label" class="scene" type="cylinder" size="0.0328 0.025" pos="0 0 0.08" material="label" mass="0"
            contype="0" conaffinity="0"/>
      <geom name="bottle_shoulder" class="scene" type="cylinder" size="0.024 0.014" pos="0 0 0.154" material="pet" mass="0" contype="8" conaffinity="3"/>
      <geom name="bottle_neck" class="scene" type="cylinder" size="0.0125 0.012" pos="0 0 0.18" material="pet" mass="0" contype="8" conaffinity="3"/>
      <geom name="bottle_cap" class="scene" type="cylinder" size="0.0145 0.007" pos="0 0 0.193" material="cap" mass="0" contype="8" conaffinity="3"/>
      <site name="bottle_top" pos="0 0 0.2" size="0.004"/>
    </body>
  </worldbody>

  <!-- the tape that holds a tilted bottle on the cube (activated by world.py when tilted; it
       peels only when its tension stays over the scenario's tape_peel_n, world.py) -->
  <equality>
    <weld name="tape" body1="cube" body2="bottle" active="false" solref="0.005 1"/>
  </equality>

  <actuator>
    <general name="rotor1" site="rotor1" gear="0 0 1 0 0 0.05" ctrlrange="0 30"/>
    <general name="rotor2" site="rotor2" gear="0 0 1 0 0 -0.05" ctrlrange="0 30"/>
    <general name="rotor3" site="rotor3" gear="0 0 1 0 0 0.05" ctrlrange="0 30"/>
    <general name="rotor4" site="rotor4" gear="0 0 1 0 0 -0.05" ctrlrange="0 30"/>
    <general name="rotor5" site="rotor5" gear="0 0 1 0 0 -0.05" ctrlrange="0 30"/>
    <general name="rotor6" site="rotor6" gear="0 0 1 0 0 0.05" ctrlrange="0 30"/>
    <!-- LX-15D bus servos: ~1.7 N m stall torque -->
    <position name="shoulder" joint="shoulder" kp="25" kv="0.6" forcerange="-1.7 1.7" ctrlrange="-0.6 2.3"/>
    <position name="elbow" joint="elbow" kp="20" kv="0.5" forcerange="-1.7 1.7" ctrlrange="-2.9 2.9"/>
    <position name="wrist" joint="wrist" kp="5" kv="0.1" forcerange="-1.0 1.0" ctrlrange="-1.6 1.6"/>
    <position name="finger_l" joint="finger_l" kp="300" kv="10" forcerange="-8 8" ctrlrange="0 0.05"/>
    <position name="finger_r" joint="finger_r" kp="300" kv="10" forcerange="-8 8" ctrlrange="0 0.05"/>
    <position name="slider" joint="slider" kp="300" kv="25" forcerange="-25 25" ctrlrange="-0.14 0.14"/>
  </actuator>

  <sensor>
    <gyro name="gyro" site="imu"/>
    <accelerometer name="accel" site="imu"/>
  </sensor>
</mujoco>
