"""Whose hand on real PX4 (issue 16): during a ``towline run --autopilot px4`` one agent's process is frozen
(SIGSTOP for ``--freeze-s``, a companion computer that hangs), its setpoints stop, and PX4's own offboard-loss
failsafe (COM_OF_LOSS_T 0.3 s, COM_OBL_RC_ACT 5: Hold) takes the vehicle.  Once the agent runs again it must read
that mode change as the autopilot's failsafe, not as a pilot's switch (``agents.process.failsafe.PilotWatch``:
PX4's CURRENT_MODE keeps the user's intended mode, OFFBOARD, and its HEARTBEAT says MAV_STATE_CRITICAL).

    sudo python benchmarks/px4_offboard_freeze.py [--px4 ../shared/px4-sitl-v1.16.0] [--out /tmp/freeze]

Prints the frozen agent's exit reason, whose hand it read and from which report (HEARTBEAT or CURRENT_MODE), when
it saw the mode change after the freeze began (CLOCK_MONOTONIC; its MAVSDK reads PX4's queued reports once it runs
again) and its ``setpoint_rate_hz_min`` (0: the agent's own stall, which its statistics show beside the autopilot's
failsafe).  Runs in a network namespace of its own (needs root and ``ip``), ~1.5 min on two cores."""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def agent_pid(out: Path, uav: int) -> int | None:
    """The pid of the run's agent ``uav`` (its command line names the run's directory and ``--uav N``)."""
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"agent" in cmd and b"--uav" in cmd and cmd[cmd.index(b"--uav") + 1] == str(uav).encode():
            if str(out).encode() in b" ".join(cmd):
                return int(d.name)
    return None


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument(
        "--px4", default=os.environ.get("TOWLINE_PX4_BUILD", str(REPO.parent / "shared" / "px4-sitl-v1.16.0"))
    )
    ap.add_argument("--out", default="/tmp/towline-px4-freeze")
    ap.add_argument("--uav", type=int, default=1)
    ap.add_argument("--freeze-s", type=float, default=1.5)
    ap.add_argument("--at-s", type=float, default=5.0, help="mission time of the freeze")
    args = ap.parse_args()
    sys.path.insert(0, str(REPO / "tests"))
    from px4_helpers import start_px4_run
    from sitl_helpers import stop_run, wait_for_mission

    from mission.bus_log import BusRecorder
    from mission.netns import Netns
    from towline.wiring import MONITOR_PORT

    out = Path(args.out).resolve()
    with Netns(f"tl-freeze-{os.getpid()}") as ns:
        proc = start_px4_run(ns, Path(args.px4), "ch5_three_leaders_6dof", out, 16.0)
        sock = ns.bind_udp(MONITOR_PORT)
        sock.settimeout(0.2)
        try:
            target = wait_for_mission(proc, out, timeout_s=400)["mission_start_s"] + args.at_s
            rec = BusRecorder(late_join=True)
            while rec.sim_time_s < target:
                try:
                    rec.handle(sock.recv(65536), time.monotonic())
                except TimeoutError:
                    continue
            pid = agent_pid(out, args.uav)
            assert pid is not None, f"agent {args.uav} not found"
            frozen_at = time.monotonic()
            os.kill(pid, signal.SIGSTOP)
            time.sleep(args.freeze_s)
            os.kill(pid, signal.SIGCONT)
            proc.communicate(timeout=400)
        finally:
            sock.close()
            stop_run(proc)
    a = json.loads((out / "agents" / f"uav_{args.uav:02d}.json").read_text())
    t = a.get("takeover") or {}
    print(json.dumps({"exit_reason": a["exit_reason"], "by": t.get("by"), "report": t.get("report"),
                      "seen_after_freeze_s": None if not t else round(t["seen_wall_s"] - frozen_at, 3),
                      "setpoint_rate_hz_min": a.get("setpoint_rate_hz_min")}))  # fmt: skip


if __name__ == "__main__":
    main()
