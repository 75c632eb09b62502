"""What ``towline study`` and ``towline run`` print at the end: the summary.json a person reads first."""

from __future__ import annotations

from pathlib import Path


def g(x, fmt: str) -> str:
    """``x`` formatted, or "n/a" when nothing was measured (None)."""
    return "n/a" if x is None else format(x, fmt)


def print_summary(s: dict, out: Path) -> None:
    p, lead, tim = s["payload"], s["leader"], s["timing"]

    print(
        f"{s['scenario']} ({s['mode']}, {s['n_leaders']} leader(s), {s['n_followers']} followers, "
        f"{s['duration_s']:.1f} s)"
    )
    print(
        f"  payload: final position error {g(p['final_position_error_m'], '.3g')} m, attitude error "
        f"{g(p['final_attitude_error_deg'], '.3g')} deg, settling {g(p['settling_time_s'], '.2f')} s after the step"
    )
    print(
        f"  leader: force RMS {g(lead['force_rms_N'], '.3f')} N (feedback {g(lead['feedback_force_rms_N'], '.3f')} N), "
        f"torque RMS {g(lead['torque_rms_Nm'], '.3f')} N m"
    )
    gs = s.get("ground_start")
    if gs:
        print(
            f"  ground start: off the ground {g(gs['liftoff_s'], '.1f')} s into the lift; at the mission start "
            f"{g(gs['hover_position_error_m'], '.3f')} m from the hover pose, tilt {g(gs['hover_tilt_deg'], '.2f')} "
            f"deg, yaw {g(gs['hover_yaw_deg'], '.2f')} deg, cables >= {g(gs['min_tension_N'], '.1f')} N"
        )
    ld = s.get("landing")
    if ld and "vehicles_landed" in ld:
        n = len(ld["vehicles_landed"])
        print(
            f"  landing: payload {'on the ground' if ld['payload_on_ground'] else 'NOT on the ground'} "
            f"({g(ld['final_payload_height_m'], '.3f')} m, tilt {g(ld['final_payload_tilt_deg'], '.1f')} deg), "
            f"touchdown at {g(ld['touchdown_speed_m_s'], '.2f')} m/s; "
            f"vehicles landed {sum(ld['vehicles_landed'])}/{n}, "
            f"disarmed {sum(ld['vehicles_disarmed'])}/{n}"
            + (f" ({ld['vehicle_state_from']})" if ld.get("vehicle_state_from") else "")
        )
    if "amplification" in s:
        a = s["amplification"]
        print(
            f"  amplification vs leader alone: force RMS x{g(a['force_rms'], '.2f')}, feedback force RMS "
            f"x{g(a['feedback_force_rms'], '.2f')}, torque RMS x{g(a['torque_rms'], '.2f')}"
        )
    c = s.get("consensus") or {}
    if c:
        print(
            f"  consensus: disagreement {g(c['disagreement_initial'], '.3g')} -> {g(c['disagreement_final'], '.3g')}, "
            f"1 % after {g(c['time_to_1pct_disagreement_s'], '.2f')} s, decay rate "
            f"{g(c['disagreement_decay_rate_per_s'], '.2f')}/s"
        )
    cab = s.get("cables") or {}
    if cab.get("min_tension_N") is not None:
        print(
            f"  cables: tension {cab['min_tension_N']:.2f} .. {cab['max_tension_N']:.2f} N, direction error "
            f"{g(cab['final_direction_error_deg'], '.2g')} deg at the end, below 1 deg "
            f"{g(cab['direction_settling_time_s'], '.2f')} s after the step"
        )
    if "ideal_wrench" in s:
        iw = s["ideal_wrench"]
        print(
            f"  vs the ideal wrench at the CoG: largest deviation {g(iw['max_position_deviation_m'], '.3g')} m, "
            f"{g(iw['max_attitude_deviation_deg'], '.3g')} deg after the step"
        )
    print(f"  timing: {tim['wall_s']:.2f} s wall, {tim['realtime_factor']:.1f}x real time")
    if s["mode"] == "sitl":
        _print_sitl(s, out)
    else:
        print(f"  wrote {out}/summary.json and {out}/trace.npz (towline report {out})")


def _print_sitl(s: dict, out: Path) -> None:
    """The SITL lines of ``print_summary``: the processes' figures, PX4's account, the files written."""

    sitl = s["sitl"]
    print(
        f"  sitl: setpoints {g(sitl['setpoint_rate_hz_p50'], '.0f')} Hz p50"
        f" (min {g(sitl['setpoint_rate_hz_min'], '.0f')}),"
        f" stream packets rejected {sitl['payload_packets_rejected']}, dropped {sitl['payload_packets_dropped']},"
        f" agent loop latency p50 {g(sitl['agent_loop_latency_ms_p50'], '.1f')} ms, server step lag p99"
        f" {g(sitl['step_lag_ms_p99'], '.1f')} ms"
    )
    px4 = s.get("px4")
    if px4 is not None:
        if "error" in px4:
            print(f"  px4: ULogs not read ({px4['error']})")
        else:
            n = len(px4["instances"])
            mood = "unhappy" if px4["unhappy"] else "no failsafe, no EKF2 validity loss, no unexpected reset in flight"
            print(f"  px4 ({n} instance(s), their ULogs under {out}/px4/I/log): {mood}")
            for line in px4["unhappy"][:12]:
                print(f"    {line}")
    print(f"  wrote {out}/summary.json, {out}/sim/telemetry.tlog, {out}/sim/truth.npz and logs in {out}/logs")


def fmt_s(x) -> str:
    return "n/a" if x is None else f"{x:.1f} s"
