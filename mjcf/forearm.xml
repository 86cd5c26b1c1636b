<!--
  neuroelbow forearm: one hinge (the elbow) driven by a flexor and an extensor.

  Single source of truth for the body (docs/model.md §5):
  * forearm + hand: mass 1.6 kg, centre of mass 0.17 m from the elbow, moment of
    inertia about the elbow 0.075 kg m^2 (Winter's anthropometric tables, 75 kg
    adult).  The inertia about the centre of mass is 0.075 - 1.6 * 0.17^2
    = 0.02876 kg m^2 (parallel-axis theorem).
  * moment arm r = 0.04 m, stored as the actuator gear (decision, docs/model.md
    §5.2: elbow-flexor moment arms near 90 deg are 3-4.5 cm; 2000 N x 0.04 m
    gives ~80 N m peak flexion torque).  Actuator controls are muscle forces in N.
  * angle convention: qpos = elbow flexion angle in rad, 0 = full extension,
    range 0..145 deg (a human elbow's active range of motion).
  * movement in the horizontal plane by default: the hinge axis is z, parallel
    to gravity, so gravity does not load the joint (an elbow manipulandum).
    The vertical plane is obtained by pointing gravity along +y at run time
    (the forearm hangs along +y at full extension).
  * isometric work: the equality constraint `hold` pins the joint at the hold
    angle (eq_data[0] offsets from qpos0 = 0); it is switched on and off with
    eq_active, so one model serves isometric and moving conditions.
-->
<mujoco model="neuroelbow_forearm">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" gravity="0 0 -9.81" integrator="Euler">
    <flag contact="disable"/>
  </option>

  <default>
    <geom contype="0" conaffinity="0"/>
  </default>

  <worldbody>
    <light name="key_light" pos="0 0 2" dir="0 0 -1"/>
    <body name="upper_arm" pos="0 0 0">
      <!-- fixed to the world: no joint.  Shoulder 0.30 m proximal to the elbow. -->
      <geom name="upper_arm_geom" type="capsule" fromto="0 -0.30 0 0 0 0" size="0.045"
            rgba="0.85 0.72 0.62 1"/>
      <body name="forearm" pos="0 0 0">
        <joint name="elbow" type="hinge" axis="0 0 1" pos="0 0 0"
               range="0 2.5307274" limited="true" damping="0.1"/>
        <inertial pos="0 0.17 0" mass="1.6" diaginertia="0.02876 0.0016 0.02876"/>
        <geom name="forearm_geom" type="capsule" fromto="0 0 0 0 0.26 0" size="0.035"
              rgba="0.85 0.72 0.62 1"/>
        <geom name="hand_geom" type="ellipsoid" pos="0 0.32 0" size="0.03 0.06 0.02"
              rgba="0.80 0.66 0.56 1"/>
        <site name="hand_tip" pos="0 0.38 0" size="0.01"/>
        <site name="elbow_site" pos="0 0 0" size="0.01"/>
      </body>
    </body>
  </worldbody>

  <equality>
    <joint name="hold" joint1="elbow" polycoef="1.5707963 0 0 0 0" active="false"
           solref="0.002 1" solimp="0.99 0.999 0.001"/>
  </equality>

  <actuator>
    <!-- ctrl = muscle force in N; gear = moment arm r in m (flexion positive) -->
    <motor name="flexor" joint="elbow" gear="0.04" ctrllimited="false"/>
    <motor name="extensor" joint="elbow" gear="-0.04" ctrllimited="false"/>
  </actuator>

  <sensor>
    <jointpos name="elbow_angle" joint="elbow"/>
    <jointvel name="elbow_velocity" joint="elbow"/>
    <jointactuatorfrc name="elbow_torque" joint="elbow"/>
  </sensor>
</mujoco>
