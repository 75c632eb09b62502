"""``towline report DIR``: thesis-style figures of a study directory.

Reads ``DIR/trace.npz`` (and ``DIR/summary.json`` when present) and writes one PNG
per figure into ``DIR/figures/``:

- ``attitude.png``     payload rate, MRPs, leader torque, leader error, followers'
                       mean estimation error and disagreement (thesis figs 2-1, 3-2,
                       4-1, D-1, depending on the law family)
- ``translation.png``  the same six panels for the translation (figs 2-2, D-3, 4-2,
                       D-2)
- ``consensus.png``    the followers' disagreement and mean estimation error norms
                       on a log axis, with the decay rate of summary.json
- ``effort.png``       the leader's force and torque norms with and without the
                       compensation share, against the leader alone (benchmark)

Towing runs (chapters 5-6, ``meta["leader_kind"]`` "uav" or "winch") add:

- ``towing.png``       payload MRPs and position, every UAV's cable direction error,
                       the leaders' UAV force norms, the single-cable tensions (signed:
                       a rigid cable that pushes is shown below the zero line) and, for
                       the winch leader, its three cable tensions and length errors
                       (thesis figs 5-4/5-5 and 6-10/6-11)
- ``snapshots.png``    3-D snapshots of the configuration (payload disc, cables, UAVs,
                       the winch leader body) at t = 0, the step, the step + 6 s and the
                       end (figs 5-4e/5-5e, 6-10g/6-11e), world NED drawn with z down

x/y/z components are blue/red/yellow; the benchmark run (the leader alone with the
full gains) is dashed in the same colours; the reference is black dashed; the
reference step time is a thin vertical grey line.
"""

from __future__ import annotations

import errno
import json
import logging
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import ticker  # noqa: E402

from mission.report_plots import (  # noqa: E402
    TraceRun,
    log_floor,
    mark_step,
    no_data,
    plot_xyz,
    positive,
    save_figure,
    style_legend,
    symlog,
)
from mission.report_towing import TOWING_KINDS, Towing, snapshot_figure, towing_figure  # noqa: E402
from mission.trace import read_trace  # noqa: E402
from towline.scenario import ScenarioError  # noqa: E402

log = logging.getLogger(__name__)

# law family -> (attitude figure, translation figure) of the thesis
THESIS_FIGURES = {
    "mrp_acceleration": ("2-1", "2-2"),
    "geometric_acceleration": ("3-2", "D-3"),
    "mrp_velocity": ("4-1", "4-2"),
    "ndi_velocity": ("D-1", "D-2"),
}


def _not_found(path: Path) -> FileNotFoundError:
    return FileNotFoundError(errno.ENOENT, "no trace.npz here (run towline study ... --out DIR first)", str(path))


def _load(directory: Path) -> tuple[dict, TraceRun, TraceRun | None, dict]:
    if not directory.is_dir():
        raise _not_found(directory)
    trace = directory / "trace.npz"
    if not trace.is_file():
        raise _not_found(trace)
    try:
        meta, arrays = read_trace(trace)
    except Exception as exc:  # noqa: BLE001 - a damaged or foreign file is the user's input: one clear line
        raise ScenarioError(
            str(trace),
            "trace",
            f"not a readable towline trace ({type(exc).__name__}: {exc}); "
            "expected the trace.npz a towline study or run writes",
        ) from None
    summary: dict = {}
    sp = directory / "summary.json"
    if sp.is_file():
        try:
            summary = json.loads(sp.read_text())
        except (OSError, ValueError) as exc:
            log.warning("%s: unreadable (%s); figures without the summary's metrics", sp, exc)
        if not isinstance(summary, dict):  # issue 15: [1, 2, 3] or null is valid JSON, not a summary
            kind = {list: "array", str: "string", bool: "boolean", int: "number", float: "number"}.get(
                type(summary), "null")  # fmt: skip
            raise ScenarioError(str(sp), "summary", f"holds a JSON {kind}, not the object a towline study or run "
                                                    "writes; remove it or write it again")  # fmt: skip
    else:
        log.warning("%s: missing; figures without the summary's metrics", sp)
    run = TraceRun(arrays, "")
    bench = TraceRun(arrays, "benchmark_") if "benchmark_t_s" in arrays else None
    return meta, run, bench, summary


def _title(meta: dict, what: str, index: int | None) -> str:
    name = meta.get("scenario", "?")
    family = meta.get("law_family", "?")
    figs = THESIS_FIGURES.get(family)
    counterpart = f", cf. thesis fig. {figs[index]}" if figs and index is not None else ""
    nf = meta.get("n_followers", 0)
    act = meta.get("follower_actuation")
    who = f"{meta.get('n_leaders', 1)} leader(s), {nf} followers" + (f" ({act} actuated)" if nf and act else "")
    return f"{name}: {what}{counterpart}\n{family}, {who}"


# ---------------------------------------------------------------------------
# figures 1 and 2: attitude and translation, 2 x 3 panels


def _motion_labels(meta: dict, run: TraceRun, att: bool) -> dict[str, tuple[str, str]]:
    """The six panels' (title, unit) of the attitude or the translation figure."""
    geometric = meta.get("law_family") == "geometric_acceleration"
    if att:
        labels = {
            "rate": ("(a) payload angular velocity $\\Omega$ (body)", "rad/s"),
            "pose": ("(b) payload MRPs $\\sigma$", "MRP (-)"),
            "effort": ("(c) leader torque $\\tau_l$ (body)", "N m"),
            "error": (
                "(d) leader attitude error $e_l$[0:3]"
                + (" (MRP of $R_d^T R$)" if geometric else " ($\\sigma - \\sigma_d$)"),
                "MRP (-)",
            ),
            "mean": ("(e) mean estimation error $\\overline{e_i} - e_l$ [0:3]", "MRP (-)"),
            "dis": ("(f) disagreement $e_i - \\overline{e_j}$ [0:3]", "MRP (-)"),
        }
    else:
        labels = {
            "rate": ("(a) payload velocity $v$ (world NED)", "m/s"),
            "pose": ("(b) payload position $r$ (world NED)", "m"),
            "effort": ("(c) leader force $F_l$ (world NED)", "N"),
            "error": ("(d) leader position error $e_l$[3:6] ($r - r_d$)", "m"),
            "mean": ("(e) mean estimation error $\\overline{e_i} - e_l$ [3:6]", "m"),
            "dis": ("(f) disagreement $e_i - \\overline{e_j}$ [3:6]", "m"),
        }
    if run.n_leaders > 1:
        labels["effort"] = (labels["effort"][0] + f", sum of {run.n_leaders} leaders", labels["effort"][1])
    return labels


def _motion_figure(meta: dict, run: TraceRun, bench: TraceRun | None, kind: str) -> plt.Figure:
    att = kind == "attitude"
    sl = slice(0, 3) if att else slice(3, 6)
    labels = _motion_labels(meta, run, att)
    if att:
        rate, pose, ref = run.omega, run.mrp, run.ref_mrp
        b_rate, b_pose = (bench.omega, bench.mrp) if bench else (None, None)
    else:
        rate, pose, ref = run.velocity, run.position, run.ref_position
        b_rate, b_pose = (bench.velocity, bench.position) if bench else (None, None)
    fig, axes = plt.subplots(2, 3, figsize=(16, 8.6), sharex=True)
    ax = axes.ravel()
    t = run.t
    bt = bench.t if bench else None

    plot_xyz(ax[0], t, rate)
    plot_xyz(ax[0], bt, b_rate, ls="--", lw=1.0, label=False)

    plot_xyz(ax[1], t, pose)
    plot_xyz(ax[1], bt, b_pose, ls="--", lw=1.0, label=False)
    if ref is not None:
        for j in range(3):
            ax[1].plot(t, ref[:, j], ls="--", lw=1.0, color="k", label="reference" if j == 0 else None)

    lw_total = run.leader_total()
    plot_xyz(ax[2], t, None if lw_total is None else lw_total[:, sl])
    b_total = bench.leader_total() if bench else None
    plot_xyz(ax[2], bt, None if b_total is None else b_total[:, sl], ls="--", lw=1.0, label=False)
    ax[2].set_title(labels["effort"][0], fontsize=10)
    if b_total is not None and lw_total is not None:
        _effort_scale(ax[2], lw_total[:, sl], b_total[:, sl])

    plot_xyz(ax[3], t, None if run.error6 is None else run.error6[:, sl])
    if bench is not None and bench.error6 is not None:
        plot_xyz(ax[3], bt, bench.error6[:, sl], ls="--", lw=1.0, label=False)

    _follower_panels(ax[4], ax[5], run, sl, labels["dis"][0])

    for a, key in zip(ax, ("rate", "pose", "effort", "error", "mean", "dis"), strict=True):
        if not a.get_title():
            a.set_title(labels[key][0], fontsize=10)
        a.set_ylabel(labels[key][1])
        a.grid(True, lw=0.4, alpha=0.5)
        mark_step(a, meta.get("step_time_s"))
    for a in axes[1]:
        a.set_xlabel("time (s)")
    if t is not None and t.size:
        ax[0].set_xlim(float(t[0]), float(t[-1]))
    ax[1].legend(loc="best", fontsize=8)
    fig.suptitle(_title(meta, kind, 0 if att else 1), fontsize=12)
    style_legend(fig, bench is not None, True)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    return fig


def _follower_panels(ax_mean, ax_dis, run: TraceRun, sl: slice, dis_title: str) -> None:
    """Panels (e) and (f): the followers' mean estimation error and their disagreement, symmetric log y."""
    mean_err = run.mean_estimation_error()
    dis = run.disagreement_components()
    if mean_err is None:
        no_data(ax_mean, "no followers")
        no_data(ax_dis, "no followers")
        return
    plot_xyz(ax_mean, run.t, mean_err[:, sl])
    symlog(ax_mean, mean_err[:, sl])
    n_f = dis.shape[1]
    lw = 0.6 if n_f > 3 else 1.0
    for i in range(n_f):
        plot_xyz(ax_dis, run.t, dis[:, i, sl], lw=lw, alpha=0.8, label=i == 0)
    symlog(ax_dis, dis[..., sl])
    ax_dis.set_title(dis_title + f", {n_f} followers", fontsize=10)


def _effort_scale(ax, main: np.ndarray, bench: np.ndarray, ratio: float = 3.0) -> None:
    """Keep the cooperative leader readable beside a much larger benchmark effort: a
    symmetric log axis, linear up to the cooperative leader's order of magnitude."""
    peak = float(np.nanmax(np.abs(main))) if main.size else 0.0
    b_peak = float(np.nanmax(np.abs(bench))) if bench.size else 0.0
    if peak > 0.0 and b_peak > ratio * peak:
        ax.set_yscale("symlog", linthresh=10 ** np.floor(np.log10(peak)), linscale=1.5)
        ax.yaxis.set_minor_locator(ticker.NullLocator())
        ax.set_title(ax.get_title() + ", symlog y", fontsize=10)


# ---------------------------------------------------------------------------
# figure 3: consensus


def _consensus_figure(meta: dict, run: TraceRun, summary: dict) -> plt.Figure:
    fig, axes = plt.subplots(1, 2, figsize=(15, 5.6), sharex=True)
    step = meta.get("step_time_s")
    t = run.t
    dis = run.disagreement_components()
    mean_err = run.mean_estimation_error()
    parts = (
        ("6-vector", slice(0, 6), "k", 1.6),
        ("attitude part [0:3]", slice(0, 3), "tab:purple", 1.1),
        ("position part [3:6]", slice(3, 6), "tab:green", 1.1),
    )
    axes[0].set_title("(a) disagreement $\\max_i \\|e_i - \\overline{e_j}\\|$", fontsize=10)
    axes[1].set_title("(b) mean estimation error $\\|\\overline{e_i} - e_l\\|$", fontsize=10)
    if dis is None:
        for a in axes:
            no_data(a, "no followers")
    else:
        ax = axes[0]
        norms = {}
        for name, sl, c, lw in parts:
            d = np.linalg.norm(dis[..., sl], axis=-1).max(axis=-1)
            norms[name] = d
            ax.semilogy(t, positive(d), color=c, lw=lw, label=f"{name}")
        rate = (summary.get("consensus") or {}).get("disagreement_decay_rate_per_s")
        d = norms["6-vector"]
        if rate is not None and d.size and d[0] > 0:
            r = d / d[0]
            below = np.flatnonzero(r < 0.1)
            if below.size:
                k0 = int(below[0])
                t_fit = t[k0:]
                y_fit = d[k0] * np.exp(-rate * (t_fit - t[k0]))
                keep = y_fit > d[0] * 1e-12
                ax.semilogy(
                    t_fit[keep], y_fit[keep], color="tab:orange", ls=":", lw=2.0, label=f"slope of exp(-{rate:.2f} t)"
                )
            ax.text(
                0.98,
                0.97,
                f"decay rate {rate:.2f} /s (summary.json)",
                transform=ax.transAxes,
                ha="right",
                va="top",
                fontsize=10,
                bbox={"boxstyle": "round", "fc": "white", "ec": "0.7"},
            )
        elif summary:
            ax.text(0.98, 0.97, "decay rate: n/a", transform=ax.transAxes, ha="right", va="top", fontsize=10)
        ax.set_ylabel("norm (MRP and m mixed)")
        ax.legend(loc="lower left", fontsize=8)

        ax = axes[1]
        for name, sl, c, lw in parts:
            ax.semilogy(t, positive(np.linalg.norm(mean_err[:, sl], axis=-1)), color=c, lw=lw, label=name)
        ax.set_ylabel("norm (MRP and m mixed)")
        final = (summary.get("consensus") or {}).get("final_mean_estimation_error")
        if final is not None:
            ax.text(
                0.98,
                0.97,
                f"final {final:.3g} (summary.json)",
                transform=ax.transAxes,
                ha="right",
                va="top",
                fontsize=10,
                bbox={"boxstyle": "round", "fc": "white", "ec": "0.7"},
            )
        ax.legend(loc="lower left", fontsize=8)
    for a in axes:
        a.set_xlabel("time (s)")
        a.grid(True, which="major", lw=0.4, alpha=0.5)
        mark_step(a, step)
    if t is not None and t.size:
        axes[0].set_xlim(float(t[0]), float(t[-1]))
    fig.suptitle(_title(meta, "consensus of the followers' estimates", None), fontsize=12)
    fig.tight_layout()
    return fig


# ---------------------------------------------------------------------------
# figure 4: effort


def _effort_figure(meta: dict, run: TraceRun, bench: TraceRun | None, summary: dict) -> plt.Figure:
    fig, axes = plt.subplots(1, 2, figsize=(15, 6.2), sharex=True)
    step = meta.get("step_time_s")
    # (label, feedback only?, colour, line width): the totals wide and light beneath the feedback share
    series = (("with compensation", False, "tab:blue", 2.6), ("feedback only", True, "tab:red", 1.2))
    for ax, sl, what, unit in ((axes[0], slice(3, 6), "force", "N"), (axes[1], slice(0, 3), "torque", "N m")):
        plotted = False
        for label, fb, c, lw in series:
            w = run.leader_total(fb)
            if w is not None:
                ax.semilogy(
                    run.t,
                    positive(np.linalg.norm(w[:, sl], axis=-1)),
                    color=c,
                    lw=lw,
                    alpha=0.9,
                    label=f"cooperative leader, {label}",
                )
                plotted = True
            bw = bench.leader_total(fb) if bench else None
            if bw is not None:
                ax.semilogy(
                    bench.t,
                    positive(np.linalg.norm(bw[:, sl], axis=-1)),
                    color=c,
                    lw=0.8 * lw,
                    ls="--",
                    label=f"leader alone, {label}",
                )
        if not plotted:
            no_data(ax, "no leader wrench")
            continue
        log_floor(ax)
        sym = "F" if what == "force" else "\\tau"
        ax.set_title(
            f"leader {what} norm $\\|{sym}_l\\|$" + (" (sum over leaders)" if run.n_leaders > 1 else ""), fontsize=10
        )
        ax.set_ylabel(f"{what} ({unit})")
        ax.set_xlabel("time (s)")
        ax.grid(True, which="major", lw=0.4, alpha=0.5)
        mark_step(ax, step)
        ax.legend(loc="lower right", fontsize=8)
    if run.t is not None and run.t.size:
        axes[0].set_xlim(float(run.t[0]), float(run.t[-1]))
    text = _effort_text(summary)
    if text:
        fig.text(
            0.5,
            0.015,
            text,
            ha="center",
            va="bottom",
            fontsize=9.5,
            family="monospace",
            bbox={"boxstyle": "round", "fc": "white", "ec": "0.7"},
        )
    fig.suptitle(_title(meta, "leader effort vs the leader alone", None), fontsize=12)
    fig.tight_layout(rect=(0, 0.11 if text else 0, 1, 1))
    return fig


def _effort_text(summary: dict) -> str:
    lines = []
    lead = summary.get("leader") or {}
    bl = ((summary.get("benchmark") or {}).get("leader")) or {}

    def g(x, fmt=".3g"):
        return "n/a" if x is None else format(x, fmt)

    if lead:
        lines.append(
            f"after the step - cooperative leader: force RMS {g(lead.get('force_rms_N'))} N "
            f"(feedback {g(lead.get('feedback_force_rms_N'))} N), torque RMS {g(lead.get('torque_rms_Nm'))} N m"
            + (
                f"  |  leader alone: force RMS {g(bl.get('force_rms_N'))} N, "
                f"torque RMS {g(bl.get('torque_rms_Nm'))} N m"
                if bl
                else ""
            )
        )
    amp = summary.get("amplification")
    if amp:
        lines.append(
            "amplification (leader alone / cooperative leader): "
            f"force RMS x{g(amp.get('force_rms'), '.2f')}, peak x{g(amp.get('force_peak'), '.2f')}, "
            f"feedback force RMS x{g(amp.get('feedback_force_rms'), '.2f')}; "
            f"torque RMS x{g(amp.get('torque_rms'), '.2f')}, peak x{g(amp.get('torque_peak'), '.2f')}, "
            f"feedback torque RMS x{g(amp.get('feedback_torque_rms'), '.2f')}"
        )
    return "\n".join(lines)


# ---------------------------------------------------------------------------
# towing runs (chapters 5-6): figures 5 and 6


def make_report(directory: Path) -> list[Path]:
    """Write the figures of the study in ``directory`` to ``directory/figures``; returns the PNG paths."""
    directory = Path(directory)
    meta, run, bench, summary = _load(directory)
    if run.t is None:
        raise ValueError(f"{directory / 'trace.npz'}: no t_s array (not a towline trace)")
    if not np.size(run.t):
        raise ScenarioError(str(directory / "trace.npz"), "trace", "no samples: nothing to plot")
    if bench is None:
        log.info("%s: no benchmark run in the trace (towline study --benchmark adds it)", directory)
    out = directory / "figures"
    if out.exists() and not out.is_dir():
        raise ScenarioError(str(out), "figures", "is a file, not a directory: towline report writes its figures "
                                                 "there; move it away")  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    paths = [
        save_figure(_motion_figure(meta, run, bench, "attitude"), out / "attitude.png"),
        save_figure(_motion_figure(meta, run, bench, "translation"), out / "translation.png"),
        save_figure(_consensus_figure(meta, run, summary), out / "consensus.png"),
        save_figure(_effort_figure(meta, run, bench, summary), out / "effort.png"),
    ]
    if meta.get("leader_kind") in TOWING_KINDS:
        arrays = run.arrays
        tow = Towing(arrays, "", meta)
        b_tow = Towing(arrays, "benchmark_", meta, benchmark=True) if bench is not None else None
        paths.append(save_figure(towing_figure(meta, run, bench, tow, b_tow), out / "towing.png"))
        paths.append(save_figure(snapshot_figure(meta, run, tow), out / "snapshots.png"))
    return paths
