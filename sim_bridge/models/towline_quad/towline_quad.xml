<?xml version="1.0"?>
<!--
  Towline quadrotor, PX4 quad-x layout, for sim_bridge.physics.jsbsim_vehicle.JsbsimVehicle.

  JSBSim structural frame: x aft, y right, z up, origin here at the CoG.  The body frame is
  FRD with its origin at the CoG, so a rotor at body (x, y, z) sits at structural (-x, y, -z).

  Rotors (PX4 CA_ROTOR<i>, airframe 10016_none_iris / 10015_gazebo-classic_iris; motor i+1):
    rotor0 front right, CCW seen from above -> reaction yaw moment +z (nose right)
    rotor1 rear left,   CCW                 -> +z
    rotor2 front left,  CW                  -> -z
    rotor3 rear right,  CW                  -> -z
  Each rotor is an external BODY force along body -z whose magnitude (lbf; JSBSim's external
  force magnitude is in lbf whatever a unit attribute says) the Python side writes every step,
  and an external BODY moment km * thrust (lbf*ft) about body +-z computed from it here.
  The cable force is an external LOCAL (NED) force at the CoG: magnitude fixed at 1/4.4482216
  so that its x/y/z properties take newtons.

  The defaults are the thesis' Table C-1 UAV (1 kg, inertia diag(0.062, 0.062, 0.125) kg m^2).
  JsbsimVehicle loads this file as it is for those; for another mass, inertia or gravity it
  loads a copy with the values marked "@param" rewritten (mass, inertia, GM, and the feet's
  spring and damping scaled with the mass).  The arm length (rotor locations), km and the drag
  coefficient are properties it writes after loading; the values here are its defaults.
-->
<fdm_config name="towline_quad" version="2.0" release="BETA">
  <fileheader>
    <author>Towline</author>
    <description>Minimal 1 kg quad-x multirotor: four rotor thrusts and drag torques as external
      reactions, linear drag relative to the air, four contact feet, a cable force.</description>
  </fileheader>

  <!-- A sphere of radius 6378137 m (towline.geo.EARTH_RADIUS_M, so JSBSim's latitude and
       longitude are exactly towline.geo's flat-earth mapping of the NED position) that does not
       rotate, with g = 9.81 m/s^2 at its surface (GM = g R^2): JSBSim's gravity is then the
       g = 9.81 the agents and the point-mass model use.  (WGS-84 would give 9.813 at 52 deg N plus
       Coriolis terms: a 3 mm/s^2 mismatch that an open-loop hover integrates to 0.15 m in 10 s.) -->
  <planet name="towline_sphere">
    <semimajor_axis unit="FT"> 20925646.325459316 </semimajor_axis>
    <semiminor_axis unit="FT"> 20925646.325459316 </semiminor_axis>
    <rotation_rate unit="RAD/SEC"> 0.0 </rotation_rate>
    <GM unit="FT3/SEC2"> 1.4093271106613616e+16 </GM> <!-- @param gravity -->
    <J2> 0.0 </J2>
  </planet>

  <metrics>
    <wingarea unit="M2"> 0.1 </wingarea>
    <wingspan unit="M"> 0.45 </wingspan>
    <chord unit="M"> 0.2 </chord>
    <htailarea unit="M2"> 0.0 </htailarea>
    <htailarm unit="M"> 0.0 </htailarm>
    <vtailarea unit="M2"> 0.0 </vtailarea>
    <vtailarm unit="M"> 0.0 </vtailarm>
    <location name="AERORP" unit="M"> <x> 0.0 </x> <y> 0.0 </y> <z> 0.0 </z> </location>
    <location name="EYEPOINT" unit="M"> <x> 0.0 </x> <y> 0.0 </y> <z> 0.0 </z> </location>
    <location name="VRP" unit="M"> <x> 0.0 </x> <y> 0.0 </y> <z> 0.0 </z> </location>
  </metrics>

  <mass_balance>
    <!-- 0.062, 0.062, 0.125 kg m^2 (thesis Table C-1) in slug ft^2 (1 slug ft^2 = 1.3558179 kg m^2): JSBSim's
         own KG*M2 factor is 1.35594, 9e-5 off, so the file gives the exact value in JSBSim's unit. -->
    <ixx unit="SLUG*FT2"> 0.04572885325519045 </ixx> <!-- @param inertia -->
    <iyy unit="SLUG*FT2"> 0.04572885325519045 </iyy>
    <izz unit="SLUG*FT2"> 0.09219526865965817 </izz>
    <ixy unit="SLUG*FT2"> 0.0 </ixy>
    <ixz unit="SLUG*FT2"> 0.0 </ixz>
    <iyz unit="SLUG*FT2"> 0.0 </iyz>
    <emptywt unit="KG"> 1.0 </emptywt> <!-- @param mass -->
    <location name="CG" unit="M"> <x> 0.0 </x> <y> 0.0 </y> <z> 0.0 </z> </location>
  </mass_balance>

  <!-- Four feet 5 cm below the CoG (body z = +0.05), 0.1 m out in x and y.  Each: 2500 N/m,
       50 N s/m (@param: x mass), so the vehicle sinks ~1 mm and its vertical bounce is critically
       damped.  JSBSim resolves static friction as a constraint: a landed vehicle does not creep. -->
  <ground_reactions>
    <contact type="STRUCTURE" name="foot_front_right">
      <location unit="M"> <x> -0.1 </x> <y> 0.1 </y> <z> -0.05 </z> </location>
      <static_friction> 1.0 </static_friction>
      <dynamic_friction> 0.8 </dynamic_friction>
      <spring_coeff unit="N/M"> 2500 </spring_coeff>
      <damping_coeff unit="N/M/SEC"> 50 </damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="foot_rear_left">
      <location unit="M"> <x> 0.1 </x> <y> -0.1 </y> <z> -0.05 </z> </location>
      <static_friction> 1.0 </static_friction>
      <dynamic_friction> 0.8 </dynamic_friction>
      <spring_coeff unit="N/M"> 2500 </spring_coeff>
      <damping_coeff unit="N/M/SEC"> 50 </damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="foot_front_left">
      <location unit="M"> <x> -0.1 </x> <y> -0.1 </y> <z> -0.05 </z> </location>
      <static_friction> 1.0 </static_friction>
      <dynamic_friction> 0.8 </dynamic_friction>
      <spring_coeff unit="N/M"> 2500 </spring_coeff>
      <damping_coeff unit="N/M/SEC"> 50 </damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="foot_rear_right">
      <location unit="M"> <x> 0.1 </x> <y> 0.1 </y> <z> -0.05 </z> </location>
      <static_friction> 1.0 </static_friction>
      <dynamic_friction> 0.8 </dynamic_friction>
      <spring_coeff unit="N/M"> 2500 </spring_coeff>
      <damping_coeff unit="N/M/SEC"> 50 </damping_coeff>
    </contact>
  </ground_reactions>

  <external_reactions>
    <!-- km = rotor drag torque / thrust, in feet (default 0.016 m); the linear drag coefficient
         in lbf per ft/s (default 0.1 N s/m).  Both are written from Python at start. -->
    <property value="0.0524934"> towline/rotor-km-ft </property>
    <property value="0.0068522"> towline/drag-lbf_per_fps </property>

    <!-- a = arm_length / sqrt(2) = 0.159099 m for the default 0.225 m arm; Python rewrites
         external_reactions/rotorN/location-{x,y,z}-in for other arm lengths. -->
    <force name="rotor0" frame="BODY">
      <location unit="M"> <x> -0.159099 </x> <y> 0.159099 </y> <z> 0.0 </z> </location>
      <direction> <x> 0.0 </x> <y> 0.0 </y> <z> -1.0 </z> </direction>
    </force>
    <force name="rotor1" frame="BODY">
      <location unit="M"> <x> 0.159099 </x> <y> -0.159099 </y> <z> 0.0 </z> </location>
      <direction> <x> 0.0 </x> <y> 0.0 </y> <z> -1.0 </z> </direction>
    </force>
    <force name="rotor2" frame="BODY">
      <location unit="M"> <x> -0.159099 </x> <y> -0.159099 </y> <z> 0.0 </z> </location>
      <direction> <x> 0.0 </x> <y> 0.0 </y> <z> -1.0 </z> </direction>
    </force>
    <force name="rotor3" frame="BODY">
      <location unit="M"> <x> 0.159099 </x> <y> 0.159099 </y> <z> 0.0 </z> </location>
      <direction> <x> 0.0 </x> <y> 0.0 </y> <z> -1.0 </z> </direction>
    </force>

    <moment name="rotor0_drag" frame="BODY">
      <function>
        <product>
          <property> external_reactions/rotor0/magnitude </property>
          <property> towline/rotor-km-ft </property>
        </product>
      </function>
      <direction> <x> 0.0 </x> <y> 0.0 </y> <z> 1.0 </z> </direction>
    </moment>
    <moment name="rotor1_drag" frame="BODY">
      <function>
        <product>
          <property> external_reactions/rotor1/magnitude </property>
          <property> towline/rotor-km-ft </property>
        </product>
      </function>
      <direction> <x> 0.0 </x> <y> 0.0 </y> <z> 1.0 </z> </direction>
    </moment>
    <moment name="rotor2_drag" frame="BODY">
      <function>
        <product>
          <property> external_reactions/rotor2/magnitude </property>
          <property> towline/rotor-km-ft </property>
        </product>
      </function>
      <direction> <x> 0.0 </x> <y> 0.0 </y> <z> -1.0 </z> </direction>
    </moment>
    <moment name="rotor3_drag" frame="BODY">
      <function>
        <product>
          <property> external_reactions/rotor3/magnitude </property>
          <property> towline/rotor-km-ft </property>
        </product>
      </function>
      <direction> <x> 0.0 </x> <y> 0.0 </y> <z> -1.0 </z> </direction>
    </moment>

    <!-- The cable: world NED force at the CoG; x, y, z written in newtons every step. -->
    <force name="cable" frame="LOCAL">
      <location unit="M"> <x> 0.0 </x> <y> 0.0 </y> <z> 0.0 </z> </location>
      <direction> <x> 1.0 </x> <y> 0.0 </y> <z> 0.0 </z> </direction>
    </force>
  </external_reactions>

  <!-- Linear drag against the velocity relative to the air (JSBSim's wind and turbulence),
       body axes: F = -c v_air. -->
  <aerodynamics>
    <axis name="ROLL"/>
    <axis name="PITCH"/>
    <axis name="YAW"/>
    <axis name="X">
      <function name="aero/towline/drag-x-lbs">
        <product>
          <value> -1.0 </value>
          <property> towline/drag-lbf_per_fps </property>
          <property> velocities/u-aero-fps </property>
        </product>
      </function>
    </axis>
    <axis name="Y">
      <function name="aero/towline/drag-y-lbs">
        <product>
          <value> -1.0 </value>
          <property> towline/drag-lbf_per_fps </property>
          <property> velocities/v-aero-fps </property>
        </product>
      </function>
    </axis>
    <axis name="Z">
      <function name="aero/towline/drag-z-lbs">
        <product>
          <value> -1.0 </value>
          <property> towline/drag-lbf_per_fps </property>
          <property> velocities/w-aero-fps </property>
        </product>
      </function>
    </axis>
  </aerodynamics>
</fdm_config>
