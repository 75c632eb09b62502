"""The report's plotting vocabulary (``towline report``, ``mission.report``): one run's trace arrays with their
derived series (``TraceRun``), the x/y/z colours, the reference-step line, the symmetric log axis, and the
figure's whole-or-nothing save."""

from __future__ import annotations

import logging
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import ticker  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402

from towline.jsonfile import write_atomic  # noqa: E402

log = logging.getLogger(__name__)

XYZ_COLORS = ("tab:blue", "tab:red", "gold")
XYZ = ("x", "y", "z")
STEP_LINE = {"color": "0.55", "lw": 0.8, "zorder": 0}
DPI = 120


class TraceRun:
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


def mark_step(ax, step_time: float | None) -> None:
    if step_time is not None:
        ax.axvline(step_time, **STEP_LINE)


def plot_xyz(ax, t, y, ls="-", lw=1.3, label=True, alpha=1.0) -> None:
    if t is None or y is None:
        return
    for j in range(3):
        ax.plot(t, y[:, j], ls=ls, lw=lw, color=XYZ_COLORS[j], alpha=alpha, label=XYZ[j] if label else None)


def no_data(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", fontsize=11, color="0.4")
    ax.set_yticks([])


def symlog(ax, data: np.ndarray) -> None:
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


def positive(y: np.ndarray) -> np.ndarray:
    """Non-positive values masked for a log axis."""
    y = np.asarray(y, dtype=float).copy()
    y[~(y > 0)] = np.nan
    return y


def style_legend(fig, with_bench: bool, with_ref: bool) -> None:
    handles = [Line2D([], [], color=c, lw=1.5, label=n) for c, n in zip(XYZ_COLORS, XYZ, strict=True)]
    handles.append(Line2D([], [], color="0.3", lw=1.3, ls="-", label="cooperative run"))
    if with_bench:
        handles.append(Line2D([], [], color="0.3", lw=1.3, ls="--", label="benchmark (leader alone, full gains)"))
    if with_ref:
        handles.append(Line2D([], [], color="k", lw=1.2, ls="--", label="reference"))
    handles.append(Line2D([], [], **STEP_LINE, label="reference step"))
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), frameon=False, fontsize=9)


def save_figure(fig, path: Path) -> Path:
    try:  # whole or not at all: a full disk leaves the figures before this one, not half of this one
        write_atomic(path, lambda f: fig.savefig(f, dpi=DPI, format=Path(path).suffix.lstrip(".") or "png"))
    finally:
        plt.close(fig)
    log.debug("wrote %s", path)
    return path


def log_floor(ax, decades: float = 4.0) -> None:
    """Limit a log axis to ``decades`` below its top so decays to round-off do not dominate."""
    lo, hi = ax.get_ylim()
    if hi > 0 and lo < hi / 10**decades:
        ax.set_ylim(hi / 10**decades, hi)
