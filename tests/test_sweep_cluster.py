"""``towline sweep --cluster``: the same sweep on a Dask distributed cluster that the test starts on
loopback (one scheduler, two single-threaded workers without nannies), with one worker killed
(SIGKILL) while it runs studies: its runs are redone on the other, none lost, none doubled, and they
are the same rows the local code computes. Needs the ``cluster`` extra (``pip install -e '.[cluster]'``)."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest

from mission.sweep import PARAM_PREFIX, RUNS_FILE, build_spec, expand, read_table, run_one, run_sweep
from towline.scenario import ScenarioError

# CI installs '.[dev]' only (.ci/run): the skip says so, and .ci/run should install '.[dev,cluster]'
distributed = pytest.importorskip("distributed", reason="the cluster extra is missing: pip install -e '.[cluster]'")

from mission.sweep_engines import DaskCluster, LocalDaskCluster  # noqa: E402

SCENARIO = "ch2_underactuated"


@pytest.fixture
def cluster(tmp_path):
    with LocalDaskCluster(tmp_path / "dask") as c:
        yield c


class KillOneWorker:
    """The cluster engine, and once the first row is in and a worker is running a study, that worker is
    sent SIGKILL; what it was running (or holding) is recorded."""

    def __init__(self, engine: DaskCluster, cluster: LocalDaskCluster):
        self.engine, self.cluster = engine, cluster
        self.killed: str | None = None
        self.lost_keys: set[str] = set()

    def run(self, fn, tasks):
        for row in self.engine.run(fn, tasks):
            yield row
            if self.killed is None:
                self._kill_a_busy_worker()

    def _kill_a_busy_worker(self) -> None:
        client = self.engine.client
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            info = client.scheduler_info()["workers"]
            for addr, keys in client.processing().items():
                if keys and addr in info:
                    name = info[addr]["name"]
                    self.cluster.workers[name].send_signal(signal.SIGKILL)
                    self.cluster.workers[name].wait()
                    self.killed = name
                    self.lost_keys = {k.split("-")[1] for k in keys}  # towline-RUNKEY-TOKEN
                    return
            time.sleep(0.02)
        raise AssertionError("no worker was running a study to kill")


@pytest.mark.sitl
def test_cluster_sweep_survives_a_killed_worker(cluster, tmp_path):
    spec = build_spec(SCENARIO, grid=["law.k_sum=1,2.53,5"], n_seeds=3, duration_s=6.0)
    engine = DaskCluster(cluster.address)
    try:
        assert "2 worker(s)" in engine.describe
        killer = KillOneWorker(engine, cluster)
        res = run_sweep(spec, tmp_path / "out", killer, progress=False, figures=False)
    finally:
        engine.close()
    assert killer.killed is not None and killer.lost_keys
    tasks = {t["key"]: t for t in expand(spec)}
    rows = read_table(res.table)
    assert res.complete and len(rows) == 9 and sorted(r["run_key"] for r in rows) == sorted(tasks)  # none lost
    assert all(r["status"] == "ok" for r in rows)
    lines = (tmp_path / "out" / RUNS_FILE).read_text().splitlines()
    assert len(lines) == 9  # none doubled
    survivor = next(n for n in cluster.workers if n != killer.killed)
    survivor_pid = cluster.workers[survivor].pid
    by = {r["run_key"]: r for r in rows}
    for key in killer.lost_keys:  # what the killed worker held was redone on the other one ...
        assert by[key]["worker"].endswith(f":{survivor_pid}")
        again = run_one(tasks[key])  # ... and is the row this process computes for it
        for k, v in again.items():
            if k.startswith("timing.") or k in ("run_wall_s", "worker"):
                continue
            assert by[key][k] == (pytest.approx(v, rel=1e-12, abs=1e-15) if isinstance(v, float) else v), k
    assert {r[PARAM_PREFIX + "law.k_sum"] for r in rows} == {1.0, 2.53, 5.0}


@pytest.mark.sitl
def test_cli_sweep_on_the_cluster_then_resumed(cluster, tmp_path):
    out = tmp_path / "s"
    cmd = [sys.executable, "-m", "mission.cli", "sweep", SCENARIO, "--grid", "law.k_sum=1,2.53", "--seeds", "2",
           "--duration", "1", "--cluster", cluster.address, "--out", str(out), "-q"]  # fmt: skip
    first = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr
    assert "Dask cluster at" in first.stdout and "4 computed now" in first.stdout
    assert len(read_table(out / "sweep.parquet")) == 4 and (out / "figures" / "sweep_law_k_sum.png").is_file()
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "0 computed now" in again.stdout and "4 found done" in again.stdout


def test_no_scheduler_is_one_clear_error():
    with pytest.raises(ScenarioError, match=r"^--cluster: tcp://127.0.0.1:9: no Dask scheduler answered"):
        DaskCluster("tcp://127.0.0.1:9", timeout_s=2.0)  # port 9 (discard): nothing listens on loopback


def test_workers_and_cluster_together_are_refused(capsys):
    from mission.cli import main

    assert main(["sweep", SCENARIO, "--cluster", "tcp://127.0.0.1:9", "--workers", "2"]) == 2
    assert "--workers" in capsys.readouterr().err
