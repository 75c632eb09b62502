"""Real PX4 v1.16 as the payload's sensor pod, for tests/test_payload_node_px4.py (run inside a network
namespace): ``towline sim free_flight --autopilot px4`` with one PX4 instance (the server is its simulator over
HIL, so EKF2 estimates the simulated body's motion), set up as a pod (``mission.topology.POD_PARAMS``), and
``towline payload-node --source udpin:0.0.0.0:14540`` on that instance's onboard link, and the agents' receiver
on the node's destination.

    python tests/payload_node_px4_rig.py OUT KEYFILE SECONDS

Prints one JSON line: the node's statistics, the receiver's counters, the last pose it took and the server's
truth of the body at that time (its truth log)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from agents.payload_stream import PayloadStreamReceiver
from mission.px4_sitl import check_build, instance_command, instance_env, prepare_instances, set_parameters
from mission.topology import POD_PARAMS
from sim_bridge.truth_log import load_truth
from towline.attitude import quat_to_dcm, rotation_angle_rad
from towline.wiring import vehicle_port

STREAM_PORT = 24650
BUILD = "/work/shared/px4-sitl-v1.16.0"


def main() -> None:
    out, key_file, seconds = Path(sys.argv[1]), sys.argv[2], float(sys.argv[3])
    build = check_build(sys.argv[4] if len(sys.argv) > 4 else BUILD)
    out.mkdir(parents=True, exist_ok=True)
    key = bytes.fromhex(Path(key_file).read_text().strip())
    procs = [subprocess.Popen([sys.executable, "-m", "mission.cli", "sim", "free_flight", "--autopilot", "px4",
                               "--key", key_file, "--out", str(out / "sim"), "--ready-file", str(out / "ready")],
                              stdout=subprocess.DEVNULL, stderr=open(out / "sim.log", "w"))]  # fmt: skip
    rc = prepare_instances(out, 1, build=build)
    procs.append(subprocess.Popen(instance_command(build, out, 0), env=instance_env(rc), stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL, cwd=out / "px4" / "0"))  # fmt: skip
    odoms = []
    try:
        t0 = time.monotonic()
        while not (out / "ready").exists():
            assert time.monotonic() - t0 < 120, "the server did not get ready"
            time.sleep(0.2)
        # a pod's own parameters, as the field rehearsal sets them (the node refuses PX4's defaults: 1023 / 7)
        set_parameters(vehicle_port(0), 1, POD_PARAMS)
        node = subprocess.Popen([sys.executable, "-m", "mission.cli", "payload-node", "--scenario", "free_flight",
                                 "--source", f"udpin:0.0.0.0:{vehicle_port(0)}", "--key", key_file, "--dest",
                                 f"127.0.0.1:{STREAM_PORT}", "--duration", str(seconds), "--stats",
                                 str(out / "node.json")],
                                stdout=subprocess.DEVNULL, stderr=open(out / "node.log", "w"))  # fmt: skip
        with PayloadStreamReceiver(key, port=STREAM_PORT) as rx:
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                rx.poll()
                o = rx.latest_odometry
                if o is not None and (not odoms or o is not odoms[-1]):
                    odoms.append(o)
                time.sleep(0.005)
            node.wait(30)
            counters = dict(rx.counters)
    finally:
        for p in reversed(procs):
            p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
    result = {"node": json.loads((out / "node.json").read_text()), "receiver": counters, "poses": len(odoms)}
    if odoms:
        truth = load_truth(out / "sim")
        last = odoms[-1]
        k = int(np.argmin(np.abs(truth["t_s"] - last.time_usec * 1e-6)))
        result["pose_error_m"] = float(np.linalg.norm(last.position_m - truth["vehicle_pos"][k, 0]))
        R_true = quat_to_dcm(truth["vehicle_quat"][k, 0])
        result["attitude_error_deg"] = float(np.degrees(rotation_angle_rad(R_true.T @ last.R)))
        result["truth_dt_s"] = float(truth["t_s"][k] - last.time_usec * 1e-6)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
