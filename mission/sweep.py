"""``towline sweep``: many lockstep studies of one scenario over a grid and/or random samples of
its fields and over seeds, one row per run in a Parquet table, resumable.

A sweep is a ``SweepSpec``: the scenario, base ``--set`` overrides, grid axes (every combination),
random axes (``samples`` draws, the same draws at every grid point, from a generator seeded by
``sample_seed`` so a rerun draws them again) and the seeds. ``expand`` turns it into tasks; each task
is keyed by what decides its result (the scenario file's text, the overrides, the seed, the benchmark
flag, the duration), so a run is never computed twice: finished rows are appended to ``runs.jsonl`` in
the output directory as they arrive (one line each, flushed to disk), and a rerun of the same command
skips every key already there. A run that raises is a row with ``status = "failed"`` and its error.

The engines (``mission.sweep_engines``) run ``run_one`` on tasks: a local process pool by default, a
Dask distributed cluster with ``--cluster ADDRESS``. A task carries the scenario's text, not its path,
so a worker on another machine needs only Towline installed, not the caller's files.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import socket
import sys
import tempfile
import time
import tomllib
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mission.catalog import SCENARIO_DIR, load_scenario
from towline.scenario import ScenarioError, parse_override, resolve

log = logging.getLogger(__name__)

DISTRIBUTIONS = ("uniform", "loguniform", "int", "choice")
PARAM_PREFIX = "param."  # table columns of the varied fields: param.law.k_sum
RUNS_FILE = "runs.jsonl"
TABLE_FILE = "sweep.parquet"
MANIFEST_FILE = "sweep.json"


# --- the specification ------------------------------------------------------------------------


@dataclass(frozen=True)
class GridAxis:
    """One field varied over listed values: ``key`` SECTION.KEY, ``values`` TOML values."""

    key: str
    values: tuple


@dataclass(frozen=True)
class RandomAxis:
    """One field drawn at random: ``dist`` one of DISTRIBUTIONS; ``args`` (low, high) for
    uniform/loguniform/int (int: both inclusive), the candidate values for choice."""

    key: str
    dist: str
    args: tuple


@dataclass(frozen=True)
class SweepSpec:
    scenario: str  # a shipped name or a path, as the user gave it
    overrides: tuple[str, ...] = ()  # --set, applied to every run before the varied fields
    grid: tuple[GridAxis, ...] = ()
    random: tuple[RandomAxis, ...] = ()
    samples: int = 0
    sample_seed: int = 0
    seeds: tuple[int, ...] = ()  # empty: the scenario's own seed
    benchmark: bool = False
    duration_s: float | None = None

    @property
    def varied(self) -> list[str]:
        return [a.key for a in self.grid] + [a.key for a in self.random]

    def as_json(self) -> dict:
        return json.loads(json.dumps(asdict(self)))


def toml_value(v: Any) -> str:
    """A Python value as TOML value text (what ``--set K=V`` parses back to ``v``)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML form for {v!r}")


def _values(text: str, flag: str, key: str) -> list:
    """``1,2.53,5`` / ``[1,0,0],[0,1,0]`` / ``step,smooth`` -> TOML values."""
    if not text.strip():
        raise ScenarioError(flag, key, "no values; expected KEY=V1,V2,..., e.g. law.k_sum=1,2.53,5")
    try:
        return list(tomllib.loads(f"v = [{text}]")["v"])
    except tomllib.TOMLDecodeError:  # bare words (step,smooth) are strings, as with --set
        return [parse_override(f"v={part}")[1] for part in text.split(",")]


def _key_value(text: str, flag: str, example: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or len(key.split(".")) != 2:
        raise ScenarioError(flag, text, f"expected SECTION.KEY=..., e.g. {flag} {example}")
    return key, value.strip()


def parse_grid(text: str) -> GridAxis:
    """``--grid law.k_sum=1,2.53,5``."""
    key, value = _key_value(text, "--grid", "law.k_sum=1,2.53,5")
    values = _values(value, "--grid", key)
    if len({toml_value(v) for v in values}) != len(values):
        raise ScenarioError("--grid", key, f"a value is listed twice in {value!r}")
    return GridAxis(key, tuple(values))


def random_axis(key: str, dist: str, args: list, where: str) -> RandomAxis:
    if dist not in DISTRIBUTIONS:
        raise ScenarioError(where, key, f"unknown distribution {dist!r}; allowed: {', '.join(DISTRIBUTIONS)}")
    if dist == "choice":
        if not args:
            raise ScenarioError(where, key, "choice needs at least one value, e.g. choice:1,2,5")
        return RandomAxis(key, dist, tuple(args))
    if len(args) != 2 or not all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in args):
        raise ScenarioError(where, key, f"{dist} needs two numbers LOW,HIGH, e.g. {dist}:1,5")
    lo, hi = args
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ScenarioError(where, key, f"{dist} needs finite LOW < HIGH, got {lo}, {hi}")
    if dist == "loguniform" and lo <= 0:
        raise ScenarioError(where, key, f"loguniform needs 0 < LOW < HIGH, got {lo}, {hi}")
    if dist == "int" and not all(isinstance(a, int) for a in args):
        raise ScenarioError(where, key, f"int needs two integers LOW,HIGH (both included), got {lo}, {hi}")
    return RandomAxis(key, dist, (lo, hi))


def parse_random(text: str) -> RandomAxis:
    """``--random law.k_sum=uniform:1,5`` (loguniform:LOW,HIGH, int:LOW,HIGH, choice:V1,V2,...)."""
    key, value = _key_value(text, "--random", "law.k_sum=uniform:1,5")
    dist, sep, rest = value.partition(":")
    if not sep:
        raise ScenarioError("--random", key, f"expected DIST:ARGS with DIST one of {', '.join(DISTRIBUTIONS)}, "
                                             f"e.g. uniform:1,5; got {value!r}")  # fmt: skip
    return random_axis(key, dist.strip(), _values(rest, "--random", key) if rest.strip() else [], "--random")


def load_sweep_file(path: str) -> dict:
    """A TOML sweep file -> SweepSpec fields. Keys: scenario, set, seeds (a count) or seed_list, samples,
    sample_seed, benchmark, duration_s, [grid] (KEY = [values]), [random] (KEY = {dist, low, high} or
    {dist = "choice", values = [...]})."""
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except OSError as exc:
        raise ScenarioError(path, "file", f"cannot be read ({exc.strerror})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ScenarioError(path, "file", f"not valid TOML ({exc})") from None
    allowed = ("scenario", "set", "seeds", "seed_list", "samples", "sample_seed", "benchmark", "duration_s",
               "grid", "random")  # fmt: skip
    out: dict = {}
    for k in data:
        if k not in allowed:
            raise ScenarioError(path, k, "unknown key; allowed: " + ", ".join(allowed))
    if "scenario" in data:
        out["scenario"] = _typed(path, "scenario", data["scenario"], str, "a scenario name or path")
    if "set" in data:
        s = data["set"]
        if not isinstance(s, list) or not all(isinstance(x, str) for x in s):
            raise ScenarioError(path, "set", 'expected a list of "SECTION.KEY=VALUE" strings')
        out["overrides"] = tuple(s)
    if "seeds" in data:
        out["n_seeds"] = _typed(path, "seeds", data["seeds"], int, "a whole number >= 1 (the count of seeds)")
    if "seed_list" in data:
        sl = data["seed_list"]
        if not isinstance(sl, list) or not sl or not all(isinstance(x, int) and not isinstance(x, bool) for x in sl):
            raise ScenarioError(path, "seed_list", "expected a non-empty list of integers")
        out["seed_list"] = tuple(sl)
    for k in ("samples", "sample_seed"):
        if k in data:
            out[k] = _typed(path, k, data[k], int, "a whole number >= 0")
    if "benchmark" in data:
        out["benchmark"] = _typed(path, "benchmark", data["benchmark"], bool, "true or false")
    if "duration_s" in data:
        d = data["duration_s"]
        if isinstance(d, bool) or not isinstance(d, (int, float)) or not d > 0:
            raise ScenarioError(path, "duration_s", f"expected a number of seconds > 0, got {d!r}")
        out["duration_s"] = float(d)
    grid = data.get("grid", {})
    if not isinstance(grid, dict):
        raise ScenarioError(path, "grid", "must be a table: [grid] with KEY = [V1, V2, ...]")
    axes = []
    for k, v in grid.items():
        if not isinstance(v, list) or not v:
            raise ScenarioError(path, f"grid.{k}", "expected a non-empty list of values")
        axes.append(parse_grid(f"{k}={', '.join(toml_value(x) for x in v)}"))
    out["grid"] = tuple(axes)
    rnd = data.get("random", {})
    if not isinstance(rnd, dict):
        raise ScenarioError(path, "random", 'must be a table: [random] with KEY = {dist = "uniform", low, high}')
    raxes = []
    for k, v in rnd.items():
        if not isinstance(v, dict) or "dist" not in v:
            raise ScenarioError(path, f"random.{k}", 'expected {dist = "uniform", low = 1, high = 5} '
                                                     'or {dist = "choice", values = [...]}')  # fmt: skip
        args = v.get("values", []) if v["dist"] == "choice" else [v.get("low"), v.get("high")]
        raxes.append(random_axis(k, v["dist"], args, f"{path}: random"))
    out["random"] = tuple(raxes)
    return out


def _typed(path: str, key: str, value, kind, allowed: str):
    ok = isinstance(value, kind) and (kind is bool or not isinstance(value, bool))
    if ok and kind is int and value < (1 if key == "seeds" else 0):
        ok = False
    if not ok:
        raise ScenarioError(path, key, f"expected {allowed}, got {value!r}")
    return value


def build_spec(
    scenario: str | None,
    overrides: Iterable[str] = (),
    grid: Iterable[str] = (),
    random: Iterable[str] = (),
    samples: int | None = None,
    sample_seed: int | None = None,
    n_seeds: int | None = None,
    seed_list: Iterable[int] | None = None,
    benchmark: bool | None = None,
    duration_s: float | None = None,
    sweep_file: str | None = None,
) -> SweepSpec:
    """The sweep from the command line's flags and an optional sweep file (flags win for single
    values; grid and random axes from both are combined, a field in both is an error). Checks every
    value against the scenario schema now, so a bad one fails before any run starts."""
    f = load_sweep_file(sweep_file) if sweep_file else {}
    scenario = scenario or f.get("scenario")
    if not scenario:
        raise ScenarioError("towline sweep", "SCENARIO", "give a scenario (a shipped name or a path), or "
                                                         "scenario = ... in the --file")  # fmt: skip
    axes = list(f.get("grid", ())) + [parse_grid(g) for g in grid]
    raxes = list(f.get("random", ())) + [parse_random(r) for r in random]
    keys = [a.key for a in axes] + [a.key for a in raxes]
    for k in keys:
        if keys.count(k) > 1:
            raise ScenarioError("--grid/--random", k, "varied twice; give each field one grid or one distribution")
        if k == "scenario.seed":
            raise ScenarioError("--grid/--random", k, "seeds are swept with --seeds N or --seed-list A,B,C")
    samples = f.get("samples", 0) if samples is None else samples
    if raxes and samples < 1:
        raise ScenarioError("--samples", "samples", "random axes need --samples N (N >= 1 draws)")
    if samples and not raxes:
        raise ScenarioError("--samples", "samples", "--samples draws random axes: add --random KEY=DIST:ARGS")
    if n_seeds is not None and seed_list is not None:
        raise ScenarioError("--seeds", "seeds", "give --seeds N or --seed-list A,B,C, not both")
    n_seeds = f.get("n_seeds") if n_seeds is None and seed_list is None else n_seeds
    seed_list = f.get("seed_list") if seed_list is None and n_seeds is None else seed_list
    user = tuple(f.get("overrides", ())) + tuple(overrides)
    duration_s = f.get("duration_s") if duration_s is None else duration_s
    base = user + (() if duration_s is None else (f"scenario.duration_s={duration_s!r}",))
    sc = load_scenario(scenario, list(base))  # names the file, key and what is allowed
    if sc.free_flight:
        raise ScenarioError(sc.source, "payload.present", "a study needs a payload; fly free_flight with towline sim")
    if seed_list is not None:
        seeds = tuple(seed_list)
        if len(set(seeds)) != len(seeds):
            raise ScenarioError("--seed-list", "seeds", "a seed is listed twice")
    elif n_seeds is not None:
        seeds = tuple(sc.scenario.seed + i for i in range(n_seeds))
    else:
        seeds = (sc.scenario.seed,)
    for s in {min(seeds), max(seeds)}:  # in range for the schema
        _check(scenario, base, "--seeds", f"scenario.seed={s}")
    for a in axes:
        for v in a.values:
            _check(scenario, base, "--grid", f"{a.key}={toml_value(v)}")
    for a in raxes:  # every choice, or the range's ends and a value inside (a float: int fields need int:)
        inside = () if a.dist in ("choice", "int") else (0.5 * (a.args[0] + a.args[1]),)
        for v in (*a.args, *inside):
            _check(scenario, base, "--random", f"{a.key}={toml_value(v)}")
    return SweepSpec(
        scenario=scenario,
        overrides=user,
        grid=tuple(axes),
        random=tuple(raxes),
        samples=samples,
        sample_seed=f.get("sample_seed", 0) if sample_seed is None else sample_seed,
        seeds=seeds,
        benchmark=bool(f.get("benchmark", False) if benchmark is None else benchmark),
        duration_s=duration_s,
    )


def _check(scenario: str, base: tuple[str, ...], flag: str, override: str) -> None:
    key = override.partition("=")[0]
    try:
        load_scenario(scenario, [*base, override])
    except ScenarioError as exc:
        if exc.key not in (key, key.split(".")[0]):  # the scenario or a --set is bad, not this value
            raise
        raise ScenarioError(flag, exc.key, exc.problem) from None


# --- tasks -------------------------------------------------------------------------------------


def _draw(rng: np.random.Generator, a: RandomAxis):
    if a.dist == "uniform":
        return float(rng.uniform(a.args[0], a.args[1]))
    if a.dist == "loguniform":
        return float(math.exp(rng.uniform(math.log(a.args[0]), math.log(a.args[1]))))
    if a.dist == "int":
        return int(rng.integers(a.args[0], a.args[1], endpoint=True))
    return a.args[int(rng.integers(len(a.args)))]


def parameter_sets(spec: SweepSpec) -> list[dict]:
    """Every combination of the grid axes, each with every random draw: [{key: value}], in a fixed order."""
    combos: list[dict] = [{}]
    for a in spec.grid:
        combos = [{**c, a.key: v} for c in combos for v in a.values]
    if spec.random:
        rng = np.random.default_rng(spec.sample_seed)
        draws = [{a.key: _draw(rng, a) for a in spec.random} for _ in range(spec.samples)]
        combos = [{**c, **d} for c in combos for d in draws]
    return combos


def scenario_text(scenario: str) -> tuple[str, str]:
    """(file stem, text) of a shipped name or a path."""
    path = resolve(scenario, SCENARIO_DIR)
    return path.stem, path.read_text(encoding="utf-8")


def run_key(text: str, overrides: list[str], seed: int, benchmark: bool) -> str:
    """What decides a run's result, hashed: the scenario file's text, the overrides in order, the seed, --benchmark."""
    canon = json.dumps({"scenario": text, "set": overrides, "seed": seed, "benchmark": benchmark}, sort_keys=True)
    return hashlib.sha256(canon.encode()).hexdigest()[:20]


def expand(spec: SweepSpec) -> list[dict]:
    """The sweep's tasks (plain dicts, cheap to send to a worker), params x seeds."""
    stem, text = scenario_text(spec.scenario)
    seeds = spec.seeds or (load_scenario(spec.scenario, list(spec.overrides)).scenario.seed,)
    duration = () if spec.duration_s is None else (f"scenario.duration_s={spec.duration_s!r}",)
    tasks = []
    for params in parameter_sets(spec):
        for seed in seeds:
            overrides = [*spec.overrides, *duration, *(f"{k}={toml_value(v)}" for k, v in params.items()),
                         f"scenario.seed={seed}"]  # fmt: skip
            tasks.append({
                "key": run_key(text, overrides, seed, spec.benchmark),
                "scenario": spec.scenario,
                "stem": stem,
                "text": text,
                "overrides": overrides,
                "params": params,
                "seed": seed,
                "benchmark": spec.benchmark,
            })  # fmt: skip
    return tasks


# --- one run (in a worker) ---------------------------------------------------------------------


def study_summary(sc, benchmark: bool) -> dict:
    """What ``towline study SCENARIO [--benchmark]`` writes to summary.json, without the files."""
    from mission.metrics import summarize
    from mission.study import run_study

    if sc.free_flight:
        raise ScenarioError(sc.source, "payload.present", "a study needs a payload")
    issues: list[str] = []
    ideal = None
    if sc.towed:
        from mission.towing_study import feasibility, ideal_wrench_scenario

        issues = feasibility(sc)
        if sc.vehicles.model != "point" and issues:  # the study's rule (towline study refuses them too)
            raise ScenarioError(sc.source, "vehicles", issues[0])
    res = run_study(sc, progress=False)
    bench = run_study(sc, alone=True, progress=False) if benchmark else None
    if sc.towed:
        ideal = run_study(ideal_wrench_scenario(sc), progress=False)
    summary = summarize(res, bench, ideal)
    if sc.towed:
        summary["feasibility"] = issues
    return summary


def flatten(d: dict, prefix: str = "") -> dict:
    """Nested summary -> {"payload.final_position_error_m": ...}; lists as JSON text."""
    out = {}
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, name + "."))
        elif isinstance(v, (list, tuple)):
            out[name] = json.dumps(v)
        else:
            out[name] = v
    return out


def param_column(v):
    """A varied field's value as a table cell: scalars as they are, vectors as their TOML text."""
    return toml_value(v) if isinstance(v, (list, tuple)) else v


def run_one(task: dict) -> dict:
    """Run one task; never raises for a failing study: the row says ``failed`` and why."""
    t0 = time.perf_counter()
    row: dict = {"run_key": task["key"], "status": "ok", "error": None}
    row.update({PARAM_PREFIX + k: param_column(v) for k, v in task["params"].items()})
    with tempfile.TemporaryDirectory(prefix="towline-sweep-") as tmp:
        path = Path(tmp) / f"{task['stem']}.toml"  # the name a scenario without one takes is its file's stem
        path.write_text(task["text"], encoding="utf-8")
        try:
            sc = load_scenario(str(path), task["overrides"])
            row.update(flatten(study_summary(sc, task["benchmark"])))
        except Exception as exc:  # a failed run is a row, not a lost sweep
            row["status"] = "failed"
            row["error"] = f"{type(exc).__name__}: {exc}".replace(str(path), task["scenario"])
            log.debug("run %s failed", task["key"], exc_info=True)
    row["seed"] = task["seed"]
    row["scenario"] = row.get("scenario") or task["stem"]
    row["run_wall_s"] = time.perf_counter() - t0
    row["worker"] = f"{socket.gethostname()}:{os.getpid()}"
    return row


def warm_up(task: dict) -> None:
    """Run ``task``'s study for one control period and drop the result: numba's compiled code is loaded
    in this process, so pool workers forked from it start warm (each would load it at its first run)."""
    run_one({**task, "overrides": [*task["overrides"], "scenario.duration_s=1e-6"]})


def failed_row(task: dict, error: str) -> dict:
    """The row of a task the engine could not run (its worker died every time it was tried)."""
    row = {"run_key": task["key"], "status": "failed", "error": error}
    row.update({PARAM_PREFIX + k: param_column(v) for k, v in task["params"].items()})
    row.update({"seed": task["seed"], "scenario": task["stem"], "run_wall_s": None, "worker": None})
    return row


# --- the store: finished rows, appended as they arrive ------------------------------------------


class RunStore:
    """``runs.jsonl``: one JSON row per finished run, appended and flushed to disk as it arrives, so a
    killed sweep loses at most the runs in flight. The last line of a file cut by a kill is ignored."""

    def __init__(self, directory: Path):
        self.path = Path(directory) / RUNS_FILE

    def load(self) -> dict[str, dict]:
        rows: dict[str, dict] = {}
        if not self.path.exists():
            return rows
        lines = self.path.read_text(encoding="utf-8").splitlines()
        for i, line in enumerate(lines):
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                if i == len(lines) - 1:  # cut by a kill mid-write: that run is simply redone
                    log.warning("%s: ignoring its incomplete last line (a run cut short)", self.path)
                    continue
                problem = "not a JSON row; the file was edited or damaged (move it away to start over)"
                raise ScenarioError(str(self.path), f"line {i + 1}", problem) from None
            rows[row["run_key"]] = row  # a retried failure: the later row wins
        return rows

    def append(self, row: dict) -> None:
        line = json.dumps(row, allow_nan=False, default=_json_default) + "\n"
        with self.path.open("a", encoding="utf-8") as fh:
            if fh.tell() and not self._ends_with_newline():
                fh.write("\n")  # after a cut line: keep one row a line
            fh.write(line)
            fh.flush()
            os.fsync(fh.fileno())

    def _ends_with_newline(self) -> bool:
        with self.path.open("rb") as fh:
            fh.seek(-1, os.SEEK_END)
            return fh.read(1) == b"\n"


def _json_default(x):
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"{type(x).__name__} is not JSON serialisable")


# --- the table ---------------------------------------------------------------------------------


def _column_values(rows: list[dict], name: str) -> list:
    vals = [r.get(name) for r in rows]
    present = [v for v in vals if v is not None]
    if present and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in present):
        if any(isinstance(v, float) for v in present):  # 1 and 2.5 in one column: all floats
            vals = [None if v is None else float(v) for v in vals]
    return vals


def write_table(rows: list[dict], path: Path) -> Path:
    """One row a run, the columns the union over rows (a failed run's metrics are null), as Parquet."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    first = ["run_key", "status", "error", "scenario", "seed"]
    names = list(dict.fromkeys(first + [k for r in rows for k in r]))
    params = sorted(n for n in names if n.startswith(PARAM_PREFIX))
    names = first + params + [n for n in names if n not in first and n not in params]
    table = pa.table({n: pa.array(_column_values(rows, n)) for n in names})
    tmp = path.with_suffix(".parquet.tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, path)  # a reader never sees half a table
    return path


def read_table(path: Path) -> list[dict]:
    import pyarrow.parquet as pq

    return pq.read_table(path).to_pylist()


# --- progress ----------------------------------------------------------------------------------


class Progress:
    """A progress bar on a terminal (a log line every 10 % otherwise): runs done of the sweep, failures,
    throughput and the remaining time from this session's rate."""

    def __init__(self, total: int, already: int, enabled: bool = True, stream=None):
        self.total, self.already, self.enabled = total, already, enabled
        self.stream = stream or sys.stderr
        self.tty = self.enabled and hasattr(self.stream, "isatty") and self.stream.isatty()
        self.done = 0
        self.failed = 0
        self.t0 = time.perf_counter()
        self.next_line = 0.1
        self.last_draw = 0.0

    def remaining_s(self) -> float | None:
        if not self.done:
            return None
        return (time.perf_counter() - self.t0) / self.done * (self.total - self.already - self.done)

    def line(self) -> str:
        n = self.already + self.done
        el = time.perf_counter() - self.t0
        rate = self.done / el if el > 0 else 0.0
        rem = self.remaining_s()
        frac = n / self.total if self.total else 1.0
        bar = "#" * int(round(24 * frac))
        return (f"[{bar:24s}] {n}/{self.total} runs ({self.failed} failed), {rate:.2f} runs/s, "
                f"remaining {'?' if rem is None else _hms(rem)}")  # fmt: skip

    def update(self, row: dict) -> None:
        self.done += 1
        self.failed += row.get("status") == "failed"
        if not self.enabled:
            return
        now = time.perf_counter()
        if self.tty:
            if now - self.last_draw > 0.2 or self.already + self.done == self.total:
                self.stream.write("\r" + self.line())
                self.stream.flush()
                self.last_draw = now
        elif (self.already + self.done) / self.total >= self.next_line or self.already + self.done == self.total:
            log.info("sweep: %s", self.line())
            while self.next_line <= (self.already + self.done) / self.total:
                self.next_line += 0.1

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _hms(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


# --- the sweep ---------------------------------------------------------------------------------


@dataclass
class SweepOutcome:
    out: Path
    table: Path
    n_runs: int
    n_failed: int
    n_computed: int  # in this session
    n_reused: int  # found in the store
    wall_s: float
    figures: list[Path] = field(default_factory=list)
    complete: bool = True


def spec_hash(spec: SweepSpec) -> str:
    return hashlib.sha256(json.dumps(spec.as_json(), sort_keys=True).encode()).hexdigest()[:8]


def default_out(spec: SweepSpec) -> Path:
    """``runs/NAME-sweep-HASH``: the same sweep lands in the same directory, so rerunning a killed
    sweep's command resumes it."""
    return Path("runs") / f"{Path(spec.scenario).stem}-sweep-{spec_hash(spec)}"


def run_sweep(
    spec: SweepSpec,
    out: Path,
    engine,
    progress: bool = True,
    retry_failed: bool = False,
    figures: bool = True,
    metrics: Iterable[str] = (),
    table_every_s: float = 60.0,
) -> SweepOutcome:
    """Run every task of ``spec`` not already in ``out``'s store on ``engine`` (``sweep_engines``), then
    write the table (``sweep.parquet``, the spec's runs in its order) and the figures."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tasks = expand(spec)
    store = RunStore(out)
    done = store.load()
    manifest = out / MANIFEST_FILE
    if manifest.exists():
        old = json.loads(manifest.read_text())
        if old.get("spec") != spec.as_json():
            log.info("%s held another sweep: its runs that match this one are reused", out)
    manifest.write_text(json.dumps({"spec": spec.as_json(), "n_runs": len(tasks)}, indent=2) + "\n")
    todo = [t for t in tasks if t["key"] not in done or (retry_failed and done[t["key"]]["status"] == "failed")]
    reused = len(tasks) - len(todo)
    if reused:
        log.info("sweep: %d of %d runs already in %s; %d to run", reused, len(tasks), store.path, len(todo))
    bar = Progress(len(tasks), reused, progress)
    wall0 = time.perf_counter()
    last_table = wall0
    wanted = {t["key"] for t in tasks}
    complete = False
    try:
        for row in engine.run(run_one, todo):
            store.append(row)
            done[row["run_key"]] = row
            bar.update(row)
            if time.perf_counter() - last_table > table_every_s:  # a table to look at during a long sweep
                write_table(_rows_in_order(tasks, done), out / TABLE_FILE)
                last_table = time.perf_counter()
        complete = all(k in done for k in wanted)
    finally:
        bar.close()
        rows = _rows_in_order(tasks, done)
        table = write_table(rows, out / TABLE_FILE) if rows else out / TABLE_FILE
    paths: list[Path] = []
    if figures and rows:
        from mission.sweep_figures import sweep_figures

        paths = sweep_figures(rows, spec, out / "figures", metrics)
    return SweepOutcome(
        out=out,
        table=table,
        n_runs=len(tasks),
        n_failed=sum(r["status"] == "failed" for r in rows),
        n_computed=bar.done,
        n_reused=reused,
        wall_s=time.perf_counter() - wall0,
        figures=paths,
        complete=complete,
    )


def _rows_in_order(tasks: list[dict], done: dict[str, dict]) -> list[dict]:
    return [done[t["key"]] for t in tasks if t["key"] in done]
