"""The towing figures of ``towline report`` (chapters 5-6, ``meta["leader_kind"]`` "uav" or "winch"):
``towing.png`` (payload MRPs and position, every UAV's cable direction error, the leaders' force norms, the
single-cable tensions and the winch leader's cable tensions and length errors; thesis figs 5-4/5-5, 6-10/6-11)
and ``snapshots.png`` (3-D snapshots of the configuration, world NED drawn with z down; figs 5-4e/5-5e,
6-10g/6-11e)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

from mission.report_plots import (  # noqa: E402
    STEP_LINE,
    XYZ,
    XYZ_COLORS,
    TraceRun,
    log_floor,
    mark_step,
    no_data,
    plot_xyz,
    positive,
)
from towline.attitude import quat_to_dcm  # noqa: E402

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


class Towing:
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


def _leader_handles(tow: Towing) -> list[Line2D]:
    handles = []
    for row, j in sorted(tow.leader_of.items(), key=lambda kv: kv[1]):
        c = LEADER_COLORS[j % len(LEADER_COLORS)]
        handles.append(Line2D([], [], color=c, lw=1.8, label=f"leader {j + 1} (UAV row {row})"))
    if tow.n_uav > len(tow.leader_of):
        handles.append(Line2D([], [], **FOLLOWER_LINE, label=f"followers ({tow.n_uav - len(tow.leader_of)})"))
    return handles


def _has_rows(series: np.ndarray | None, ndim: int) -> bool:
    return series is not None and series.ndim == ndim and series.shape[1] > 0


class _Panels:
    """The towing figure's panels, each ``panel(ax) -> (title, unit)``, on one run, its benchmark and their
    towing series."""

    def __init__(self, run: TraceRun, bench: TraceRun | None, tow: Towing, b_tow: Towing | None, winch: bool):
        self.run, self.bench, self.tow, self.b_tow, self.winch = run, bench, tow, b_tow, winch
        self.t = run.t
        self.bt = bench.t if bench else None

    def chosen(self) -> list:
        singles = _has_rows(self.tow.cable_err, 2) or _has_rows(self.tow.tension, 2)
        panels = [self.mrp, self.position]
        if singles:
            panels.append(self.cable_error)
        panels.append(self.leader_force)
        if singles:
            panels.append(self.tension)
        if self.winch:
            panels += [self.winch_tension, self.winch_length]
        return panels

    def _pose(self, a, main, b_main, ref, title, unit):
        plot_xyz(a, self.t, main)
        plot_xyz(a, self.bt, b_main, ls="--", lw=1.0, label=False)
        if ref is not None:
            for j in range(3):
                a.plot(self.t, ref[:, j], ls="--", lw=1.0, color="k")
        return title, unit

    def mrp(self, a):
        run, bench = self.run, self.bench
        return self._pose(a, run.mrp, bench.mrp if bench else None, run.ref_mrp, "payload MRPs $\\sigma$", "MRP (-)")

    def position(self, a):
        run, bench = self.run, self.bench
        b_pos = bench.position if bench else None
        return self._pose(a, run.position, b_pos, run.ref_position, "payload position $r$ (world NED)", "m")

    def cable_error(self, a):
        tow = self.tow
        title = "cable direction error $\\angle(\\eta_i, \\eta_{des,i})$ (5-21), log y"
        if not _has_rows(tow.cable_err, 2):
            no_data(a, "no cable direction errors")
            return title, "deg"
        for row in _draw_order(tow):
            a.semilogy(self.t, positive(tow.cable_err[:, row]), **tow.row_style(row))
        log_floor(a, decades=6.0)
        return title, "deg"

    def leader_force(self, a):
        title = "leader UAV force norm $\\|F\\|$ (on the UAV body, without gravity)"
        lf, b_tow = self.tow.leader_force, self.b_tow
        if not _has_rows(lf, 3):
            no_data(a, "no leader UAV force")
            return title, "N"
        blf = b_tow.leader_force if b_tow else None
        for j in range(lf.shape[1]):
            c = WINCH_LEADER_COLOR if self.winch else LEADER_COLORS[j % len(LEADER_COLORS)]
            a.plot(self.t, np.linalg.norm(lf[:, j], axis=-1), color=c, lw=1.3)
            if _has_rows(blf, 3) and blf.shape[1] > j:
                a.plot(b_tow.t, np.linalg.norm(blf[:, j], axis=-1), color=c, lw=1.0, ls="--")
        return title, "N"

    def tension(self, a):
        tow = self.tow
        title = "single-cable tensions (rigid cables: < 0 = pushing)"
        if not _has_rows(tow.tension, 2):
            no_data(a, "no single-cable tensions")
            return title, "N"
        for row in _draw_order(tow):
            a.plot(self.t, tow.tension[:, row], **tow.row_style(row))
        _mark_negative(a, self.t, tow.tension, "pushing", tow)
        return title, "N"

    def _winch(self, a, series, b_series, title, unit):
        if not _has_rows(series, 2):
            no_data(a, "no winch series")
            return title, unit
        for i in range(series.shape[1]):
            c = WINCH_COLORS[i % len(WINCH_COLORS)]
            a.plot(self.t, series[:, i], color=c, lw=1.3)
            if _has_rows(b_series, 2) and b_series.shape[1] > i:
                a.plot(self.b_tow.t, b_series[:, i], color=c, lw=1.0, ls="--")
        a.axhline(0.0, color="k", lw=0.7, zorder=0)
        return title, unit

    def winch_tension(self, a):
        b_series = self.b_tow.winch_tension if self.b_tow else None
        title = "winch cable tensions $\\lambda_i$ (applied, >= 0)"
        return self._winch(a, self.tow.winch_tension, b_series, title, "N")

    def winch_length(self, a):
        b_series = self.b_tow.winch_length_error if self.b_tow else None
        title = "winch cable length error $\\|\\rho_i\\| - l_{i,des}$"
        return self._winch(a, self.tow.winch_length_error, b_series, title, "m")


def towing_figure(meta: dict, run: TraceRun, bench: TraceRun | None, tow: Towing, b_tow: Towing | None) -> plt.Figure:
    winch = meta.get("leader_kind") == "winch"
    t = run.t
    panels = _Panels(run, bench, tow, b_tow, winch).chosen()
    ncols = 3 if len(panels) + 1 <= 6 else 4
    fig, axes = plt.subplots(2, ncols, figsize=(5.2 * ncols, 8.8), sharex=True)
    ax = axes.ravel()
    for n, (a, panel) in enumerate(zip(ax, panels, strict=False)):
        title, unit = panel(a)
        a.set_title(f"({chr(ord('a') + n)}) {title}", fontsize=10)
        a.set_ylabel(unit)
        a.grid(True, which="major", lw=0.4, alpha=0.5)
        mark_step(a, meta.get("step_time_s"))
    for a in axes[1]:
        a.set_xlabel("time (s)")
        a.xaxis.set_tick_params(labelbottom=True)
    if t is not None and t.size:
        ax[0].set_xlim(float(t[0]), float(t[-1]))
    # the next panel holds the legend and a few numbers; any further ones stay empty
    for a in ax[len(panels) :]:
        a.axis("off")
    _towing_key(ax[len(panels)], meta, bench is not None, tow, b_tow, winch)
    fig.suptitle(_towing_title(meta, "towing", 0), fontsize=12)
    fig.tight_layout()
    return fig


def _towing_key(key, meta: dict, with_bench: bool, tow: Towing, b_tow: Towing | None, winch: bool) -> None:
    """The legend panel: what the colours and line styles are, and the run's numbers."""
    handles = [Line2D([], [], color=c, lw=1.5, label=f"{n} component") for c, n in zip(XYZ_COLORS, XYZ, strict=True)]
    handles.append(Line2D([], [], color="0.3", lw=1.3, label="towing run"))
    if with_bench:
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


def _draw_order(tow: Towing) -> list[int]:
    """Followers first (beneath), then the leaders."""
    rows = range(tow.n_uav)
    return [r for r in rows if tow.role(r) is None] + [r for r in rows if tow.role(r) is not None]


def _mark_negative(ax, t, y: np.ndarray, what: str, tow: Towing) -> None:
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


def _towing_text(meta: dict, tow: Towing, b_tow: Towing | None) -> str:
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


def _same_run(tow: Towing, b_tow: Towing) -> bool:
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


def _payload_centre_body(meta: dict, tow: Towing) -> np.ndarray:
    """The payload disc's centre in the body frame (from the CoG)."""
    off = meta.get("payload_cog_offset_m")
    if off is not None:
        return np.asarray(off, dtype=float)
    if tow.attach is not None and tow.attach.ndim == 2 and tow.attach.shape[0] >= 3:
        return tow.attach.mean(axis=0)  # the attachment points are equally spaced on the rim
    return np.zeros(3)


def _snapshot_geometry(meta: dict, tow: Towing, k: int) -> dict:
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


def snapshot_figure(meta: dict, run: TraceRun, tow: Towing) -> plt.Figure:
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
