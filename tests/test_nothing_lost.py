"""Nothing lost (issue 7), without the standard SITL ports: the server flushes its truth as it
goes and ``load_truth`` reads the chunks of a killed server exactly as the final ``truth.npz``
of one that stopped cleanly; the partial summary of an interrupted run is computed from what
was recorded; the launcher's children keep their logs when they crash and are all gone after
the teardown, a child that ignores SIGTERM included. The server runs in this process, not
paced, on private loopback ports. (The real `towline run` interrupted by a signal is
tests/test_run_interrupt.py, on the standard ports.)"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from sitl_helpers import processes_naming, small_server

from mission.catalog import load_scenario
from mission.run import Children, partial_summary
from sim_bridge.truth_log import TRUTH_KEYS, load_truth


@pytest.mark.sitl
def test_truth_chunks_while_running_equal_the_final_truth(tmp_path):
    srv = small_server(tmp_path / "sim", 2.0)
    srv.run()
    ends = srv.truth.chunk_ends  # the row count at every chunk handed to the writer
    assert len(ends) >= 3 and ends == sorted(ends) and ends[0] < 0.5 * len(srv.truth)  # during the run, in order
    assert (tmp_path / "sim" / "truth.npz").exists() and not (tmp_path / "sim" / "truth.d").exists()
    whole = load_truth(tmp_path / "sim")
    assert set(whole) == set(TRUTH_KEYS) and whole["t_s"].size == pytest.approx(200, abs=2)  # 2 s at 100 Hz


@pytest.mark.sitl
def test_a_killed_server_leaves_chunks_that_load_truth_reads(tmp_path):
    # the server is "killed" after the loop: close() never runs, only the chunks flushed so far exist
    srv = small_server(tmp_path / "sim", 2.0)
    srv.close = lambda: None  # what SIGKILL does to the final write
    srv.run()
    srv.truth.wait()
    sim = tmp_path / "sim"
    assert not (sim / "truth.npz").exists() and list((sim / "truth.d").glob("*.npz"))
    got = load_truth(sim)
    T = srv.truth.rows
    n = got["t_s"].size
    assert 0.5 * len(T["t_s"]) <= n <= len(T["t_s"])  # everything up to the last statistics interval
    for k in TRUTH_KEYS:
        np.testing.assert_array_equal(got[k], np.array(T[k][:n]))
    (sim / "truth.d" / "99999.npz").write_bytes(b"PK\x03\x04 half a chunk")  # the one being written at the kill
    assert load_truth(sim)["t_s"].size == n
    for ap in srv.autopilots:
        ap.close()
    srv.monitor.close()
    srv.imu.close()
    srv.tlog.close()


def test_no_truth_at_all_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no truth recorded"):
        load_truth(tmp_path)


@pytest.mark.parametrize("killed", [False, True], ids=["server-stopped", "server-killed"])
@pytest.mark.sitl
def testpartial_summary_of_an_interrupted_mission(tmp_path, killed):
    # 6 s of simulation, a mission scheduled from 3 s to 23 s: interrupted 3 s into it
    out = tmp_path / "run"
    srv = small_server(out / "sim", 6.0)
    if killed:
        srv.close = lambda: None  # only the flushed chunks remain
    srv.run()
    if killed:
        srv.truth.wait()
    sc = srv.sc
    mission = {"mission_start_s": 3.0, "mission_end_s": 23.0}
    s = partial_summary(sc, out, mission, "SIGTERM", None)
    assert s["partial"] is True and s["interrupted_by"] == "SIGTERM" and s["mode"] == "sitl"
    t_last = float(load_truth(out / "sim")["t_s"][-1])
    assert s["interrupted_at_s"] == pytest.approx(t_last - 3.0)
    assert 1.5 <= s["interrupted_at_s"] <= 3.0  # killed: up to the last statistics interval (0.5 s)
    assert s["duration_s"] == pytest.approx(s["interrupted_at_s"], abs=1e-6)  # the metrics cover what was flown
    assert s["payload"]["final_position_error_m"] is not None
    assert s["sitl"]["agents_reporting"] == 0  # no agent statistics: said, not a crash
    json.dumps(s)  # writable as summary.json
    if not killed:
        for ap in srv.autopilots:
            assert ap.handler_errors == 0


def testpartial_summary_before_the_mission_and_without_any_truth(tmp_path):
    sc = load_scenario("ch5_three_leaders")
    s = partial_summary(sc, tmp_path, None, "SIGINT", None)
    assert s == {"scenario": "ch5_three_leaders", "mode": "sitl", "partial": True, "interrupted_by": "SIGINT",
                 "interrupted_at_s": None}  # fmt: skip
    s = partial_summary(sc, tmp_path, {"mission_start_s": 3.0, "mission_end_s": 9.0}, None, "RuntimeError: boom")
    assert s["partial"] is True and s["failed"] == "RuntimeError: boom" and "metrics_error" in s
    assert s["interrupted_at_s"] is None


@pytest.mark.sitl
def test_children_logs_survive_a_crash_and_nothing_is_left_behind(tmp_path):
    logs = tmp_path / "logs"
    logs.mkdir()
    kids = Children(logs)
    marker = Path(f"/towline-nothing-lost-{os.getpid()}")  # on each child's command line
    crash = "import sys; print('line 1', flush=True); print('to stderr', file=sys.stderr); raise RuntimeError('boom')"
    # a stubborn child: ignores SIGTERM and starts a grandchild in its process group
    stubborn = ("import signal, subprocess, sys, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
                f"subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)', {str(marker)!r}]); "
                "print('ready', flush=True); time.sleep(60)")  # fmt: skip
    # a well-behaved child: stops on SIGTERM and says so (the launcher's teardown must reach it)
    polite = ("import signal, sys, time; signal.signal(signal.SIGTERM, lambda *a: (print('got SIGTERM', flush=True), "
              "sys.exit(0))); print('ready', flush=True); time.sleep(60)")  # fmt: skip
    kids.start("crasher", [sys.executable, "-c", crash, str(marker)])
    kids.start("stubborn", [sys.executable, "-c", stubborn, str(marker)])
    kids.start("polite", [sys.executable, "-c", polite, str(marker)])
    deadline = time.monotonic() + 30
    while ("ready" not in (logs / "stubborn.log").read_text() or "ready" not in (logs / "polite.log").read_text()
           or kids.procs["crasher"].poll() is None):  # fmt: skip
        assert time.monotonic() < deadline
        time.sleep(0.05)
    assert len(processes_naming(marker)) == 3  # the stubborn child, its grandchild and the polite one
    t0 = time.monotonic()
    kids.terminate(grace_s=1.0)
    assert time.monotonic() - t0 < 10.0
    assert not processes_naming(marker)  # SIGKILL to the whole group after the grace period
    text = (logs / "crasher.log").read_text()
    assert "line 1" in text and "to stderr" in text and "RuntimeError: boom" in text and "Traceback" in text
    assert kids.procs["crasher"].returncode == 1 and kids.procs["stubborn"].returncode == -signal.SIGKILL
    # SIGTERM reached the polite child (not blocked: the launcher blocks it only around its own fork)
    assert "got SIGTERM" in (logs / "polite.log").read_text() and kids.procs["polite"].returncode == 0
    assert os.getpgid(os.getpid()) != kids.procs["stubborn"].pid  # the children had process groups of their own
