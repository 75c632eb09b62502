"""The embedded autopilot against real PX4 v1.16 (``mission.conformance``): one JSBSim vehicle, the same setpoints.

The flights need the PX4 build of ``tests/px4_helpers.py`` (``$TOWLINE_PX4_BUILD`` or the shared
``../shared/px4-sitl-v1.16.0``) and skip with the reason without one; they run in a network namespace of their
own (PX4's ports are fixed).  The metric's arithmetic is checked on synthetic flights without PX4.
``python benchmarks/px4_conformance.py`` flies every sequence and prints the table.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from px4_helpers import require_px4

from mission.conformance import (
    MASK_ACCELERATION,
    MASK_POS_VEL_ACC,
    MASK_POSITION,
    MASK_VELOCITY,
    TOLERANCE,
    Flight,
    Sequence,
    compare,
    fly_both,
    sequences_named,
    step_setpoint,
)
from towline.attitude import quat_to_dcm

# ----------------------------------------------------------------------------- the metric (no PX4)


def _synthetic(name: str, seq: Sequence, offset=(0.0, 0.0, 0.0), ramp_m_s: float = 0.0) -> Flight:
    """A flight whose window holds a smooth 1 m move north with a 10 deg pitch pulse; ``offset`` shifts every
    position, ``ramp_m_s`` adds a steady northward drift from the step on."""
    t = np.arange(-1.0, seq.window_s + 1.0, 0.002)
    x = np.clip(t / seq.window_s, 0.0, 1.0)
    s = x * x * (3 - 2 * x)
    pos = np.column_stack([s + ramp_m_s * np.clip(t, 0.0, None), 0 * t, 0 * t - 5.0]) + np.asarray(offset)
    vel = np.gradient(pos, t, axis=0)
    pitch = np.radians(10.0) * np.sin(np.pi * x)
    quat = np.column_stack([np.cos(pitch / 2), 0 * t, np.sin(pitch / 2), 0 * t])
    z = np.zeros_like(pos)
    f = Flight(name, t_s=t, pos=pos, vel=vel, quat=quat, omega=z, acc=z, load_N=t * 0, sp_acc=z)
    f.windows = {seq.name: {"preroll_s": 0.0, "step_s": 0.0, "end_s": seq.window_s}}
    return f


def test_the_metric_is_zero_for_the_same_response_and_ignores_a_constant_offset():
    """Displacement from the window start: a constant offset (PX4's EKF origin sits a few cm from the truth's)
    is no difference; identical responses give 0 on every quantity."""
    seq = Sequence("s", "position", (1.0, 0.0, 0.0), 2.0)
    r = compare(_synthetic("e", seq, offset=(0.3, -0.2, 0.1)), _synthetic("p", seq), seq)
    assert r["pos_rel"] == pytest.approx(0.0, abs=1e-12)
    assert r["vel_rel"] == pytest.approx(0.0, abs=1e-9)
    assert r["att_rel"] == pytest.approx(0.0, abs=1e-6)
    assert r["pos_scale_m"] == pytest.approx(1.0, abs=1e-9) and r["att_scale_deg"] == pytest.approx(10.0, abs=1e-3)
    assert r["pass"]


def test_the_metric_of_a_drift_is_its_rms_over_the_step_size():
    """A drift v t added to one response: its RMS over the window, sqrt(mean (v t)^2) on the 4 ms grid, over the
    other's 1 m move (float rounding only; the velocity's one sample at the kink is halved by np.gradient)."""
    seq = Sequence("s", "position", (1.0, 0.0, 0.0), 2.0)
    v = 0.05
    r = compare(_synthetic("e", seq, ramp_m_s=v), _synthetic("p", seq), seq)
    grid = np.arange(0.0, seq.window_s + 1e-9, 0.004)
    assert r["pos_rms_m"] == pytest.approx(float(np.sqrt(np.mean((v * grid) ** 2))), rel=1e-9)
    assert r["pos_rel"] == pytest.approx(r["pos_rms_m"] / 1.0, rel=1e-9)
    assert r["vel_rms_m_s"] == pytest.approx(v, rel=1e-3)  # np.gradient halves the kink's one sample
    assert r["att_rel"] == pytest.approx(0.0, abs=1e-6)


def test_the_setpoints_carry_the_agents_masks_and_the_loads_feed_forward():
    """MAVSDK's masks (reference/px4-mavlink.md: position 2552, velocity 2503, acceleration 3135; the lift's
    position + velocity + acceleration 2048) and the load's weight fed forward upward, as agents feed a cable's."""
    pos, acc = sequences_named(["pos_step", "pos_step_load"]), sequences_named(["acc_step", "acc_step_load"])
    assert step_setpoint(pos[0], 0.1, (0, 0, -5), 1.0).type_mask == MASK_POSITION == 2552
    sp = step_setpoint(pos[1], 0.1, (0, 0, -5), 1.0)
    assert sp.type_mask == MASK_POS_VEL_ACC == 2048 and sp.accel_m_s2 == (0.0, 0.0, -9.81)
    assert step_setpoint(sequences_named(["vel_step"])[0], 0.1, (0, 0, -5), 1.0).type_mask == MASK_VELOCITY == 2503
    for seq in acc:
        before, after = step_setpoint(seq, -0.1, (0, 0, -5), 1.0), step_setpoint(seq, 0.1, (0, 0, -5), 1.0)
        assert before.type_mask == after.type_mask == MASK_ACCELERATION == 3135
        assert before.accel_m_s2 == (0.0, 0.0, -seq.load_N) and after.accel_m_s2 == (2.0, 0.0, -seq.load_N)


# ----------------------------------------------------------------------------- flown on both autopilots

FLOWN = ("acc_step", "acc_step_load")
TONE = "ripple_5hz_load"  # the leaders' liveness tone, under a cable's load


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    """The agents' acceleration step, without and with one vehicle weight hanging below: embedded, then PX4
    (about 50 s of simulation each, PX4 on real time as towline run paces it)."""
    build = require_px4()
    out = tmp_path_factory.mktemp("conformance")
    emb, px4 = fly_both(out, (*FLOWN, TONE), build, nice=5, capture=True, timeout_s=600.0)
    return emb, px4


def _steady(f: Flight, name: str, after_s: float = 0.5):
    w = f.windows[name]
    t = np.asarray(f.t_s)
    sel = (t > w["step_s"] + after_s) & (t < w["end_s"])
    return {k: np.asarray(getattr(f, k))[sel] for k in ("vel", "acc", "quat")}


@pytest.mark.px4
@pytest.mark.parametrize("name", FLOWN)
def test_both_autopilots_give_the_acceleration_asked_for(flights, name):
    """Independent of the comparison: 0.5 s after the step each vehicle accelerates north at the commanded
    2 m/s^2 (the truth's acceleration plus the model's linear drag, 0.1 N s/m, JsbsimVehicle's default) and
    tilts by atan(2 / (g + load / m)) -- the a = F/m + g e3 contract, which PX4 keeps only with
    MPC_ACC_DECOUPLE = 0 (its default 1 would tilt the loaded vehicle by atan(2 / g), twice as far).
    Tolerances: 2 % of the acceleration and 0.2 deg of tilt.  PX4 flies on EKF2's attitude and HIL_SENSOR's noisy
    accelerometer, and the window is the second after the step (from 0.5 s on): measured 2.003-2.006 m/s^2 and,
    on the unloaded step, 0.015 deg above to 0.12 deg below the closed form (a fresh-clone CI run: PX4's own
    estimate 11.45 deg, 0.07 deg short of what it was asked, the truth 0.05 deg below its estimate); the embedded
    autopilot 2.000 m/s^2 on the closed form.  0.2 deg still tells the contract from MPC_ACC_DECOUPLE = 1's, which
    differs by 5.7 deg on the loaded step."""
    seq = sequences_named([name])[0]
    want_tilt = math.degrees(math.atan2(seq.step[0], 9.81 + seq.load_N / 1.0))
    for f in flights:
        s = _steady(f, name)
        a_north = float(np.mean(s["acc"][:, 0] + 0.1 * s["vel"][:, 0]))
        tilt = float(np.mean([math.degrees(math.acos(quat_to_dcm(q)[2, 2])) for q in s["quat"]]))
        assert a_north == pytest.approx(seq.step[0], rel=0.02), (f.autopilot, a_north)
        assert tilt == pytest.approx(want_tilt, abs=0.2), (f.autopilot, tilt, want_tilt)


@pytest.mark.px4
@pytest.mark.parametrize("name", FLOWN)
def test_the_embedded_autopilot_flies_the_acceleration_step_as_px4_does(flights, name):
    """The issue's metric over the 1.5 s step window: RMS difference of position, velocity and attitude between
    the two truths, relative to PX4's own response, within the issue's goal of 10 %.  Measured 0.8-2.9 % (the
    attitude transient: PX4's rate and attitude loops run at the 250 Hz HIL rate behind its gyro filters and
    uORB chain, the embedded ones at 1 kHz).  The goal is the bound, not the measurement: the same autopilots
    run again differ by EKF2's noise, and 10 % is what the issue asks; a broken contract (MPC_ACC_DECOUPLE = 1
    on PX4, a hover thrust off by 10 %, a tilt limit not applied) moves these by tens of percent."""
    emb, px4 = flights
    r = compare(emb, px4, sequences_named([name])[0])
    assert r["pos_rel"] <= TOLERANCE and r["vel_rel"] <= TOLERANCE and r["att_rel"] <= TOLERANCE, r
    assert r["att_scale_deg"] > 5.0  # PX4 did fly the step (it tilts 5.8-11.5 deg), not a hover against a hover


@pytest.mark.px4
def test_the_liveness_tone_reaches_the_vehicle_as_late_on_both(flights):
    """The leaders' 5 Hz pilot tone (agents.liveness: 3 m/s^2 of acceleration setpoint along the thrust) under a
    cable's load: the truth's vertical acceleration at 5 Hz has the same amplitude and lag on both autopilots, and
    its velocity agrees within the issue's 10 %.  The embedded lag includes PX4's staged controllers
    (sim_bridge.command_pipeline.PX4_PIPELINE_DELAY_S); measured 33.8 / 34.3 ms, 2.53 / 2.52 m/s^2, velocity
    2.7 % apart; without the delay 27.8 ms and 13 %.  Tolerances: 2 ms of lag (one 2 ms physics step, on which a
    delay falls due; PX4's setpoint waits 0-8 ms for its position controller, 4 ms on average, which the harness
    matches only on average) and 3 % of amplitude (the 20 ms motor lag is the same model on both: measured 0.4 %)."""
    emb, px4 = flights
    r = compare(emb, px4, sequences_named([TONE])[0])
    tone = r["tone"]
    assert abs(tone["embedded_lag_ms"] - tone["px4_lag_ms"]) < 2.0, tone
    assert tone["embedded_m_s2"] == pytest.approx(tone["px4_m_s2"], rel=0.03), tone
    assert r["vel_rel"] <= TOLERANCE, r
