"""PX4's mission protocol (``MissionProtocol``, PX4 ``MavlinkMissionManager``): MISSION_INT upload and download,
clear, set current, the ACKs, for the three plan types PX4 keeps (mission, geofence, rally).

Upload: MISSION_COUNT opens a transfer (count 0 clears the plan and is acknowledged at once); the autopilot asks
for each item with MISSION_REQUEST_INT, in order, re-asking after ``RETRY_S`` up to ``RETRIES`` times, and ends the
transfer with a MISSION_ACK (ACCEPTED, or why not: a wrong sequence number is answered with a request for the right
one, as PX4 does; an item of another plan type, a frame it cannot fly or a count beyond ``MAX_ITEMS`` is refused).
The plan is replaced only when the last item has arrived.  Download: MISSION_REQUEST_LIST is answered with
MISSION_COUNT, each MISSION_REQUEST_INT (or the float MISSION_REQUEST) with its item.  MISSION_CLEAR_ALL clears one
plan type (or all: MAV_MISSION_TYPE_ALL) and is acknowledged.  MISSION_SET_CURRENT and MAV_CMD_DO_SET_MISSION_CURRENT
move the mission's current item; MISSION_CURRENT reports it (a stream, and at once on a change), MISSION_ITEM_REACHED
each item done (``navigator``)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from sim_bridge.autopilot.link import Link

MAX_ITEMS = 500  # per plan type (PX4's dataman on SITL holds 500 mission items)

RETRY_S = 0.25  # an item asked for and not come: asked again after this
RETRIES = 5  # ... this many times, then the transfer is cancelled (MAV_MISSION_OPERATION_CANCELLED)

MISSION, FENCE, RALLY = mavlink.MAV_MISSION_TYPE_MISSION, mavlink.MAV_MISSION_TYPE_FENCE, mavlink.MAV_MISSION_TYPE_RALLY

# frames an item may use (PX4 accepts the global ones, relative or not, and MAV_FRAME_MISSION for DO commands)
FRAMES_OK = {
    mavlink.MAV_FRAME_GLOBAL,
    mavlink.MAV_FRAME_GLOBAL_INT,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    mavlink.MAV_FRAME_MISSION,
}

FLOAT_FRAME = {  # MISSION_ITEM (float) carries the frames without _INT
    mavlink.MAV_FRAME_GLOBAL_INT: mavlink.MAV_FRAME_GLOBAL,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
}

INT_FRAME = {v: k for k, v in FLOAT_FRAME.items()}  # MISSION_ITEM_INT carries the _INT frames (PX4's download)

FENCE_COMMANDS = {
    mavlink.MAV_CMD_NAV_FENCE_RETURN_POINT,
    mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
    mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION,
    mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION,
    mavlink.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION,
}


@dataclass(frozen=True)
class PlanItem:
    """One stored item, as MISSION_ITEM_INT carries it (x, y: degE7 in global frames)."""

    seq: int
    frame: int
    command: int
    autocontinue: int
    params: tuple[float, float, float, float]
    x: int
    y: int
    z: float

    @property
    def lat_deg(self) -> float:
        return self.x * 1e-7

    @property
    def lon_deg(self) -> float:
        return self.y * 1e-7


@dataclass
class Upload:
    """An upload in progress: who sends it, what has come, when the last request went out."""

    link: Link
    src: tuple[int, int]
    mission_type: int
    count: int
    items: list
    asked_t: float
    retries: int = 0


def _item_problem(item: PlanItem, mission_type: int) -> int | None:
    """Why PX4 would refuse an item of this plan type (a MAV_MISSION_RESULT), or None."""
    if item.frame not in FRAMES_OK:
        return mavlink.MAV_MISSION_UNSUPPORTED_FRAME
    if any(math.isinf(v) for v in (*item.params, item.z)):  # NaN is MAVLink's "not set"; infinity is nothing
        return mavlink.MAV_MISSION_INVALID_PARAM7
    if item.frame != mavlink.MAV_FRAME_MISSION and not (abs(item.x) <= 900_000_000 and abs(item.y) <= 1_800_000_000):
        return mavlink.MAV_MISSION_INVALID_PARAM5_X
    if mission_type == FENCE and item.command not in FENCE_COMMANDS:
        return mavlink.MAV_MISSION_UNSUPPORTED
    if mission_type == RALLY and item.command != mavlink.MAV_CMD_NAV_RALLY_POINT:
        return mavlink.MAV_MISSION_UNSUPPORTED
    if mission_type == MISSION and (item.command in FENCE_COMMANDS or item.command == mavlink.MAV_CMD_NAV_RALLY_POINT):
        return mavlink.MAV_MISSION_UNSUPPORTED
    return None


class MissionProtocol:
    """EmbeddedAutopilot's mission protocol (a mixin: its state lives in ``EmbeddedAutopilot.__init__``:
    ``_plans``, ``_upload``, ``_mis_current``)."""

    def plan(self, mission_type: int = MISSION) -> list[PlanItem]:
        """The stored plan of a type (a copy)."""
        return list(self._plans[mission_type])

    def _ack(self, link: Link, dst: tuple[int, int], mission_type: int, result: int) -> None:
        self._send(link, mavlink.MAVLink_mission_ack_message(*dst, result, mission_type))

    def _plan_type(self, m) -> int | None:
        t = getattr(m, "mission_type", MISSION)
        return t if t in self._plans else None

    def _plan_request(self, link: Link, m) -> tuple[tuple[int, int], int] | None:
        """A plan message's (sender, plan type), or None: not for this vehicle (ignored), or a plan type it does not
        keep (answered MAV_MISSION_UNSUPPORTED)."""
        if not self._for_us(m.target_system, m.target_component):
            return None
        src = (m.get_srcSystem(), m.get_srcComponent())
        mtype = self._plan_type(m)
        if mtype is None:
            self._ack(link, src, getattr(m, "mission_type", 0), mavlink.MAV_MISSION_UNSUPPORTED)
            return None
        return src, mtype

    def _store_plan(self, mission_type: int, items: list[PlanItem]) -> None:
        self._plans[mission_type] = items
        if mission_type == MISSION:
            self._mission_changed()

    # ------------------------------------------------------------------ upload
    def _on_mission_count(self, link: Link, m) -> None:
        got = self._plan_request(link, m)
        if got is None:
            return
        src, mtype = got
        if m.count > MAX_ITEMS:
            self._ack(link, src, mtype, mavlink.MAV_MISSION_NO_SPACE)
            return
        if m.count == 0:
            self._upload = None
            self._store_plan(mtype, [])
            self._ack(link, src, mtype, mavlink.MAV_MISSION_ACCEPTED)
            return
        self._upload = Upload(link, src, mtype, m.count, [], self._t)  # a new COUNT restarts any transfer
        self._request_item(self._upload)

    def _request_item(self, up: Upload) -> None:
        seq = len(up.items)
        self._send(up.link, mavlink.MAVLink_mission_request_int_message(*up.src, seq, up.mission_type))
        up.asked_t = self._t

    def _on_mission_item_int(self, link: Link, m) -> None:
        item = PlanItem(m.seq, m.frame, m.command, m.autocontinue, (m.param1, m.param2, m.param3, m.param4),
                        m.x, m.y, m.z)  # fmt: skip
        self._take_item(link, m, item)

    def _on_mission_item(self, link: Link, m) -> None:
        """The float item (MISSION_FLOAT): stored as MISSION_ITEM_INT would carry it (degE7, _INT frames)."""
        glob = m.frame != mavlink.MAV_FRAME_MISSION
        ok = math.isfinite(m.x) and math.isfinite(m.y) and abs(m.x) <= 1e3 and abs(m.y) <= 1e3
        if not ok:  # beyond the globe: refused as INVALID_PARAM5_X (a DO command's x/y are not used)
            x = y = 0 if not glob else 2_000_000_000
        elif glob:
            x, y = int(round(m.x * 1e7)), int(round(m.y * 1e7))
        else:
            x, y = int(m.x), int(m.y)
        frame = INT_FRAME.get(m.frame, m.frame)
        item = PlanItem(m.seq, frame, m.command, m.autocontinue, (m.param1, m.param2, m.param3, m.param4), x, y, m.z)
        self._take_item(link, m, item)

    def _take_item(self, link: Link, m, item: PlanItem) -> None:
        if not self._for_us(m.target_system, m.target_component):
            return
        up = self._upload
        src = (m.get_srcSystem(), m.get_srcComponent())
        if up is None or src != up.src or self._plan_type(m) != up.mission_type:
            return  # not in a transfer with this sender (PX4 ignores it too)
        if m.seq != len(up.items):  # a repeat or one ahead: ask for the one wanted
            self._request_item(up)
            return
        problem = _item_problem(item, up.mission_type)
        if problem is not None:
            self._upload = None
            self._ack(link, src, up.mission_type, problem)
            return
        up.items.append(item)
        up.retries = 0
        if len(up.items) < up.count:
            self._request_item(up)
            return
        self._upload = None
        self._store_plan(up.mission_type, up.items)
        self._ack(link, src, up.mission_type, mavlink.MAV_MISSION_ACCEPTED)

    def _step_mission_transfer(self) -> None:
        """Re-ask for an item that did not come (``RETRY_S``), cancel after ``RETRIES``."""
        up = self._upload
        if up is None or self._t - up.asked_t < RETRY_S:
            return
        if up.retries >= RETRIES:
            self._upload = None
            self._ack(up.link, up.src, up.mission_type, mavlink.MAV_MISSION_OPERATION_CANCELLED)
            return
        up.retries += 1
        self._request_item(up)

    # ------------------------------------------------------------------ download, clear, current
    def _on_mission_request_list(self, link: Link, m) -> None:
        got = self._plan_request(link, m)
        if got is None:
            return
        src, mtype = got
        n = len(self._plans[mtype])
        self._send(link, mavlink.MAVLink_mission_count_message(*src, n, mtype))

    def _send_item(self, link: Link, m, as_int: bool) -> None:
        if not self._for_us(m.target_system, m.target_component):
            return
        src = (m.get_srcSystem(), m.get_srcComponent())
        mtype = self._plan_type(m)
        items = self._plans[mtype] if mtype is not None else []
        if not 0 <= m.seq < len(items):
            self._ack(link, src, mtype if mtype is not None else 0, mavlink.MAV_MISSION_INVALID_SEQUENCE)
            return
        it = items[m.seq]
        # as PX4 v1.16 answers (seen on the wire): the current flag on the mission's current item and on a fence's or
        # rally plan's first; a fence item's autocontinue 0 (PX4 does not keep it); the _INT frames in MISSION_ITEM_INT
        current = int(it.seq == (self._mis_current if mtype == MISSION else 0))
        autocontinue = 0 if mtype == FENCE else it.autocontinue
        if as_int:
            frame = INT_FRAME.get(it.frame, it.frame)
            msg = mavlink.MAVLink_mission_item_int_message(*src, it.seq, frame, it.command, current, autocontinue,
                                                           *it.params, it.x, it.y, it.z, mtype)  # fmt: skip
        else:
            glob = it.frame != mavlink.MAV_FRAME_MISSION
            x, y = (it.lat_deg, it.lon_deg) if glob else (float(it.x), float(it.y))
            frame = FLOAT_FRAME.get(it.frame, it.frame)
            msg = mavlink.MAVLink_mission_item_message(*src, it.seq, frame, it.command, current, autocontinue,
                                                       *it.params, x, y, it.z, mtype)  # fmt: skip
        self._send(link, msg)

    def _on_mission_request_int(self, link: Link, m) -> None:
        self._send_item(link, m, True)

    def _on_mission_request(self, link: Link, m) -> None:
        self._send_item(link, m, False)

    def _on_mission_clear_all(self, link: Link, m) -> None:
        if not self._for_us(m.target_system, m.target_component):
            return
        src = (m.get_srcSystem(), m.get_srcComponent())
        mtype = getattr(m, "mission_type", MISSION)
        if mtype == mavlink.MAV_MISSION_TYPE_ALL:
            for t in self._plans:
                self._store_plan(t, [])
        elif mtype in self._plans:
            self._store_plan(mtype, [])
        else:
            self._ack(link, src, mtype, mavlink.MAV_MISSION_UNSUPPORTED)
            return
        self._ack(link, src, mtype, mavlink.MAV_MISSION_ACCEPTED)

    def _on_mission_set_current(self, link: Link, m) -> None:
        if not self._for_us(m.target_system, m.target_component):
            return
        if self._set_mission_current(m.seq):
            return
        self._ack(link, (m.get_srcSystem(), m.get_srcComponent()), MISSION, mavlink.MAV_MISSION_INVALID_SEQUENCE)

    def _on_mission_ack(self, link: Link, m) -> None:
        pass  # the end of a download: nothing to do (PX4 only logs it)

    def _msg_mission_current(self):
        n = len(self._plans[MISSION])
        return mavlink.MAVLink_mission_current_message(
            min(self._mis_current, max(n - 1, 0)), n, self._mission_state(), 0
        )

    mission_handlers: dict[str, Callable] = {
        "MISSION_COUNT": _on_mission_count,
        "MISSION_ITEM_INT": _on_mission_item_int,
        "MISSION_ITEM": _on_mission_item,
        "MISSION_REQUEST_LIST": _on_mission_request_list,
        "MISSION_REQUEST_INT": _on_mission_request_int,
        "MISSION_REQUEST": _on_mission_request,
        "MISSION_CLEAR_ALL": _on_mission_clear_all,
        "MISSION_SET_CURRENT": _on_mission_set_current,
        "MISSION_ACK": _on_mission_ack,
    }
