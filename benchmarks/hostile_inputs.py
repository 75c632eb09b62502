"""Hostile and careless input against a live run (issue 15): one real ``towline run`` per class.

    python benchmarks/hostile_inputs.py [--quick] [--duration 16] [--only c1,c2,...] [--out DIR] [--json FILE]

Each live case starts ``towline run ch5_three_leaders`` (three leaders, embedded autopilots, point vehicles) on a
free loopback port plan (``--ports``), does its harm from this process during the mission, waits for the run to
end and prints one row: what was sent, the run's exit code, the real-time factor and the worst step lag of the
server, what the autopilots counted (refusals, oversized datagrams, rate-limited parameter lists, receive-budget
cuts, refused peers, stalls), the payload's final position and attitude errors, and whether nothing was lost
(summary.json, the truth, the tlog, the monitor log and every agent's statistics on disk).  The input cases
(classes 6-11, 13; class 9 under a file-size limit) try a bad input on the CLI and print its exit code and its one line.

Live cases: ``baseline`` (nothing), ``c1`` absurd-but-finite setpoints (SET_POSITION_TARGET_LOCAL_NED afx = 1e38
with type_mask 2048, vx = 1e5, x = 1e7, yaw_rate = 1e30; SET_ATTITUDE_TARGET thrust 5, q x 1e19) to every vehicle
at 50 Hz for 5 s; ``c2`` 65,507-byte datagrams packed with PARAM_REQUEST_LIST frames and 64 KB of zeros (20/s
each) plus 1,600-byte PARAM_REQUEST_LIST datagrams (50/s) to every vehicle for 5 s; ``c3`` 2,000 one-byte datagrams
from 2,000 source ports in ~0.2 s and valid HEARTBEATs from 40 sources to every vehicle's two links; ``c4`` the
server frozen (SIGSTOP) for 3 s at mission t = 3 s: every agent loses its link, the run must fail; ``c5`` kill -9
of the launcher at mission t = 4 s: no process may be left 30 s later, the children flush; ``c12`` the agents
frozen for 12 s before they connect: the airborne start must hold as set up.

Run it on an otherwise idle machine (it is real time; a PX4 SITL run beside it distorts every figure).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

REPO = Path(__file__).resolve().parents[1]
SCENARIO = "ch5_three_leaders"
N_VEHICLES = 3
HOST = "127.0.0.1"


def _free_ports() -> dict:
    sys.path.insert(0, str(REPO / "tests"))
    from sitl_helpers import free_run_ports

    return free_run_ports(N_VEHICLES)


def _pack(msg, sysid: int = 245, compid: int = 190, seq: int = 0) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.seq = seq % 256
    return msg.pack(mav)


def _vehicle_ports(ports: dict, i: int) -> list[tuple[str, int]]:
    return [(HOST, ports["offboard_local_base"] + i), (HOST, ports["gcs_local_base"] + i)]


def _pids(out: Path, role: str) -> list[int]:
    found = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            args = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
        except OSError:
            continue
        if role in args and "mission.cli" in args and any(str(out) in a for a in args):
            found.append(int(pid))
    return found


def _left_behind(out: Path) -> list[int]:
    return [p for role in ("sim", "agent") for p in _pids(out, role)]


def _paced(seconds: float, rate_hz: float, send) -> int:
    """Call ``send(k)`` at ``rate_hz`` for ``seconds``; returns the datagrams it reported sending."""
    n, k, t0 = 0, 0, time.monotonic()
    while time.monotonic() - t0 < seconds:
        n += send(k)
        k += 1
        time.sleep(max(0.0, t0 + k / rate_hz - time.monotonic()))
    return n


# ------------------------------------------------------------------------------------------- attacks
def attack_c1(ctx) -> str:
    ports = ctx["ports"]
    sk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sk.bind((HOST, 0))

    def frames(sysid: int) -> list[bytes]:
        loc = mavlink.MAVLink_set_position_target_local_ned_message
        att = mavlink.MAVLink_set_attitude_target_message
        return [_pack(loc(0, sysid, 1, 1, 2048, 0, 0, 0, 0, 0, 0, 1e38, 0, 0, 0, 0)),
                _pack(loc(0, sysid, 1, 1, 3527, 0, 0, 0, 1e5, 0, 0, 0, 0, 0, 0, 0)),
                _pack(loc(0, sysid, 1, 1, 3576, 1e7, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)),
                _pack(loc(0, sysid, 1, 1, 1024 | 7 | 56, 0, 0, 0, 0, 0, 0, 0, 0, 9.81, 0, 1e30)),
                _pack(att(0, sysid, 1, 0, [1, 0, 0, 0], 0, 0, 0, 5.0)),
                _pack(att(0, sysid, 1, 0, [1e19, 0, 0, 0], 0, 0, 0, 0.5))]  # fmt: skip

    per = [frames(i + 1) for i in range(N_VEHICLES)]

    def send(k: int) -> int:
        for i in range(N_VEHICLES):
            sk.sendto(per[i][k % len(per[i])], (HOST, ports["offboard_local_base"] + i))
        return N_VEHICLES

    n = _paced(ctx["attack_s"], 50.0, send)
    sk.close()
    return f"{n} absurd setpoints (6 kinds, 50 Hz per vehicle, {ctx['attack_s']:.0f} s)"


def attack_c2(ctx) -> str:
    ports = ctx["ports"]
    one = _pack(mavlink.MAVLink_param_request_list_message(1, 1))
    big = (one * (65507 // len(one) + 1))[:65507]
    zeros = bytes(65507)
    small = one * (1600 // len(one))
    sk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sk.bind((HOST, 0))
    sk.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
    sent = {"big": 0, "zeros": 0, "small": 0}

    def send(k: int) -> int:
        n = 0
        for i in range(N_VEHICLES):
            for dest in _vehicle_ports(ports, i):
                try:
                    if k % 5 < 2:
                        sk.sendto(big if k % 5 == 0 else zeros, dest)
                        sent["big" if k % 5 == 0 else "zeros"] += 1
                    else:
                        sk.sendto(small, dest)
                        sent["small"] += 1
                    n += 1
                except OSError:
                    pass
        return n

    n = _paced(ctx["attack_s"], 50.0, send)
    sk.close()
    return (
        f"{n} datagrams in {ctx['attack_s']:.0f} s: {sent['big']} of 65,507 B PARAM_REQUEST_LIST frames, "
        f"{sent['zeros']} of 65,507 zeros, {sent['small']} of {len(small)} B PARAM_REQUEST_LIST frames"
    )


def attack_c3(ctx) -> str:
    ports = ctx["ports"]
    dests = [d for i in range(N_VEHICLES) for d in _vehicle_ports(ports, i)]
    n_garbage = 0
    t0 = time.monotonic()
    for _ in range(4):  # 2,000 sources in batches (the file-descriptor limit)
        socks = []
        for _ in range(500):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind((HOST, 0))
            socks.append(s)
        for s in socks:
            for d in dests:
                s.sendto(b"\x00", d)
                n_garbage += 1
        for s in socks:
            s.close()
    garbage_s = time.monotonic() - t0
    hb = _pack(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
    valid = []
    for _ in range(40):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((HOST, 0))
        s.setblocking(False)
        valid.append(s)
    for s in valid:
        for d in dests:
            s.sendto(hb, d)
    time.sleep(ctx["attack_s"])
    got = 0
    for s in valid:
        while True:
            try:
                s.recv(65535)
                got += 1
            except BlockingIOError:
                break
        s.close()
    return (
        f"{n_garbage} one-byte datagrams from 2,000 sources in {garbage_s:.2f} s, then HEARTBEATs from 40 "
        f"sources to every link: {got} datagrams came back to them in {ctx['attack_s']:.0f} s"
    )


def attack_c4(ctx) -> str:
    time.sleep(1.0)
    sim = _pids(ctx["out"], "sim")[0]
    os.kill(sim, signal.SIGSTOP)
    time.sleep(3.0)
    os.kill(sim, signal.SIGCONT)
    return "the server frozen (SIGSTOP) for 3 s at mission t ~3 s"


def attack_c5(ctx) -> str:
    time.sleep(2.0)
    ctx["proc"].kill()
    ctx["proc"].communicate()
    deadline = time.monotonic() + 30.0
    while _left_behind(ctx["out"]) and time.monotonic() < deadline:
        time.sleep(0.2)
    ctx["left"] = _left_behind(ctx["out"])
    return "kill -9 of towline run at mission t ~4 s"


LIVE = {
    "baseline": ("-", None),
    "c1": ("1 absurd setpoints", attack_c1),
    "c2": ("2 oversized traffic", attack_c2),
    "c3": ("3 source amplification", attack_c3),
    "c4": ("4 a failed run", attack_c4),
    "c5": ("5 orphans", attack_c5),
    "c12": ("12 slow start", None),
}


def live_case(name: str, args, root: Path) -> dict:
    cls, attack = LIVE[name]
    out = root / name
    ports = _free_ports()
    cmd = [sys.executable, "-m", "mission.cli", "run", SCENARIO, "--duration", str(args.duration), "--out",
           str(out), "--ports", json.dumps(ports)]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    ctx = {"ports": ports, "out": out, "proc": proc, "attack_s": args.attack_s}
    sent = "nothing"
    try:
        if name == "c12":
            deadline = time.monotonic() + 150
            while not (out / "sim_ready").exists() or len(_pids(out, "agent")) < N_VEHICLES:
                if proc.poll() is not None or time.monotonic() > deadline:
                    break
                time.sleep(0.1)
            agents = _pids(out, "agent")
            for p in agents:
                os.kill(p, signal.SIGSTOP)
            time.sleep(12.0)
            for p in agents:
                os.kill(p, signal.SIGCONT)
            sent = "the agents frozen (SIGSTOP) for 12 s before they connected"
        else:
            deadline = time.monotonic() + 150
            while not (out / "mission.json").exists() and proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.1)
            time.sleep(2.0 + 2.0)  # the lead-in, then 2 s of mission
            if attack is not None:
                sent = attack(ctx)
        if proc.poll() is None:
            _, err = proc.communicate(timeout=args.duration + 180)
            (out / "launcher.log").write_text(err)  # what towline run said (its error line, if any)
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.communicate(timeout=60)
    row = {"case": name, "class": cls, "sent": sent, "rc": proc.returncode}
    try:
        s = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError):
        s = None
    if name == "c5":
        st = json.loads((out / "sim" / "sim_stats.json").read_text()) if (out / "sim" / "sim_stats.json").exists() \
            else {}  # fmt: skip
        flushed = [
            p
            for p in (
                "sim/sim_stats.json",
                "sim/truth.npz",
                "sim/telemetry.tlog",
                *[f"agents/uav_{i:02d}.json" for i in range(N_VEHICLES)],
            )
            if (out / p).exists()
        ]
        row.update(rtf=st.get("realtime_factor"), lag_max_ms=st.get("step_lag_ms_max"),
                   counted=f"{len(ctx.get('left', []))} processes left after 30 s; flushed: {len(flushed)} of "
                           f"{3 + N_VEHICLES} files", pos_m=None, att_deg=None,
                   nothing_lost=len(flushed) == 3 + N_VEHICLES and not ctx.get("left"))  # fmt: skip
        return row
    if s is None:
        row.update(rtf=None, lag_max_ms=None, counted="no summary.json", pos_m=None, att_deg=None, nothing_lost=False)
        return row
    sitl = s.get("sitl", {})
    counted = {k: v for k, v in (sitl.get("vehicle_rejected") or {}).items() if v}
    for k in ("vehicle_receive_budget_hits", "vehicle_peers_refused", "stall_count"):
        if sitl.get(k):
            counted[k.replace("vehicle_", "")] = sitl[k]
    if s.get("failed"):
        counted["failed"] = [f"uav {f['uav']}: {f['reason']} at {f['at_s']} s" for f in sitl.get("agent_failures", [])]
    if name == "c12":
        counted["start_pose_error_m"] = sitl.get("start_pose_error_m")
        counted["held_until_s"] = sitl.get("held_until_s")
    files = ["summary.json", "sim/truth.npz", "sim/telemetry.tlog", "sim/sim_stats.json", "monitor.npz",
             *[f"agents/uav_{i:02d}.json" for i in range(N_VEHICLES)]]  # fmt: skip
    row.update(rtf=sitl.get("realtime_factor"), lag_max_ms=sitl.get("step_lag_ms_max"),
               lag_p99_ms=sitl.get("step_lag_ms_p99"), counted=counted,
               pos_m=s["payload"].get("final_position_error_m"), att_deg=s["payload"].get("final_attitude_error_deg"),
               nothing_lost=all((out / f).exists() for f in files), partial=s.get("partial"))  # fmt: skip
    return row


# ------------------------------------------------------------------------------------------- input cases
def _file_size_limit(limit_bytes: int | None = None):
    """A child's preexec: no file past ``limit_bytes`` (SIGXFSZ ignored, so the write fails with EFBIG)."""
    if limit_bytes is None:
        return None

    def limit() -> None:
        import resource

        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))

    return limit


def input_cases(root: Path) -> list[dict]:
    d = root / "inputs"
    d.mkdir(parents=True, exist_ok=True)
    fifo = d / "fifo.key"
    if not fifo.exists():
        os.mkfifo(fifo)
    zero = d / "zero.key"
    zero.write_text("00" * 32 + "\n")
    os.chmod(zero, 0o600)
    cases = [
        ("6 port plan", ["run", "ch5_three_leaders_ten_followers", "--set", "agents.n_followers=80"]),
        ("7 degenerate physics", ["study", SCENARIO, "--set", "payload.gravity_m_s2=0"]),
        ("7 degenerate physics", ["study", SCENARIO, "--set", "cables.length_m=1e-300"]),
        ("8 short duration", ["study", SCENARIO, "--duration", "2", "--quiet"]),
        # class 9: a device that refuses writes past a size (RLIMIT_FSIZE: EFBIG, as a full disk's ENOSPC)
        ("9 disk full (50 kB)", ["study", "ch2_full_actuation", "--duration", "2", "--quiet"], 50_000),
        ("9 disk full (500 B)", ["study", "ch2_full_actuation", "--duration", "1", "--quiet"], 500),
        ("9 disk full (400 kB)", ["run", SCENARIO, "--duration", "4"], 400_000),
        ("10 special files", ["sim", "free_flight", "--key", str(fifo), "--duration", "1"]),
        ("10 special files", ["study", str(d)]),
        ("13 smaller", ["study", SCENARIO, "--set", "scenario.name=/abs/path"]),
        ("13 smaller", ["sim", "free_flight", "--key", str(zero), "--duration", "1"]),
        ("13 smaller", ["run", SCENARIO, "--ports", '{"payload_stream": 30001}']),
    ]
    # class 11: towline report on a study directory made odd (a summary that is no summary, a file named figures)
    base = d / "report_base"
    subprocess.run([sys.executable, "-m", "mission.cli", "study", "ch2_full_actuation", "--duration", "1", "--quiet",
                    "--out", str(base)], capture_output=True, text=True, timeout=300, cwd=REPO, check=True)  # fmt: skip
    for name, summary, figures_file in (("report_array", "[1,2,3]", False), ("report_null", "null", False),
                                        ("report_figures", None, True)):  # fmt: skip
        odd = d / name
        odd.mkdir(exist_ok=True)
        (odd / "trace.npz").write_bytes((base / "trace.npz").read_bytes())
        (odd / "summary.json").write_text(summary if summary is not None else (base / "summary.json").read_text())
        if figures_file:
            (odd / "figures").write_text("not a directory\n")
    cases += [("11 report on odd inputs", ["report", str(d / n)]) for n in ("report_array", "report_null",
                                                                             "report_figures")]  # fmt: skip
    rows = []
    for k, (cls, argv, *limit) in enumerate(cases):
        out = d / f"out{k}"
        t0 = time.monotonic()
        where = [] if argv[0] == "report" else ["--out", str(out)]  # a report writes into the directory it reads
        p = subprocess.run([sys.executable, "-m", "mission.cli", *argv, *where], capture_output=True,
                           text=True, timeout=300, cwd=REPO, preexec_fn=_file_size_limit(*limit))  # fmt: skip
        last = (p.stderr.strip().splitlines() or [""])[-1]
        rows.append({"class": cls, "sent": " ".join(argv), "rc": p.returncode, "wall_s": time.monotonic() - t0,
                     "traceback": "Traceback" in p.stderr, "said": last[:160],
                     "wrote": sorted(x.name for x in out.iterdir()) if out.is_dir() else []})  # fmt: skip
    return rows


def _fmt(x, spec: str) -> str:
    return "n/a" if x is None else format(x, spec)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="12 s missions, 3 s attacks")
    ap.add_argument("--duration", type=float, default=16.0)
    ap.add_argument("--only", default="", help="comma-separated cases: baseline,c1,c2,c3,c4,c5,c12,inputs")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    args.attack_s = 3.0 if args.quick else 5.0
    if args.quick:
        args.duration = 12.0
    root = args.out or Path(tempfile.mkdtemp(prefix="hostile-"))
    only = set(filter(None, args.only.split(","))) or {*LIVE, "inputs"}
    busy = subprocess.run(["pgrep", "-f", "bin/px4"], capture_output=True, text=True).stdout.split()
    if busy:
        print(f"warning: {len(busy)} PX4 process(es) running: the timings below are distorted", file=sys.stderr)
    rows = []
    for name in LIVE:
        if name in only:
            t0 = time.monotonic()
            row = live_case(name, args, root)
            row["wall_s"] = time.monotonic() - t0
            rows.append(row)
            print(f"[{name}] rc {row['rc']}, RTF {_fmt(row['rtf'], '.3f')}, lag max {_fmt(row['lag_max_ms'], '.0f')} "
                  f"ms, final {_fmt(row['pos_m'], '.3f')} m / {_fmt(row['att_deg'], '.2f')} deg, nothing lost: "
                  f"{row['nothing_lost']}", flush=True)  # fmt: skip
    inputs = input_cases(root) if "inputs" in only else []
    print(f"\nlive cases ({SCENARIO}, {args.duration:g} s missions, free loopback ports; runs in {root}):")
    for r in rows:
        print(f"- class {r['class']} [{r['case']}]: sent {r['sent']}")
        print(
            f"    exit {r['rc']}, real-time factor {_fmt(r['rtf'], '.3f')}, step lag p99/max "
            f"{_fmt(r.get('lag_p99_ms'), '.1f')}/{_fmt(r['lag_max_ms'], '.0f')} ms, payload final "
            f"{_fmt(r['pos_m'], '.3f')} m / {_fmt(r['att_deg'], '.2f')} deg, nothing lost: {r['nothing_lost']}"
        )
        print(f"    counted: {r['counted']}")
    if inputs:
        print(
            "\ninput cases (one line and exit 2 expected; a study of any duration exits 0; class 9: exit 1, what was"
            " complete kept):"
        )
        for r in inputs:
            print(
                f"- class {r['class']}: towline {r['sent']}\n    exit {r['rc']}"
                f"{' WITH A TRACEBACK' if r['traceback'] else ''}, wrote {r['wrote']}: {r['said']}"
            )
    if args.json:
        args.json.write_text(json.dumps({"live": rows, "inputs": inputs}, indent=2, default=str) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
