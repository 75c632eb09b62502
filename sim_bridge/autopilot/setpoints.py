"""Offboard setpoints: SET_POSITION_TARGET_LOCAL_NED and SET_ATTITUDE_TARGET parsed and bounded, the offboard
signal (``Setpoints``)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from sim_bridge.autopilot.frames import wrap_pi
from sim_bridge.autopilot.link import Link
from sim_bridge.vehicles import GRAVITY_M_S2

Array = np.ndarray

# SET_POSITION_TARGET_LOCAL_NED type_mask bits (ignore flags) and SET_ATTITUDE_TARGET bits
TM_X, TM_Y, TM_Z, TM_VX, TM_VY, TM_VZ, TM_AX, TM_AY, TM_AZ = 1, 2, 4, 8, 16, 32, 64, 128, 256

TM_FORCE, TM_YAW, TM_YAW_RATE = 512, 1024, 2048

MASK_POSITION, MASK_VELOCITY, MASK_ACCELERATION = 2552, 2503, 3135  # what MAVSDK sends

ATT_ROLL_RATE, ATT_PITCH_RATE, ATT_YAW_RATE, ATT_THRUST_BODY, ATT_THROTTLE, ATT_ATTITUDE = 1, 2, 4, 32, 64, 128

E3 = np.array([0.0, 0.0, 1.0])

NAN3 = np.full(3, np.nan)


def finite3(v) -> bool:
    return math.isfinite(v[0]) and math.isfinite(v[1]) and math.isfinite(v[2])


# Physical ranges of what an offboard setpoint may ask for (issue 15): finite but absurd values are refused and
# counted in ``rejected["out_of_range"]``, as NaN is.  Generous on purpose: no client flying this vehicle wants
# more, so a valid setpoint is never refused.
MAX_SETPOINT_DISTANCE_M = (
    5000.0  # |local position| per axis: the flat-earth mapping (towline.geo) holds within a few km
)

MAX_SETPOINT_SPEED_M_S = 40.0  # |velocity|: twice the highest MPC_XY_VEL_MAX may be set to (20 m/s)

SETPOINT_THRUST_MARGIN = 2.0  # |a - g e3| <= this x max thrust / mass: a = F/m + g e3 with twice the thrust there is

MAX_SETPOINT_YAW_RAD = 2.0 * math.pi  # MAVLink's yaw is -pi..pi; 0..2 pi clients are common

MAX_SETPOINT_RATE_RAD_S = math.radians(1800.0)  # yaw rate, body rates: the top of MC_YAWRATE_MAX's range


@dataclass(frozen=True)
class Setpoint:
    """One accepted offboard setpoint, in the shared world frame."""

    t: float
    kind: str  # "local" (position/velocity/acceleration) or "attitude"
    pos: Array = field(default_factory=lambda: NAN3)
    vel: Array = field(default_factory=lambda: NAN3)
    acc: Array = field(default_factory=lambda: NAN3)
    yaw: float = math.nan
    yaw_rate: float = math.nan
    q: Array | None = None  # attitude target FRD -> NED
    rates: Array | None = None  # body rates when the attitude is ignored
    thrust: float = math.nan  # 0..1


class Setpoints:
    """EmbeddedAutopilot's setpoints (a mixin: its state lives in ``EmbeddedAutopilot.__init__``)."""

    def setpoint_rate_hz(self, link: str = "offboard", window_s: float = 1.0) -> float:
        """Accepted setpoints per second on a link over the last ``window_s`` of sim time."""
        lk = self.offboard_link if link == "offboard" else self.gcs_link
        return sum(1 for ts in lk.setpoint_times if ts > self._t - window_s) / window_s

    # ------------------------------------------------------------------ setpoints
    def _on_set_position_target_local_ned(self, link: Link, m) -> None:
        if not self._for_us(m.target_system, m.target_component):
            return
        tm = m.type_mask
        frame = m.coordinate_frame
        if frame not in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_NED):
            self.rejected["frame"] += 1
            return
        used = [
            (m.x, TM_X),
            (m.y, TM_Y),
            (m.z, TM_Z),
            (m.vx, TM_VX),
            (m.vy, TM_VY),
            (m.vz, TM_VZ),
            (m.afx, TM_AX),
            (m.afy, TM_AY),
            (m.afz, TM_AZ),
            (m.yaw, TM_YAW),
            (m.yaw_rate, TM_YAW_RATE),
        ]
        if any(not (tm & bit) and not math.isfinite(v) for v, bit in used):
            self.rejected["nonfinite"] += 1
            return
        if not self._local_in_range(m, tm):
            self.rejected["out_of_range"] += 1
            return

        # scalar Python, not numpy: the server handles ~100 of these per vehicle and second
        nan = math.nan
        pos = (nan if tm & TM_X else m.x, nan if tm & TM_Y else m.y, nan if tm & TM_Z else m.z)
        vel = (nan if tm & TM_VX else m.vx, nan if tm & TM_VY else m.vy, nan if tm & TM_VZ else m.vz)
        acc = (nan if tm & TM_AX else m.afx, nan if tm & TM_AY else m.afy, nan if tm & TM_AZ else m.afz)
        if frame == mavlink.MAV_FRAME_BODY_NED:  # PX4: no position; vel/acc rotated by yaw, all axes or none
            yaw = self._current_yaw()
            c, s = math.cos(yaw), math.sin(yaw)
            pos = (nan, nan, nan)
            vel = (c * vel[0] - s * vel[1], s * vel[0] + c * vel[1], vel[2]) if finite3(vel) else (nan, nan, nan)
            acc = (c * acc[0] - s * acc[1], s * acc[0] + c * acc[1], acc[2]) if finite3(acc) else (nan, nan, nan)
        fp, fv, fa = [tuple(math.isfinite(x) for x in v) for v in (pos, vel, acc)]
        if any(fa) and tm & TM_FORCE:
            self.rejected["force"] += 1  # PX4: "SET_POSITION_TARGET_LOCAL_NED force not supported"
            return
        axes_set = all(a or b or c for a, b, c in zip(fp, fv, fa, strict=True))
        if not axes_set or fp[0] != fp[1] or fv[0] != fv[1] or fa[0] != fa[1]:
            self.rejected["incomplete"] += 1
            return
        pos = np.array(pos, dtype=float)
        vel = np.array(vel, dtype=float)
        acc = np.array(acc, dtype=float)
        sp = Setpoint(
            self._t,
            "local",
            pos + self.start_ned_m,
            vel,
            acc,
            math.nan if tm & TM_YAW else wrap_pi(float(m.yaw)),
            math.nan if tm & TM_YAW_RATE else float(m.yaw_rate),
        )
        self._accept_setpoint(link, sp)

    def _local_in_range(self, m, tm: int) -> bool:
        """The fields of a SET_POSITION_TARGET_LOCAL_NED its type_mask uses, within their physical ranges (the
        module's ``MAX_SETPOINT_*``); every one is finite here."""
        d = MAX_SETPOINT_DISTANCE_M
        if any(not tm & bit and abs(v) > d for v, bit in ((m.x, TM_X), (m.y, TM_Y), (m.z, TM_Z))):
            return False
        vx, vy, vz = (0.0 if tm & TM_VX else m.vx), (0.0 if tm & TM_VY else m.vy), (0.0 if tm & TM_VZ else m.vz)
        if vx * vx + vy * vy + vz * vz > MAX_SETPOINT_SPEED_M_S**2:
            return False
        if not (tm & TM_AX and tm & TM_AY and tm & TM_AZ):
            ax, ay = (0.0 if tm & TM_AX else m.afx), (0.0 if tm & TM_AY else m.afy)
            az = 0.0 if tm & TM_AZ else m.afz - GRAVITY_M_S2
            a_max = SETPOINT_THRUST_MARGIN * self.max_thrust_N / self.mass_kg
            if ax * ax + ay * ay + az * az > a_max * a_max:
                return False
        if not tm & TM_YAW and abs(m.yaw) > MAX_SETPOINT_YAW_RAD:
            return False
        return tm & TM_YAW_RATE or abs(m.yaw_rate) <= MAX_SETPOINT_RATE_RAD_S

    def _on_set_attitude_target(self, link: Link, m) -> None:
        if not self._for_us(m.target_system, m.target_component):
            return
        tm = m.type_mask
        vals = list(m.q) + [m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate, m.thrust]
        if not all(math.isfinite(v) for v in vals):  # PX4 requires every field finite
            self.rejected["nonfinite"] += 1
            return
        # MAVLink: thrust 0..1 (-1..1 with reverse thrust, clipped to 0 here); rates in rad/s; a unit quaternion
        # (the tolerance: float32 rounding and clients that normalise loosely; 1e30 is not a rotation)
        qn2 = m.q[0] ** 2 + m.q[1] ** 2 + m.q[2] ** 2 + m.q[3] ** 2
        if (not -1.0 <= m.thrust <= 1.0
                or any(abs(w) > MAX_SETPOINT_RATE_RAD_S for w in (m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate))
                or (not tm & ATT_ATTITUDE and not 0.81 <= qn2 <= 1.21)):  # fmt: skip
            self.rejected["out_of_range"] += 1
            return
        if tm & ATT_THRUST_BODY or tm & ATT_THROTTLE:
            self.rejected["unsupported"] += 1  # thrust_body extension / thrust-less targets not simulated
            return
        q = rates = None
        if not tm & ATT_ATTITUDE:
            q = np.array(m.q, dtype=float)
            q = q / float(np.linalg.norm(q))
        else:
            rates = np.array(
                [
                    0.0 if tm & b else float(v)
                    for v, b in zip(
                        (m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate),
                        (ATT_ROLL_RATE, ATT_PITCH_RATE, ATT_YAW_RATE),
                        strict=True,
                    )
                ]
            )
        sp = Setpoint(self._t, "attitude", q=q, rates=rates, thrust=min(max(float(m.thrust), 0.0), 1.0))
        self._accept_setpoint(link, sp)

    def _accept_setpoint(self, link: Link, sp: Setpoint) -> None:
        self._setpoint = sp
        self.last_setpoint_t = sp.t
        link.setpoints += 1
        link.setpoint_times.append(sp.t)
        while link.setpoint_times and link.setpoint_times[0] < sp.t - 5.0:
            link.setpoint_times.popleft()

    def _offboard_signal(self) -> bool:
        """PX4's rule of thumb: a setpoint stream of at least 2 Hz, i.e. the last one < 0.5 s old."""
        return self._setpoint is not None and self._t - self._setpoint.t <= min(0.5, self._params["COM_OF_LOSS_T"])

    setpoints_handlers: dict[str, Callable] = {
        "SET_POSITION_TARGET_LOCAL_NED": _on_set_position_target_local_ned,
        "SET_ATTITUDE_TARGET": _on_set_attitude_target,
    }
