"""Nothing lost (issue 7): `towline run` as a real process, interrupted — SIGTERM in the middle
of the mission, SIGINT before it starts — still writes summary.json (``partial: true``, the
signal, the mission time reached), the server's truth and statistics and every agent's
statistics, and leaves no process behind.

The run's whole port plan is moved to free loopback ports (``towline run --ports``), so the test
never touches the standard SITL ports and can run beside a real mission.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from sitl_helpers import free_run_ports, processes_naming

pytestmark = pytest.mark.sitl  # starts a run's processes or a server on real sockets: -m 'not sitl' leaves it out

SCENARIO = "ch5_three_leaders"


def _start(out: Path) -> subprocess.Popen:
    return subprocess.Popen(  # flown with the scenario's own [sitl] settings
        [sys.executable, "-m", "mission.cli", "run", SCENARIO, "--duration", "20", "--out", str(out),
         "--ports", json.dumps(free_run_ports())],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def _wait(pred, timeout_s: float, proc: subprocess.Popen, what: str) -> None:
    end = time.monotonic() + timeout_s
    while not pred():
        assert proc.poll() is None, f"towline run exited while waiting for {what}: {proc.communicate()}"
        assert time.monotonic() < end, f"timed out waiting for {what}"
        time.sleep(0.1)


@pytest.mark.parametrize(
    "sig, when",
    [(signal.SIGTERM, "mid-mission"), (signal.SIGINT, "before the mission")],
    ids=["SIGTERM-mid-mission", "SIGINT-before-the-mission"],
)
def test_interrupted_run_writes_a_partial_summary_and_leaves_nothing(tmp_path, sig, when):
    out = tmp_path / "run"
    proc = _start(out)
    try:
        if when == "mid-mission":
            _wait(lambda: (out / "mission.json").exists(), 120, proc, "the mission to be scheduled")
            mission = json.loads((out / "mission.json").read_text())
            time.sleep(8.0)  # lead-in (2 s) + ~6 s of mission
        else:
            _wait(lambda: (out / "sim_ready").exists(), 120, proc, "the server")
            time.sleep(1.5)  # the server runs; the agents are still compiling and connecting (several s)
            assert not (out / "mission.json").exists()
            mission = None
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 128 + sig, (proc.returncode, stderr[-3000:])
    assert "Traceback" not in stderr, stderr[-3000:]
    assert not processes_naming(out), processes_naming(out)
    s = json.loads((out / "summary.json").read_text())
    assert s["partial"] is True and s["interrupted_by"] == signal.Signals(sig).name and s["mode"] == "sitl"
    assert s["scenario"] == SCENARIO
    # the server stopped on its own SIGTERM handler: truth and statistics flushed
    truth = np.load(out / "sim" / "truth.npz")
    assert truth["t_s"].size > 50  # >= 0.5 s at 100 Hz
    assert json.loads((out / "sim" / "sim_stats.json").read_text())["sim_time_s"] > 0.5
    assert not (out / "sim" / "truth.d").exists()  # the chunks are folded into truth.npz on a clean stop
    assert (out / "sim" / "telemetry.tlog").stat().st_size > 0
    if mission is None:
        assert s["interrupted_at_s"] is None  # never reached the mission
    else:
        # ~6 s of the 20 s mission flown; the metrics cover what was flown
        assert 2.0 < s["interrupted_at_s"] < 15.0, s["interrupted_at_s"]
        assert s["duration_s"] == pytest.approx(s["interrupted_at_s"], abs=0.05)
        assert s["payload"]["final_position_error_m"] is not None
        stats = [json.loads((out / "agents" / f"uav_{i:02d}.json").read_text()) for i in range(3)]
        assert all(a["exit_reason"] == "terminated" for a in stats), [a["exit_reason"] for a in stats]
        assert all(a["setpoints"] > 100 for a in stats)
        assert s["sitl"]["agents_reporting"] == 3
    # every child's log is there and ends cleanly (no traceback from the teardown)
    for log in (out / "logs").glob("*.log"):
        assert "Traceback" not in log.read_text(errors="replace"), log
