"""The embedded autopilot: one PX4-compatible MAVLink endpoint per simulated vehicle.

``EmbeddedAutopilot`` is wired like PX4 SITL instance ``i`` (0-based) and behaves like PX4
(v1.16, with PX4's own SIH simulator as the reference) for offboard use, so that a stock
MAVSDK or pymavlink script flies it unmodified:

* Links (UDP, loopback, non-blocking): the offboard/API link is bound to
  ``host:14580+i`` and sends to ``host:14540+i`` for ``i <= 9`` and ``host:14700+i`` from
  ``i = 10`` on (Towline's rule, DESIGN.md: PX4 itself sends every instance above 9 to 14549);
  the GCS link is bound to ``host:18570+i`` and sends to ``host:14550``.  Like PX4, each link
  also answers whoever talks to it: every address heard from in the last ``PEER_TIMEOUT_S``
  gets the link's traffic too.  MAVLink 2, unsigned (MAVSDK has no signing), sysid ``i+1``,
  compid 1 (MAV_COMP_ID_AUTOPILOT1), type quadrotor, autopilot PX4.
* The ``tap`` (the run's tlog) sees every datagram received on either link and those the offboard link sends:
  the GCS link sends the same streams again at its own rates and with its own sequence numbers, and a log with
  both reads, to pymavlink's ``mavloss.py``, as one sender losing most of its messages.  What the GCS link
  alone sends (replies to a ground station's requests) is the ground station's own log's business.
* ``poll(t_s)`` drains the sockets and handles every message (commands are acknowledged at
  once); ``update(t_s, state)`` runs the flight modes and the position/velocity/acceleration
  controller at ``control_rate_hz`` and returns the ``VehicleCommand`` for the vehicle model
  (held between control ticks); ``send_telemetry(t_s, state)`` streams, rate-limited per
  link and message (call it every server tick).  ``t_s`` is the simulation clock: it is the
  autopilot's boot clock (``time_boot_ms``) and every timeout runs on it.
* Flight modes (PX4 ``nav_state``): AUTO_LOITER (Hold), AUTO_TAKEOFF, AUTO_LAND, AUTO_RTL (Return), AUTO_MISSION,
  ORBIT, OFFBOARD, and with MANUAL_CONTROL POSCTL and ALTCTL (``manual``); the navigator (``navigator``: Return
  with PX4's RTL parameters, Mission, Orbit, DO_CHANGE_SPEED, the geofence) and the mission protocol (``mission``:
  mission, fence and rally plans) are PX4's.  The attitude-only modes (MANUAL, STABILIZED, ACRO) and a mode whose
  requirements are not met (Mission without a mission, Return on the ground, Position without sticks) are
  rejected with MAV_RESULT_TEMPORARILY_REJECTED, as PX4 rejects them.  A battery drains with the rotors' power
  and has PX4's failsafe (``battery``).  SET_MODE is PX4's DO_SET_MODE; CURRENT_MODE goes out as PX4's stream
  sends it; MAVLink FTP is answered as PX4 answers with no file (``ftp``: a ground station's parameter-file open
  fails at once instead of timing out).  docs/ground-stations.md lists the surface and how it compares with PX4.
* Control (PX4 ``PositionControl`` structure, ``MPC_*`` gains and limits from the parameter
  table): position -> velocity (P), velocity -> acceleration (PID with PX4's anti-windup),
  acceleration feed-forward added, then the thrust force ``F = m (a_sp - g e3)`` -- gravity
  compensated and nothing else, as PX4 with ``MPC_USE_HTE = 0`` and an exact hover thrust --
  clipped with vertical priority to ``MPC_THR_MAX`` x max thrust, ``MPC_THR_MIN`` and the tilt
  limit ``min(MPC_TILTMAX_AIR, vehicle max tilt)``, then ``limit_force``.  While landed and
  not asked to climb, the output is idle thrust and the integrators are reset (PX4's takeoff
  handling).
* Frames: the vehicle state is in the shared world NED frame (scenario origin).  Like PX4,
  LOCAL_POSITION_NED and the LOCAL_NED setpoint frame have their origin at the vehicle's own
  start point (``start_ned_m``); GLOBAL_POSITION_INT, HOME_POSITION and GPS_GLOBAL_ORIGIN
  give the mapping to the shared origin.  Geodetic coordinates use a flat-earth (local
  tangent plane, equirectangular) conversion about the shared origin, the project's one
  mapping (``towline.geo``, also the agents') -- see ``ned_to_geodetic``; its error is far below
  the degE7 (1.1 cm) quantisation within a few km of the origin.

Deviations from PX4, on purpose: a setpoint with a NaN/inf in a field its type_mask uses is
dropped and counted (PX4 treats NaN as "not controlled"), as is one that leaves an axis
without any setpoint (PX4 would fail its controller's input check) and one beyond the physical
ranges ``MAX_SETPOINT_*`` (``out_of_range``; PX4 takes any finite value); a HEARTBEAT is also sent
at once when the mode or arming state changes (PX4 waits for the next 1 Hz one), so clients
see mode changes within milliseconds; forced arming (param2 = 21196) skips the checks.

Hostile traffic (issue 15) costs a bounded amount per ``poll``: a datagram longer than PX4's receive
buffer (``MAX_DATAGRAM_BYTES``) is dropped whole (``oversized``), each link reads at most
``POLL_MAX_BYTES`` and stops after ``POLL_BUDGET_S`` (the rest waits in the socket for the next poll; each cut
is counted in the link's ``budget_hits``); a parameter list (34 replies) is sent at most
once per ``PARAM_LIST_INTERVAL_S`` per requesting system/component and ``PARAM_LISTS_PER_INTERVAL`` times per
link (further requests: ``rate_limited``).  Only an address that sent a whole, valid MAVLink frame becomes a
peer, and a link keeps at most ``MAX_PEERS`` of them (more: ``peers_refused``, logged once per link).

Layout, split as PX4 splits its modules: ``link`` (sockets, the port rule from ``towline.wiring``, intake budgets),
``parameters`` (the table and the parameter protocol), ``commands`` (MAV_CMDs), ``setpoints`` (offboard parsing and
bounds), ``modes`` (nav states, arming, hold / takeoff / land, the land detector, offboard loss),
``position_control`` (PX4's PositionControl, compiled), ``streams`` (telemetry and its rates), ``frames`` (shared
NED, LOCAL_NED, geodetic), ``mission`` (the mission protocol), ``navigator`` (Return, Mission, Orbit, geofence),
``manual`` (MANUAL_CONTROL, Position and Altitude), ``battery``; ``embedded`` composes them into
``EmbeddedAutopilot``, one mixin each, the state in its ``__init__``.  The command's way to the motors afterwards
is ``sim_bridge.command_pipeline``'s.
"""

# the package's public names, where they were when it was one module (sim_bridge/autopilot.py)
from sim_bridge.autopilot.embedded import EmbeddedAutopilot
from sim_bridge.autopilot.frames import MAX_ALT_M, geodetic_to_ned, ned_to_geodetic
from sim_bridge.autopilot.link import (
    COMP_ID,
    GCS_LOCAL_BASE,
    GCS_REMOTE_PORT,
    MAX_DATAGRAM_BYTES,
    MAX_PEERS,
    OFFBOARD_LOCAL_BASE,
    OFFBOARD_REMOTE_BASE,
    OFFBOARD_REMOTE_BASE_HIGH,
    PEER_TIMEOUT_S,
    POLL_BUDGET_S,
    POLL_MAX_BYTES,
    Tap,
    offboard_remote_port,
)
from sim_bridge.autopilot.modes import (
    MAIN_ACRO,
    MAIN_ALTCTL,
    MAIN_AUTO,
    MAIN_MANUAL,
    MAIN_OFFBOARD,
    MAIN_POSCTL,
    MAIN_STABILIZED,
    NAV_STATES,
    SUB_LAND,
    SUB_LOITER,
    SUB_MISSION,
    SUB_READY,
    SUB_RTL,
    SUB_TAKEOFF,
    decode_px4_custom_mode,
    px4_custom_mode,
)
from sim_bridge.autopilot.parameters import (
    MISSION_OFFBOARD_LOSS_S,
    PARAM_LIST_INTERVAL_S,
    PARAM_LISTS_PER_INTERVAL,
    PARAM_SPECS,
    ParamSpec,
    thrust_min_fraction,
)
from sim_bridge.autopilot.setpoints import (
    ATT_ATTITUDE,
    ATT_PITCH_RATE,
    ATT_ROLL_RATE,
    ATT_THROTTLE,
    ATT_THRUST_BODY,
    ATT_YAW_RATE,
    MASK_ACCELERATION,
    MASK_POSITION,
    MASK_VELOCITY,
    MAX_SETPOINT_DISTANCE_M,
    MAX_SETPOINT_RATE_RAD_S,
    MAX_SETPOINT_SPEED_M_S,
    MAX_SETPOINT_YAW_RAD,
    SETPOINT_THRUST_MARGIN,
    TM_AX,
    TM_AY,
    TM_AZ,
    TM_FORCE,
    TM_VX,
    TM_VY,
    TM_VZ,
    TM_X,
    TM_Y,
    TM_YAW,
    TM_YAW_RATE,
    TM_Z,
)
from sim_bridge.autopilot.streams import CAPABILITIES, FLIGHT_SW_VERSION, NORMAL_RATES_HZ, ONBOARD_RATES_HZ, STREAM_IDS

__all__ = [
    "EmbeddedAutopilot",
    "Tap",
    "OFFBOARD_LOCAL_BASE",
    "OFFBOARD_REMOTE_BASE",
    "OFFBOARD_REMOTE_BASE_HIGH",
    "GCS_LOCAL_BASE",
    "GCS_REMOTE_PORT",
    "PEER_TIMEOUT_S",
    "MAX_PEERS",
    "MAX_DATAGRAM_BYTES",
    "POLL_MAX_BYTES",
    "POLL_BUDGET_S",
    "COMP_ID",
    "offboard_remote_port",
    "PARAM_LIST_INTERVAL_S",
    "PARAM_LISTS_PER_INTERVAL",
    "ParamSpec",
    "PARAM_SPECS",
    "MISSION_OFFBOARD_LOSS_S",
    "thrust_min_fraction",
    "MAIN_MANUAL",
    "MAIN_ALTCTL",
    "MAIN_POSCTL",
    "MAIN_AUTO",
    "MAIN_ACRO",
    "MAIN_OFFBOARD",
    "MAIN_STABILIZED",
    "SUB_READY",
    "SUB_TAKEOFF",
    "SUB_LOITER",
    "SUB_MISSION",
    "SUB_RTL",
    "SUB_LAND",
    "NAV_STATES",
    "px4_custom_mode",
    "decode_px4_custom_mode",
    "ned_to_geodetic",
    "geodetic_to_ned",
    "MAX_ALT_M",
    "TM_X",
    "TM_Y",
    "TM_Z",
    "TM_VX",
    "TM_VY",
    "TM_VZ",
    "TM_AX",
    "TM_AY",
    "TM_AZ",
    "TM_FORCE",
    "TM_YAW",
    "TM_YAW_RATE",
    "MASK_POSITION",
    "MASK_VELOCITY",
    "MASK_ACCELERATION",
    "ATT_ROLL_RATE",
    "ATT_PITCH_RATE",
    "ATT_YAW_RATE",
    "ATT_THRUST_BODY",
    "ATT_THROTTLE",
    "ATT_ATTITUDE",
    "MAX_SETPOINT_DISTANCE_M",
    "MAX_SETPOINT_SPEED_M_S",
    "SETPOINT_THRUST_MARGIN",
    "MAX_SETPOINT_YAW_RAD",
    "MAX_SETPOINT_RATE_RAD_S",
    "STREAM_IDS",
    "ONBOARD_RATES_HZ",
    "NORMAL_RATES_HZ",
    "CAPABILITIES",
    "FLIGHT_SW_VERSION",
]
