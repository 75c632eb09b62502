"""PX4's own account of a run: what each instance's ULog says about failsafes, its estimator and its modes.

``towline run --autopilot px4`` reads every instance's ULog (``OUT/px4/<i>/log/<date>/<time>.ulg``, written by PX4's
logger from boot) with pyulog after the instances stopped and puts the result under ``px4`` in ``summary.json``:

* ``instances[i].ulog``: the file;
* ``failsafes``: each time ``vehicle_status.failsafe`` came on, when (s on PX4's clock, which in lockstep is the
  simulation's) and why: the ``failsafe_flags`` conditions that were newly set at that moment, and PX4's own
  "Failsafe..." text messages;
* ``ekf_validity_losses``: each time ``vehicle_local_position`` lost one of ``xy_valid``, ``z_valid``,
  ``v_xy_valid``, ``v_z_valid`` while armed (before arming EKF2 is still converging, which is no fault);
* ``ekf_resets``: how often EKF2 reset its position, height, velocities or heading (the ``*_reset_counter``
  increments) while armed; one heading reset per flight is EKF2's in-flight magnetometer alignment (its yaw is
  realigned once the vehicle is clear of the ground's magnetic disturbances, ``mag_aligned_in_flight``) and is
  not counted as a fault (``EXPECTED_RESETS``);
* ``mode_changes``: every ``nav_state`` change, with PX4's mode names;
* ``warnings``: PX4's log messages of level WARNING or worse (count and the first ones);
* ``armed_at_end``, ``landed_at_end``: PX4's arming state and land detector (``vehicle_land_detected.landed``)
  at the end of its log -- what a run that lands (``scenario.finish = "land"``) reports as each vehicle's own
  state (:func:`fill_landing`);
* ``unhappy``: a list of one-line findings (failsafes, validity losses, resets, errors) -- empty when PX4 saw
  nothing wrong; the printed summary shows it.

Times are seconds on PX4's clock (the ULog timestamps; PX4 boots at the simulation's 0 in lockstep).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

# PX4 v1.16 msg/VehicleStatus.msg NAVIGATION_STATE_*
NAV_STATES = {
    0: "MANUAL", 1: "ALTCTL", 2: "POSCTL", 3: "AUTO_MISSION", 4: "AUTO_LOITER", 5: "AUTO_RTL", 6: "POSITION_SLOW",
    10: "ACRO", 12: "DESCEND", 13: "TERMINATION", 14: "OFFBOARD", 15: "STAB", 17: "AUTO_TAKEOFF", 18: "AUTO_LAND",
    19: "AUTO_FOLLOW_TARGET", 20: "AUTO_PRECLAND", 21: "ORBIT", 22: "AUTO_VTOL_TAKEOFF",
}  # fmt: skip
VALIDITY_FLAGS = ("xy_valid", "z_valid", "v_xy_valid", "v_z_valid")
RESET_COUNTERS = ("xy_reset_counter", "z_reset_counter", "vxy_reset_counter", "vz_reset_counter",
                  "heading_reset_counter")  # fmt: skip
# resets EKF2 makes in every normal flight (see the module docstring): not reported as unhappy
EXPECTED_RESETS = {"heading_resets": 1}
WARNING_LEVEL = 4  # ULog log levels are syslog's: 0 EMERG .. 4 WARNING .. 7 DEBUG
MAX_LISTED = 20  # events listed per kind and instance (counts are always complete)


def find_ulogs(px4_dir: Path, n: int) -> list[Path | None]:
    """The newest ULog of each instance ``0..n-1`` under ``px4_dir`` (``OUT/px4``), None where there is none."""
    out: list[Path | None] = []
    for i in range(n):
        files = sorted((px4_dir / str(i) / "log").glob("*/*.ulg"), key=lambda p: p.stat().st_mtime)
        out.append(files[-1] if files else None)
    return out


def _topic(ulog, name: str) -> dict | None:
    for d in ulog.data_list:
        if d.name == name and d.multi_id == 0:
            return d.data
    return None


def _rising(flags: np.ndarray) -> np.ndarray:
    """Indices where a 0/1 series turns on (index 0 counts if it starts on)."""
    f = np.asarray(flags).astype(bool)
    return np.flatnonzero(f & ~np.concatenate([[False], f[:-1]]))


def _armed_mask(ulog, t_s: np.ndarray) -> np.ndarray:
    """Whether PX4 was armed at each time ``t_s`` (vehicle_status.arming_state == 2, ARMING_STATE_ARMED)."""
    st = _topic(ulog, "vehicle_status")
    if st is None or not len(st["timestamp"]):
        return np.zeros(len(t_s), dtype=bool)
    ts = st["timestamp"] * 1e-6
    k = np.clip(np.searchsorted(ts, t_s, side="right") - 1, 0, len(ts) - 1)
    return (st["arming_state"][k] == 2) & (t_s >= ts[0])


def read_instance(path: Path) -> dict:
    """What one instance's ULog says (the module docstring's keys, without ``ulog``)."""
    from pyulog import ULog

    ulog = ULog(str(path))
    texts = [(m.timestamp * 1e-6, m.log_level, m.message.strip()) for m in ulog.logged_messages]
    res: dict = {"failsafes": [], "ekf_validity_losses": [], "ekf_resets": {}, "mode_changes": [], "warnings": {}}

    st = _topic(ulog, "vehicle_status")
    if st is not None and len(st["timestamp"]):
        ts = st["timestamp"] * 1e-6
        nav = st["nav_state"].astype(int)
        for k in np.flatnonzero(np.diff(nav)) + 1:
            res["mode_changes"].append({"t_s": round(float(ts[k]), 3),
                                        "from": NAV_STATES.get(int(nav[k - 1]), str(nav[k - 1])),
                                        "to": NAV_STATES.get(int(nav[k]), str(nav[k]))})  # fmt: skip
        res["final_mode"] = NAV_STATES.get(int(nav[-1]), str(nav[-1]))
        res["armed_at_end"] = bool(st["arming_state"][-1] == 2)
    ld = _topic(ulog, "vehicle_land_detected")
    if ld is not None and len(ld["timestamp"]):
        res["landed_at_end"] = bool(ld["landed"][-1])
        ff = _topic(ulog, "failsafe_flags")
        for k in _rising(st["failsafe"]):
            t = float(ts[k])
            reasons: list[str] = []
            if ff is not None and len(ff["timestamp"]):
                tf = ff["timestamp"] * 1e-6
                j = int(np.clip(np.searchsorted(tf, t, side="right") - 1, 0, len(tf) - 1))
                reasons = [name for name in ff if not name.startswith(("timestamp", "mode_req_"))
                           and ff[name][j] and not (j > 0 and ff[name][max(j - 5, 0)])]  # fmt: skip
                if not reasons:  # a condition set earlier whose failsafe only now took effect
                    reasons = [name for name in ff if not name.startswith(("timestamp", "mode_req_")) and ff[name][j]]
            said = [m for (tm, _, m) in texts if "ailsafe" in m and t - 0.5 <= tm <= t + 1.0]
            res["failsafes"].append({"t_s": round(t, 3), "mode": NAV_STATES.get(int(nav[k]), str(nav[k])),
                                     "reasons": reasons, "messages": said[:3]})  # fmt: skip

    lp = _topic(ulog, "vehicle_local_position")
    if lp is not None and len(lp["timestamp"]):
        t = lp["timestamp"] * 1e-6
        armed = _armed_mask(ulog, t)
        for flag in VALIDITY_FLAGS:
            lost = np.flatnonzero((lp[flag][1:] == 0) & (lp[flag][:-1] != 0)) + 1
            for k in lost[armed[lost]]:
                back = np.flatnonzero(lp[flag][k:] != 0)
                gone_s = round(float(t[k + back[0]] - t[k]), 3) if back.size else None  # None: never back
                res["ekf_validity_losses"].append({"t_s": round(float(t[k]), 3), "flag": flag, "for_s": gone_s})
        res["ekf_validity_losses"].sort(key=lambda e: e["t_s"])
        for c in RESET_COUNTERS:
            steps = np.flatnonzero(np.diff(lp[c].astype(int)) != 0) + 1
            res["ekf_resets"][c.replace("_counter", "s")] = int(np.count_nonzero(armed[steps]))

    warn = [(tm, lvl, m) for (tm, lvl, m) in texts if lvl <= WARNING_LEVEL]
    res["warnings"] = {"count": len(warn), "first": [f"{tm:.2f} s: {m}" for tm, _, m in warn[:MAX_LISTED]]}
    res["failsafes"] = res["failsafes"][:MAX_LISTED]
    res["n_validity_losses"] = len(res["ekf_validity_losses"])
    res["ekf_validity_losses"] = res["ekf_validity_losses"][:MAX_LISTED]
    return res


def unhappy(i: int, r: dict) -> list[str]:
    """One line per thing PX4 instance ``i`` (its read_instance result) was unhappy about."""
    lines = []
    for f in r.get("failsafes", []):
        why = ", ".join(f["reasons"]) or "no flag set"
        said = f"; PX4: {f['messages'][0]}" if f["messages"] else ""
        lines.append(f"px4 {i}: failsafe at {f['t_s']:.2f} s ({why}) -> {f['mode']}{said}")
    if r.get("n_validity_losses"):
        first = r["ekf_validity_losses"][0]
        lines.append(f"px4 {i}: EKF2 lost validity {r['n_validity_losses']} time(s) in flight, first {first['flag']} "
                     f"at {first['t_s']:.2f} s")  # fmt: skip
    resets = {k: v for k, v in r.get("ekf_resets", {}).items() if v > EXPECTED_RESETS.get(k, 0)}
    if resets:
        lines.append(f"px4 {i}: EKF2 resets in flight: " + ", ".join(f"{k} {v}" for k, v in resets.items()))
    errors = [w for w in r.get("warnings", {}).get("first", []) if "ERROR" in w.upper() or "rror" in w]
    if errors:
        lines.append(f"px4 {i}: {errors[0]}")
    return lines


def fill_landing(summary: dict) -> None:
    """A landing run's vehicles' own state from PX4 (``summary["px4"]``): the run's summary takes it from the
    embedded autopilots' statistics, which a PX4 run has not."""
    landing, px4 = summary.get("landing"), summary.get("px4")
    if not landing or not px4 or "instances" not in px4:
        return
    landed = [bool(x.get("landed_at_end")) for x in px4["instances"]]
    disarmed = [x.get("armed_at_end") is False for x in px4["instances"]]
    landing.update({"vehicles_landed": landed, "vehicles_disarmed": disarmed, "vehicle_state_from": "PX4 ULog",
                    "all_landed_and_disarmed": bool(landed) and all(landed) and all(disarmed)})  # fmt: skip


def px4_summary(px4_dir: Path, n: int) -> dict:
    """``summary.json``'s ``px4`` section for instances ``0..n-1`` under ``px4_dir`` (``OUT/px4``)."""
    instances = []
    lines: list[str] = []
    for i, path in enumerate(find_ulogs(px4_dir, n)):
        if path is None:
            instances.append({"instance": i, "ulog": None, "error": "no ULog written"})
            lines.append(f"px4 {i}: no ULog written")
            continue
        try:
            r = read_instance(path)
        except Exception as exc:  # noqa: BLE001 - a truncated log (a killed PX4) must not cost the summary
            log.warning("PX4 instance %d: cannot read %s: %s", i, path, exc)
            instances.append({"instance": i, "ulog": str(path), "error": f"unreadable: {exc}"})
            lines.append(f"px4 {i}: ULog unreadable ({exc})")
            continue
        instances.append({"instance": i, "ulog": str(path), **r})
        lines += unhappy(i, r)
    return {
        "instances": instances,
        "failsafes": sum(len(x.get("failsafes", [])) for x in instances),
        "ekf_validity_losses": sum(x.get("n_validity_losses", 0) for x in instances),
        "ekf_resets": sum(sum(x.get("ekf_resets", {}).values()) for x in instances),
        "unhappy": lines,
    }
