"""The wiring contract (DESIGN.md, "The SITL system"): every fixed port, the port rule, and the MAVLink
system and component ids the processes speak as.  One home for what the server, the agents and the launcher
must agree on; each of them may move the whole plan (tests do, to free ports) but starts from these.

Vehicle ``i`` (0-based) is MAVLink system ``i + 1``.  Its autopilot's offboard link is bound to
``OFFBOARD_LOCAL_BASE + i`` and sends to the vehicle's API port (``vehicle_port``): 14540+i up to i = 9, as
PX4; PX4 makes every instance above 9 send to 14549, which separate agent processes cannot share, and
14540+i would hit the GCS port 14550 at i = 10, so Towline uses 14700+i from i = 10 on.  Its GCS link is
bound to ``GCS_LOCAL_BASE + i`` and sends to ``GCS_PORT``.  PX4 instance ``i`` connects to the simulator on
TCP ``HIL_PORT_BASE + i``.  The payload stream, the monitoring bus and the GCS command link are broadcasts
to ``BROADCAST_ADDR`` (SITL: loopback only)."""

from __future__ import annotations

BROADCAST_ADDR = "127.255.255.255"  # SITL broadcasts stay on 127.0.0.0/8; a field deployment sets its own
PAYLOAD_STREAM_PORT = 14650  # the signed payload-IMU stream (every agent binds it, SO_REUSEADDR)
MONITOR_PORT = 14651  # the monitoring bus: the server's and the agents' telemetry, any number of listeners
COMMAND_PORT = 14652  # the GCS -> leaders command link (followers never bind it)
GCS_PORT = 14550  # the single-consumer GCS port (QGroundControl, MAVProxy), as with PX4

VEHICLE_PORT_BASE = 14540  # vehicle i's API port (where its agent listens) for i <= VEHICLE_PORT_LOW_MAX
VEHICLE_PORT_HIGH_BASE = 14700  # ... and from i = VEHICLE_PORT_LOW_MAX + 1 on: 14700+i
VEHICLE_PORT_LOW_MAX = 9
OFFBOARD_LOCAL_BASE = 14580  # the autopilot's offboard link is bound to 14580+i
GCS_LOCAL_BASE = 18570  # the autopilot's GCS link is bound to 18570+i
HIL_PORT_BASE = 4560  # PX4 instance i connects to the simulator on TCP 4560+i (PX4 fixes 4560)

SERVER_SYSID = 250  # the simulation server on the monitoring bus (its component: 1)
ONBOARD_COMPID = 191  # MAV_COMP_ID_ONBOARD_COMPUTER: every agent, as its vehicle's sysid
AUTOPILOT_COMPID = 1  # MAV_COMP_ID_AUTOPILOT1: every vehicle's autopilot


def vehicle_port(index: int, low_base: int = VEHICLE_PORT_BASE, high_base: int = VEHICLE_PORT_HIGH_BASE) -> int:
    """The API port of vehicle ``index`` (0-based): ``low_base + i`` up to i = 9, ``high_base + i`` after."""
    return low_base + index if index <= VEHICLE_PORT_LOW_MAX else high_base + index


def vehicle_sysid(index: int) -> int:
    """The MAVLink system id of vehicle ``index`` (0-based), its autopilot's and its agent's."""
    return index + 1


# A serial link (a companion computer on a flight controller's TELEM port, the payload computer on its sensor pod):
# ``serial://DEVICE:BAUD``, MAVSDK's form (its CliArg splits at the first ':' after the path and wants a path from
# '/'), which the payload node's pymavlink link takes too.  The rates: the POSIX termios ones both transports set.
SERIAL_BAUDS = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 576000, 921600, 1000000, 1500000,
                2000000, 3000000)  # fmt: skip
SERIAL_EXAMPLE = "serial:///dev/ttyAMA0:921600"


def parse_serial_url(url: str) -> tuple[str, int]:
    """``serial://DEVICE:BAUD`` -> (DEVICE, BAUD); a ValueError saying what is wrong and what is allowed."""
    rest = url[len("serial://") :] if url.startswith("serial://") else None
    if rest is None:
        raise ValueError(f"{url!r}: not a serial URL (e.g. {SERIAL_EXAMPLE})")
    device, sep, baud = rest.rpartition(":")
    if not sep or not device:
        raise ValueError(f"{url!r}: needs a device and a baud rate, serial://DEVICE:BAUD (e.g. {SERIAL_EXAMPLE})")
    if not device.startswith("/") or ":" in device:
        raise ValueError(f"{url!r}: the device must be an absolute path without ':' (e.g. /dev/ttyACM0; a "
                         "/dev/serial/by-path name has ':', use its /dev/tty* target)")  # fmt: skip
    if not baud.isdigit() or int(baud) not in SERIAL_BAUDS:
        raise ValueError(f"{url!r}: baud rate {baud!r} is not one of {', '.join(map(str, SERIAL_BAUDS))}")
    return device, int(baud)
