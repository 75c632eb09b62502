"""summary.json of a SITL run (``towline run``), from the server's truth, the logger's
record of the monitoring bus (the followers' published estimates) and each agent's
statistics: the study's metrics (DESIGN.md keys, mode "sitl") plus ``sitl.*``.

Times are on the mission clock (0 at the mission start the launcher fixed).  Quantities
the truth does not carry are null: the leaders' feedback share (a commanded quantity
inside each agent) and the cable direction error (its reference lives in the agent)."""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path

import numpy as np

from agents.laws.setup import agent_layout, leader_agents, reference_at
from mission.lockstep import StudyResult, TowingSeries
from mission.metrics import summarize
from mission.trace import write_trace
from sim_bridge.truth_log import load_truth
from towline.attitude import mrp_to_dcm, quat_to_dcm, quat_to_mrp
from towline.commands import ReferenceChange
from towline.measurement import continuous_quat
from towline.scenario import Scenario

log = logging.getLogger(__name__)
# an airborne mission starts "as planned" if the payload is this close to where the run set it up: ten times
# the pose noise of the stream, far below the metres a slow start sank it (issue 15, class 12)
START_POSE_TOLERANCE_M = 0.2


def read_stats_json(path: Path) -> dict | None:
    """A statistics file, or None if it is missing or unreadable (a process killed while writing)."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def sitl_summary(sc: Scenario, out: Path, mission: dict) -> dict:
    truth = load_truth(out / "sim")
    res, origin, changes, leaders_agree = _mission_result(sc, out, truth, mission)
    write_trace(out / "trace.npz", res, mode="sitl")  # towline report reads a run as it reads a study
    s = summarize(res)
    s["mode"] = "sitl"
    s["mission_start_s"] = mission["mission_start_s"]
    if mission.get("lift_start_s") is not None:
        s["ground_start"] = ground_start_summary(sc, truth, mission, origin)
    s["cables"]["final_direction_error_deg"] = None
    s["cables"]["direction_settling_time_s"] = None
    sim_stats = read_stats_json(out / "sim" / "sim_stats.json") or {}  # a killed server wrote none
    agents = [read_stats_json(out / "agents" / f"uav_{i:02d}.json") for i in range(sc.agents.n_agents)]
    s["sitl"] = _sitl_section(sc, out, truth, mission["mission_start_s"], sim_stats, agents)
    if sc.scenario.finish == "land":
        s["landing"] = landing_summary(sc, truth, mission, agents, sim_stats.get("autopilots") or [])
    s["timing"] = {"wall_s": sim_stats.get("wall_s"), "realtime_factor": sim_stats.get("realtime_factor")}
    # live GCS changes (towline reference): the metrics above are against the reference the leaders flew
    s["reference_changes"] = [c.as_json() for c in changes]
    s["reference_changes_leaders_agree"] = leaders_agree
    return s


def _mission_result(sc: Scenario, out: Path, truth: dict, mission: dict):
    """The mission window of the truth as a study's result (the same metrics and trace as a study): (the
    StudyResult, the references' origin (3,) shared NED, the leaders' reference changes, whether they agree)."""
    t_all = truth["t_s"]
    start, end = mission["mission_start_s"], mission["mission_end_s"]
    sel = (t_all >= start) & (t_all <= end + 1e-9)
    # the estimates are logged from the agents' first published sample on: drop earlier rows
    if not sel.any():
        reasons = [json.loads(f.read_text()).get("exit_reason") for f in sorted((out / "agents").glob("uav_*.json"))]
        raise RuntimeError(f"no mission flown: the run ended at t = {t_all[-1]:.1f} s, before the mission start "
                           f"{start:.1f} s (agents: {reasons})")  # fmt: skip
    t = t_all[sel] - start
    x = truth["payload"][sel]
    q = x[:, :4].copy()
    prev = None
    for k in range(q.shape[0]):
        q[k] = continuous_quat(q[k], prev)
        prev = q[k]
    mrp = quat_to_mrp(q)
    # references are relative to the start pose (airborne: the payload hanging at start_altitude_m) or to the
    # lift-off hover pose (ground: start_altitude_m above where the payload lay when the lift started)
    origin = np.array([0.0, 0.0, -sc.scenario.start_altitude_m])
    if mission.get("lift_start_s") is not None:
        k0 = min(int(np.searchsorted(t_all, mission["lift_start_s"])), t_all.size - 1)
        origin = truth["payload"][k0, 4:7] + origin
    lay = agent_layout(sc)
    changes, leaders_agree = _reference_changes(out, leader_agents(sc), start)
    ref = np.zeros((t.size, 6))
    for k, tk in enumerate(t):
        r = reference_at(sc, tk, changes)
        ref[k, :3], ref[k, 3:] = r.sigma, r.r + origin
    state = x.copy()
    state[:, :4] = q
    P = lay.attach_m  # towline.payload.rim_points, as the server lays them out
    winch = "winch_tension" in truth  # the chapter 6 leader body is vehicle 0, before the single-cable vehicles
    pos = truth["vehicle_pos"][sel][:, 1:] if winch else truth["vehicle_pos"][sel]
    R = quat_to_dcm(q)
    d = pos - (np.einsum("tij,nj->tni", R, P) + x[:, None, 4:7])
    cable_force = truth["tension"][sel][..., None] * (d / np.linalg.norm(d, axis=-1, keepdims=True))  # on the payload
    lr = lay.leader_rows
    fl = cable_force[:, lr]
    body = np.einsum("tji,tnj->tni", R, fl)  # R^T f
    lw = np.concatenate([np.cross(P[lr][None], body), fl], axis=-1)
    est = _follower_estimates(out / "monitor.npz", lay.follower_rows, t, start, winch)
    e_l = np.concatenate([mrp - ref[:, :3], x[:, 4:7] - ref[:, 3:]], axis=-1)
    towed = TowingSeries(
        tension=truth["tension"][sel], uav_pos=pos, leader_uav_force=truth["force"][sel][:, lr],
        uav_force=truth["force"][sel][:, 1:] if winch else truth["force"][sel],
        cable_err_deg=np.full(truth["tension"][sel].shape, np.nan), attach_m=P,
    )  # fmt: skip
    lfb = np.full_like(lw, np.nan)
    if winch:
        lw, lfb, towed = _winch_leader(sc, truth, sel, state, ref, towed)
    res = StudyResult(
        scenario=sc, alone=False, t_s=t, state=state, mrp=mrp, ref=ref, leader_wrench=lw,
        leader_feedback=lfb, leader_error6=e_l,
        estimates=est, follower_command=cable_force[:, lay.follower_rows],
        wall_s=0.0, towing=towed,
    )  # fmt: skip
    return res, origin, changes, leaders_agree


def _follower_estimates(mon_path: Path, follower_rows, t, start: float, winch: bool) -> np.ndarray:
    """The followers' published estimates (``est_mrp``, ``est_pos`` on the monitoring bus, ``monitor.npz``) on
    the mission's times ``t``: (len(t), n_f, 6), NaN where a follower published nothing (yet)."""
    est = np.full((t.size, follower_rows.size, 6), np.nan)
    if not mon_path.exists() or not follower_rows.size:
        return est
    mon = np.load(mon_path)
    for j, row in enumerate(follower_rows):
        sysid = int(row) + (2 if winch else 1)  # the winch leader is vehicle 0 (sysid 1), before the cables
        for part, name in ((slice(0, 3), "est_mrp"), (slice(3, 6), "est_pos")):
            m = (mon["sysid"] == sysid) & (mon["name"] == name)
            if m.sum() >= 2:
                tm = mon["t_s"][m] - start
                for c in range(3):
                    est[:, j, part.start + c] = np.interp(t, tm, mon["xyz"][m][:, c], left=np.nan)
    return est


def _sitl_section(sc: Scenario, out: Path, truth: dict, start: float, sim_stats: dict, agents: list) -> dict:
    """``summary["sitl"]``: what the run's processes measured (stream, setpoints, latencies, the server's pace),
    what a fault did to the fleet, the start pose, leader liveness."""
    ok = [a for a in agents if a]
    streams = [a["payload_stream"] for a in ok]

    def total(key):
        return int(sum(st.get(key, 0) for st in streams))

    rejected_keys = ("unsigned", "bad_signature", "replayed", "malformed", "unexpected_source")
    rates = [a["payload_stream_rate_hz"] for a in ok if a.get("payload_stream_rate_hz")]
    sitl = {
        "agents_reporting": len(ok),
        "setpoint_rate_hz_p50": float(np.median([a["setpoint_rate_hz_p50"] for a in ok])) if ok else None,
        "setpoint_rate_hz_min": float(min(a["setpoint_rate_hz_min"] for a in ok)) if ok else None,
        "payload_stream_rate_hz": float(np.median(rates)) if rates else None,  # HIGHRES_IMU, as the agents measured
        "payload_packets_dropped": total("dropped"),
        "payload_packets_rejected": int(sum(total(k) for k in rejected_keys)),
        "payload_packets_late": total("late"),
        "agent_loop_latency_ms_p50": float(np.median([a["loop_latency_ms_p50"] for a in ok])) if ok else None,
        "agent_loop_latency_ms_p99": float(max(a["loop_latency_ms_p99"] for a in ok)) if ok else None,
        "step_lag_ms_p99": sim_stats.get("step_lag_ms_p99"),
        "step_lag_ms_max": sim_stats.get("step_lag_ms_max"),
        "realtime_factor": sim_stats.get("realtime_factor"),
        "agent_exit_reasons": [a.get("exit_reason") if a else "no statistics" for a in agents],
    }
    # agents that died (killed, crashed) and the vehicles' failsafes: what a fault did to the fleet
    codes_path = out / "agents" / "exit_codes.json"
    codes = json.loads(codes_path.read_text()) if codes_path.exists() else {}
    sitl["agents_failed"] = sorted(int(name.split("_")[1]) for name, c in codes.items() if c is not None and c != 0)
    sitl["agent_exit_codes"] = [codes.get(f"agent_{i:02d}") for i in range(sc.agents.n_agents)]
    aps = sim_stats.get("autopilots") or []
    sitl["vehicle_failsafes"] = {
        str(i): ap["mode_changes"] for i, ap in enumerate(aps) if ap.get("offboard_loss_events")
    }
    sitl.update(vehicle_refusals(aps))
    sitl.update(_start_pose(sc, truth, start, sim_stats))
    sitl["stall_count"] = sim_stats.get("stall_count")
    sitl["stall_max_ms"] = sim_stats.get("stall_max_ms")
    # leader liveness (agents.liveness): which follower declared which leader lost, and the weakest any
    # follower heard a tone relative to its detection threshold (the false-alarm margin of the run)
    heard = {i: a["liveness"] for i, a in enumerate(agents) if a and (a.get("liveness") or {}).get("frequencies_hz")}
    sitl["leader_lost"] = {
        str(i): lv["lost_leader_uav"] for i, lv in heard.items() if lv["lost_leader_uav"] is not None
    }
    margins = [
        min(lv["amplitude_min_m_s2"]) / lv["threshold_m_s2"] for lv in heard.values() if lv["amplitude_min_m_s2"]
    ]
    sitl["liveness_margin_min"] = float(min(margins)) if margins else None
    return sitl


def _start_pose(sc: Scenario, truth: dict, start: float, sim_stats: dict) -> dict:
    """Issue 15, class 12: did the mission start from the pose the run was set up in (airborne: the payload
    hanging where it started; the server holds it there until the mission starts)."""
    t_all = truth["t_s"]
    k0 = min(int(np.searchsorted(t_all, start)), t_all.size - 1)
    err = (float(np.linalg.norm(truth["payload"][k0, 4:7] - truth["payload"][0, 4:7]))
           if sc.scenario.start == "airborne" else None)  # fmt: skip
    if err is not None and err > START_POSE_TOLERANCE_M:
        log.warning(
            "the mission did not start as planned: the payload was %.2f m from where the run set it up "
            "(the vehicles held in the autopilots' hold while the agents connected)",
            err,
        )
    return {"start_pose_error_m": err, "held_until_s": sim_stats.get("pinned_until_s"),
            "started_as_planned": None if err is None else bool(err <= START_POSE_TOLERANCE_M)}  # fmt: skip


def vehicle_refusals(autopilots: list) -> dict:
    """What the vehicles' autopilots refused (sim_stats.json's ``autopilots``): ``vehicle_rejected`` summed over
    vehicles per reason, ``vehicle_rejected_by_uav`` (the non-zero counts of each), and the totals of
    ``vehicle_peers_refused`` and ``vehicle_receive_budget_hits`` (issue 15, classes 2-3)."""
    total: dict[str, int] = {}
    by_uav: dict[str, dict] = {}
    peers = budget = 0
    for i, ap in enumerate(autopilots):
        rej = {k: int(v) for k, v in (ap.get("rejected") or {}).items() if v}
        for k, v in rej.items():
            total[k] = total.get(k, 0) + v
        if rej:
            by_uav[str(i)] = rej
        peers += sum((ap.get("peers_refused") or {}).values())
        budget += sum((ap.get("receive_budget_hits") or {}).values())
    return {"vehicle_rejected": total, "vehicle_rejected_by_uav": by_uav, "vehicle_peers_refused": peers,
            "vehicle_receive_budget_hits": budget}  # fmt: skip


def _winch_leader(
    sc: Scenario, truth, sel, state, ref, towed: TowingSeries
) -> tuple[np.ndarray, np.ndarray, TowingSeries]:
    """The chapter 6 leader from the truth, as the study records it: the winch cables' wrench at the payload CoG
    [torque body; force world] (t, 1, 6) and its part beyond the IKP's static share (the same minus
    ``rho_bar_des lambda_des``), and ``towed`` with the applied tensions, the length errors ``|rho_i| - l_i,des``
    against the IKP of the reference flown, the body pose and the commanded body force (6-15)."""
    from agents.laws.winch import build_winch_leader
    from sim_bridge.physics.towing import winch_cables

    law = build_winch_leader(sc)
    lam, xl = truth["winch_tension"][sel], truth["leader_body"][sel]
    n = lam.shape[0]
    lw, lfb = np.zeros((n, 1, 6)), np.zeros((n, 1, 6))
    err = np.zeros((n, 3))
    p_o = law.body.attach_payload_m
    for k in range(n):
        xk = state[k]
        f, length, _ = winch_cables(law.body, xk[:4], xk[4:7], xk[7:10], xk[10:13], xl[k, :4], xl[k, 4:7],
                                    xl[k, 7:10], xl[k, 10:13], lam[k])  # fmt: skip
        sol = law.ikp(mrp_to_dcm(ref[k, :3]))
        R = quat_to_dcm(xk[:4])
        fb = f - sol.cable_dirs * sol.tensions_N[:, None]
        lw[k, 0] = np.concatenate([np.cross(p_o, f @ R).sum(0), f.sum(0)])
        lfb[k, 0] = np.concatenate([np.cross(p_o, fb @ R).sum(0), fb.sum(0)])
        err[k] = length - sol.cable_lengths_m
    towed = dataclasses.replace(towed, winch_tension=lam, winch_length_error=err, leader_body_pose=xl[:, :7],
                                leader_uav_force=truth["force"][sel][:, :1])  # fmt: skip
    return lw, lfb, towed


def _reference_changes(out: Path, leaders, mission_start_s: float) -> tuple[list[ReferenceChange], bool]:
    """The live reference changes the leaders accepted (on the mission clock), and whether every leader
    accepted the same ones (one broadcast command to all: they should)."""
    seen = []
    for uav in leaders:
        stats = read_stats_json(out / "agents" / f"uav_{int(uav):02d}.json")
        if stats is not None:
            seen.append(stats.get("reference_changes") or [])
    if not seen:
        return [], True
    agree = all(x == seen[0] for x in seen)
    changes = [
        ReferenceChange(c["t_activate_s"] - mission_start_s, tuple(c["position_m"]), tuple(c["rotation_vector_rad"]))
        for c in seen[0]
    ]
    return changes, agree


def ground_start_summary(sc: Scenario, truth, mission: dict, hover_m) -> dict:
    """The lift of a ground start, from the truth: when the payload left the ground, how close it came to the
    lift-off hover pose by the mission start, the vehicles' altitudes and the cable tensions then."""
    t = truth["t_s"]
    lift, start = mission["lift_start_s"], mission["mission_start_s"]
    z = truth["payload"][:, 6]
    z0 = z[min(int(np.searchsorted(t, lift)), t.size - 1)]
    off = np.flatnonzero((t >= lift) & (z < z0 - 0.05))  # 5 cm up: off the ground
    k = min(int(np.searchsorted(t, start)), t.size - 1)
    q = truth["payload"][k, :4]
    R = quat_to_dcm(q if q[0] >= 0 else -q)
    return {
        "lift_start_s": lift,
        "liftoff_s": float(t[off[0]] - lift) if off.size else None,
        "hover_position_error_m": float(np.linalg.norm(truth["payload"][k, 4:7] - hover_m)),
        "hover_tilt_deg": float(np.degrees(np.arccos(np.clip(R[2, 2], -1.0, 1.0)))),
        "hover_yaw_deg": float(np.degrees(np.arctan2(R[1, 0], R[0, 0]))),
        "min_vehicle_altitude_m": float(-truth["vehicle_pos"][k, :, 2].max()),
        "min_tension_N": float(truth["tension"][k].min()),
    }


LANDING_ON_GROUND_M = 0.05  # the payload "on the ground": its CoG within this of where it rests (the contact's
# penetration under the 10 kg payload is millimetres), and slower than LANDING_AT_REST_M_S
LANDING_AT_REST_M_S = 0.05


def landing_summary(sc: Scenario, truth, mission: dict, agents: list, autopilots: list) -> dict:
    """The landing after the mission (``scenario.finish = "land"``), from the truth and the agents' statistics:
    the payload at the end (on the ground? height above where it rests, tilt), its descent speed when its rim
    first touched the ground and over the descent, the cables' least tension while it came down (taut: the
    formation carried it), every vehicle landed and disarmed (the autopilots' own state), and the time from the
    mission end until the last agent saw its vehicle disarmed."""
    from towline.payload import rim_points

    t = truth["t_s"]
    start = mission["mission_end_s"]
    plans = [a.get("landing") if a else None for a in agents]
    known = [p for p in plans if p]
    phases = known[0]["phase_times_s"] if known else None
    # where the payload rests: where it lay before a ground start, else the simulated ground plane (z = 0)
    ground_z = 0.0
    if mission.get("lift_start_s") is not None:
        ground_z = float(truth["payload"][min(int(np.searchsorted(t, mission["lift_start_s"])), t.size - 1), 6])
    after = t >= start
    x = truth["payload"][after]
    ta = t[after]
    out: dict = {"landing_start_s": start, "agents_planned": len(known),
                 "phase_times_agree": all(p["phase_times_s"] == phases for p in known) and len(known) == len(plans),
                 "phase_times_s": phases}  # fmt: skip
    if ta.size < 2:
        return out
    R = quat_to_dcm(x[:, :4])  # either sign of the quaternion: the same rotation
    height = ground_z - x[:, 6]
    rim = np.einsum("tij,nj->tni", R, rim_points(36, sc.payload.radius_m, np.array(sc.payload.cog_offset_m)))
    rim_z = rim[..., 2].max(axis=1) + x[:, 6]  # the rim's lowest point (NED: largest z)
    touch = np.flatnonzero(rim_z >= ground_z - 0.005)  # 5 mm: the first contact (the stiff ground's penetration)
    vz = x[:, 12]  # CoG velocity, world NED: down is positive
    desc = (ta >= phases["descend"][0]) & (ta < phases["descend"][1]) if phases else np.zeros(ta.size, bool)
    # carried: the descent until the payload's rim first touched the ground (its last ~0.7 s on PX4 may rest on
    # the ground already; the cables then go slack, which the touchdown speed, not the carry, is judged by)
    carried = desc & (ta < ta[touch[0]]) if touch.size else desc
    disarmed = [p.get("disarmed_at_s") if p else None for p in plans]
    landed = [bool(ap.get("landed")) for ap in autopilots]
    off = [not ap.get("armed", True) for ap in autopilots]
    out.update({
        "payload_on_ground": bool(abs(height[-1]) < LANDING_ON_GROUND_M
                                  and np.linalg.norm(x[-1, 10:13]) < LANDING_AT_REST_M_S),
        "final_payload_height_m": float(height[-1]),
        "final_payload_tilt_deg": float(np.degrees(np.arccos(np.clip(R[-1, 2, 2], -1.0, 1.0)))),
        "touchdown_s": float(ta[touch[0]] - start) if touch.size else None,
        "touchdown_speed_m_s": float(vz[touch[0]]) if touch.size else None,
        "max_descent_speed_m_s": float(vz[desc].max()) if desc.any() else None,
        "min_tension_descent_N": float(truth["tension"][after][carried].min()) if carried.any() else None,
        "final_vehicle_altitude_max_m": float(-truth["vehicle_pos"][-1, :, 2].min()),
        "vehicles_landed": landed,
        "vehicles_disarmed": off,
        "all_landed_and_disarmed": bool(autopilots) and all(landed) and all(off),
        "disarmed_by": [p.get("disarmed_by") if p else None for p in plans],
        "all_disarmed_after_s": (max(disarmed) - start) if disarmed and None not in disarmed else None,
    })  # fmt: skip
    return out
