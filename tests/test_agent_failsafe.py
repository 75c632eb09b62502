"""The agent's failsafe state machine (``agents.process.failsafe``) on synthetic stream times: what the
mission does in each tick of a stream that stops, comes back, flaps, while flying offboard or not, and after a
leader's loss.  The expected answers are DESIGN.md's rules written out as times (a stream older than
``stream_timeout_s`` is lost; the vehicle holds; it leaves the hold once the stream is healthy for
``stream_resume_s``), not the machine's own arithmetic."""

from __future__ import annotations

import math

import pytest

from agents.process.failsafe import Action, Failsafe, Hold, Stream

TIMEOUT_S, RESUME_S, DT_S, STREAM_DT_S = 0.5, 0.3, 0.01, 0.004  # the defaults; 100 Hz loop, 250 Hz stream


def _arrival(t_s: float, gaps: list[tuple[float, float]]) -> float | None:
    """The newest sample's arrival at ``t_s`` of a stream sent every STREAM_DT_S from 0 except in ``gaps``."""
    last = None
    k = 0
    while k * STREAM_DT_S <= t_s + 1e-12:
        ts = k * STREAM_DT_S
        if not any(a <= ts < b for a, b in gaps):
            last = ts
        k += 1
    return last


def _fly(gaps, t_end_s: float, offboard: bool = True, loaded: bool = True, stop_confirmed_after: int = 0,
         leader_lost_at_s: float | None = None, resume_s: float = RESUME_S) -> tuple[Failsafe, list]:  # fmt: skip
    """Tick the machine from 0 to ``t_end_s`` as the mission does: after ``ENTER_HOLD`` it holds loaded (or
    stops offboard, confirmed on the ``stop_confirmed_after``-th attempt); returns the machine and every tick's
    action."""
    fs = Failsafe(TIMEOUT_S, resume_s)
    actions, attempts = [], 0
    for k in range(round(t_end_s / DT_S) + 1):
        t = k * DT_S
        if leader_lost_at_s is not None and fs.leader_lost is None and t >= leader_lost_at_s:
            fs.lose_leader(2)
        a = fs.step(t, _arrival(t, gaps), offboard)
        if a is Action.ENTER_HOLD:
            if loaded:
                fs.held(loaded=True)
            else:
                attempts += 1
                if attempts > stop_confirmed_after:
                    fs.held(loaded=False)
                    offboard = False
        actions.append((t, a))
    return fs, actions


def _first(actions, action: Action, after_s: float = -1.0) -> float:
    return next(t for t, a in actions if a is action and t > after_s)


def test_a_healthy_stream_flies_the_mission_every_tick():
    fs, actions = _fly([], 3.0)
    assert {a for _, a in actions} == {Action.FLY}
    assert fs.stream is Stream.HEALTHY and fs.hold is Hold.NONE and fs.leader_lost is None


def test_a_stream_that_stops_is_held_after_the_timeout_and_left_once_healthy_for_the_resume_time():
    # the stream's last sample before the gap arrives at 0.996 s; lost when it is TIMEOUT_S old
    fs, actions = _fly([(1.0, 3.0)], 5.0)
    last_before = math.floor(1.0 / STREAM_DT_S - 1e-9) * STREAM_DT_S
    enter = _first(actions, Action.ENTER_HOLD)
    assert enter == pytest.approx(math.ceil((last_before + TIMEOUT_S) / DT_S - 1e-9) * DT_S)
    assert [a for t, a in actions if t < enter] == [Action.FLY] * round(enter / DT_S)
    # entered once; then held through the gap and RESUME_S beyond it (the first sample back arrives at 3.0 s)
    assert sum(a is Action.ENTER_HOLD for _, a in actions) == 1
    back = _first(actions, Action.FLY, after_s=enter)
    assert back == pytest.approx(3.0 + RESUME_S)
    assert all(a is Action.HOLD for t, a in actions if enter < t < back)
    assert all(a is Action.FLY for t, a in actions if t >= back)
    assert fs.hold is Hold.NONE and fs.stream is Stream.HEALTHY  # the stream's hold ended with it


def test_a_flapping_stream_does_not_flap_the_vehicle():
    # with a resume time of 1 s: back for 0.1 s between two outages, healthy from 2.0 s until the second outage
    # is 0.5 s old (2.6 s), shorter than the resume time: one hold, and the resume clock starts afresh at 3.0 s
    fs, actions = _fly([(1.0, 2.0), (2.1, 3.0)], 5.0, resume_s=1.0)
    assert sum(a is Action.ENTER_HOLD for _, a in actions) == 1
    enter = _first(actions, Action.ENTER_HOLD)
    assert _first(actions, Action.FLY, after_s=enter) == pytest.approx(3.0 + 1.0)
    # the default resume time is shorter than the loss timeout: the same stream resumes between the outages
    _, actions = _fly([(1.0, 2.0), (2.1, 3.0)], 5.0)
    assert sum(a is Action.ENTER_HOLD for _, a in actions) == 2


def test_a_stream_lost_before_offboard_enters_no_hold_and_flies_again_at_once():
    # not flying offboard (an airborne start before its switch): the autopilot holds anyway, nothing to enter,
    # and a returning stream needs no resume time
    fs, actions = _fly([(1.0, 3.0)], 4.0, offboard=False)
    assert Action.ENTER_HOLD not in {a for _, a in actions}
    assert all(a is Action.HOLD for t, a in actions if 1.5 <= t < 3.0)
    assert _first(actions, Action.FLY, after_s=2.0) == pytest.approx(3.0)
    assert fs.hold is Hold.NONE


def test_an_unconfirmed_stop_is_asked_again_until_the_autopilot_holds():
    fs, actions = _fly([(1.0, 9.0)], 3.0, loaded=False, stop_confirmed_after=3)
    enters = [t for t, a in actions if a is Action.ENTER_HOLD]
    assert len(enters) == 4 and enters == pytest.approx([enters[0] + k * DT_S for k in range(4)])
    assert fs.hold is Hold.AUTOPILOT and not fs.loaded and fs.stream is Stream.HELD


def test_the_autopilot_hold_ends_with_the_stream_and_the_mission_goes_on():
    fs, actions = _fly([(1.0, 2.0)], 3.0, loaded=False)
    assert fs.hold is Hold.NONE
    assert _first(actions, Action.FLY, after_s=1.6) == pytest.approx(2.0 + RESUME_S)


def test_a_leader_loss_holds_loaded_to_the_end_through_a_stream_loss():
    fs, actions = _fly([(2.0, 3.0)], 5.0, leader_lost_at_s=1.0)
    assert fs.leader_lost == 2 and fs.hold is Hold.LEADER_LOADED and fs.loaded
    # the stream loss is held (loaded: the leader loss's hold goes on), and the stream's return ends nothing
    assert sum(a is Action.ENTER_HOLD for _, a in actions) == 1
    assert _first(actions, Action.FLY, after_s=2.6) == pytest.approx(3.0 + RESUME_S)


def test_the_timeout_is_strict_and_a_stream_never_seen_is_lost():
    fs = Failsafe(TIMEOUT_S, RESUME_S)
    assert fs.stream_ok(10.0, 10.0 - TIMEOUT_S + 1e-6) and not fs.stream_ok(10.0, 10.0 - TIMEOUT_S)
    assert not fs.stream_ok(10.0, None)
    assert fs.step(0.0, None, offboard=True) is Action.ENTER_HOLD
