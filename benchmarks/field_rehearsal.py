"""The field rehearsal against the loopback run (issue 16): the same PX4 mission flown twice, once with every
process on one loopback and the server's own payload stream, once with ``--topology field`` (each drone a
namespace holding its PX4 and its agent, the payload a namespace holding a PX4 sensor pod fed over HIL and
``towline payload-node``, the server a namespace of its own, all on a bridge), and the figures side by side.

    sudo python benchmarks/field_rehearsal.py [--scenario ch5_three_leaders_6dof] [--duration 30] [--px4 DIR]

Prints, per topology: the final position and attitude errors (and the attitude's RMS and max over the last
10 s), the settling time, the cables' least tension, the real-time factor, the payload stream's rate at the
agents, the agents' loop latency (a sample's arrival to the setpoint it produced, p50 / p99) and, for the field
run, how far the pod's EKF2 was from the truth over the mission (position and attitude, RMS and max: the
stream's own error) and how often the payload node stopped the stream.  Each run sits in a network namespace
of its own (``mission.netns``); both need root and PX4."""

from __future__ import annotations

import argparse
import glob
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mission.netns import Netns  # noqa: E402


def fly(topology: str, args, out: Path) -> dict:
    cmd = [sys.executable, "-m", "mission.cli", "run", args.scenario, "--autopilot", "px4", "--px4", args.px4,
           "--duration", str(args.duration), "--topology", topology, "--out", str(out), *args.extra]  # fmt: skip
    t0 = time.monotonic()
    print(f"[{topology}] flying {args.scenario} for {args.duration:g} s ...", flush=True)
    with Netns(f"tl-bench-{topology[:4]}-{os.getpid()}") as ns:
        proc = subprocess.run([*ns.prefix(), *cmd], cwd=REPO, capture_output=True, text=True)
    (out.parent / f"{out.name}.log").write_text(proc.stdout + proc.stderr)
    print(f"[{topology}] exit {proc.returncode} after {time.monotonic() - t0:.0f} s wall", flush=True)
    return json.loads((out / "summary.json").read_text())


def pod_error(out: Path) -> dict:
    """The pod's EKF2 (its ULog's vehicle_attitude and vehicle_local_position, on the sim clock) against the
    server's truth of the payload over the mission: position (m) and attitude (deg), RMS and max."""
    from pyulog import ULog

    from sim_bridge.truth_log import load_truth
    from towline.attitude import quat_to_dcm, rotation_angle_rad

    m = json.loads((out / "mission.json").read_text())
    truth = load_truth(out / "sim")
    t, x = truth["t_s"], truth["payload"]
    n = len(truth["vehicle_pos"][0])
    ulog = ULog(sorted(glob.glob(str(out / "px4" / str(n) / "log" / "*" / "*.ulg")))[-1])
    att = ulog.get_dataset("vehicle_attitude").data
    pos = ulog.get_dataset("vehicle_local_position").data
    origin = np.array(json.loads((out / "payload_node.json").read_text())["ekf_origin_m"])
    dp, da = [], []
    for ts in np.arange(m["mission_start_s"], m["mission_end_s"], 0.05):
        i = min(np.searchsorted(t, ts), len(t) - 1)
        j = min(np.searchsorted(att["timestamp"] * 1e-6, t[i]), len(att["timestamp"]) - 1)
        k = min(np.searchsorted(pos["timestamp"] * 1e-6, t[i]), len(pos["timestamp"]) - 1)
        q = np.array([att[f"q[{c}]"][j] for c in range(4)])
        da.append(np.degrees(rotation_angle_rad(quat_to_dcm(q).T @ quat_to_dcm(x[i, :4]))))
        p = origin + np.array([pos["x"][k], pos["y"][k], pos["z"][k]])
        dp.append(float(np.linalg.norm(p - x[i, 4:7])))
    dp, da = np.array(dp), np.array(da)
    return {"pos_rms_m": float(np.sqrt(np.mean(dp**2))), "pos_max_m": float(dp.max()),
            "att_rms_deg": float(np.sqrt(np.mean(da**2))), "att_max_deg": float(da.max())}  # fmt: skip


def late_attitude(out: Path, last_s: float = 10.0) -> dict:
    """The payload's attitude error against the reference (truth, the trace) over the mission's last ``last_s``:
    RMS and max, deg (a steadier figure of the wander than the final instant)."""
    from towline.attitude import mrp_to_dcm, quat_to_dcm, rotation_angle_rad

    d = np.load(out / "trace.npz")
    sel = d["t_s"] >= d["t_s"][-1] - last_s
    e = np.array([np.degrees(rotation_angle_rad(mrp_to_dcm(r).T @ quat_to_dcm(q)))
                  for r, q in zip(d["reference_mrp"][sel], d["payload_quat_wxyz"][sel], strict=True)])  # fmt: skip
    return {"rms_deg": float(np.sqrt(np.mean(e**2))), "max_deg": float(e.max())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="ch5_three_leaders_6dof")
    ap.add_argument("--duration", type=float, default=30.0)
    shared = str(REPO.parent / "shared" / "px4-sitl-v1.16.0")
    ap.add_argument("--px4", default=os.environ.get("TOWLINE_PX4_BUILD", shared))
    ap.add_argument("--out", default=f"/tmp/field-rehearsal-{os.getpid()}")
    ap.add_argument("extra", nargs="*", help="more towline run arguments (after --)")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = {}
    for topology in ("loopback", "field"):
        s = fly(topology, args, out / topology)
        rows[topology] = s
    pe = pod_error(out / "field")

    def g(v, f):
        return "n/a" if v is None else format(v, f)

    print(f"\n{args.scenario}, {args.duration:g} s on PX4 v1.16 (runs under {out}):")
    print(f"{'':34s} {'loopback':>12s} {'field':>12s}")
    lines = [("final position error (m)", lambda s: s["payload"]["final_position_error_m"], ".4f"),
             ("final attitude error (deg)", lambda s: s["payload"]["final_attitude_error_deg"], ".2f"),
             ("settling after the step (s)", lambda s: s["payload"]["settling_time_s"], ".2f"),
             ("least cable tension (N)", lambda s: s["cables"]["min_tension_N"], ".2f"),
             ("real-time factor", lambda s: s["sitl"]["realtime_factor"], ".2f"),
             ("payload stream at the agents (Hz)", lambda s: s["sitl"]["payload_stream_rate_hz"], ".0f"),
             ("agent loop latency p50 (ms)", lambda s: s["sitl"]["agent_loop_latency_ms_p50"], ".2f"),
             ("agent loop latency p99 (ms)", lambda s: s["sitl"]["agent_loop_latency_ms_p99"], ".2f"),
             ("stream packets rejected", lambda s: s["sitl"]["payload_packets_rejected"], "d"),
             ("failed", lambda s: "yes" if s.get("failed") else "no", "s")]  # fmt: skip
    for name, get, f in lines:
        print(f"{name:34s} {g(get(rows['loopback']), f):>12s} {g(get(rows['field']), f):>12s}")
    late = {k: late_attitude(out / k) for k in rows}
    for key, label in (("rms_deg", "RMS"), ("max_deg", "max")):
        name = f"attitude error, last 10 s {label} (deg)"
        print(f"{name:34s} {late['loopback'][key]:>12.2f} {late['field'][key]:>12.2f}")
    node = rows["field"]["sitl"].get("payload_node", {})
    print(f"\nfield: the pod's EKF2 against the truth over the mission: position RMS {pe['pos_rms_m']:.3f} m "
          f"(max {pe['pos_max_m']:.3f}), attitude RMS {pe['att_rms_deg']:.2f} deg (max {pe['att_max_deg']:.2f}); "
          f"payload node: {len(node.get('stops', []))} stop(s) {[s['why'] for s in node.get('stops', [])]}, sent "
          f"{node.get('sent', {})}")  # fmt: skip


if __name__ == "__main__":
    main()
