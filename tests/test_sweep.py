"""``towline sweep`` on the local process pool: the spec and its errors, what a run computes (the same
as ``towline study``), the table, failed runs as rows, resuming after ``kill -9``, and the pool
redoing the runs of a worker that died."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mission.catalog import load_scenario
from mission.cli import main
from mission.metrics import summarize
from mission.study import run_study
from mission.sweep import (
    PARAM_PREFIX,
    RUNS_FILE,
    TABLE_FILE,
    RunStore,
    build_spec,
    default_out,
    expand,
    flatten,
    parse_grid,
    read_table,
    run_one,
    run_sweep,
)
from mission.sweep_engines import MAX_CRASHES, LocalPool
from towline.scenario import ScenarioError

SCENARIO = "ch2_underactuated"
SHORT = 1.0  # s simulated: ~0.1 s a run, enough for every metric to be computed (the step is later)
DIVERGES = 9000.0  # law.k_sum at which the 1 kHz loop of ch2 diverges within 0.3 s: a run that fails


# --- the spec ------------------------------------------------------------------------------------


def test_grid_values_are_toml_values():
    assert parse_grid("law.k_sum=1,2.53,5").values == (1, 2.53, 5)
    assert parse_grid("reference.axis=[1,0,0],[0,1,0]").values == ([1, 0, 0], [0, 1, 0])
    assert parse_grid("reference.shaping=step,smooth").values == ("step", "smooth")


@pytest.mark.parametrize(
    "kwargs, flag, words",
    [
        ({"grid": ["law.k_sum=-1"]}, "--grid", "law.k_sum"),
        ({"grid": ["law.no_such_key=1"]}, "--grid", "unknown key"),
        ({"grid": ["law.k_sum=1,1"]}, "--grid", "listed twice"),
        ({"grid": ["k_sum=1"]}, "--grid", "SECTION.KEY"),
        ({"grid": ["law.k_sum="]}, "--grid", "no values"),
        ({"grid": ["scenario.seed=1,2"]}, "--grid/--random", "--seeds"),
        ({"random": ["law.k_sum=uniform:5,1"], "samples": 3}, "--random", "LOW < HIGH"),
        ({"random": ["law.k_sum=normal:1,2"], "samples": 3}, "--random", "unknown distribution"),
        ({"random": ["law.k_sum=uniform:1,5"]}, "--samples", "--samples N"),
        ({"random": ["agents.n_followers=uniform:0,10"], "samples": 3}, "--random", "integer"),
        ({"grid": ["law.k_sum=1"], "random": ["law.k_sum=uniform:1,2"], "samples": 2}, "--grid/--random", "twice"),
    ],
)
def test_bad_sweeps_name_the_flag_and_the_key(kwargs, flag, words):
    with pytest.raises(ScenarioError) as err:
        build_spec(SCENARIO, **kwargs)
    assert str(err.value).startswith(flag) and words in str(err.value)


def test_cli_bad_grid_is_one_line_and_exit_2(capsys, tmp_path):
    assert main(["sweep", SCENARIO, "--grid", "law.k_sum=1,-2", "--out", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--grid" in err[0] and "law.k_sum" in err[0] and "allowed" in err[0]
    assert not (tmp_path / "s").exists()  # checked before anything started


def test_sweep_file_and_flags_combine(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text(
        'scenario = "ch2_underactuated"\nseeds = 2\nsamples = 3\nset = ["payload.mass_kg=8"]\n'
        '[grid]\n"law.k_sum" = [1, 5]\n[random]\n"law.gamma_attitude" = {dist = "loguniform", low = 0.1, high = 1}\n'
    )
    spec = build_spec(None, grid=["agents.n_followers=0,3"], sweep_file=str(f))
    tasks = expand(spec)
    assert len(tasks) == 2 * 2 * 3 * 2  # k_sum x n_followers x samples x seeds
    assert len({t["key"] for t in tasks}) == len(tasks)
    draws = {t["params"]["law.gamma_attitude"] for t in tasks}
    assert len(draws) == 3 and all(0.1 <= d <= 1.0 for d in draws)
    assert all("payload.mass_kg=8" in t["overrides"] for t in tasks)
    # the same spec draws the same samples and keys (what resuming relies on)
    assert [t["key"] for t in expand(build_spec(None, grid=["agents.n_followers=0,3"], sweep_file=str(f)))] == [
        t["key"] for t in tasks
    ]
    bad = tmp_path / "bad.toml"
    bad.write_text('scenario = "ch2_underactuated"\ngrids = 1\n')
    with pytest.raises(ScenarioError, match="grids: unknown key"):
        build_spec(None, sweep_file=str(bad))


def test_run_key_follows_what_decides_the_result(tmp_path):
    a = expand(build_spec(SCENARIO, grid=["law.k_sum=1,2"], n_seeds=2))
    assert len({t["key"] for t in a}) == 4
    b = expand(build_spec(SCENARIO, grid=["law.k_sum=1,2"], n_seeds=2, benchmark=True))
    assert not {t["key"] for t in a} & {t["key"] for t in b}
    # the same runs written out as --set give the same keys: a key is the run, not the way it was asked for
    text = (Path(load_scenario(SCENARIO).source)).read_text()
    own = tmp_path / f"{SCENARIO}.toml"
    own.write_text(text)
    c = expand(build_spec(str(own), grid=["law.k_sum=1,2"], n_seeds=2))
    assert [t["key"] for t in c] == [t["key"] for t in a]
    own.write_text(text + "\n[model_error]\nmass_scale = 1.1\n")  # another file: other runs
    d = expand(build_spec(str(own), grid=["law.k_sum=1,2"], n_seeds=2))
    assert not {t["key"] for t in d} & {t["key"] for t in a}


# --- one run -----------------------------------------------------------------------------------


def test_a_row_is_the_study_summary_of_its_parameters():
    spec = build_spec(SCENARIO, grid=["law.k_sum=1.5"], seed_list=[7], duration_s=5.0, benchmark=True)
    (task,) = expand(spec)
    row = run_one(task)
    assert row["status"] == "ok" and row["error"] is None
    assert row[PARAM_PREFIX + "law.k_sum"] == 1.5 and row["seed"] == 7
    sc = load_scenario(SCENARIO, ["scenario.duration_s=5.0", "law.k_sum=1.5", "scenario.seed=7"])
    direct = flatten(summarize(run_study(sc, progress=False), run_study(sc, alone=True, progress=False)))
    assert direct["seed"] == 7 and direct["duration_s"] == 5.0
    for k, v in direct.items():
        if k.startswith("timing."):
            continue
        if isinstance(v, float):
            assert row[k] == pytest.approx(v, rel=1e-12, abs=1e-15), k  # the same deterministic computation
        else:
            assert row[k] == v, k


def test_a_failing_run_is_a_row_with_its_error():
    (task,) = expand(build_spec(SCENARIO, grid=[f"law.k_sum={DIVERGES}"], duration_s=SHORT))
    row = run_one(task)
    assert row["status"] == "failed"
    assert row["error"].startswith("FloatingPointError: ch2_underactuated: the payload state diverged")
    assert "/tmp" not in row["error"]  # the scenario as the user named it, not the worker's copy


# --- whole sweeps on the local pool --------------------------------------------------------------


@pytest.mark.sitl
def test_local_sweep_table_figures_and_failed_rows(tmp_path):
    spec = build_spec(SCENARIO, grid=[f"law.k_sum=1,2.53,{DIVERGES}"], n_seeds=2, duration_s=SHORT)
    res = run_sweep(spec, tmp_path, LocalPool(2), progress=False)
    assert res.complete and res.n_runs == 6 and res.n_computed == 6 and res.n_reused == 0 and res.n_failed == 2
    rows = read_table(res.table)
    assert [r["run_key"] for r in rows] == [t["key"] for t in expand(spec)]  # the spec's order, each once
    by = {(r[PARAM_PREFIX + "law.k_sum"], r["seed"]): r for r in rows}
    assert set(by) == {(k, s) for k in (1.0, 2.53, DIVERGES) for s in (1, 2)}
    for s in (1, 2):
        assert by[(DIVERGES, s)]["status"] == "failed" and "diverged" in by[(DIVERGES, s)]["error"]
        assert by[(DIVERGES, s)]["payload.final_position_error_m"] is None
        assert by[(1.0, s)]["status"] == "ok"
    # the sweep varied what it says it varied: the disagreement decays at Gamma K_sum (2-31, DESIGN.md errata),
    # so its rate scales with k_sum; 2 % for the rate's fit over a finite, sampled decay
    rate = {k: by[(k, 1)]["consensus.disagreement_decay_rate_per_s"] for k in (1.0, 2.53)}
    assert rate[2.53] / rate[1.0] == pytest.approx(2.53, rel=0.02)
    assert [p.name for p in res.figures] == ["sweep_law_k_sum.png"]
    assert res.figures[0].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and res.figures[0].stat().st_size > 10_000
    # resuming a finished sweep computes nothing
    again = run_sweep(spec, tmp_path, LocalPool(2), progress=False, figures=False)
    assert again.n_computed == 0 and again.n_reused == 6
    assert len((tmp_path / RUNS_FILE).read_text().splitlines()) == 6
    # --retry-failed redoes the failures only (deterministic: they fail again)
    retried = run_sweep(spec, tmp_path, LocalPool(2), progress=False, retry_failed=True, figures=False)
    assert retried.n_computed == 2 and retried.n_failed == 2 and len(read_table(retried.table)) == 6


@pytest.mark.sitl
def test_store_ignores_a_last_line_cut_by_a_kill(tmp_path):
    spec = build_spec(SCENARIO, grid=["law.k_sum=1,2"], duration_s=SHORT)
    tasks = expand(spec)
    store = RunStore(tmp_path)
    store.append(run_one(tasks[0]))
    with (tmp_path / RUNS_FILE).open("a") as fh:
        fh.write('{"run_key": "' + tasks[1]["key"] + '", "status": "o')  # the kill came mid-line
    assert list(store.load()) == [tasks[0]["key"]]
    res = run_sweep(spec, tmp_path, LocalPool(1), progress=False, figures=False)
    assert res.n_computed == 1 and res.n_reused == 1
    lines = (tmp_path / RUNS_FILE).read_text().splitlines()
    assert [json.loads(x)["run_key"] for x in (lines[0], lines[2])] == [t["key"] for t in tasks]


def _children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout.split()
    return [int(p) for p in out]


@pytest.mark.sitl
def test_cli_sweep_resumes_after_kill_9_without_recomputing(tmp_path):
    out = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "mission.cli", "sweep", SCENARIO, "--grid", "law.k_sum=1,2.53,5",
           "--seeds", "4", "--duration", "8", "--workers", "2", "--out", str(out)]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    runs = out / RUNS_FILE
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if runs.exists() and len(runs.read_text().splitlines()) >= 3:
            break
        time.sleep(0.05)
    assert proc.poll() is None, f"the sweep ended before it could be killed: {proc.stderr.read()}"
    family = [proc.pid, *_children(proc.pid)]
    family += [c for p in family[1:] for c in _children(p)]
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    for _ in range(200):  # the pool's processes see their parent gone and end by themselves
        alive = [p for p in family[1:] if Path(f"/proc/{p}").exists() and "Z" not in _state(p)]
        if not alive:
            break
        time.sleep(0.05)
    assert not alive, f"processes left behind by the killed sweep: {alive}"
    before = [json.loads(x) for x in runs.read_text().splitlines() if x.endswith("}")]
    assert 3 <= len(before) < 12
    done = subprocess.run(cmd + ["-q"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert f"{len(before)} found done" in done.stdout
    rows = read_table(out / TABLE_FILE)
    assert len(rows) == 12 and len({r["run_key"] for r in rows}) == 12 and all(r["status"] == "ok" for r in rows)
    first = {r["run_key"]: r for r in before}
    for r in rows:  # the runs done before the kill are the very rows recorded then (same worker, same wall time)
        if r["run_key"] in first:
            assert (r["worker"], r["run_wall_s"]) == (first[r["run_key"]]["worker"], first[r["run_key"]]["run_wall_s"])
    lines = [json.loads(x) for x in runs.read_text().splitlines() if x.endswith("}")]
    assert sorted(x["run_key"] for x in lines) == sorted(r["run_key"] for r in rows)  # nothing computed twice
    assert (out / "figures" / "sweep_law_k_sum.png").is_file()


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[1].split()[0]
    except (FileNotFoundError, IndexError):
        return "Z"


def test_default_out_is_the_same_for_the_same_sweep():
    a = build_spec(SCENARIO, grid=["law.k_sum=1,2"], n_seeds=3)
    assert default_out(a) == default_out(build_spec(SCENARIO, grid=["law.k_sum=1,2"], n_seeds=3))
    assert default_out(a) != default_out(build_spec(SCENARIO, grid=["law.k_sum=1,3"], n_seeds=3))


# --- the pool when a worker dies ---------------------------------------------------------------


def dies_once_then_runs(task: dict) -> dict:
    """A run whose worker is killed the first time it runs (a marker file remembers), then succeeds;
    ``task["always"]`` kills it every time."""
    marker = Path(task["marker"])
    if task["always"] or not marker.exists():
        marker.touch()
        os.kill(os.getpid(), signal.SIGKILL)
    return {"run_key": task["key"], "status": "ok", "pid": os.getpid(), "value": task["value"]}


@pytest.mark.sitl
def test_pool_redoes_the_runs_of_a_dead_worker_and_gives_up_on_a_killer(tmp_path):
    tasks = [
        {
            "key": f"k{i}",
            "params": {},
            "seed": 1,
            "stem": "x",
            "value": i,
            "always": i == 5,
            "marker": str(tmp_path / (f"m{i}" if i in (2, 5) else "shared")),
        }  # fmt: skip
        for i in range(8)
    ]
    (tmp_path / "shared").touch()  # only tasks 2 and 5 kill their worker
    rows = list(LocalPool(2).run(dies_once_then_runs, tasks))
    by = {r["run_key"]: r for r in rows}
    assert sorted(by) == sorted(t["key"] for t in tasks) and len(rows) == len(tasks)  # none lost, none twice
    assert all(by[f"k{i}"]["status"] == "ok" and by[f"k{i}"]["value"] == i for i in range(8) if i != 5)
    assert by["k5"]["status"] == "failed" and f"{MAX_CRASHES} times" in by["k5"]["error"]


def test_figure_means_over_seeds(tmp_path):
    """The figure's line is the mean over seeds of the table's values (read back from the plot)."""
    import matplotlib.pyplot as plt

    from mission.sweep_figures import metric_panel

    spec = build_spec(SCENARIO, grid=["law.k_sum=1,2.53"], n_seeds=2, duration_s=SHORT)
    rows = [run_one(t) for t in expand(spec)]
    fig, ax = plt.subplots()
    metric_panel(ax, rows, "law.k_sum", "consensus.disagreement_final", spec)
    (line,) = [ln for ln in ax.get_lines() if ln.get_linestyle() == "-"]
    want = [np.mean([r["consensus.disagreement_final"] for r in rows if r[PARAM_PREFIX + "law.k_sum"] == k])
            for k in (1, 2.53)]  # fmt: skip
    np.testing.assert_allclose(line.get_ydata(), want, rtol=1e-12)
    plt.close(fig)
