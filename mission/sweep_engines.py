"""Where a sweep's runs execute: ``LocalPool`` (a process pool on this machine, the default) or
``DaskCluster`` (``--cluster ADDRESS``: an existing Dask distributed scheduler).

One signature for the role: ``engine.run(fn, tasks)`` yields ``fn(task)`` for every task, in the
order they finish, each exactly once; ``fn`` returns a row and never raises for a failing study
(``mission.sweep.run_one``). A worker that dies takes its runs with it: both engines run them again
elsewhere, and a run that kills ``MAX_CRASHES`` workers becomes a failed row, so one bad run cannot
stall a sweep.

Why Dask and not Ray: both are on PyPI here; Dask distributed is pure Python on top of the numpy
stack Towline already has (dask + distributed + tornado/msgpack/cloudpickle, ~10 MB), its scheduler
and workers are two plain commands (``dask scheduler``, ``dask worker ADDRESS``) that need no
cluster manager, and it re-runs a lost worker's tasks on the others by itself. Ray brings a
~70 MB wheel, its own object store, a GCS and raylets per node, which a sweep of independent
studies has no use for.
"""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import os
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

from mission.sweep import failed_row, run_one, warm_up
from towline.scenario import ScenarioError

log = logging.getLogger(__name__)

MAX_CRASHES = 3  # as Dask's default distributed.scheduler.allowed-failures


def default_workers() -> int:
    """The cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


class LocalPool:
    """A pool of ``workers`` processes (default: one per core), forked from this process once it has
    imported the study code, so a worker costs a fork, not an import of numpy, numba and the laws. (The
    driver runs no thread and no compiled code before it forks: what makes fork safe here.)"""

    name = "local"

    def __init__(self, workers: int | None = None):
        self.workers = workers or default_workers()
        self.describe = f"local process pool, {self.workers} worker(s)"

    def _pool(self) -> ProcessPoolExecutor:
        import mission.metrics  # noqa: F401  (inherited by the workers)
        import mission.study  # noqa: F401

        ctx = mp.get_context("fork")
        return ProcessPoolExecutor(max_workers=self.workers, mp_context=ctx, initializer=_end_with_parent)

    def run(self, fn: Callable[[dict], dict], tasks: Iterable[dict]) -> Iterator[dict]:
        """A dead worker breaks the whole pool and every run in flight with it, and which run killed it
        is unknown: those runs are redone one at a time (nothing else in flight), so a run that kills its
        worker again is known to, and after ``MAX_CRASHES`` such deaths it becomes a failed row."""
        pending = list(tasks)[::-1]  # popped from the end: the sweep's order
        if pending and fn is run_one:
            warm_up(pending[-1])
        suspects: list[dict] = []  # in flight when a worker died: run alone
        crashes: dict[str, int] = {}
        window = 2 * self.workers  # bounded submission: a 10,000-run sweep holds a few futures, not 10,000
        pool = self._pool()
        inflight: dict = {}
        alone = None  # the key of the suspect running alone
        try:
            while pending or suspects or inflight:
                if suspects:
                    if not inflight:
                        t = suspects.pop()
                        inflight[pool.submit(fn, t)] = t
                        alone = t["key"]
                else:
                    while pending and len(inflight) < window:
                        t = pending.pop()
                        inflight[pool.submit(fn, t)] = t
                finished, _ = wait(inflight, return_when=FIRST_COMPLETED)
                broken = False
                for fut in finished:
                    try:
                        row = fut.result()
                    except BrokenProcessPool:
                        broken = True
                        continue
                    del inflight[fut]
                    yield row
                if not broken:
                    continue
                # a worker died (killed, out of memory, a crash in compiled code)
                lost = list(inflight.values())
                inflight.clear()
                pool.shutdown(wait=True, cancel_futures=True)
                pool = self._pool()
                if len(lost) == 1 and lost[0]["key"] == alone:  # it ran alone: it is what killed the worker
                    t = lost[0]
                    crashes[t["key"]] = crashes.get(t["key"], 0) + 1
                    log.warning("sweep: run %s killed its worker (%d of %d)", t["key"], crashes[t["key"]], MAX_CRASHES)
                    if crashes[t["key"]] >= MAX_CRASHES:
                        yield failed_row(t, f"WorkerDied: its worker process died each of the {MAX_CRASHES} "
                                            "times it ran (alone)")  # fmt: skip
                    else:
                        suspects.append(t)
                else:
                    log.warning("sweep: a worker process died; its %d run(s) in flight are redone one at a time",
                                len(lost))  # fmt: skip
                    suspects.extend(lost[::-1])
        finally:
            pool.shutdown(wait=False, cancel_futures=True)


def _end_with_parent(poll_s: float = 0.5) -> None:
    """In each pool worker: end when its parent, the sweep, is gone. A killed sweep (``kill -9``)
    cannot tell its workers, and they would wait for work for ever: each holds both ends of the
    pool's task queue, so it never reads an end of file."""
    parent = os.getppid()

    def watch():
        while os.getppid() == parent:
            time.sleep(poll_s)
        os._exit(1)

    threading.Thread(target=watch, name="end-with-parent", daemon=True).start()


class DaskCluster:
    """An existing Dask distributed scheduler at ``address`` (``tcp://HOST:8786``); its workers need
    Towline installed (``pip install 'towline[cluster]'``), nothing else: tasks carry the scenario."""

    name = "dask"

    def __init__(self, address: str, timeout_s: float = 30.0):
        try:
            from distributed import Client
        except ImportError:
            raise ScenarioError("--cluster", "cluster", "needs Dask distributed: pip install -e '.[cluster]'") from None
        try:
            self.client = Client(address, timeout=timeout_s, set_as_default=False)
        except (OSError, TimeoutError, ValueError) as exc:
            problem = f"no Dask scheduler answered ({exc}); expected tcp://HOST:PORT of a running `dask scheduler`"
            raise ScenarioError("--cluster", address, problem) from None
        try:
            self.client.wait_for_workers(1, timeout=timeout_s)
        except TimeoutError:
            self.close()
            raise ScenarioError("--cluster", address, f"the scheduler has no worker after {timeout_s:.0f} s "
                                                      "(start some: dask worker ADDRESS)") from None  # fmt: skip
        try:
            self.client.submit(_worker_check, pure=False).result(timeout=timeout_s)
        except Exception as exc:
            self.close()
            raise ScenarioError("--cluster", address, f"a worker cannot run Towline's studies ({type(exc).__name__}: "
                                                      f"{exc}); install Towline on every worker") from None  # fmt: skip
        n = len(self.client.scheduler_info().get("workers", {}))
        self.describe = f"Dask cluster at {address}, {n} worker(s)"
        self.token = uuid.uuid4().hex[:8]

    def dask_key(self, task: dict) -> str:
        """The run's key on the scheduler: ``towline-RUNKEY-TOKEN`` (TOKEN: this sweep's, so two sweeps
        sharing a scheduler never share a future)."""
        return f"towline-{task['key']}-{self.token}"

    def run(self, fn: Callable[[dict], dict], tasks: Iterable[dict]) -> Iterator[dict]:
        from distributed import as_completed
        from distributed.scheduler import KilledWorker

        futures = {}
        for t in tasks:
            fut = self.client.submit(fn, t, key=self.dask_key(t), pure=False)
            futures[fut] = t
        try:
            for fut in as_completed(list(futures), loop=self.client.loop):
                t = futures.pop(fut)
                try:
                    yield fut.result()
                except KilledWorker:  # the scheduler redid it on other workers until allowed-failures
                    yield failed_row(t, "WorkerDied: every worker that ran it died (Dask KilledWorker)")
                fut.release()
        finally:
            for fut in futures:
                fut.cancel()

    def close(self) -> None:
        self.client.close()


class LocalDaskCluster:
    """A Dask scheduler and ``n_workers`` single-threaded workers on 127.0.0.1, each its own process
    (``dask scheduler`` / ``dask worker``, no nanny: a killed worker stays dead), for tests and
    ``benchmarks/sweep_scaling.py``; ``address`` is what ``--cluster`` takes. ``close()`` ends them."""

    def __init__(self, directory: Path, n_workers: int = 2, timeout_s: float = 60.0):
        dask = str(Path(sys.executable).parent / "dask")
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        self.procs: list[subprocess.Popen] = []
        sf = directory / "scheduler.json"
        sf.unlink(missing_ok=True)
        self.procs.append(self._start([dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                                       "--scheduler-file", str(sf)], directory / "scheduler.log"))  # fmt: skip
        deadline = time.monotonic() + timeout_s
        address = None
        while address is None and time.monotonic() < deadline and self.procs[0].poll() is None:
            try:
                address = json.loads(sf.read_text())["address"]
            except (OSError, ValueError, KeyError):  # not there yet, or half written
                time.sleep(0.1)
        if address is None:
            self.close()
            raise RuntimeError(f"the Dask scheduler did not start: {(directory / 'scheduler.log').read_text()}")
        self.address = address
        self.workers: dict[str, subprocess.Popen] = {}
        for i in range(n_workers):
            name = f"w{i}"
            self.workers[name] = self._start([dask, "worker", address, "--nthreads", "1", "--no-nanny",
                                              "--no-dashboard", "--host", "127.0.0.1", "--name", name,
                                              "--memory-limit", "0"], directory / f"{name}.log")  # fmt: skip
            self.procs.append(self.workers[name])

    @staticmethod
    def _start(cmd: list[str], log_path: Path) -> subprocess.Popen:
        with log_path.open("w") as fh:
            return subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)

    def close(self) -> None:
        for p in self.procs[::-1]:
            if p.poll() is None:
                p.terminate()
        for p in self.procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    def __enter__(self) -> LocalDaskCluster:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _worker_check() -> str:
    import mission.study  # noqa: F401  (imports the laws and compiles nothing yet)

    return "ok"


def make_engine(cluster: str | None, workers: int | None):
    if cluster:
        if workers:
            raise ScenarioError("--workers", "workers", "sizes the local pool; a --cluster has its own workers")
        return DaskCluster(cluster)
    return LocalPool(workers)
