"""Conformance of the embedded autopilot with real PX4 v1.16: the same setpoint sequences on both, compared.

    python benchmarks/px4_conformance.py [--px4 BUILD] [--out DIR] [--sequences a,b] [--reuse]

One JSBSim vehicle of ``ch5_three_leaders_6dof`` flies every sequence of ``mission.conformance.SEQUENCES``
(position, velocity and acceleration steps, each also under a 9.81 N downward load; a 5 Hz thrust tone like the
leaders' liveness tone; a thrust-saturated acceleration step) behind the embedded autopilot and behind PX4 (started
and configured as ``towline run --autopilot px4`` does, in lockstep over the HIL link), inside a network namespace
of its own.  Prints, per sequence, the RMS difference between the two truth responses over the step window as a
percentage of PX4's own response (position, velocity, attitude) and pass/fail against the issue's 10 %; writes
``DIR/px4_conformance.json`` (the figures), ``DIR/px4_conformance.png`` (the responses overlaid, one panel per
sequence) and keeps both flights (``DIR/flights/{embedded,px4}.npz``, PX4's ULog under ``DIR/flights/px4/0/log``).
``--reuse`` recomputes the table and figure from flights already there.  About 2.5 minutes on two cores.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mission.conformance import (  # noqa: E402
    SEQUENCE_NAMES,
    TOLERANCE,
    compare,
    fly_both,
    load_flight,
    sequences_named,
    window_response,
)

SHARED_BUILD = REPO.parent / "shared" / "px4-sitl-v1.16.0"


def _pct(x) -> str:
    return f"{100 * x:5.1f}" if x is not None else "  n/a"


def table(rows: list[dict]) -> str:
    lines = [f"{'sequence':22s} {'pos %':>6s} {'vel %':>6s} {'att %':>6s} {'(tilt %)':>8s}  "
             f"{'PX4 response (m, m/s, deg)':27s} result"]  # fmt: skip
    for r in rows:
        size = f"{r['pos_scale_m']:.3f} {r['vel_scale_m_s']:.3f} {r['att_scale_deg']:.2f}"
        extra = ""
        if "tone" in r:
            tn = r["tone"]
            extra = (f"  tone (embedded / PX4) {tn['embedded_m_s2']:.2f} / {tn['px4_m_s2']:.2f} m/s^2, "
                     f"lag {tn['embedded_lag_ms']:.1f} / {tn['px4_lag_ms']:.1f} ms")  # fmt: skip
        if r["att_rel"] is None:
            extra += f"  att {r['att_rms_deg']:.2f} deg rms"
        lines.append(f"{r['sequence']:22s} {_pct(r['pos_rel'])}  {_pct(r['vel_rel'])}  {_pct(r['att_rel'])}   "
                     f"({_pct(r['tilt_rel'])})  "
                     f"{size:27s} {'pass' if r['pass'] else 'FAIL'}{extra}")  # fmt: skip
    return "\n".join(lines)


def figure(emb, px4, seqs, rows, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(seqs)
    cols = 3 if n > 4 else n
    nrows = math.ceil(n / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(5.2 * cols, 3.4 * nrows), squeeze=False)
    for ax, seq, r in zip(axes.flat, seqs, rows, strict=False):
        w = px4.windows[seq.name]
        grid = np.arange(-seq.preroll_s - 0.3, seq.window_s + 1e-9, 0.004)
        e, p = window_response(emb, seq, grid), window_response(px4, seq, grid)
        if seq.kind == "ripple":
            for resp, ls, who in ((p, "-", "PX4"), (e, "--", "embedded")):
                ax.plot(grid, resp["acc_z"], ls, color="C0", label=f"{who} a_z (m/s^2)")
            ax.set_ylabel("vertical acceleration, m/s^2")
        else:
            axis = 0 if abs(seq.step[0]) >= abs(seq.step[2]) else 2
            ang = np.degrees(np.arccos(np.clip((np.trace(p["rot"], axis1=1, axis2=2) - 1) / 2, -1, 1)))
            ange = np.degrees(np.arccos(np.clip((np.trace(e["rot"], axis1=1, axis2=2) - 1) / 2, -1, 1)))
            for resp, a, ls, who in ((p, ang, "-", "PX4"), (e, ange, "--", "embedded")):
                ax.plot(grid, resp["pos"][:, axis] / max(r["pos_scale_m"], 1e-9), ls, color="C0",
                        label=f"{who} position")  # fmt: skip
                ax.plot(grid, (resp["vel"][:, axis] - resp["vel"][0, axis]) / max(r["vel_scale_m_s"], 1e-9), ls,
                        color="C1", label=f"{who} velocity")  # fmt: skip
                ax.plot(grid, a / max(r["att_scale_deg"], 1e-9), ls, color="C2", label=f"{who} rotation")
            ax.set_ylabel(f"{'NED'[axis]} response / PX4's size")
        ax.axvline(0.0, color="0.6", lw=0.8)
        ax.set_title(f"{seq.label}\npos {_pct(r['pos_rel'])} %, vel {_pct(r['vel_rel'])} %, att {_pct(r['att_rel'])} %",
                     fontsize=9)  # fmt: skip
        ax.set_xlabel(f"s after the step (t = {w['step_s']:.1f} s on PX4)")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    axes.flat[0].legend(fontsize=7, loc="best")
    fig.suptitle("Embedded autopilot (dashed) against PX4 v1.16 (solid): the same vehicle, the same setpoints")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--px4", default=os.environ.get("TOWLINE_PX4_BUILD") or str(SHARED_BUILD))
    ap.add_argument("--out", type=Path, default=REPO / "runs" / "px4_conformance")
    ap.add_argument("--sequences", default=",".join(SEQUENCE_NAMES))
    ap.add_argument("--speed", type=float, default=1.0, help="simulated s per wall s with PX4 (towline run: 1)")
    ap.add_argument("--reuse", action="store_true", help="compare the flights already in --out/flights")
    a = ap.parse_args()
    seqs = sequences_named([n for n in a.sequences.split(",") if n])
    flights = a.out / "flights"
    t0 = time.monotonic()
    others = subprocess.run(["pgrep", "-f", "bin/px4"], capture_output=True, text=True).stdout.split()
    if not a.reuse:
        if others:
            print(f"note: {len(others)} other PX4 process(es) on this machine share its cores", file=sys.stderr)
        print(f"flying {len(seqs)} sequence(s) on the embedded autopilot, then on PX4 ({a.px4})", file=sys.stderr)
        emb, px4 = fly_both(flights, [s.name for s in seqs], a.px4, speed=a.speed)
    else:
        emb, px4 = load_flight(flights / "embedded.npz"), load_flight(flights / "px4.npz")
    rows = [compare(emb, px4, s) for s in seqs]
    print(table(rows))
    print(f"within {100 * TOLERANCE:.0f} %: {sum(r['pass'] for r in rows)} of {len(rows)} sequences")
    a.out.mkdir(parents=True, exist_ok=True)
    figure(emb, px4, seqs, rows, a.out / "px4_conformance.png")
    result = {
        "tolerance": TOLERANCE,
        "sequences": rows,
        "px4": {k: px4.info.get(k) for k in ("version", "build", "ulog", "parameters", "counters", "speed")},
        "embedded": emb.info,
        "wall_s": {"embedded": emb.wall_s, "px4": px4.wall_s},
        "other_px4_processes": len(others),
        "load_average": os.getloadavg(),
    }
    (a.out / "px4_conformance.json").write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {a.out / 'px4_conformance.json'} and {a.out / 'px4_conformance.png'} "
          f"({time.monotonic() - t0:.0f} s)", file=sys.stderr)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
