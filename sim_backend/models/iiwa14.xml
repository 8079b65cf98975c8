<?xml version="1.0" encoding="utf-8"?>
<!--
  KUKA LBR iiwa 14 R820 class arm, 7 revolute joints, for the passive-DS controller service.

  One file feeds both the simulator (MuJoCo) and the controller's model (pinocchio's MJCF
  parser), so the two dynamics are the same by construction; tests/sim_backend checks it.

  Frames
    Every body frame is world-aligned at q = 0 (arm straight up, "candle" pose) and sits on its
    joint's axis, so each joint axis is a signed unit vector. The axes alternate z, y, z, -y, z,
    y, z: this is KUKA's sign convention as reproduced by the Drake/iiwa_stack description (A4
    turns about -y at q = 0, see below), so joint angles mean the same as on the KUKA pendant.
    Link offsets along z [m]: base->A1 0.1575, A1->A2 0.2025 (base->A2 0.36), A2->A3 0.2045,
    A3->A4 0.2155 (A2->A4 0.42), A4->A5 0.1845, A5->A6 0.2155 (A4->A6 0.40), A6->A7 0.081,
    A7->flange 0.045 (A6->flange 0.126). The flange is at z = 1.306 m at q = 0.

  Inertial parameters (mass [kg], centre of mass [m], principal inertia about the COM [kg m^2])
    Source: RobotLocomotion/drake, manipulation/models/iiwa_description/urdf/
    iiwa14_no_collision.urdf (derived from the IFL-CAMP iiwa_stack iiwa14 xacro). Those values
    are given in the URDF link frames; here they are rotated into the world-aligned frames above
    (all URDF joint rotations are multiples of 90 deg, so the diagonal inertias are only
    permuted, and centre-of-mass coordinates permuted/sign-flipped). Masses are taken unchanged:
    link 1..7 = 5.76, 6.35, 3.5, 3.5, 3.5, 1.8, 1.2 kg (total moving mass 25.61 kg). Note the
    Drake file records that these exceed KUKA's CAD masses for the distal links (e.g. link 7:
    1.2 kg vs 0.31 kg CAD); the heavier set is kept because it is the published, widely used one
    and it lumps in cabling and covers.

  Joint limits (KUKA LBR iiwa 14 R820 datasheet): A1..A7 = +-170, +-120, +-170, +-120, +-170,
    +-120, +-175 deg. Torque limits [Nm]: 320, 320, 176, 176, 110, 40, 40, stored as
    actuatorfrcrange for the controller to read; they clamp nothing here because torques are
    written to qfrc_applied (there are no actuators).

  Armature (reflected rotor inertia) [kg m^2]: 0.40, 0.40, 0.25, 0.25, 0.15, 0.10, 0.10.
    These are ESTIMATES, not published KUKA numbers. Each joint is a motor behind a harmonic
    drive; the motor's inertia J_m appears at the joint multiplied by the square of the ratio N.
    With N ~ 160 (typical harmonic-drive ratio in LWR-class arms; N^2 = 25600) and rotor
    inertias J_m ~ 1.6e-5 (A1, A2), 1.0e-5 (A3, A4), 6e-6 (A5), 4e-6 (A6, A7) kg m^2, scaled
    with each joint's torque rating (bigger motors have bigger rotors), N^2 J_m gives the values
    above, within the 0.1-0.5 kg m^2 order commonly quoted for such joints. They matter most at
    the wrist, where the link inertias are ~1e-3 kg m^2 and the rotor term dominates M(q).

  Damping = 0 and frictionloss = 0 on purpose: the controller supplies all damping, and with no
  unmodelled dissipation the simulator's dynamics equal the controller's model exactly, which
  the energy audit relies on.

  Contacts: robot geoms have contype=2 conaffinity=1, so two robot geoms never collide
  ((2 & 1) == 0 both ways) while a default floor (contype=1 conaffinity=1) still touches them.
  Geometry is plain capsules/cylinders (no meshes) so the file is self-contained; masses come
  from the explicit <inertial> elements only (inertiafromgeom="false").

  Joint limits are MuJoCo limit constraints (soft, hence dissipative): at a stop they do work
  that is neither controller nor external work, so an energy audit is exact only inside the
  ranges. (A free swing that hits the stops loses ~55 J of ~100 J in 10 s that way.)

  Integrator: RK4 at 1 ms. Measured on a free-swinging arm (zero torque, gravity, limits
  disabled for the measurement, start at rest from q = (10, 60, -20, -70, 30, 50, 0) deg, peak
  kinetic energy ~95 J), energy error over 10 s: Euler (MuJoCo's semi-implicit Euler) +7.3 J,
  RK4 -2.8e-7 J (max |dE| 7.6 J vs 4.2e-7 J). The energy audit compares joules, so RK4.
-->
<mujoco model="iiwa14">
  <compiler angle="degree" autolimits="true" inertiafromgeom="false"/>

  <option timestep="0.001" integrator="RK4" gravity="0 0 -9.81"/>

  <default>
    <joint damping="0" frictionloss="0" limited="true" actuatorfrclimited="true"/>
    <geom contype="2" conaffinity="1" rgba="0.9 0.9 0.88 1"/>
    <default class="orange">
      <geom rgba="1.0 0.42 0.04 1"/>
    </default>
  </default>

  <worldbody>
    <light name="top" pos="0 0 3" dir="0 0 -1" directional="true"/>

    <!-- Base (link 0): fixed to the world; its inertia never enters the dynamics. -->
    <body name="link0" pos="0 0 0">
      <inertial pos="-0.1 0 0.07" mass="5" diaginertia="0.05 0.06 0.03"/>
      <geom name="link0_geom" type="cylinder" fromto="0 0 0 0 0 0.1275" size="0.11"/>

      <body name="link1" pos="0 0 0.1575">
        <inertial pos="0 -0.03 0.12" mass="5.76" diaginertia="0.033 0.0333 0.0123"/>
        <joint name="joint1" axis="0 0 1" range="-170 170" armature="0.40"
               actuatorfrcrange="-320 320"/>
        <geom name="link1_geom" type="capsule" fromto="0 0 0 0 0 0.2025" size="0.07"/>

        <body name="link2" pos="0 0 0.2025">
          <inertial pos="-0.0003 0.042 0.059" mass="6.35" diaginertia="0.0305 0.011 0.0304"/>
          <joint name="joint2" axis="0 1 0" range="-120 120" armature="0.40"
                 actuatorfrcrange="-320 320"/>
          <geom name="link2_geom" class="orange" type="capsule" fromto="0 0 0 0 0 0.2045"
                size="0.07"/>

          <body name="link3" pos="0 0 0.2045">
            <inertial pos="0 0.03 0.13" mass="3.5" diaginertia="0.025 0.0238 0.0076"/>
            <joint name="joint3" axis="0 0 1" range="-170 170" armature="0.25"
                   actuatorfrcrange="-176 176"/>
            <geom name="link3_geom" type="capsule" fromto="0 0 0 0 0 0.2155" size="0.065"/>

            <body name="link4" pos="0 0 0.2155">
              <inertial pos="0 -0.034 0.067" mass="3.5" diaginertia="0.017 0.006 0.0164"/>
              <joint name="joint4" axis="0 -1 0" range="-120 120" armature="0.25"
                     actuatorfrcrange="-176 176"/>
              <geom name="link4_geom" class="orange" type="capsule" fromto="0 0 0 0 0 0.1845"
                    size="0.065"/>

              <body name="link5" pos="0 0 0.1845">
                <inertial pos="-0.0001 -0.021 0.076" mass="3.5"
                          diaginertia="0.01 0.0087 0.00449"/>
                <joint name="joint5" axis="0 0 1" range="-170 170" armature="0.15"
                       actuatorfrcrange="-110 110"/>
                <geom name="link5_geom" type="capsule" fromto="0 0 0 0 0 0.2155" size="0.06"/>

                <body name="link6" pos="0 0 0.2155">
                  <inertial pos="0 0.0004 0.0006" mass="1.8" diaginertia="0.0049 0.0036 0.0047"/>
                  <joint name="joint6" axis="0 1 0" range="-120 120" armature="0.10"
                         actuatorfrcrange="-40 40"/>
                  <geom name="link6_geom" class="orange" type="capsule" fromto="0 0 0 0 0 0.081"
                        size="0.06"/>

                  <body name="link7" pos="0 0 0.081">
                    <inertial pos="0 0 0.02" mass="1.2" diaginertia="0.001 0.001 0.001"/>
                    <joint name="joint7" axis="0 0 1" range="-175 175" armature="0.10"
                           actuatorfrcrange="-40 40"/>
                    <geom name="link7_geom" type="cylinder" fromto="0 0 0 0 0 0.045"
                          size="0.045"/>
                    <!-- Tool flange: 0.045 m past A7's origin, 0.126 m past the A6 axis; axes
                         world-aligned at q = 0 (z out of the flange). -->
                    <site name="ee" pos="0 0 0.045" size="0.01" rgba="0.2 0.8 0.2 1"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
