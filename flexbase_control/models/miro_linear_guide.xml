<mujoco model="miro_linear_guide">
  <!-- MIRO-like arm on a 1-DoF vertical linear guide (paper, Section VI).
       The base spring is NOT in this file: the simulator applies the stiffness model
       (linear or nonlinear, flexbase_control.stiffness) as a generalised force, so the
       same file serves every spring.  Slide-joint position 0 is the unstretched spring. -->
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.000333333333333" gravity="0 0 -9.81" integrator="implicitfast"/>  <!-- one physics step per 3 kHz control cycle -->
  <default>
    <geom contype="0" conaffinity="0"/>  <!-- visual only: no contacts in these experiments -->
  </default>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <body name="base" pos="0 0 0.6">  <!-- assumption: carriage origin 0.6 m above the floor when the spring is unstretched -->
      <inertial mass="10.2" pos="0 0 0" diaginertia="0.085 0.085 0.153"/>  <!-- m_b = 10.2 kg (paper, Section VI-A: same as Table I); block inertia (assumption) -->
      <!-- Vertical linear guide (paper, Section VI-A).  Its friction is not given in the paper:
           damping      = viscous friction of the guide, N s/m: 31.3, identified so that CI settles in the
                          paper's 2.5 s (flexbase-reproduce identify-friction; config/scenario_release.yaml)
           frictionloss = stiction / Coulomb friction of the guide, N: 3.0, fixed (assumption) before that
                          identification, since one settling time cannot fix two parameters
           The simulator may override both from the scenario parameters
           guide_viscous_ns_per_m and guide_stiction_n. -->
      <joint name="base_z" type="slide" axis="0 0 1" damping="31.3" frictionloss="3.0"/>
      <geom type="box" size="0.15 0.15 0.05" rgba="0.3 0.3 0.35 1"/>
      <!-- ===== MIRO-like 7-DoF SRS arm (identical in every base variant) =====
           Axes z-y-z-y-z-y-z (docs/design.md, "The robot models").  Source of the numbers:
           * link lengths: KUKA LBR iiwa 14 (MuJoCo Menagerie kuka_iiwa_14) scaled by 0.8,
             giving 0.288 / 0.336 / 0.320 / 0.101 m shoulder / upper arm / forearm / flange;
           * link masses: iiwa 14 (Menagerie) scaled by 8.2 / 25.61 = 0.320187 so the arm
             weighs 8.2 kg (paper, Table I: m_r);
           * CoM offsets: iiwa 14 (Menagerie, rotated into these world-aligned link frames) x 0.8;
           * inertias: iiwa 14 (Menagerie, same rotation) x 0.320187 (mass) x 0.64 (length^2);
           * joint ranges: iiwa 14 data sheet (+-170, +-120, +-170, +-120, +-170, +-120, +-175 deg);
           * torque limits: iiwa 14 (320, 320, 176, 176, 110, 40, 40 N m) x 0.256, i.e. about
             [82, 82, 45, 45, 28, 10, 10] N m;
           * armature (reflected rotor inertia): assumption, MIRO data are not public; it keeps
             the 3 kHz torque loop well-posed at the wrist; pinocchio adds it to M like MuJoCo.
           The elbow of the task x_t is joint3, "the third manipulator joint" (paper, Section V-A). -->
      <body name="link1" pos="0 0 0.176">  <!-- 0.05 m top of the base block + 0.126 m = 0.8 x 0.1575 m (iiwa) -->
        <inertial mass="1.844280" pos="0 -0.024 0.096" diaginertia="0.00682383 0.00676236 0.00252052"/>  <!-- iiwa link1 5.76 kg scaled -->
        <joint name="joint1" axis="0 0 1" range="-2.96706 2.96706" actuatorfrcrange="-82 82" armature="0.05"/>  <!-- +-170 deg; 320 N m x 0.256; armature: assumption -->
        <geom type="capsule" fromto="0 0 0 0 0 0.162" size="0.05" rgba="0.9 0.9 0.9 1"/>
        <body name="link2" pos="0 0 0.162">  <!-- 0.8 x 0.2025 m (iiwa); shoulder at 0.288 m -->
          <inertial mass="2.033190" pos="-0.00024 0.0336 0.0472" diaginertia="0.00625006 0.00225412 0.00622957"/>  <!-- iiwa link2 6.35 kg scaled -->
          <joint name="joint2" axis="0 1 0" range="-2.0944 2.0944" actuatorfrcrange="-82 82" armature="0.05"/>  <!-- +-120 deg; 320 N m x 0.256; armature: assumption -->
          <geom type="capsule" fromto="0 0 0 0 0 0.1636" size="0.045" rgba="1 0.42 0.04 1"/>
          <body name="link3" pos="0 0 0.1636">  <!-- 0.8 x 0.2045 m (iiwa) -->
            <inertial mass="1.120656" pos="0 0.024 0.104" diaginertia="0.005123 0.00487709 0.00155739"/>  <!-- iiwa link3 3.5 kg scaled -->
            <joint name="joint3" axis="0 0 1" range="-2.96706 2.96706" actuatorfrcrange="-45 45" armature="0.03"/>  <!-- +-170 deg; 176 N m x 0.256; the task's elbow coordinate -->
            <geom type="capsule" fromto="0 0 0 0 0 0.1724" size="0.045" rgba="0.9 0.9 0.9 1"/>
            <body name="link4" pos="0 0 0.1724">  <!-- 0.8 x 0.2155 m (iiwa); elbow at 0.288 + 0.336 m -->
              <inertial mass="1.120656" pos="0 -0.0272 0.0536" diaginertia="0.00348364 0.00122952 0.00336069"/>  <!-- iiwa link4 3.5 kg scaled -->
              <joint name="joint4" axis="0 1 0" range="-2.0944 2.0944" actuatorfrcrange="-45 45" armature="0.03"/>  <!-- +-120 deg; 176 N m x 0.256 -->
              <geom type="capsule" fromto="0 0 0 0 0 0.1476" size="0.04" rgba="1 0.42 0.04 1"/>
              <body name="link5" pos="0 0 0.1476">  <!-- 0.8 x 0.1845 m (iiwa) -->
                <inertial mass="1.120656" pos="-0.00008 -0.0168 0.0608" diaginertia="0.0020492 0.0017828 0.000920091"/>  <!-- iiwa link5 3.5 kg scaled -->
                <joint name="joint5" axis="0 0 1" range="-2.96706 2.96706" actuatorfrcrange="-28 28" armature="0.02"/>  <!-- +-170 deg; 110 N m x 0.256 -->
                <geom type="capsule" fromto="0 0 0 0 0 0.1724" size="0.035" rgba="0.9 0.9 0.9 1"/>
                <body name="link6" pos="0 0 0.1724">  <!-- 0.8 x 0.2155 m (iiwa); wrist at 0.288 + 0.336 + 0.320 m -->
                  <inertial mass="0.576337" pos="0 0.00032 0.00048" diaginertia="0.00100411 0.000737712 0.000963124"/>  <!-- iiwa link6 1.8 kg scaled -->
                  <joint name="joint6" axis="0 1 0" range="-2.0944 2.0944" actuatorfrcrange="-10 10" armature="0.01"/>  <!-- +-120 deg; 40 N m x 0.256 -->
                  <geom type="capsule" fromto="0 0 0 0 0 0.0648" size="0.035" rgba="1 0.42 0.04 1"/>
                  <body name="link7" pos="0 0 0.0648">  <!-- 0.8 x 0.081 m (iiwa) -->
                    <inertial mass="0.384225" pos="0 0 0.016" diaginertia="0.00020492 0.00020492 0.00020492"/>  <!-- iiwa link7 1.2 kg scaled -->
                    <joint name="joint7" axis="0 0 1" range="-3.05433 3.05433" actuatorfrcrange="-10 10" armature="0.01"/>  <!-- +-175 deg; 40 N m x 0.256 -->
                    <geom type="cylinder" fromto="0 0 0 0 0 0.036" size="0.03" rgba="0.2 0.2 0.2 1"/>
                    <site name="ee" pos="0 0 0.036" size="0.01"/>  <!-- flange: 0.8 x 0.045 m (iiwa attachment site); 0.0648 + 0.036 = 0.101 m -->
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>  <!-- joint torque interface (paper, Section VI-A: 3 kHz); limits as on the joints -->
    <motor name="joint1" joint="joint1" ctrlrange="-82 82"/>
    <motor name="joint2" joint="joint2" ctrlrange="-82 82"/>
    <motor name="joint3" joint="joint3" ctrlrange="-45 45"/>
    <motor name="joint4" joint="joint4" ctrlrange="-45 45"/>
    <motor name="joint5" joint="joint5" ctrlrange="-28 28"/>
    <motor name="joint6" joint="joint6" ctrlrange="-10 10"/>
    <motor name="joint7" joint="joint7" ctrlrange="-10 10"/>
  </actuator>
  <!-- Metadata read by flexbase_control.model.RobotModel (MuJoCo ignores it). -->
  <custom>
    <text name="flexbase_base_body" data="base"/>
    <text name="flexbase_ee_site" data="ee"/>
    <text name="flexbase_elbow_joint" data="joint3"/>
  </custom>
</mujoco>
