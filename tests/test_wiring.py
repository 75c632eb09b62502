"""The contracts of ``towline.wiring`` (DESIGN.md's port plan) and ``towline.exit_reason`` (the texts agents
write and the launcher reads back)."""

from __future__ import annotations

import pytest

from towline.exit_reason import PLANNED, ExitReason
from towline.wiring import GCS_PORT, OFFBOARD_LOCAL_BASE, PAYLOAD_STREAM_PORT, vehicle_port


def test_vehicle_ports_follow_px4_up_to_nine_and_avoid_the_gcs_port_after():
    # DESIGN.md: 14540+i for i <= 9 (PX4's), 14700+i from i = 10 (14540+10 would be the GCS port 14550)
    assert [vehicle_port(i) for i in (0, 1, 9)] == [14540, 14541, 14549]
    assert [vehicle_port(i) for i in (10, 11, 99)] == [14710, 14711, 14799]
    ports = {vehicle_port(i) for i in range(100)}
    assert len(ports) == 100 and GCS_PORT not in ports and PAYLOAD_STREAM_PORT not in ports
    assert not ports & {OFFBOARD_LOCAL_BASE + i for i in range(60)}  # the autopilots' own ends, 14580+i
    assert vehicle_port(3, 20000, 30000) == 20003 and vehicle_port(12, 20000, 30000) == 30012


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ("mission complete", ExitReason.MISSION_COMPLETE),
        ("landed", ExitReason.LANDED),
        ("leader lost: uav 3", ExitReason.LEADER_LOST),
        ("terminated", ExitReason.TERMINATED),
        ("vehicle link lost", ExitReason.VEHICLE_LINK_LOST),
        ("vehicle link: no autopilot within the connect timeout", ExitReason.NO_AUTOPILOT),
        ("vehicle link: --local-origin is 0.120 m from the vehicle's GPS_GLOBAL_ORIGIN", ExitReason.ORIGIN_REJECTED),
        ("geofence", ExitReason.GEOFENCE),
        ("preflight: no payload stream", ExitReason.PREFLIGHT),
        ("arming refused: COMMAND_DENIED", ExitReason.ARMING_REFUSED),
        ("arming: the lift started before the vehicle was armed", ExitReason.ARMING),
        ("payload stream lost for 5 s during the lift: hold", ExitReason.PAYLOAD_STREAM_LOST),
        ("lift failed: cable slack (0.80 m of 1 m)", ExitReason.LIFT_FAILED),
        ("landing: payload stream lost for 5 s: hold", ExitReason.LANDING),
        ("landing failed: not landed 10 s after the plan's end", ExitReason.LANDING_FAILED),
    ],
)
def test_every_written_reason_reads_back_as_its_kind(text, reason):
    assert ExitReason.of(text) is reason
    detail = text[len(reason.value) :].removeprefix(": ").removeprefix(" ") or None
    sep = " " if reason is ExitReason.PAYLOAD_STREAM_LOST else ": "
    assert reason.text(detail, sep) == text


def test_only_the_planned_ends_are_planned():
    # towline run fails a run whose agent ended any other way (mission.run.agent_outcomes)
    assert {ExitReason.of(t) for t in ("mission complete", "landed", "leader lost: uav 0")} == PLANNED
    for text in ("vehicle link lost", "geofence", "terminated", "", None, "mission completed", "leader lostx"):
        assert ExitReason.of(text) not in PLANNED
