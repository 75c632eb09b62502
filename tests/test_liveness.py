"""Leader liveness (agents.liveness): the leaders' pilot tones and the followers' lock-in detector, on
synthetic payload accelerations whose answers are known (a sinusoid of known amplitude, white noise of
known spread, a tone that stops at a known time). The SITL runs (tests/test_sitl_run.py: no false alarm
through a clean mission; tests/test_faults_run.py: a killed leader) check it in the loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents.liveness import CHECK_EVERY_S, LivenessDetector, leader_tone, liveness_plan, tone_amplitudes
from mission.catalog import load_scenario
from towline.scenario import ScenarioError

SCENARIO = "ch5_three_leaders_ten_followers"


def _samples(duration_s: float, rate_hz: float = 100.0, jitter_s: float = 0.003, seed: int = 0):
    """Sample times as the agent takes them: one per control tick, ticks jittered (the loop's p50 latency)."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    return np.sort(t + rng.uniform(-jitter_s, jitter_s, t.size))


def test_a_sinusoid_reads_its_amplitude_on_any_axis_and_nothing_at_the_other_tones():
    t = _samples(2.0)
    amplitude = 0.1
    direction = np.array([0.3, -0.5, 0.81])
    direction /= np.linalg.norm(direction)
    # a tone at 5 Hz split over three axes, on top of gravity and a slow ramp (a payload accelerating)
    a = amplitude * np.sin(2 * np.pi * 5.0 * t + 0.7)[:, None] * direction + [0.2, -0.1, 9.81] + 0.3 * t[:, None]
    amp = tone_amplitudes(t, a, [4.0, 5.0, 6.0])
    # why 2 %: 3 ms jitter on 100 Hz samples perturbs the window sums by ~0.3 %, the trend removal leaves
    # the ramp's edges to the Hann window (its sidelobes at 8-12 bins are below -60 dB)
    assert amp[1] == pytest.approx(amplitude, rel=0.02)
    # the neighbours sit two bins away (1 Hz spacing, 2 s window): on the Hann window's first null
    assert amp[0] < 0.02 * amplitude and amp[2] < 0.02 * amplitude


def test_white_noise_stays_far_below_the_threshold():
    # the payload IMU's accelerometer noise (0.02 m/s^2 per sample per axis) read at 100 Hz over the 2 s
    # window: the lock-in's noise floor is ~2 sigma sqrt(1.5 / N) per axis (Hann's noise bandwidth 1.5 bins)
    rng = np.random.default_rng(3)
    t = _samples(2.0)
    floors = []
    for _ in range(200):
        a = rng.normal(0.0, 0.02, (t.size, 3))
        floors.append(tone_amplitudes(t, a, [4.0, 5.0, 6.0]))
    floors = np.array(floors)
    expected_rms = 2 * 0.02 * math.sqrt(1.5 / t.size) * math.sqrt(3)  # three axes in the norm
    assert np.sqrt(np.mean(floors**2)) == pytest.approx(expected_rms, rel=0.15)  # 600 draws: ~6 % spread
    plan = liveness_plan(load_scenario(SCENARIO, [], sitl=True))  # 13 agents: the smallest expectation
    assert floors.max() < 0.5 * plan.threshold_m_s2


def test_the_plan_follows_the_scenario():
    sc = load_scenario(SCENARIO, [], sitl=True)
    plan = liveness_plan(sc)
    assert plan.enabled and plan.frequencies_hz == (4.0, 5.0, 6.0) and plan.leader_rows == (0, 4, 9)
    assert plan.expected_m_s2 == pytest.approx(3.0 / (10.0 + 13 * 1.0))
    assert plan.threshold_m_s2 == pytest.approx(0.25 * plan.expected_m_s2)
    # nobody listens without followers; a zero tone switches it off
    assert not liveness_plan(load_scenario("ch5_three_leaders", [], sitl=True)).enabled
    assert not liveness_plan(load_scenario(SCENARIO, ["liveness.tone_force_N=0"], sitl=True)).enabled
    f = leader_tone(plan, 1, 0.05, np.array([0.0, 3.0, -4.0]))  # sin(2 pi 5 0.05) = 1
    assert np.allclose(f, 3.0 * np.array([0.0, 0.6, -0.8]))
    assert plan.guard_hz == (7.5, 8.5)  # 3 and 5 bins past the highest tone
    assert np.allclose(leader_tone(plan, 1, 0.05, np.zeros(3)), 0.0)  # no direction: no tone


@pytest.mark.parametrize(
    ("override", "key"),
    [("liveness.tone_base_hz=20", "liveness.tone_spacing_hz"),  # 22 Hz > 100 Hz / 5
     ("liveness.tone_spacing_hz=0.5", "liveness.tone_spacing_hz"),  # 2 / window = 1 Hz
     ("liveness.detect_fraction=0", "liveness.detect_fraction")],
)  # fmt: skip
def test_bad_settings_name_their_key(override, key):
    with pytest.raises(ScenarioError) as err:
        load_scenario(SCENARIO, [override], sitl=True)
    assert key in str(err.value)


def _feed(det: LivenessDetector, t0: float, t1: float, amps, rng, stop=None, jolt=None):
    """Samples of all tones (amplitudes ``amps``) plus IMU noise from t0 to t1; leader ``stop=(k, t)`` goes
    silent at t; ``jolt=(t, dv)``: a step of ``dv`` m/s^2 in the acceleration at t, decaying in 0.3 s (a
    reference step's force jump). Returns the first (time, leader) the detector declared, or None."""
    freqs = det.plan.frequencies_hz
    for t in np.arange(t0, t1, 0.01):
        a = np.array([0.0, 0.0, 9.81]) + rng.normal(0.0, 0.02, 3)
        if jolt is not None and t >= jolt[0]:
            a[0] += jolt[1] * math.exp(-(t - jolt[0]) / 0.3)
        for k, (f, amp) in enumerate(zip(freqs, amps, strict=True)):
            if stop is not None and k == stop[0] and t >= stop[1]:
                continue
            a[k % 3] += amp * math.sin(2 * math.pi * f * t + k)
        det.update(t, a)
        k = det.check(t)
        if k is not None:
            return t, k
    return None


def _listening(seed: int):
    """The 13-agent scenario's plan, live tones of 1.5 x the expectation (the 6-agent SITL run measured 1.05-1.25 x),
    a noise generator and a fresh detector."""
    plan = liveness_plan(load_scenario(SCENARIO, [], sitl=True))
    return plan, [1.5 * plan.expected_m_s2] * 3, np.random.default_rng(seed), LivenessDetector(plan)


def test_a_silent_leader_is_declared_after_the_window_and_the_delay_and_never_before():
    plan, live, rng, det = _listening(1)
    assert _feed(det, 0.0, 10.0, live, rng) is None  # ten seconds of live tones: no alarm
    found = _feed(det, 10.0, 20.0, live, rng, stop=(1, 12.0))
    assert found is not None and found[1] == 1
    # the tone must fade below 25 % inside the Hann window (~65 % of it silent: 1.3 s) then stay there 1 s
    delay = found[0] - 12.0
    assert plan.lost_after_s < delay < plan.window_s + plan.lost_after_s + 2 * CHECK_EVERY_S, delay
    assert det.check(25.0) == 1 and det.stats()["lost_leader_uav"] == plan.leader_rows[1]


def test_a_jolt_hides_a_missing_tone_until_the_window_is_clean_again():
    # a leader falls silent together with a violent transient (its kill, a reference step): while the
    # guards read the transient the windows judge nothing (a transient's leakage can mask or fake a tone),
    # then the loss is declared from clean windows only
    plan, live, rng, det = _listening(4)
    assert _feed(det, 0.0, 6.0, live, rng) is None
    found = _feed(det, 6.0, 20.0, live, rng, stop=(2, 8.0), jolt=(8.0, 3.0))
    assert det.dirty > 0  # the jolt's 2 s in the window were seen as dirty
    assert found is not None and found[1] == 2
    # clean again once the jolt has left the 2 s window (~2 s after it), then lost_after_s of clean silence
    assert 8.0 + plan.window_s * 0.9 + plan.lost_after_s < found[0] < 8.0 + 2 * plan.window_s + plan.lost_after_s
    # and the same jolt with every tone on is no alarm, whatever its size (it only makes windows dirty)
    for dv in (0.3, 3.0, 30.0):
        det = LivenessDetector(plan)
        assert _feed(det, 0.0, 14.0, live, np.random.default_rng(5), jolt=(6.0, dv)) is None, dv


def test_a_stream_gap_resets_the_judgement():
    # after a reset (a stream loss: every agent holds, the tones stop) nothing is judged until a whole
    # window of fresh samples has arrived, so the leaders' own resume (0.3 s hysteresis) never reads as a loss
    plan, live, rng, det = _listening(2)
    assert _feed(det, 0.0, 5.0, live, rng) is None
    det.reset()
    # the leaders come back 0.3 s after the followers start listening again: silence first, then tones
    assert _feed(det, 7.0, 7.3, [0.0, 0.0, 0.0], rng) is None
    assert _feed(det, 7.3, 15.0, live, rng) is None
    assert det.lost is None


def test_repeated_and_nonfinite_samples_are_ignored():
    plan = liveness_plan(load_scenario(SCENARIO, [], sitl=True))
    det = LivenessDetector(plan)
    det.update(1.0, np.array([0.0, 0.0, 9.81]))
    det.update(1.0, np.array([5.0, 0.0, 9.81]))  # the same IMU sample read again by the next tick
    det.update(0.99, np.array([5.0, 0.0, 9.81]))  # reordered
    det.update(1.01, np.array([np.nan, 0.0, 9.81]))
    assert list(det.window()[0]) == [1.0]


def test_the_window_survives_moving_to_the_front_and_growing():
    # Why: the detector keeps its window in preallocated arrays that are moved to the front when full and
    # enlarged when a window holds more samples than they do; either way the window must be exactly the
    # samples of the last window_s, in order, with their accelerations.
    from dataclasses import replace

    base = liveness_plan(load_scenario(SCENARIO, [], sitl=True))
    rng = np.random.default_rng(2)
    for window_s in (base.window_s, 30.0):  # 500 samples at 250 Hz (moves), 7,500 (grows past 2,048)
        det = LivenessDetector(replace(base, window_s=window_s))
        ts = np.arange(0, 40.0, 0.004)
        acc = rng.normal(size=(ts.size, 3))
        for t, a in zip(ts, acc, strict=True):
            det.update(float(t), a)
        keep = ts >= ts[-1] - window_s
        t_w, a_w = det.window()
        np.testing.assert_array_equal(t_w, ts[keep])
        np.testing.assert_array_equal(a_w, acc[keep])
