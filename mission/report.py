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
from matplotlib.lines import Line2D  # noqa: E402

from mission.trace import read_trace  # noqa: E402

log = logging.getLogger(__name__)

XYZ_COLORS = ("tab:blue", "tab:red", "gold")
XYZ = ("x", "y", "z")
STEP_LINE = {"color": "0.55", "lw": 0.8, "zorder": 0}
DPI = 120

# law family -> (attitude figure, translation figure) of the thesis
THESIS_FIGURES = {
    "mrp_acceleration": ("2-1", "2-2"),
    "geometric_acceleration": ("3-2", "D-3"),
    "mrp_velocity": ("4-1", "4-2"),
    "ndi_velocity": ("D-1", "D-2"),
}


class _Run:
    """One run's arrays (main or benchmark) with derived series."""

    def __init__(self, arrays: dict[str, np.ndarray], prefix: str):
        self.prefix = prefix

        def get(name):
            return arrays.get(prefix + name)

        self.t = get("t_s")
        self.omega = get("payload_omega_rad_s")
        self.position = get("payload_position_m")
        self.velocity = get("payload_velocity_m_s")
        self.mrp = get("payload_mrp")
        self.ref_mrp = get("reference_mrp")
        self.ref_position = get("reference_position_m")
        self.wrench = get("leader_wrench")
        self.feedback = get("leader_feedback_wrench")
        self.error6 = get("leader_error6")
        est = get("follower_estimate6")
        self.estimates = est if est is not None and est.ndim == 3 and est.shape[1] > 0 else None

    @property
    def n_leaders(self) -> int:
        return 0 if self.wrench is None or self.wrench.ndim != 3 else self.wrench.shape[1]

    def leader_total(self, feedback: bool = False) -> np.ndarray | None:
        """The leaders' wrench summed over leaders, (N, 6)."""
        w = self.feedback if feedback else self.wrench
        if w is None or w.ndim != 3 or w.shape[1] == 0:
            return None
        return w.sum(axis=1)

    def disagreement_components(self) -> np.ndarray | None:
        """e_i - mean_j e_j, (N, n_f, 6)."""
        if self.estimates is None:
            return None
        return self.estimates - self.estimates.mean(axis=1, keepdims=True)

    def mean_estimation_error(self) -> np.ndarray | None:
        """mean_i(e_i) - e_l, (N, 6)."""
        if self.estimates is None or self.error6 is None:
            return None
        return self.estimates.mean(axis=1) - self.error6


def _not_found(path: Path) -> FileNotFoundError:
    return FileNotFoundError(errno.ENOENT, "no trace.npz here (run towline study ... --out DIR first)", str(path))


def _load(directory: Path) -> tuple[dict, _Run, _Run | None, dict]:
    if not directory.is_dir():
        raise _not_found(directory)
    trace = directory / "trace.npz"
    if not trace.is_file():
        raise _not_found(trace)
    meta, arrays = read_trace(trace)
    summary: dict = {}
    sp = directory / "summary.json"
    if sp.is_file():
        try:
            summary = json.loads(sp.read_text())
        except (OSError, ValueError) as exc:
            log.warning("%s: unreadable (%s); figures without the summary's metrics", sp, exc)
    else:
        log.warning("%s: missing; figures without the summary's metrics", sp)
    run = _Run(arrays, "")
    bench = _Run(arrays, "benchmark_") if "benchmark_t_s" in arrays else None
    return meta, run, bench, summary


# ---------------------------------------------------------------------------
# plotting helpers


def _mark_step(ax, step_time: float | None) -> None:
    if step_time is not None:
        ax.axvline(step_time, **STEP_LINE)


def _xyz(ax, t, y, ls="-", lw=1.3, label=True, alpha=1.0) -> None:
    if t is None or y is None:
        return
    for j in range(3):
        ax.plot(t, y[:, j], ls=ls, lw=lw, color=XYZ_COLORS[j], alpha=alpha, label=XYZ[j] if label else None)


def _no_data(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", fontsize=11, color="0.4")
    ax.set_yticks([])


def _symlog(ax, data: np.ndarray) -> None:
    """A symmetric log y-axis spanning ~8 decades below the peak of ``data``."""
    finite = np.abs(data[np.isfinite(data)])
    peak = float(finite.max()) if finite.size else 0.0
    if peak <= 0.0:
        return
    ax.set_yscale("symlog", linthresh=peak * 1e-8, linscale=0.3)
    top = 10 ** np.ceil(np.log10(peak))
    ax.set_ylim(-top, top)
    ticks = [top * 10.0**-k for k in range(0, 7, 2)]
    ax.set_yticks([-v for v in ticks] + [0.0] + ticks[::-1])
    ax.yaxis.set_major_formatter(ticker.FuncFormatter(_sym_fmt))
    ax.yaxis.set_minor_locator(ticker.NullLocator())


def _sym_fmt(v: float, _pos=None) -> str:
    if v == 0:
        return "0"
    e = int(np.round(np.log10(abs(v))))
    return f"{'-' if v < 0 else ''}1e{e}" if abs(e) > 1 else f"{v:g}"


def _positive(y: np.ndarray) -> np.ndarray:
    """Non-positive values masked for a log axis."""
    y = np.asarray(y, dtype=float).copy()
    y[~(y > 0)] = np.nan
    return y


def _style_legend(fig, with_bench: bool, with_ref: bool) -> None:
    handles = [Line2D([], [], color=c, lw=1.5, label=n) for c, n in zip(XYZ_COLORS, XYZ, strict=True)]
    handles.append(Line2D([], [], color="0.3", lw=1.3, ls="-", label="cooperative run"))
    if with_bench:
        handles.append(Line2D([], [], color="0.3", lw=1.3, ls="--", label="benchmark (leader alone, full gains)"))
    if with_ref:
        handles.append(Line2D([], [], color="k", lw=1.2, ls="--", label="reference"))
    handles.append(Line2D([], [], **STEP_LINE, label="reference step"))
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), frameon=False, fontsize=9)


def _save(fig, path: Path) -> Path:
    try:
        fig.savefig(path, dpi=DPI)
    finally:
        plt.close(fig)
    log.debug("wrote %s", path)
    return path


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


def _motion_figure(meta: dict, run: _Run, bench: _Run | None, kind: str) -> plt.Figure:
    att = kind == "attitude"
    sl = slice(0, 3) if att else slice(3, 6)
    step = meta.get("step_time_s")
    geometric = meta.get("law_family") == "geometric_acceleration"
    if att:
        rate, pose, ref = run.omega, run.mrp, run.ref_mrp
        b_rate, b_pose = (bench.omega, bench.mrp) if bench else (None, None)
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
        rate, pose, ref = run.velocity, run.position, run.ref_position
        b_rate, b_pose = (bench.velocity, bench.position) if bench else (None, None)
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

    fig, axes = plt.subplots(2, 3, figsize=(16, 8.6), sharex=True)
    ax = axes.ravel()
    t = run.t
    bt = bench.t if bench else None

    _xyz(ax[0], t, rate)
    _xyz(ax[0], bt, b_rate, ls="--", lw=1.0, label=False)

    _xyz(ax[1], t, pose)
    _xyz(ax[1], bt, b_pose, ls="--", lw=1.0, label=False)
    if ref is not None:
        for j in range(3):
            ax[1].plot(t, ref[:, j], ls="--", lw=1.0, color="k", label="reference" if j == 0 else None)

    lw_total = run.leader_total()
    _xyz(ax[2], t, None if lw_total is None else lw_total[:, sl])
    b_total = bench.leader_total() if bench else None
    _xyz(ax[2], bt, None if b_total is None else b_total[:, sl], ls="--", lw=1.0, label=False)
    ax[2].set_title(labels["effort"][0], fontsize=10)
    if b_total is not None and lw_total is not None:
        _effort_scale(ax[2], lw_total[:, sl], b_total[:, sl])

    _xyz(ax[3], t, None if run.error6 is None else run.error6[:, sl])
    if bench is not None and bench.error6 is not None:
        _xyz(ax[3], bt, bench.error6[:, sl], ls="--", lw=1.0, label=False)

    mean_err = run.mean_estimation_error()
    dis = run.disagreement_components()
    if mean_err is None:
        _no_data(ax[4], "no followers")
        _no_data(ax[5], "no followers")
    else:
        _xyz(ax[4], t, mean_err[:, sl])
        _symlog(ax[4], mean_err[:, sl])
        n_f = dis.shape[1]
        lw = 0.6 if n_f > 3 else 1.0
        for i in range(n_f):
            _xyz(ax[5], t, dis[:, i, sl], lw=lw, alpha=0.8, label=i == 0)
        _symlog(ax[5], dis[..., sl])
        ax[5].set_title(labels["dis"][0] + f", {n_f} followers", fontsize=10)

    for a, key in zip(ax, ("rate", "pose", "effort", "error", "mean", "dis"), strict=True):
        if not a.get_title():
            a.set_title(labels[key][0], fontsize=10)
        a.set_ylabel(labels[key][1])
        a.grid(True, lw=0.4, alpha=0.5)
        _mark_step(a, step)
    for a in axes[1]:
        a.set_xlabel("time (s)")
    if t is not None and t.size:
        ax[0].set_xlim(float(t[0]), float(t[-1]))
    ax[1].legend(loc="best", fontsize=8)
    fig.suptitle(_title(meta, kind, 0 if att else 1), fontsize=12)
    _style_legend(fig, bench is not None, True)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    return fig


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


def _consensus_figure(meta: dict, run: _Run, summary: dict) -> plt.Figure:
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
            _no_data(a, "no followers")
    else:
        ax = axes[0]
        norms = {}
        for name, sl, c, lw in parts:
            d = np.linalg.norm(dis[..., sl], axis=-1).max(axis=-1)
            norms[name] = d
            ax.semilogy(t, _positive(d), color=c, lw=lw, label=f"{name}")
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
            ax.semilogy(t, _positive(np.linalg.norm(mean_err[:, sl], axis=-1)), color=c, lw=lw, label=name)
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
        _mark_step(a, step)
    if t is not None and t.size:
        axes[0].set_xlim(float(t[0]), float(t[-1]))
    fig.suptitle(_title(meta, "consensus of the followers' estimates", None), fontsize=12)
    fig.tight_layout()
    return fig


# ---------------------------------------------------------------------------
# figure 4: effort


def _effort_figure(meta: dict, run: _Run, bench: _Run | None, summary: dict) -> plt.Figure:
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
                    _positive(np.linalg.norm(w[:, sl], axis=-1)),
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
                    _positive(np.linalg.norm(bw[:, sl], axis=-1)),
                    color=c,
                    lw=0.8 * lw,
                    ls="--",
                    label=f"leader alone, {label}",
                )
        if not plotted:
            _no_data(ax, "no leader wrench")
            continue
        _floor(ax)
        sym = "F" if what == "force" else "\\tau"
        ax.set_title(
            f"leader {what} norm $\\|{sym}_l\\|$" + (" (sum over leaders)" if run.n_leaders > 1 else ""), fontsize=10
        )
        ax.set_ylabel(f"{what} ({unit})")
        ax.set_xlabel("time (s)")
        ax.grid(True, which="major", lw=0.4, alpha=0.5)
        _mark_step(ax, step)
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


def _floor(ax, decades: float = 4.0) -> None:
    """Limit a log axis to ``decades`` below its top so decays to round-off do not dominate."""
    lo, hi = ax.get_ylim()
    if hi > 0 and lo < hi / 10**decades:
        ax.set_ylim(hi / 10**decades, hi)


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


def make_report(directory: Path) -> list[Path]:
    """Write the figures of the study in ``directory`` to ``directory/figures``; returns the PNG paths."""
    directory = Path(directory)
    meta, run, bench, summary = _load(directory)
    if run.t is None:
        raise ValueError(f"{directory / 'trace.npz'}: no t_s array (not a towline trace)")
    if bench is None:
        log.info("%s: no benchmark run in the trace (towline study --benchmark adds it)", directory)
    out = directory / "figures"
    out.mkdir(parents=True, exist_ok=True)
    paths = [
        _save(_motion_figure(meta, run, bench, "attitude"), out / "attitude.png"),
        _save(_motion_figure(meta, run, bench, "translation"), out / "translation.png"),
        _save(_consensus_figure(meta, run, summary), out / "consensus.png"),
        _save(_effort_figure(meta, run, bench, summary), out / "effort.png"),
    ]
    return paths
