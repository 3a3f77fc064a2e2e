<!--
  CAPSTONE CubeSat attitude model (Zhang, Peng & Bai, "Imitation Learning for Satellite
  Attitude Control under Unknown Perturbations", section "Kinematics and Dynamics Simulation").

  * One free rigid body, no gravity, no contacts.
  * Inertia J = diag(0.482, 1.094, 1.100) kg m^2 (the paper's Eq. for J), mass 25 kg, set
    explicitly on the root body; every geom is massless and visual only.
  * Physics step 0.01 s with RK4 (see docs/model.md for why RK4).
  * Three body-frame torque actuators (+-0.1 Nm): a joint transmission on the free joint's
    rotational dofs, whose generalized forces MuJoCo expresses in the body frame.
  Body axes: x is the long (64 cm) axis, the antenna dish sits on the +y face, the two
  deployed solar panels extend along +-z (which is why J_z is slightly above J_y).
-->
<mujoco model="capstone">
  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>
  <option timestep="0.01" integrator="RK4" gravity="0 0 0" density="0" viscosity="0">
    <flag contact="disable" gravity="disable"/>
  </option>

  <visual>
    <global offwidth="640" offheight="480"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.6 0.6 0.6"/>
  </visual>

  <default>
    <geom contype="0" conaffinity="0" group="1" mass="0"/>
    <motor ctrllimited="true" ctrlrange="-0.1 0.1"/>
  </default>

  <asset>
    <material name="bus" rgba="0.78 0.76 0.70 1"/>
    <material name="panel" rgba="0.10 0.14 0.42 1"/>
    <material name="frame" rgba="0.35 0.35 0.38 1"/>
    <material name="antenna" rgba="0.92 0.92 0.92 1"/>
    <material name="target" rgba="0.1 0.8 0.2 0.5"/>
  </asset>

  <worldbody>
    <light name="sun" pos="3 -3 4" dir="-0.6 0.6 -0.8" directional="true"/>
    <body name="capstone" pos="0 0 0">
      <freejoint name="attitude"/>
      <inertial pos="0 0 0" mass="25" diaginertia="0.482 1.094 1.100"/>
      <!-- bus: 64 x 34 x 34 cm -->
      <geom name="bus" type="box" size="0.32 0.17 0.17" material="bus"/>
      <!-- deployed solar panels on +-z, hinged at the bus edge -->
      <geom name="panel_pz" type="box" pos="0 0 0.42" size="0.30 0.005 0.24" material="panel"/>
      <geom name="panel_nz" type="box" pos="0 0 -0.42" size="0.30 0.005 0.24" material="panel"/>
      <geom name="hinge_pz" type="cylinder" fromto="-0.3 0 0.17 0.3 0 0.17" size="0.008" material="frame"/>
      <geom name="hinge_nz" type="cylinder" fromto="-0.3 0 -0.17 0.3 0 -0.17" size="0.008" material="frame"/>
      <!-- antenna on the +y face: feed mast and dish; boresight = body +y -->
      <geom name="antenna_mast" type="cylinder" fromto="0 0.17 0 0 0.23 0" size="0.012" material="frame"/>
      <geom name="antenna_dish" type="cylinder" fromto="0 0.23 0 0 0.245 0" size="0.11" material="antenna"/>
      <site name="antenna_boresight" pos="0 0.245 0" zaxis="0 1 0" size="0.01"/>
      <!-- a star tracker and thruster nozzles for looks -->
      <geom name="star_tracker" type="box" pos="-0.25 -0.17 0.1" size="0.04 0.02 0.04" material="frame"/>
      <geom name="nozzle" type="cylinder" fromto="-0.32 0 0 -0.36 0 0" size="0.03" material="frame"/>
    </body>
  </worldbody>

  <actuator>
    <!-- joint transmission on the free joint: gear picks the rotational dof (body frame) -->
    <motor name="torque_x" joint="attitude" gear="0 0 0 1 0 0"/>
    <motor name="torque_y" joint="attitude" gear="0 0 0 0 1 0"/>
    <motor name="torque_z" joint="attitude" gear="0 0 0 0 0 1"/>
  </actuator>
</mujoco>
