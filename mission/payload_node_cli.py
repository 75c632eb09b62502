"""``towline payload-node``: the command wiring of ``agents.payload_node`` (the process on the payload's own
computer): its flags, the scenario's shared origin and sensor mounting, the key, the destinations."""

from __future__ import annotations

import json
import logging
import signal
from pathlib import Path

from mission import cli_args as ca
from towline import wiring
from towline.scenario import ScenarioError

log = logging.getLogger(__name__)


def add_parser(sub) -> None:
    p = sub.add_parser("payload-node", help="the payload's sensor node: a MAVLink sensor pod -> the signed stream")
    p.add_argument("--scenario", required=True, metavar="SCENARIO",
                   help="for the shared origin and the sensor's mounting (payload.sensor_*)")  # fmt: skip
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument(
        "--source",
        required=True,
        metavar="URL",
        help="the sensor pod: udpin:0.0.0.0:14560, udpout:HOST:PORT, serial:///dev/ttyACM0:921600",
    )
    p.add_argument("--key", required=True, metavar="FILE", help="the payload stream's signing key")
    p.add_argument(
        "--dest",
        action="append",
        metavar="HOST:PORT",
        help="where the stream goes (repeatable: a subnet broadcast, unicast addresses, a multicast "
        f"group); default {wiring.BROADCAST_ADDR}:{wiring.PAYLOAD_STREAM_PORT}",
    )
    p.add_argument(
        "--mount-rpy-deg",
        metavar="R,P,Y",
        help="the sensor's orientation on the payload (roll, pitch, yaw of its FRD axes in the payload's); "
        "default the scenario's payload.sensor_mount_rpy_deg",
    )
    p.add_argument(
        "--lever-arm-m",
        metavar="X,Y,Z",
        help="the sensor's position in the payload body frame (FRD) from the payload's body origin, m; "
        "default the scenario's payload.sensor_lever_arm_m",
    )
    p.add_argument(
        "--check-s",
        type=ca.seconds,
        default=2.0,
        metavar="S",
        help="the source healthy this long before the stream (re)starts",
    )
    p.add_argument(
        "--min-rate-fraction",
        type=ca.finite,
        default=0.8,
        metavar="F",
        help="HIGHRES_IMU and ODOMETRY at no less than F of 250 / 50 Hz",
    )
    p.add_argument(
        "--clock-tolerance",
        type=ca.finite,
        default=0.2,
        metavar="F",
        help="the source's clock must run at 1 +- F s per wall second (default 0.2; a SITL pod on a lockstep "
        "simulator runs at its real-time factor: towline run --topology field passes 0.9)",
    )
    p.add_argument(
        "--pod-params",
        choices=("check", "off"),
        default="check",
        help="check (default): stream only once the pod's EKF2_GPS_CHECK and EKF2_IMU_CTRL leave out what breaks "
        "a carried, never-armed pod's estimate (docs/field-deployment.md); off: a source without PX4's parameters",
    )
    p.add_argument("--multicast-ttl", type=int, default=1, metavar="N")
    p.add_argument("--duration", type=ca.seconds, metavar="S", help="stop after S seconds")
    p.add_argument("--stats", metavar="FILE", help="write the node's statistics (JSON) here at exit")
    p.set_defaults(func=cmd_payload_node)


def mounting(sc, mount_rpy_deg: str | None, lever_arm_m: str | None) -> tuple[tuple, tuple]:
    """The sensor's mounting: the scenario's ``payload.sensor_mount_rpy_deg`` and ``payload.sensor_lever_arm_m``,
    each overridden by its flag when given."""
    rpy = sc.payload.sensor_mount_rpy_deg
    arm = sc.payload.sensor_lever_arm_m
    if mount_rpy_deg is not None:
        rpy = ca.three_floats(mount_rpy_deg, "--mount-rpy-deg", "R,P,Y in degrees")
    if lever_arm_m is not None:
        arm = ca.three_floats(lever_arm_m, "--lever-arm-m", "X,Y,Z in metres")
    return tuple(rpy), tuple(arm)


def cmd_payload_node(args) -> int:
    from agents.payload_node import Mounting, PayloadNode, SourceHealth, StreamSender, open_source
    from mission.catalog import load_scenario
    from towline.keys import load_signing_key

    sc = load_scenario(args.scenario, list(args.overrides), True)
    dests = [
        ca.host_port(d, "--dest") for d in (args.dest or [f"{wiring.BROADCAST_ADDR}:{wiring.PAYLOAD_STREAM_PORT}"])
    ]
    mount = Mounting.from_rpy_deg(*mounting(sc, args.mount_rpy_deg, args.lever_arm_m))
    key = load_signing_key(args.key)
    try:
        source = open_source(args.source)
    except ValueError as e:
        raise ScenarioError("--source", "source", str(e)) from None
    origin = (sc.scenario.origin_lat_deg, sc.scenario.origin_lon_deg, sc.scenario.origin_alt_m)
    health = SourceHealth(
        min_rate_fraction=args.min_rate_fraction,
        clock_tolerance=args.clock_tolerance,
        pod_params=args.pod_params == "check",
    )
    node = PayloadNode(source, StreamSender(key, dests, multicast_ttl=args.multicast_ttl), mount, origin, health,
                       check_s=args.check_s, reopen=lambda: open_source(args.source))  # fmt: skip
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    log.info("payload node: %s -> %s", args.source, ", ".join(f"{h}:{p}" for h, p in dests))
    try:
        stats = node.run(args.duration)
    except KeyboardInterrupt:
        stats = node.stats()
    if args.stats:
        Path(args.stats).write_text(json.dumps(stats, indent=2) + "\n")
    return 0
