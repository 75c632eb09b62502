"""A stock ground station switching one vehicle's mode during a run (issue 16's pilot takeover), as a process
of its own on the run's network:

    python tests/gcs_mode_switch.py --sysid 2 [--mode LOITER | --param NAME=VALUE] [--port 14550] [--watch-s 8]

It listens where QGroundControl does (udpin 0.0.0.0:14550: every vehicle's GCS link sends there, PX4 and the
embedded autopilot alike), waits for a HEARTBEAT from the vehicle's autopilot, and answers that datagram's
sender with pymavlink's own ``set_mode`` (for a PX4 vehicle: COMMAND_LONG DO_SET_MODE with PX4's custom mode;
``LOITER`` is PX4's Hold, which a vehicle without RC accepts).  Then it watches that vehicle's heartbeats for
``--watch-s`` seconds.  It prints one JSON line: ``sent_monotonic_s`` (CLOCK_MONOTONIC, the machine's clock
every process shares: comparable with the agent's own ``time.monotonic`` records), the COMMAND_ACK's result
and the modes the vehicle showed after the switch as ``[[monotonic_s, custom_mode], ...]``.  With ``--param`` it
sets a REAL32 parameter instead (pymavlink's ``param_set_send``; ``ack_result`` the value the PARAM_VALUE echo
carries), and the modes then are the autopilot's own doing (a battery failsafe after ``BAT1_CAPACITY=1``); each
mode comes with the HEARTBEAT's ``system_status``: ``[[monotonic_s, custom_mode, system_status], ...]``.
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink's mavutil picks its dialect: the vehicles speak v2

from pymavlink import mavutil  # noqa: E402

from towline.wiring import AUTOPILOT_COMPID, GCS_PORT  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sysid", type=int, required=True)
    ap.add_argument("--mode", default="LOITER")
    ap.add_argument("--param", metavar="NAME=VALUE", help="set this REAL32 parameter instead of a mode")
    ap.add_argument("--port", type=int, default=GCS_PORT)
    ap.add_argument("--watch-s", type=float, default=8.0)
    ap.add_argument("--timeout-s", type=float, default=20.0)
    args = ap.parse_args()
    conn = mavutil.mavlink_connection(f"udpin:0.0.0.0:{args.port}", source_system=255, source_component=190,
                                      dialect="common")  # fmt: skip
    deadline = time.monotonic() + args.timeout_s
    while True:
        m = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=1.0)
        if time.monotonic() > deadline:
            raise SystemExit(f"no HEARTBEAT from system {args.sysid} within {args.timeout_s:g} s")
        if m is not None and m.get_srcSystem() == args.sysid and m.get_srcComponent() == AUTOPILOT_COMPID:
            break  # conn.last_address is now this vehicle's GCS link, conn.messages["HEARTBEAT"] its heartbeat
    conn.target_system, conn.target_component = args.sysid, AUTOPILOT_COMPID
    sent = time.monotonic()
    name = None
    if args.param:
        name, _, value = args.param.partition("=")
        conn.mav.param_set_send(args.sysid, AUTOPILOT_COMPID, name.encode(), float(value),
                                mavutil.mavlink.MAV_PARAM_TYPE_REAL32)  # fmt: skip
    else:
        conn.set_mode(args.mode)
    ack, modes = None, []
    end = sent + args.watch_s
    while time.monotonic() < end:
        m = conn.recv_match(type=["HEARTBEAT", "COMMAND_ACK", "PARAM_VALUE"], blocking=True, timeout=0.5)
        if m is None or m.get_srcSystem() != args.sysid:
            continue
        if m.get_type() == "COMMAND_ACK" and m.command == mavutil.mavlink.MAV_CMD_DO_SET_MODE and ack is None:
            ack = m.result
        elif m.get_type() == "PARAM_VALUE" and name is not None and m.param_id == name and ack is None:
            ack = m.param_value
        elif m.get_type() == "HEARTBEAT" and m.get_srcComponent() == AUTOPILOT_COMPID:
            modes.append([time.monotonic(), m.custom_mode, m.system_status])
    print(json.dumps({"sent_monotonic_s": sent, "ack_result": ack, "modes": modes}), flush=True)


if __name__ == "__main__":
    main()
