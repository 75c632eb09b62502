"""``towline payload-node`` on real PX4 v1.16 as the payload's sensor pod (``tests/payload_node_px4_rig.py``):
the node requests HIGHRES_IMU at 250 Hz and ODOMETRY at 50 Hz from PX4's onboard link, waits for EKF2 to be
valid, and streams PX4's own estimate in the contract; the agents' receiver accepts every frame, and the pose
is the server's truth of the body to EKF2's accuracy."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from towline.keys import generate_key

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.px4


def test_px4s_own_estimate_becomes_the_payload_stream(tmp_path: Path):
    from px4_helpers import require_px4

    from mission.netns import Netns

    build = require_px4()
    kf = tmp_path / "k.key"
    kf.write_text(generate_key().hex())
    kf.chmod(0o600)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    with Netns(f"tl-pod-{os.getpid()}") as ns:
        p = subprocess.run([*ns.prefix(), sys.executable, str(REPO / "tests" / "payload_node_px4_rig.py"),
                            str(tmp_path / "rig"), str(kf), "14", str(build)],
                           capture_output=True, text=True, timeout=300, env=env, cwd=REPO)  # fmt: skip
    assert p.returncode == 0, p.stderr[-3000:]
    r = json.loads(p.stdout.strip().splitlines()[-1])
    node, rx = r["node"], r["receiver"]
    assert node["counters"]["starts"] == 1 and node["stops"] == [], node  # EKF2 valid once, and it stayed so
    assert rx["accepted"] == rx["datagrams"] and rx["malformed"] == 0, rx  # PX4's NaN covariances made contract
    # PX4 gave 250 / 50 Hz on request: several seconds of both (measured ~1840 / ~370 in 14 s after EKF2's start)
    assert rx["HIGHRES_IMU"] > 5 * rx["ODOMETRY"] * 0.9 and rx["ODOMETRY"] > 150, rx
    # EKF2 on the simulated RTK-grade GNSS, the EKF origin's 1e-7 deg steps (~1 cm): measured 0.5-1.9 cm / 0.3 deg
    # off the truth of the vehicle standing at its spawn point; 10 cm / 2 deg is far from a wrong frame or origin
    assert r["pose_error_m"] < 0.10 and r["attitude_error_deg"] < 2.0, r
    print("payload node on PX4:", {k: r[k] for k in ("pose_error_m", "attitude_error_deg", "truth_dt_s", "poses")}, rx)
    assert abs(r["truth_dt_s"]) < 0.01, r  # the stream's time is the simulation's: PX4's lockstepped clock
