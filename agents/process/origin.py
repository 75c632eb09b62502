"""Where the vehicle's local frame sits in the shared one (DESIGN.md: agents convert their vehicle's local
position to the shared origin): pure, the vehicle link asks for the vehicle's reported origin."""

from __future__ import annotations

import numpy as np

from towline.exit_reason import ExitReason

# A given local origin (--local-origin) against the vehicle's reported one: the degE7 steps (here at most
# ~7 mm) and, on a ground start, the few millimetres between the spawn and where the vehicle armed
LOCAL_ORIGIN_TOLERANCE_M = 0.05


def local_origin(
    reported_ned_m: np.ndarray, given_m, source: str = "GPS_GLOBAL_ORIGIN"
) -> tuple[np.ndarray | None, dict]:
    """Where the vehicle's LOCAL_NED origin is in the shared frame, from the origin the vehicle reports
    (``reported_ned_m``: the shared-frame NED of its estimator's origin, GPS_GLOBAL_ORIGIN, named by ``source``)
    and the origin ``given_m`` (or None).

    LOCAL_POSITION_NED is relative to the estimator's origin, not to the home: PX4 sets its home from its
    global position estimate when that first becomes valid, a few centimetres (the estimate's error then)
    from its EKF origin, and moves it on arming (measured on PX4 v1.16 SITL: a home 2-3 cm off the EKF origin).
    GPS_GLOBAL_ORIGIN carries latitude and longitude in 1e-7 deg: 1.1 cm north, 0.7 cm east at 52 deg.  A UAV's
    world position is that origin plus its local position, and the cable direction (5-8) comes from it and
    the payload's pose: a 3 mm error is 0.17 deg on a 1 m cable, a static force error of 0.04 N on a 13 N
    cable.  With one leader of eleven (ch6_single_leader_ten_followers) only the leader's 1/11 of the gain
    answers a static error (the followers see no motion, their estimates stay at zero): measured, a 3.2 deg /
    5 cm offset with exact sensors.  So towline run passes the spawn point where it knows the vehicle's origin
    (the embedded autopilot); a deployment passes a surveyed origin or accepts the steps.  Returns the origin
    to use (None: the given one disagrees with the reported one by more than LOCAL_ORIGIN_TOLERANCE_M -- a
    wrong origin or a wrong vehicle) and what to report."""
    reported = np.asarray(reported_ned_m, dtype=float)
    if given_m is None:
        return reported.copy(), {"source": source, "reported_gap_m": 0.0, "origin_m": reported.tolist()}
    given = np.asarray(given_m, dtype=float)
    gap = float(np.linalg.norm(reported - given))
    info = {"source": "--local-origin", "checked_against": source, "reported_gap_m": gap, "origin_m": given.tolist()}
    return (given.copy() if gap <= LOCAL_ORIGIN_TOLERANCE_M else None), info


def origin_failure(info: dict) -> str:
    """The exit reason of a rejected --local-origin (``local_origin``'s report)."""
    return ExitReason.ORIGIN_REJECTED.text(
        f"--local-origin is {info['reported_gap_m']:.3f} m from the vehicle's {info['checked_against']} "
        f"(allowed {LOCAL_ORIGIN_TOLERANCE_M} m): a wrong origin or a wrong vehicle"
    )
