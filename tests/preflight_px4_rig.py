"""Real PX4 SITL with one parameter changed, for tests/test_preflight.py (run inside a network namespace):

    python tests/preflight_px4_rig.py --build DIR --out DIR --key FILE --param NAME=VALUE

The server (``towline sim ch5_three_leaders_6dof --autopilot px4``) and one PX4 v1.16 instance per vehicle, the
mission's parameters set on each as ``towline run`` sets them (``mission.px4_sitl``) except NAME on instance 0;
then ``towline agent --uav 0`` twice: with the default ``--params check`` (it must refuse), and with ``--params
set`` (it sets the parameter and goes on: it is stopped once its preflight is done).  Then instance 0's value
of NAME is read back over MAVLink by pymavlink, independently of the agent.  Prints one JSON line."""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

from mission.catalog import load_scenario
from mission.px4_sitl import (
    INT32,
    check_build,
    instance_command,
    instance_env,
    mission_params,
    prepare_instances,
    set_parameters,
)
from towline.wiring import vehicle_port

SCENARIO = "ch5_three_leaders_6dof"


def _agent(out: Path, key: str, mode: str, name: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "mission.cli", "agent", "--scenario", SCENARIO, "--uav", "0",
                             "--key", key, "--params", mode, "--stats", str(out / f"agent_{mode}.json"),
                             "--ready-file", str(out / f"agent_{mode}.ready")],
                            stdout=subprocess.DEVNULL, stderr=open(out / f"agent_{mode}.log", "w"))  # fmt: skip


def _read(port: int, sysid: int, name: str, is_int: bool) -> float:
    """``name`` as PX4 instance ``sysid`` holds it, read with pymavlink (PARAM_REQUEST_READ; PX4 sends an INT32 as
    the float with the same four bytes), independently of the agent's MAVSDK."""
    import os
    import struct

    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=254, dialect="common")
    try:
        conn.wait_heartbeat(timeout=30)
        for _ in range(5):
            conn.mav.param_request_read_send(sysid, 1, name.encode(), -1)
            m = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=1.0)
            if m is not None and m.param_id.rstrip("\x00") == name:
                v = m.param_value
                return float(struct.unpack("<i", struct.pack("<f", v))[0]) if is_int else float(v)
    finally:
        conn.close()
    raise SystemExit(f"no PARAM_VALUE for {name}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--build", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--key", required=True)
    ap.add_argument("--param", required=True)
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    name, value = args.param.split("=")
    sc = load_scenario(SCENARIO, [], sitl=True)
    n = sc.agents.n_agents
    build = check_build(args.build)
    procs = [subprocess.Popen([sys.executable, "-m", "mission.cli", "sim", SCENARIO, "--autopilot", "px4", "--key",
                               args.key, "--out", str(out / "sim"), "--ready-file", str(out / "sim_ready")],
                              stdout=subprocess.DEVNULL, stderr=open(out / "sim.log", "w"))]  # fmt: skip
    rc = prepare_instances(out, n, build=build)
    env = instance_env(rc)
    for i in range(n):
        procs.append(subprocess.Popen(instance_command(build, out, i), env=env, stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL, cwd=out / "px4" / str(i)))  # fmt: skip
    result: dict = {}
    try:
        deadline = time.monotonic() + 180
        while not (out / "sim_ready").exists():
            assert time.monotonic() < deadline, "the server did not get ready"
            time.sleep(0.2)
        params = mission_params(sc)
        for i in range(n):
            p = dict(params)
            if i == 0:
                p[name] = (float(value), params[name][1])
            set_parameters(vehicle_port(i), i + 1, p)
        for mode in ("check", "set"):
            agent = _agent(out, args.key, mode, name)
            deadline = time.monotonic() + 90
            while agent.poll() is None and not (out / f"agent_{mode}.ready").exists():
                assert time.monotonic() < deadline, f"agent --params {mode}: neither refused nor ready"
                time.sleep(0.2)
            if agent.poll() is None:
                agent.send_signal(signal.SIGTERM)  # preflight done, stream healthy: that is all this rig asks
            agent.wait(30)
            result[mode] = json.loads((out / f"agent_{mode}.json").read_text())
        result["after"] = {name: _read(vehicle_port(0), 1, name, params[name][1] == INT32)}
    finally:
        for p in reversed(procs):
            p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
    print(json.dumps({m: {"exit_reason": r["exit_reason"], "preflight": r["preflight"]} if m != "after" else r
                      for m, r in result.items()}))  # fmt: skip


if __name__ == "__main__":
    main()
