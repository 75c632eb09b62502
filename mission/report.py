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
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

from mission.trace import read_trace  # noqa: E402
from towline.attitude import quat_to_dcm  # noqa: E402
from towline.jsonfile import write_atomic  # noqa: E402
from towline.scenario import ScenarioError  # noqa: E402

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
        self.arrays = arrays  # the whole trace (both runs), for the towing figures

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
    try:  # whole or not at all: a full disk leaves the figures before this one, not half of this one
        write_atomic(path, lambda f: fig.savefig(f, dpi=DPI, format=Path(path).suffix.lstrip(".") or "png"))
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
# towing runs (chapters 5-6): figures 5 and 6

TOWING_KINDS = ("uav", "winch")
LEADER_COLORS = ("tab:purple", "tab:green", "tab:orange", "tab:brown", "tab:pink", "tab:cyan", "tab:olive")
WINCH_COLORS = ("tab:orange", "tab:purple", "tab:green")  # the three winch cables (fig 6-10)
WINCH_LEADER_COLOR = "tab:brown"
FOLLOWER_LINE = {"color": "0.55", "lw": 0.6, "alpha": 0.8}
WINCH_ANGLES_DEG = (0.0, 120.0, 240.0)
SNAPSHOT_AFTER_STEP_S = 6.0
SNAPSHOT_VIEW = (18.0, -55.0)  # matplotlib (elev, azim) of the 3-D snapshots, deg
# (leader kind, with followers) -> (towing figure, snapshot panel) of the thesis
TOWING_FIGURES = {
    ("uav", False): ("5-4", "5-4e"),
    ("uav", True): ("5-5", "5-5e"),
    ("winch", False): ("6-10", "6-10g"),
    ("winch", True): ("6-11", "6-11e"),
}


class _Towing:
    """The towing series of one run (main or benchmark) of a chapter 5-6 trace."""

    def __init__(self, arrays: dict[str, np.ndarray], prefix: str, meta: dict, benchmark: bool = False):
        def get(name):
            v = arrays.get(prefix + name)
            return None if v is None else np.asarray(v, dtype=float)

        self.t = get("t_s")
        self.quat = get("payload_quat_wxyz")
        self.position = get("payload_position_m")
        self.attach = get("attach_m")
        self.uav_pos = get("uav_pos")
        self.tension = get("tension")
        self.cable_err = get("cable_err_deg")
        self.leader_force = get("leader_uav_force")
        self.winch_tension = get("winch_tension")
        self.winch_length_error = get("winch_length_error")
        self.leader_pose = get("leader_body_pose")
        n = 0 if self.uav_pos is None or self.uav_pos.ndim != 3 else self.uav_pos.shape[1]
        self.n_uav = n
        if benchmark:  # the leaders alone: every single-cable row is a leader
            rows = list(range(n)) if meta.get("leader_kind") == "uav" else []
        else:
            rows = [int(i) for i in meta.get("leader_rows", range(n if not meta.get("n_followers") else 0))]
        # single-cable row -> leader index (0, 1, ...) or None for a follower
        self.leader_of = {r: j for j, r in enumerate(rows) if r < n}

    def role(self, row: int) -> int | None:
        return self.leader_of.get(row)

    def row_style(self, row: int, lw: float = 1.3) -> dict:
        j = self.role(row)
        if j is None:
            return dict(FOLLOWER_LINE)
        return {"color": LEADER_COLORS[j % len(LEADER_COLORS)], "lw": lw}

    @property
    def has_winch(self) -> bool:
        return self.winch_tension is not None and self.winch_tension.ndim == 2 and self.winch_tension.shape[1] > 0


def _ring(radius: float, angles_deg=WINCH_ANGLES_DEG) -> np.ndarray:
    th = np.radians(np.asarray(angles_deg, dtype=float))
    return radius * np.stack([np.cos(th), np.sin(th), np.zeros_like(th)], axis=-1)


def _towing_figure_ids(meta: dict) -> tuple[str, str] | None:
    return TOWING_FIGURES.get((meta.get("leader_kind"), bool(meta.get("n_followers", 0))))


def _towing_title(meta: dict, what: str, panel: int) -> str:
    figs = _towing_figure_ids(meta)
    counterpart = f", cf. thesis fig. {figs[panel]}" if figs else ""
    nf = meta.get("n_followers", 0)
    kind = meta.get("leader_kind")
    if kind == "winch":
        who = "one winch leader (3 extendable cables)"
    else:
        who = f"{meta.get('n_leaders', 0)} leader UAV(s)"
    who += f", {nf} follower UAV(s)" if nf else ", no followers"
    cable = meta.get("cable_length_m")
    extra = f", single cables {cable:g} m" if cable is not None and (kind == "uav" or nf) else ""
    return f"{meta.get('scenario', '?')}: {what}{counterpart}\n{who}{extra}"


def _leader_handles(tow: _Towing) -> list[Line2D]:
    handles = []
    for row, j in sorted(tow.leader_of.items(), key=lambda kv: kv[1]):
        c = LEADER_COLORS[j % len(LEADER_COLORS)]
        handles.append(Line2D([], [], color=c, lw=1.8, label=f"leader {j + 1} (UAV row {row})"))
    if tow.n_uav > len(tow.leader_of):
        handles.append(Line2D([], [], **FOLLOWER_LINE, label=f"followers ({tow.n_uav - len(tow.leader_of)})"))
    return handles


def _has_rows(series: np.ndarray | None, ndim: int) -> bool:
    return series is not None and series.ndim == ndim and series.shape[1] > 0


def _towing_figure(meta: dict, run: _Run, bench: _Run | None, tow: _Towing, b_tow: _Towing | None) -> plt.Figure:
    winch = meta.get("leader_kind") == "winch"
    step = meta.get("step_time_s")
    t = run.t
    bt = bench.t if bench else None
    singles = _has_rows(tow.cable_err, 2) or _has_rows(tow.tension, 2)

    def pose_panel(a, main, b_main, ref, title, unit):
        _xyz(a, t, main)
        _xyz(a, bt, b_main, ls="--", lw=1.0, label=False)
        if ref is not None:
            for j in range(3):
                a.plot(t, ref[:, j], ls="--", lw=1.0, color="k")
        return title, unit

    def mrp_panel(a):
        return pose_panel(a, run.mrp, bench.mrp if bench else None, run.ref_mrp, "payload MRPs $\\sigma$", "MRP (-)")

    def position_panel(a):
        b_pos = bench.position if bench else None
        return pose_panel(a, run.position, b_pos, run.ref_position, "payload position $r$ (world NED)", "m")

    def cable_error_panel(a):
        title = "cable direction error $\\angle(\\eta_i, \\eta_{des,i})$ (5-21), log y"
        if not _has_rows(tow.cable_err, 2):
            _no_data(a, "no cable direction errors")
            return title, "deg"
        for row in _draw_order(tow):
            a.semilogy(t, _positive(tow.cable_err[:, row]), **tow.row_style(row))
        _floor(a, decades=6.0)
        return title, "deg"

    def leader_force_panel(a):
        title = "leader UAV force norm $\\|F\\|$ (on the UAV body, without gravity)"
        lf = tow.leader_force
        if not _has_rows(lf, 3):
            _no_data(a, "no leader UAV force")
            return title, "N"
        blf = b_tow.leader_force if b_tow else None
        for j in range(lf.shape[1]):
            c = WINCH_LEADER_COLOR if winch else LEADER_COLORS[j % len(LEADER_COLORS)]
            a.plot(t, np.linalg.norm(lf[:, j], axis=-1), color=c, lw=1.3)
            if _has_rows(blf, 3) and blf.shape[1] > j:
                a.plot(b_tow.t, np.linalg.norm(blf[:, j], axis=-1), color=c, lw=1.0, ls="--")
        return title, "N"

    def tension_panel(a):
        title = "single-cable tensions (rigid cables: < 0 = pushing)"
        if not _has_rows(tow.tension, 2):
            _no_data(a, "no single-cable tensions")
            return title, "N"
        for row in _draw_order(tow):
            a.plot(t, tow.tension[:, row], **tow.row_style(row))
        _mark_negative(a, t, tow.tension, "pushing", tow)
        return title, "N"

    def winch_panel(a, series, b_series, title, unit):
        if not _has_rows(series, 2):
            _no_data(a, "no winch series")
            return title, unit
        for i in range(series.shape[1]):
            c = WINCH_COLORS[i % len(WINCH_COLORS)]
            a.plot(t, series[:, i], color=c, lw=1.3)
            if _has_rows(b_series, 2) and b_series.shape[1] > i:
                a.plot(b_tow.t, b_series[:, i], color=c, lw=1.0, ls="--")
        a.axhline(0.0, color="k", lw=0.7, zorder=0)
        return title, unit

    def winch_tension_panel(a):
        b_series = b_tow.winch_tension if b_tow else None
        return winch_panel(a, tow.winch_tension, b_series, "winch cable tensions $\\lambda_i$ (applied, >= 0)", "N")

    def winch_length_panel(a):
        b_series = b_tow.winch_length_error if b_tow else None
        title = "winch cable length error $\\|\\rho_i\\| - l_{i,des}$"
        return winch_panel(a, tow.winch_length_error, b_series, title, "m")

    panels = [mrp_panel, position_panel]
    if singles:
        panels.append(cable_error_panel)
    panels.append(leader_force_panel)
    if singles:
        panels.append(tension_panel)
    if winch:
        panels += [winch_tension_panel, winch_length_panel]
    ncols = 3 if len(panels) + 1 <= 6 else 4
    fig, axes = plt.subplots(2, ncols, figsize=(5.2 * ncols, 8.8), sharex=True)
    ax = axes.ravel()
    for n, (a, panel) in enumerate(zip(ax, panels, strict=False)):
        title, unit = panel(a)
        a.set_title(f"({chr(ord('a') + n)}) {title}", fontsize=10)
        a.set_ylabel(unit)
        a.grid(True, which="major", lw=0.4, alpha=0.5)
        _mark_step(a, step)
    for a in axes[1]:
        a.set_xlabel("time (s)")
        a.xaxis.set_tick_params(labelbottom=True)
    if t is not None and t.size:
        ax[0].set_xlim(float(t[0]), float(t[-1]))

    # the next panel holds the legend and a few numbers; any further ones stay empty
    key = ax[len(panels)]
    for a in ax[len(panels) :]:
        a.axis("off")
    handles = [Line2D([], [], color=c, lw=1.5, label=f"{n} component") for c, n in zip(XYZ_COLORS, XYZ, strict=True)]
    handles.append(Line2D([], [], color="0.3", lw=1.3, label="towing run"))
    if bench is not None:
        handles.append(Line2D([], [], color="0.3", lw=1.0, ls="--", label="benchmark (leader(s) alone)"))
    handles.append(Line2D([], [], color="k", lw=1.0, ls="--", label="reference"))
    handles.append(Line2D([], [], **STEP_LINE, label="reference step"))
    if winch:
        handles.append(Line2D([], [], color=WINCH_LEADER_COLOR, lw=1.8, label="winch leader UAV"))
        handles += [Line2D([], [], color=WINCH_COLORS[i], lw=1.8, label=f"winch cable {i + 1}") for i in range(3)]
    handles += _leader_handles(tow)
    key.legend(handles=handles, loc="upper left", fontsize=9, frameon=False)
    text = _towing_text(meta, tow, b_tow)
    if text:
        key.text(0.0, 0.0, text, transform=key.transAxes, ha="left", va="bottom", fontsize=8.5, family="monospace")
    fig.suptitle(_towing_title(meta, "towing", 0), fontsize=12)
    fig.tight_layout()
    return fig


def _draw_order(tow: _Towing) -> list[int]:
    """Followers first (beneath), then the leaders."""
    rows = range(tow.n_uav)
    return [r for r in rows if tow.role(r) is None] + [r for r in rows if tow.role(r) is not None]


def _mark_negative(ax, t, y: np.ndarray, what: str, tow: _Towing) -> None:
    """A zero line and, if any value is negative, a red band and the most negative sample."""
    ax.axhline(0.0, color="k", lw=0.8, zorder=1)
    finite = np.where(np.isfinite(y), y, np.inf)
    k, row = np.unravel_index(int(np.argmin(finite)), y.shape)
    low = float(y[k, row])
    if low < 0.0:
        ax.axhspan(low * 1.15, 0.0, color="tab:red", alpha=0.08, zorder=0)
        ax.plot([t[k]], [low], marker="v", color="tab:red", ms=7, zorder=5)
        who = "follower" if tow.role(int(row)) is None else f"leader {tow.role(int(row)) + 1}"
        frac = float(np.mean(np.any(y < 0.0, axis=1)))
        ax.text(
            0.98,
            0.03,
            f"min {low:.2f} N at t = {t[k]:.2f} s ({who}, row {row}): {what}\n"
            f"some cable < 0 in {100 * frac:.1f}% of the samples",
            transform=ax.transAxes,
            ha="right",
            va="bottom",
            fontsize=8.5,
            color="tab:red",
            bbox={"boxstyle": "round", "fc": "white", "ec": "tab:red", "alpha": 0.9},
        )


def _towing_text(meta: dict, tow: _Towing, b_tow: _Towing | None) -> str:
    lines = []
    if b_tow is not None and not meta.get("n_followers") and _same_run(tow, b_tow):
        lines.append("no followers: the benchmark is this very run (dashed lines hidden beneath)")
    if tow.tension is not None and tow.tension.size:
        lines.append(f"single cables: tension {np.nanmin(tow.tension):.2f} .. {np.nanmax(tow.tension):.2f} N")
    if tow.cable_err is not None and tow.cable_err.size:
        lines.append(
            f"cable direction error: max {np.nanmax(tow.cable_err):.1f} deg, final max "
            f"{np.nanmax(tow.cable_err[-1]):.2g} deg"
        )
    if tow.has_winch:
        lines.append(f"winch tensions {np.nanmin(tow.winch_tension):.2f} .. {np.nanmax(tow.winch_tension):.2f} N")
        if tow.winch_length_error is not None and tow.winch_length_error.size:
            lines.append(f"winch length error: final max |.| {np.nanmax(np.abs(tow.winch_length_error[-1])):.2g} m")
    return "\n".join(lines)


def _same_run(tow: _Towing, b_tow: _Towing) -> bool:
    a, b = tow.position, b_tow.position
    return a is not None and b is not None and a.shape == b.shape and bool(np.allclose(a, b, rtol=0, atol=1e-12))


# --- snapshots


def _snapshot_times(meta: dict, t: np.ndarray) -> list[int]:
    """Sample indices at t = 0, the step, step + 6 s and the end (duplicates dropped)."""
    t0, t1 = float(t[0]), float(t[-1])
    step = meta.get("step_time_s")
    wanted = [t0] + ([step, step + SNAPSHOT_AFTER_STEP_S] if step is not None else [0.5 * (t0 + t1)]) + [t1]
    out: list[int] = []
    for w in wanted:
        if w is None or w > t1 + 1e-9:
            continue
        k = int(np.argmin(np.abs(t - w)))
        if not out or abs(t[k] - t[out[-1]]) > 0.25 and k not in out:
            out.append(k)
    return out


def _payload_centre_body(meta: dict, tow: _Towing) -> np.ndarray:
    """The payload disc's centre in the body frame (from the CoG)."""
    off = meta.get("payload_cog_offset_m")
    if off is not None:
        return np.asarray(off, dtype=float)
    if tow.attach is not None and tow.attach.ndim == 2 and tow.attach.shape[0] >= 3:
        return tow.attach.mean(axis=0)  # the attachment points are equally spaced on the rim
    return np.zeros(3)


def _snapshot_geometry(meta: dict, tow: _Towing, k: int) -> dict:
    """World points of the configuration at sample ``k``."""
    R = quat_to_dcm(tow.quat[k])
    r = tow.position[k]
    radius = float(meta.get("payload_radius_m") or 1.0)
    centre = _payload_centre_body(meta, tow)
    disc = r + (centre + _ring(radius, np.linspace(0.0, 360.0, 73)[:-1])) @ R.T
    g = {"cog": r, "disc": disc}
    if tow.n_uav:
        g["attach"] = r + tow.attach @ R.T
        g["uav"] = tow.uav_pos[k]
    if meta.get("leader_kind") == "winch" and tow.leader_pose is not None:
        q_l, r_l = tow.leader_pose[k, :4], tow.leader_pose[k, 4:7]
        rl = float(meta.get("winch_attach_leader_radius_m", 0.5))
        rp = float(meta.get("winch_attach_payload_radius_m", 0.9))
        off = np.asarray(meta.get("payload_cog_offset_m", (0.0, 0.0, 0.0)), dtype=float)
        g["leader"] = r_l
        g["leader_pts"] = r_l + _ring(rl) @ quat_to_dcm(q_l).T
        g["winch_pts"] = r + (_ring(rp) + off) @ R.T
    return g


def _snapshot_figure(meta: dict, run: _Run, tow: _Towing) -> plt.Figure:
    ks = _snapshot_times(meta, tow.t)
    geoms = [_snapshot_geometry(meta, tow, k) for k in ks]
    pts = np.concatenate([np.vstack([v for v in g.values()]) for g in geoms])
    ref = run.ref_position
    if ref is not None:
        pts = np.vstack([pts, ref[ks]])
    pad = 0.25
    lo, hi = pts.min(axis=0) - pad, pts.max(axis=0) + pad
    ncols = 2 if len(ks) > 2 else len(ks)
    nrows = int(np.ceil(len(ks) / ncols))
    fig = plt.figure(figsize=(7.2 * ncols, 5.6 * nrows + 1.2))
    step = meta.get("step_time_s")
    winch = "leader_pts" in geoms[0]
    for n, (k, g) in enumerate(zip(ks, geoms, strict=True)):
        ax = fig.add_subplot(nrows, ncols, n + 1, projection="3d")
        ax.computed_zorder = False  # cables and UAVs drawn over the (translucent) payload disc
        disc = Poly3DCollection([g["disc"]], facecolor="0.6", edgecolor="0.25", alpha=0.4, lw=0.8, zorder=1)
        ax.add_collection3d(disc)
        ax.scatter(*g["cog"], color="k", marker="x", s=25, depthshade=False, zorder=4)
        if ref is not None:
            ax.scatter(*ref[k], color="k", marker="+", s=60, depthshade=False, zorder=4)
        if "uav" in g:
            for row in _draw_order(tow):
                j = tow.role(row)
                c = "k" if j is None else LEADER_COLORS[j % len(LEADER_COLORS)]
                seg = np.vstack([g["attach"][row], g["uav"][row]])
                ax.plot(*seg.T, color=c, lw=0.8 if j is None else 1.6, zorder=2)
                ax.scatter(*g["uav"][row], color=c, s=18 if j is None else 40, depthshade=False, zorder=3)
        if winch:
            for i in range(3):
                seg = np.vstack([g["winch_pts"][i], g["leader_pts"][i]])
                ax.plot(*seg.T, color=WINCH_COLORS[i], lw=1.6, zorder=2)
            tri = Poly3DCollection(
                [g["leader_pts"]], facecolor=WINCH_LEADER_COLOR, edgecolor="k", alpha=0.75, lw=1.0, zorder=3
            )
            ax.add_collection3d(tri)
        # the same box in every panel, equal scales; NED: y and z inverted together (a proper
        # rotation of matplotlib's right-handed view, not a mirror image), so z points down
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(hi[1], lo[1])
        ax.set_zlim(hi[2], lo[2])
        ax.set_box_aspect(tuple(hi - lo), zoom=1.2)
        ax.view_init(elev=SNAPSHOT_VIEW[0], azim=SNAPSHOT_VIEW[1])
        ax.set_xlabel("north x (m)", fontsize=8)
        ax.set_ylabel("east y (m)", fontsize=8)
        ax.set_zlabel("down z (m)", fontsize=8)
        ax.tick_params(labelsize=7)
        label = f"t = {tow.t[k]:.1f} s"
        if step is not None and abs(tow.t[k] - step) < 0.05:
            label += " (reference step)"
        elif k == len(tow.t) - 1:
            label += " (end)"
        ax.set_title(label, fontsize=10)
    handles = [Patch(facecolor="0.6", edgecolor="0.25", alpha=0.45, label="payload disc")]
    handles.append(Line2D([], [], color="k", marker="x", ls="", label="payload CoG"))
    if ref is not None:
        handles.append(Line2D([], [], color="k", marker="+", ls="", ms=9, label="reference position"))
    for j in sorted(tow.leader_of.values()):
        c = LEADER_COLORS[j % len(LEADER_COLORS)]
        handles.append(Line2D([], [], color=c, marker="o", lw=1.6, label=f"leader {j + 1} and cable"))
    if tow.n_uav > len(tow.leader_of):
        handles.append(Line2D([], [], color="k", marker="o", ms=4, lw=0.8, label="followers and cables"))
    if winch:
        handles.append(Patch(facecolor=WINCH_LEADER_COLOR, edgecolor="k", alpha=0.75, label="winch leader body"))
        handles += [Line2D([], [], color=WINCH_COLORS[i], lw=1.6, label=f"winch cable {i + 1}") for i in range(3)]
    fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 6), frameon=False, fontsize=9)
    fig.suptitle(_towing_title(meta, "configuration snapshots (world NED, z down)", 1), fontsize=12)
    fig.tight_layout(rect=(0, 0.07, 1, 0.97))
    return fig


# ---------------------------------------------------------------------------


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
        _save(_motion_figure(meta, run, bench, "attitude"), out / "attitude.png"),
        _save(_motion_figure(meta, run, bench, "translation"), out / "translation.png"),
        _save(_consensus_figure(meta, run, summary), out / "consensus.png"),
        _save(_effort_figure(meta, run, bench, summary), out / "effort.png"),
    ]
    if meta.get("leader_kind") in TOWING_KINDS:
        arrays = run.arrays
        tow = _Towing(arrays, "", meta)
        b_tow = _Towing(arrays, "benchmark_", meta, benchmark=True) if bench is not None else None
        paths.append(_save(_towing_figure(meta, run, bench, tow, b_tow), out / "towing.png"))
        paths.append(_save(_snapshot_figure(meta, run, tow), out / "snapshots.png"))
    return paths
