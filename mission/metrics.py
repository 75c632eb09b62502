"""summary.json metrics (DESIGN.md, stable keys) from a study's time series.

All metrics are computed from the full-rate series (the control rate), not from the
decimated trace.  Keys are nested objects: ``payload.final_position_error_m`` is
``summary["payload"]["final_position_error_m"]``.  Metrics that do not apply to a
scenario (cables without cables) are present with the value null.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from mission.lockstep import StudyResult
from towline.attitude import attitude_error_deg, mrp_to_dcm, quat_to_dcm

Array = NDArray[np.float64]

SETTLE_ATT_DEG = 3.0
SETTLE_POS_FRACTION = 0.05
SETTLE_POS_FLOOR_M = 0.05


def _f(x) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def stays_below_from(t: Array, ok: Array, t0: float) -> float | None:
    """Seconds from ``t0`` until ``ok`` holds for the rest of the series (None if it
    does not hold at the end)."""
    sel = t >= t0
    tt, oo = t[sel], ok[sel]
    if not oo.size or not oo[-1]:
        return None
    bad = np.flatnonzero(~oo)
    return 0.0 if not bad.size else float(tt[bad[-1] + 1] - t0)


def errors(res: StudyResult) -> tuple[Array, Array]:
    """Position error (m) and attitude error (deg, angle of R_des^T R) at every step."""
    pos = np.linalg.norm(res.state[:, 4:7] - res.ref[:, 3:], axis=-1)
    att = attitude_error_deg(mrp_to_dcm(res.ref[:, :3]), quat_to_dcm(res.state[:, :4]))
    return pos, att


def payload_metrics(res: StudyResult) -> dict:
    sc = res.scenario
    pos, att = errors(res)
    step = float(np.linalg.norm(sc.reference.position_m))
    tol = max(SETTLE_POS_FRACTION * step, SETTLE_POS_FLOOR_M)
    ok = (pos < tol) & (att < SETTLE_ATT_DEG)
    return {
        "final_position_error_m": _f(pos[-1]),
        "final_attitude_error_deg": _f(att[-1]),
        "settling_time_s": _f(stays_below_from(res.t_s, ok, sc.reference.step_time_s)),
        "settling_position_tolerance_m": tol,
        "settling_attitude_tolerance_deg": SETTLE_ATT_DEG,
    }


def _rms_peak(x: Array) -> tuple[float, float]:
    """x (N, n_leaders, 3): norm per leader -> RMS and peak per leader -> mean over leaders."""
    n = np.linalg.norm(x, axis=-1)
    return float(np.sqrt(np.mean(n**2, axis=0)).mean()), float(n.max(axis=0).mean())


def leader_metrics(res: StudyResult) -> dict:
    sel = res.t_s >= res.scenario.reference.step_time_s
    if not sel.any():  # the run ended before the step: no effort after it to report
        keys = (
            "force_rms_N",
            "force_peak_N",
            "torque_rms_Nm",
            "torque_peak_Nm",
            "feedback_force_rms_N",
            "feedback_torque_rms_Nm",
            "uav_force_rms_N",
            "uav_force_peak_N",
        )
        return dict.fromkeys(keys)
    w, fb = res.leader_wrench[sel], res.leader_feedback[sel]
    f_rms, f_peak = _rms_peak(w[..., 3:])
    t_rms, t_peak = _rms_peak(w[..., :3])
    fb_f_rms, _ = _rms_peak(fb[..., 3:])
    fb_t_rms, _ = _rms_peak(fb[..., :3])
    return {
        "force_rms_N": _f(f_rms),
        "force_peak_N": _f(f_peak),
        "torque_rms_Nm": _f(t_rms),
        "torque_peak_Nm": _f(t_peak),
        "feedback_force_rms_N": _f(fb_f_rms),
        "feedback_torque_rms_Nm": _f(fb_t_rms),
        "uav_force_rms_N": None,  # UAV leaders only (chapters 5-6)
        "uav_force_peak_N": None,
    }


def towing_leader_metrics(res: StudyResult) -> dict:
    """UAV leaders: the commanded force on the UAV body (5-8, 6-15) over [step, end]."""
    f = res.towing.leader_uav_force if res.towing is not None else None
    sel = res.t_s >= res.scenario.reference.step_time_s
    if f is None or not f.shape[1] or not sel.any():
        return {}
    rms, peak = _rms_peak(f[sel])
    return {"uav_force_rms_N": rms, "uav_force_peak_N": peak}


CABLE_SETTLE_DEG = 1.0


def cable_metrics(res: StudyResult) -> dict:
    """Single cables (chapters 5-6): direction error to the reference eta_des (5-21, as an
    angle), tensions over the run (after the first step: the start has no tension sample)."""
    keys = ("final_direction_error_deg", "min_tension_N", "max_tension_N", "direction_settling_time_s")
    towed = res.towing
    err, ten = (towed.cable_err_deg, towed.tension) if towed is not None else (None, None)
    out = dict.fromkeys(keys)
    if err is not None and err.shape[1]:
        worst = err.max(axis=1)
        out["final_direction_error_deg"] = _f(worst[-1])
        out["direction_settling_time_s"] = _f(
            stays_below_from(res.t_s, worst < CABLE_SETTLE_DEG, res.scenario.reference.step_time_s)
        )
        if ten.shape[0] > 1:  # a run of one sample has no tension after its start
            out["min_tension_N"] = _f(ten[1:].min())
            out["max_tension_N"] = _f(ten[1:].max())
            pushing = ten[1:] < 0.0
            out["rigid_pushing_fraction"] = _f(pushing.any(axis=1).mean())  # of steps where some cable would push
    w = towed.winch_tension if towed is not None else None
    if w is not None:
        out["winch_min_tension_N"] = _f(w.min())
        out["winch_max_tension_N"] = _f(w.max())
        out["winch_final_length_error_m"] = _f(np.abs(towed.winch_length_error[-1]).max())
    return out


def deviation(res: StudyResult, other: StudyResult) -> dict:
    """Largest difference after the step between two runs of the same reference (e.g. the
    towed payload against the ideal case of a wrench at the CoG): position (m) and the
    angle between the two attitudes (deg), both sampled at the coarser run's times."""
    t0 = res.scenario.reference.step_time_s
    sel = res.t_s >= t0
    if not sel.any():  # the run ended before the step (issue 15: any duration has its summary)
        return dict.fromkeys(("max_position_deviation_m", "max_position_deviation_at_s", "max_attitude_deviation_deg",
                              "max_attitude_deviation_at_s"))  # fmt: skip
    idx = np.clip(np.searchsorted(other.t_s, res.t_s[sel]), 0, other.t_s.size - 1)
    dp = np.linalg.norm(res.state[sel, 4:7] - other.state[idx, 4:7], axis=-1)
    da = attitude_error_deg(quat_to_dcm(other.state[idx, :4]), quat_to_dcm(res.state[sel, :4]))
    k = int(np.argmax(dp))
    return {
        "max_position_deviation_m": _f(dp.max()),
        "max_position_deviation_at_s": _f(res.t_s[sel][k]),
        "max_attitude_deviation_deg": _f(da.max()),
        "max_attitude_deviation_at_s": _f(res.t_s[sel][int(np.argmax(da))]),
    }


def disagreement(est: Array, part: slice = slice(0, 6)) -> Array:
    """max_i || e_i - mean_j e_j || over followers, per step; est (N, n_f, 6)."""
    e = est[..., part]
    return np.linalg.norm(e - e.mean(axis=1, keepdims=True), axis=-1).max(axis=-1)


def _decay_stats(t: Array, d: Array, prefix: str) -> dict:
    """initial, final, and seconds from the observers' start until ``d`` stays below 1 %
    of its initial value."""
    d0 = float(d[0])
    return {
        f"{prefix}initial": _f(d0),
        f"{prefix}final": _f(d[-1]),
        f"{prefix}time_to_1pct_s": _f(stays_below_from(t, d < 0.01 * d0, 0.0)) if d0 > 0 else None,
    }


def decay_rate(t: Array, d: Array) -> float | None:
    """Exponential decay rate (1/s) of ``d`` by a log-linear fit over the part of the
    run where it has fallen from 10 % to 1e-8 of its initial value (past the initial
    transient, above round-off)."""
    if d[0] <= 0:
        return None
    r = d / d[0]
    sel = (r < 0.1) & (r > 1e-8)
    if sel.sum() < 10:
        return None
    slope = np.polyfit(t[sel], np.log(d[sel]), 1)[0]
    return float(-slope)


def consensus_metrics(res: StudyResult) -> dict:
    est = res.estimates
    if est.shape[1] == 0:
        return {}
    t = res.t_s
    ok = np.all(np.isfinite(est), axis=(1, 2))  # SITL: the followers' published estimates, where known
    if not ok.all():
        if not ok.any():
            return {}
        first = int(np.argmax(ok))
        est, t = est[first:], t[first:]
        res = StudyResult(**{**res.__dict__, "estimates": est, "t_s": t, "leader_error6": res.leader_error6[first:]})
    d = disagreement(est)
    out = _decay_stats(t, d, "disagreement_")
    out["time_to_1pct_disagreement_s"] = out.pop("disagreement_time_to_1pct_s")
    att = _decay_stats(t, disagreement(est, slice(0, 3)), "disagreement_attitude_")
    pos = _decay_stats(t, disagreement(est, slice(3, 6)), "disagreement_position_")
    out.update(att)
    out.update(pos)
    mean_err = est[-1].mean(axis=0) - res.leader_error6[-1]
    out["final_mean_estimation_error"] = _f(np.linalg.norm(mean_err))
    out["disagreement_decay_rate_per_s"] = decay_rate(t, d)
    return out


def summarize(res: StudyResult, bench: StudyResult | None = None, ideal: StudyResult | None = None) -> dict:
    """The summary of a study; ``bench`` the leader(s)-alone run, ``ideal`` (towing) the
    same reference flown by a wrench at the CoG (the thesis' ideal case of 5-4-1)."""
    sc = res.scenario
    summary = {
        "scenario": sc.name,
        "mode": "study",
        "duration_s": float(res.t_s[-1]),
        "step_time_s": sc.reference.step_time_s,
        "n_leaders": sc.agents.n_leaders,
        "n_followers": sc.agents.n_followers,
        "seed": sc.scenario.seed,
        "law_family": sc.law.family,
        "control_rate_hz": sc.rates.control_rate_hz,
        "physics_dt_s": sc.rates.physics_dt_s,
        "payload": payload_metrics(res),
        "leader": leader_metrics(res),
        "consensus": consensus_metrics(res),
        "cables": cable_metrics(res),
        "timing": {"wall_s": res.wall_s, "realtime_factor": float(res.t_s[-1] / res.wall_s) if res.wall_s else None},
    }
    summary["leader"].update(towing_leader_metrics(res))
    if bench is not None:
        b_pay, b_lead = payload_metrics(bench), {**leader_metrics(bench), **towing_leader_metrics(bench)}
        summary["benchmark"] = {"payload": b_pay, "leader": b_lead}
        lead = summary["leader"]

        def ratio(a, b):
            return _f(a / b) if a is not None and b else None

        summary["amplification"] = {
            "force_rms": ratio(b_lead["force_rms_N"], lead["force_rms_N"]),
            "force_peak": ratio(b_lead["force_peak_N"], lead["force_peak_N"]),
            "torque_rms": ratio(b_lead["torque_rms_Nm"], lead["torque_rms_Nm"]),
            "torque_peak": ratio(b_lead["torque_peak_Nm"], lead["torque_peak_Nm"]),
            "feedback_force_rms": ratio(b_lead["feedback_force_rms_N"], lead["feedback_force_rms_N"]),
            "feedback_torque_rms": ratio(b_lead["feedback_torque_rms_Nm"], lead["feedback_torque_rms_Nm"]),
        }
        st, bst = summary["payload"]["settling_time_s"], b_pay["settling_time_s"]
        summary["payload"]["settling_delay_vs_benchmark_s"] = (
            _f(st - bst) if st is not None and bst is not None else None
        )
    if ideal is not None:
        summary["ideal_wrench"] = {"payload": payload_metrics(ideal), **deviation(res, ideal)}
    return summary
