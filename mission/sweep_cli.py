"""``towline sweep``: the command wiring of ``mission.sweep`` (many studies of a scenario over a grid or random
samples of fields and seeds, on a local process pool or a Dask cluster): its flags and its printed account."""

from __future__ import annotations

import sys
from pathlib import Path

from mission import cli_args as ca
from towline.scenario import ScenarioError


def cmd_sweep(args) -> int:
    from mission.sweep import build_spec, default_out

    seed_list = None
    if args.seed_list is not None:
        try:
            seed_list = [int(x) for x in args.seed_list.split(",")]
        except ValueError:
            problem = f"expected integers A,B,C, got {args.seed_list!r}"
            raise ScenarioError("--seed-list", "seed-list", problem) from None
    spec = build_spec(args.scenario, args.overrides, args.grid, args.random, args.samples, args.sample_seed,
                      args.seeds, seed_list, True if args.benchmark else None, args.duration, args.file)  # fmt: skip
    out = ca.check_out(Path(args.out) if args.out else default_out(spec))
    from mission.sweep import expand, run_sweep  # the heavy modules only once every input is known good
    from mission.sweep_engines import make_engine

    engine = make_engine(args.cluster, args.workers)
    n = len(expand(spec))
    print(f"sweep of {spec.scenario}: {n} runs ({', '.join(spec.varied) or 'seeds only'}; "
          f"{len(spec.seeds)} seed(s)) on the {engine.describe}, into {out}", flush=True)  # fmt: skip
    try:
        res = run_sweep(spec, out, engine, progress=not args.quiet, retry_failed=args.retry_failed,
                        metrics=args.metric)  # fmt: skip
    except KeyboardInterrupt:
        print(f"towline: interrupted; the finished runs are in {out}; the same command resumes", file=sys.stderr)
        return 130
    finally:
        getattr(engine, "close", lambda: None)()
    print(f"  {res.n_runs} runs: {res.n_computed} computed now in {res.wall_s:.1f} s, {res.n_reused} found done, "
          f"{res.n_failed} failed" + (" (their errors: the table's error column)" if res.n_failed else ""))  # fmt: skip
    print(f"  wrote {res.table}" + "".join(f"\n  wrote {p}" for p in res.figures))
    return 0


def add_parser(sub) -> None:
    p = sub.add_parser("sweep", help="many studies of a scenario over a grid / random samples of fields and seeds")
    p.add_argument(
        "scenario",
        metavar="SCENARIO",
        nargs="?",
        help="a shipped scenario name or a path to a TOML file (or scenario = ... in --file)",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scenario field in every run, e.g. --set payload.mass_kg=4 (repeatable)",
    )
    p.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="KEY=V1,V2,...",
        help="vary a field over values, every combination with the other grids, e.g. "
        "--grid law.k_sum=1,2.53,5 (repeatable)",
    )
    p.add_argument(
        "--random",
        action="append",
        default=[],
        metavar="KEY=DIST:ARGS",
        help="draw a field: uniform:LOW,HIGH, loguniform:LOW,HIGH, int:LOW,HIGH or choice:V1,V2 "
        "(repeatable; needs --samples)",
    )
    p.add_argument(
        "--samples",
        type=ca.arg_type(int, lambda n: n >= 0, "a whole number >= 0"),
        metavar="N",
        help="random draws, each run at every grid point",
    )
    p.add_argument(
        "--sample-seed",
        type=ca.arg_type(int, lambda n: n >= 0, "a whole number >= 0"),
        metavar="N",
        help="seed of the random draws (default 0; the same seed draws the same samples)",
    )
    p.add_argument(
        "--seeds",
        type=ca.count,
        metavar="N",
        help="N seeds per setting: the scenario's seed and the N-1 after it (default: its seed)",
    )
    p.add_argument("--seed-list", metavar="A,B,C", help="these seeds per setting")
    p.add_argument(
        "--file",
        metavar="SWEEP.toml",
        help="a sweep file: scenario, set, seeds (a count) or seed_list, samples, sample_seed, benchmark, "
        "duration_s, [grid] KEY = [V1, V2], [random] KEY = {dist = 'uniform', low = 1, high = 5}",
    )
    p.add_argument("--duration", type=ca.seconds, metavar="S", help="simulated seconds of every run")
    p.add_argument("--benchmark", action="store_true", help="each run also flies the leader alone (amplification.*)")
    p.add_argument(
        "--out", metavar="DIR", help="output directory (default runs/SCENARIO-sweep-HASH: the same sweep resumes there)"
    )
    p.add_argument("--workers", type=ca.count, metavar="N", help="local pool size (default: one per core)")
    p.add_argument(
        "--cluster",
        metavar="ADDRESS",
        help="run on a Dask distributed scheduler, e.g. tcp://127.0.0.1:8786 (pip install '.[cluster]')",
    )
    p.add_argument("--retry-failed", action="store_true", help="run again the runs that failed last time")
    p.add_argument(
        "--metric",
        action="append",
        default=[],
        metavar="NAME",
        help="a summary metric to plot, e.g. payload.settling_time_s (repeatable; default: the main ones)",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_sweep)
