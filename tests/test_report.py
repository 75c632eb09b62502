"""``towline report``: the figures of a real (short) study directory."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mission.catalog import load_scenario
from mission.metrics import summarize
from mission.report import make_report
from mission.study import run_study
from mission.trace import read_trace, write_trace

FIGURES = ("attitude.png", "translation.png", "consensus.png", "effort.png")
TOWING_FIGURES = ("towing.png", "snapshots.png")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
MIN_BYTES = 15_000  # a panel grid of curves is far larger (>25 kB even with empty panels)


def _study_dir(
    directory: Path, overrides: list[str], benchmark: bool, scenario: str = "ch2_underactuated", duration: float = 6
) -> Path:
    sc = load_scenario(scenario, [f"scenario.duration_s={duration}", *overrides])
    res = run_study(sc, progress=False)
    bench = run_study(sc, alone=True, progress=False) if benchmark else None
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "summary.json").write_text(json.dumps(summarize(res, bench)))
    write_trace(directory / "trace.npz", res, bench)
    return directory


def _check_figures(directory: Path, paths: list[Path], names: tuple[str, ...] = FIGURES) -> None:
    assert [p.name for p in paths] == list(names)
    for name in names:
        p = directory / "figures" / name
        assert p in [Path(q) for q in paths]
        assert p.is_file(), p
        data = p.read_bytes()
        assert data.startswith(PNG_MAGIC), p
        assert len(data) > MIN_BYTES, (p, len(data))


@pytest.fixture(scope="module")
def study_dir(tmp_path_factory) -> Path:
    return _study_dir(tmp_path_factory.mktemp("report") / "ch2", ["agents.n_followers=4"], benchmark=True)


def test_report_writes_every_figure(study_dir):
    meta, arrays = read_trace(study_dir / "trace.npz")
    assert meta["n_followers"] == 4 and "benchmark_t_s" in arrays
    paths = make_report(study_dir)
    _check_figures(study_dir, paths)


def test_report_is_repeatable(study_dir):
    """A second report over the same directory overwrites the figures."""
    first = make_report(study_dir)
    second = make_report(study_dir)
    assert first == second
    _check_figures(study_dir, second)


def test_report_zero_followers_without_benchmark(tmp_path):
    d = _study_dir(tmp_path / "alone", ["agents.n_followers=0"], benchmark=False)
    meta, arrays = read_trace(d / "trace.npz")
    assert meta["n_followers"] == 0 and arrays["follower_estimate6"].shape[1] == 0
    assert "benchmark_t_s" not in arrays
    _check_figures(d, make_report(d))


def test_report_without_summary(study_dir, tmp_path):
    """summary.json is optional: the figures come from the trace alone."""
    d = tmp_path / "trace_only"
    d.mkdir()
    (d / "trace.npz").write_bytes((study_dir / "trace.npz").read_bytes())
    _check_figures(d, make_report(d))


def test_missing_directory_raises(tmp_path):
    missing = tmp_path / "nope"
    with pytest.raises(FileNotFoundError) as info:
        make_report(missing)
    assert info.value.filename == str(missing)
    assert "trace.npz" in info.value.strerror
    assert not missing.exists()


def test_directory_without_trace_raises(tmp_path):
    with pytest.raises(FileNotFoundError) as info:
        make_report(tmp_path)
    assert info.value.filename == str(tmp_path / "trace.npz")
    assert not (tmp_path / "figures").exists()


def test_cli_report_missing_dir_is_one_line(tmp_path, capsys):
    from mission.cli import main

    missing = tmp_path / "nope"
    assert main(["report", str(missing)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(missing) in err[0] and "no trace.npz here" in err[0]


def test_wrench_leader_run_has_no_towing_figures(study_dir):
    """Chapters 2-4: exactly the four figures, no towing ones."""
    meta, _ = read_trace(study_dir / "trace.npz")
    assert meta.get("leader_kind", "wrench") == "wrench"
    paths = make_report(study_dir)
    _check_figures(study_dir, paths)
    for name in TOWING_FIGURES:
        assert not (study_dir / "figures" / name).exists()


@pytest.mark.parametrize(
    ("scenario", "kind", "n_followers"),
    [
        ("ch5_three_leaders", "uav", 0),  # three leader UAVs (fig 5-4)
        ("ch6_single_leader", "winch", 0),  # the winch leader alone: no single cables (fig 6-10)
        ("ch6_single_leader_ten_followers", "winch", 10),  # winch leader and single-cable followers (fig 6-11)
    ],
)
def test_report_towing_figures(tmp_path, scenario, kind, n_followers):
    d = _study_dir(tmp_path / scenario, [], benchmark=True, scenario=scenario, duration=5)
    meta, arrays = read_trace(d / "trace.npz")
    assert meta["leader_kind"] == kind and meta["n_followers"] == n_followers
    assert "benchmark_t_s" in arrays
    paths = make_report(d)
    _check_figures(d, paths, FIGURES + TOWING_FIGURES)


def test_report_towing_without_benchmark(tmp_path):
    d = _study_dir(tmp_path / "ch5_alone", [], benchmark=False, scenario="ch5_three_leaders", duration=5)
    _check_figures(d, make_report(d), FIGURES + TOWING_FIGURES)
