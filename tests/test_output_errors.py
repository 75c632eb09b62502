"""Issue 15, class 9: a full disk (or a file-size limit, a read-only mount) stops the writers in order, keeps what
was complete, marks what is not, says so in one line and exits non-zero.

The device is real: ``/dev/full`` (every write ENOSPC) for the telemetry log in-process, and a file-size limit
(``RLIMIT_FSIZE``, SIGXFSZ ignored: a write past it fails with EFBIG, as a write onto a full disk fails with
ENOSPC) for whole ``towline`` commands, inherited by every child of a run."""

from __future__ import annotations

import json
import resource
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from sim_bridge.tlog import TlogWriter

REPO = Path(__file__).resolve().parents[1]


def towline_limited(limit_bytes: int, *args: str, timeout_s: float = 300.0) -> subprocess.CompletedProcess:
    """``towline ARGS`` with no file allowed past ``limit_bytes``."""

    def limit() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))

    return subprocess.run([sys.executable, "-m", "mission.cli", *args], cwd=REPO, preexec_fn=limit,
                          capture_output=True, text=True, timeout=timeout_s)  # fmt: skip


def error_lines(p: subprocess.CompletedProcess) -> list[str]:
    assert "Traceback" not in p.stderr, p.stderr
    return [ln for ln in p.stderr.splitlines() if ln.startswith("towline: error:")]


def no_leftovers(d: Path) -> None:
    """Nothing half-written: no temporaries, no empty files."""
    for f in d.rglob("*"):
        if f.is_file():
            assert not f.name.endswith(".tmp"), f
            assert f.stat().st_size > 0, f


def test_a_telemetry_log_on_a_full_device_stops_and_says_why():
    """/dev/full refuses every write: the writer records why and stops; the caller (the server's loop) goes on."""
    w = TlogWriter(Path("/dev/full"), flush_interval_s=0.0)
    for _ in range(20):
        w.write(b"\xfd" + bytes(40))
    w.flush()
    w.close()
    assert w.error == "No space left on device"
    assert w.records == 1  # the first record's flush failed: nothing after it was taken


@pytest.mark.sitl
def test_a_study_whose_trace_does_not_fit_keeps_its_summary_and_says_so(tmp_path):
    """50 kB: the 2 s ch2 trace (~200 kB) does not fit, its summary (~2 kB) does: exit 1, one line naming the
    trace, summary.json marks it incomplete, no trace.npz and no temporary left."""
    out = tmp_path / "s"
    p = towline_limited(50_000, "study", "ch2_full_actuation", "--duration", "2", "--out", str(out), "-q")
    assert p.returncode == 1, p.stderr
    lines = error_lines(p)
    assert len(lines) == 1 and "trace.npz" in lines[0] and "File too large" in lines[0], p.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["incomplete"] == {"trace.npz": "File too large"}
    assert s["payload"]["final_position_error_m"] is not None  # the computed results kept
    assert not (out / "trace.npz").exists()
    no_leftovers(out)


@pytest.mark.sitl
def test_a_study_with_no_room_at_all_leaves_nothing_half_written(tmp_path):
    """500 bytes: not even the summary fits: one line naming summary.json, exit 1, no 0-byte or partial file."""
    out = tmp_path / "s"
    p = towline_limited(500, "study", "ch2_full_actuation", "--duration", "1", "--out", str(out), "-q")
    assert p.returncode == 1, p.stderr
    lines = error_lines(p)
    assert len(lines) == 1 and "summary.json" in lines[0], p.stderr
    assert not (out / "summary.json").exists() and not (out / "trace.npz").exists()
    no_leftovers(out)


@pytest.mark.sitl
def test_a_report_that_does_not_fit_keeps_the_figures_before_and_names_the_one(tmp_path):
    """The figures are written one by one: under a limit below one figure, the first is refused by name, exit 1,
    nothing half-written; without the limit the same report writes them all."""
    out = tmp_path / "s"
    ok = subprocess.run([sys.executable, "-m", "mission.cli", "study", "ch2_full_actuation", "--duration", "2",
                         "--out", str(out), "-q"], cwd=REPO, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert ok.returncode == 0, ok.stderr
    p = towline_limited(30_000, "report", str(out))
    assert p.returncode == 1, p.stderr
    lines = error_lines(p)
    assert len(lines) == 1 and "figures/" in lines[0] and ".png" in lines[0], p.stderr
    no_leftovers(out)
    full = subprocess.run([sys.executable, "-m", "mission.cli", "report", str(out)], cwd=REPO,
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert full.returncode == 0, full.stderr
    assert len(list((out / "figures").glob("*.png"))) >= 2


@pytest.mark.sitl
def test_a_run_whose_telemetry_log_fills_the_device_fails_with_what_it_kept(tmp_path):
    """A 4 s embedded run under 400 kB per file: the tlog reaches the limit during the run (it grows ~100 kB/s);
    the server goes on (the vehicles are flying), the truth and the summary are written whole, the run exits
    1 with one line naming the file, and summary.json lists what is incomplete."""
    out = tmp_path / "r"
    p = towline_limited(400_000, "run", "ch5_three_leaders", "--duration", "4", "--out", str(out))
    assert p.returncode == 1, p.stderr
    lines = error_lines(p)
    assert len(lines) == 1 and "output incomplete" in lines[0] and "telemetry.tlog" in lines[0], p.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["incomplete"] == {"sim/telemetry.tlog": "File too large"}, s.get("incomplete")
    assert s["sitl"]["agent_exit_reasons"] == ["mission complete"] * 3  # the run itself went on to its end
    assert (out / "sim" / "truth.npz").exists() and (out / "trace.npz").exists()
    sim = json.loads((out / "sim" / "sim_stats.json").read_text())
    assert sim["incomplete"] == {"telemetry.tlog": "File too large"}
    no_leftovers(out)
