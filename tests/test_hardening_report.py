"""Issue 15, class 11: ``towline report`` on odd inputs -- a summary.json that is valid JSON but no summary, a
file named ``figures`` in DIR, traces of one or no sample -- is one line and exit 2, never a traceback; a short
but real trace still gets its figures."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mission.catalog import load_scenario
from mission.study import run_study
from mission.trace import write_trace


@pytest.fixture(scope="module")
def study_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("report") / "study"
    d.mkdir()
    res = run_study(load_scenario("ch2_underactuated", ["scenario.duration_s=0.2"]), progress=False)
    write_trace(d / "trace.npz", res)
    return d


def _report(d: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mission.cli", "report", str(d)], capture_output=True, text=True,
                          timeout=120)  # fmt: skip


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


@pytest.mark.parametrize("text, kind", [("[1,2,3]", "array"), ("null", "null"), ("3", "number"), ('"x"', "string")])
@pytest.mark.sitl
def test_a_summary_that_is_not_an_object_is_one_line(study_dir, tmp_path, text, kind):
    d = _copy(study_dir, tmp_path / "d")
    (d / "summary.json").write_text(text)
    p = _report(d)
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr[-2000:]
    assert (
        p.stderr.strip()
        .splitlines()[-1]
        .endswith(
            f"summary: holds a JSON {kind}, not the object a towline study or run writes; remove it or write it again"
        )
    )


@pytest.mark.sitl
def test_a_file_named_figures_is_one_line(study_dir, tmp_path):
    d = _copy(study_dir, tmp_path / "d")
    (d / "figures").write_text("not a directory\n")
    p = _report(d)
    assert p.returncode == 2 and "Traceback" not in p.stderr and "figures: is a file" in p.stderr, p.stderr[-2000:]


@pytest.mark.parametrize("rows", [0, 1, 2])
@pytest.mark.sitl
def test_traces_of_few_samples(study_dir, tmp_path, rows):
    d = tmp_path / "d"
    d.mkdir()
    with np.load(study_dir / "trace.npz") as z:
        arrays = {k: z[k] for k in z.files}
    n = arrays["t_s"].shape[0]
    np.savez(d / "trace.npz", **{k: v[:rows] if v.ndim and v.shape[0] == n else v for k, v in arrays.items()})
    p = _report(d)
    assert "Traceback" not in p.stderr, p.stderr[-2000:]
    if rows == 0:
        assert p.returncode == 2 and "no samples" in p.stderr
    else:  # one sample is a point on each panel: drawn, not refused
        assert p.returncode == 0 and len(list((d / "figures").glob("*.png"))) == 4
