"""Running ``towline run --autopilot px4`` against a real PX4 SITL build from the tests.

The build: ``$TOWLINE_PX4_BUILD``, else ``../shared/px4-sitl-v1.16.0`` beside the repository (where the shared
PX4 v1.16.0 runtime lies on these machines and in CI); the tests that need it skip with the reason otherwise.
A run goes into a network namespace of its own when the tests run as root and ``ip`` is there (loopback only:
its ports cannot meet those of any other run on the machine), else it runs on the machine's loopback.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from mission.netns import Netns

REPO = Path(__file__).resolve().parents[1]
SHARED_BUILD = REPO.parent / "shared" / "px4-sitl-v1.16.0"


def px4_build() -> Path | None:
    """The PX4 SITL build the tests fly, or None."""
    given = os.environ.get("TOWLINE_PX4_BUILD")
    path = Path(given).expanduser() if given else SHARED_BUILD
    return path.resolve() if (path / "bin" / "px4").is_file() else None


def require_px4() -> Path:
    build = px4_build()
    if build is None:
        where = os.environ.get("TOWLINE_PX4_BUILD") or SHARED_BUILD
        pytest.skip(f"no PX4 SITL build at {where} (set TOWLINE_PX4_BUILD to a PX4 v1.16 build directory)")
    return build


def px4_run_command(ns: Netns, build: Path, scenario: str, out: Path, duration_s: float, *extra: str) -> list[str]:
    return [*ns.prefix(), sys.executable, "-m", "mission.cli", "run", scenario, "--autopilot", "px4", "--px4",
            str(build), "--duration", str(duration_s), "--out", str(out), *extra]  # fmt: skip


def run_px4(build: Path, scenario: str, out: Path, duration_s: float, *extra: str, timeout_s: float = 420.0) -> dict:
    """A whole ``towline run --autopilot px4`` in its own namespace; its summary.json (the run's output on failure)."""
    with Netns(f"tl-test-{os.getpid()}") as ns:
        proc = subprocess.run(px4_run_command(ns, build, scenario, out, duration_s, *extra), cwd=REPO,
                              capture_output=True, text=True, timeout=timeout_s)  # fmt: skip
    (out.parent / f"{out.name}.log").write_text(proc.stdout + proc.stderr)
    assert (out / "summary.json").exists(), proc.stdout[-3000:] + proc.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    s["_returncode"] = proc.returncode
    s["_output"] = proc.stdout[-3000:] + proc.stderr[-3000:]
    return s


def start_px4_run(ns: Netns, build: Path, scenario: str, out: Path, duration_s: float, *extra: str) -> subprocess.Popen:
    """``towline run --autopilot px4`` as a child inside ``ns`` (``Netns.bind_udp`` listens to its monitoring bus
    there), its output captured."""
    return subprocess.Popen(px4_run_command(ns, build, scenario, out, duration_s, *extra), cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)  # fmt: skip
