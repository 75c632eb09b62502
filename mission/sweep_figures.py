"""A sweep's figures: each chosen metric against each varied field, with the spread over seeds.

For a grid field: per value, the mean over the runs that share it (line), the min..max band and
every run as a dot; when other grid fields vary too, one line per combination of theirs (up to
``MAX_LINES``, else pooled). For a random field: every run as a dot. Failed runs are counted in the
title and marked on the axis below the data; a metric that is null (e.g. a settling time that never
came) is counted as "n/a" in the legend. Without varied fields the figure is the metrics over seeds.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from mission.sweep import PARAM_PREFIX, SweepSpec  # noqa: E402

DEFAULT_METRICS = (
    "payload.final_position_error_m",
    "payload.final_attitude_error_deg",
    "payload.settling_time_s",
    "consensus.time_to_1pct_disagreement_s",
    "leader.force_rms_N",
    "amplification.force_rms",
    "cables.max_tension_N",
)
MAX_LINES = 6


def _number(v) -> float | None:
    if v is None or isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    return float(v) if math.isfinite(v) else None


def chosen_metrics(rows: list[dict], metrics=()) -> list[str]:
    """The metrics asked for, else the defaults that have a number in some run."""
    if metrics:
        return list(metrics)
    ok = [r for r in rows if r["status"] == "ok"]
    return [m for m in DEFAULT_METRICS if any(_number(r.get(m)) is not None for r in ok)]


def _positions(values: list) -> tuple[list[float], list[str] | None]:
    """x positions of a field's values: the numbers themselves, else categories in first-seen order."""
    if all(_number(v) is not None for v in values):
        return [float(v) for v in values], None
    cats = list(dict.fromkeys(str(v) for v in values))
    return [float(cats.index(str(v))) for v in values], cats


def _sort_key(text: str) -> tuple:
    """Numbers in numeric order (50 before 100), then words."""
    try:
        return (0, float(text), "")
    except ValueError:
        return (1, 0.0, text)


def _log_scale(y: np.ndarray) -> bool:
    y = y[np.isfinite(y)]
    return bool(y.size) and bool(np.all(y > 0)) and y.max() / y.min() > 100.0


def metric_panel(ax, rows: list[dict], field: str, metric: str, spec: SweepSpec) -> None:
    col = PARAM_PREFIX + field if field != "seed" else "seed"
    ok = [r for r in rows if r["status"] == "ok"]
    failed = [r for r in rows if r["status"] == "failed"]
    xs_all, cats = _positions([r.get(col) for r in rows])
    xpos = {id(r): x for r, x in zip(rows, xs_all, strict=True)}
    grid_field = any(a.key == field for a in spec.grid)
    others = [a.key for a in spec.grid if a.key != field]
    groups: dict[tuple, list[dict]] = {}
    for r in ok:
        groups.setdefault(tuple(str(r.get(PARAM_PREFIX + k)) for k in others), []).append(r)
    if len(groups) > MAX_LINES:
        groups = {("all settings of " + ", ".join(others) + " pooled",): ok}
    ys_all = []
    for gi, (label, grp) in enumerate(sorted(groups.items(), key=lambda kv: [_sort_key(v) for v in kv[0]])):
        color = f"C{gi % 10}"
        xs = np.array([xpos[id(r)] for r in grp])
        ys = np.array([np.nan if _number(r.get(metric)) is None else _number(r.get(metric)) for r in grp])
        ys_all.extend(ys[np.isfinite(ys)])
        n_na = int(np.sum(~np.isfinite(ys)))
        pooled = len(label) == 1 and label[0].endswith(" pooled")
        if pooled:
            name = label[0]
        elif len(groups) > 1:
            name = ", ".join(f"{k}={v}" for k, v in zip(others, label, strict=True))
        else:
            name = ""
        if n_na:
            name = f"{name} ({n_na} n/a)".strip()
        ax.plot(xs, ys, "o", ms=3.5, alpha=0.45, color=color, label=None)
        if grid_field or field == "seed":
            ux = np.unique(xs)
            stats = [ys[(xs == u) & np.isfinite(ys)] for u in ux]
            keep = [i for i, s in enumerate(stats) if s.size]
            if keep and field != "seed":
                mean = np.array([stats[i].mean() for i in keep])
                lo = np.array([stats[i].min() for i in keep])
                hi = np.array([stats[i].max() for i in keep])
                ax.plot(ux[keep], mean, "-", color=color, lw=1.6, label=name or "mean over seeds")
                if any(stats[i].size > 1 for i in keep):
                    ax.fill_between(ux[keep], lo, hi, color=color, alpha=0.15, lw=0)
            elif name:
                ax.plot([], [], "o", color=color, label=name)
        elif name:
            ax.plot([], [], "o", color=color, label=name)
    if failed:
        ax.plot([xpos[id(r)] for r in failed], [0.0] * len(failed), "x", color="red", ms=7,
                transform=ax.get_xaxis_transform(), clip_on=False, label=f"failed ({len(failed)})")  # fmt: skip
    if _log_scale(np.array(ys_all, dtype=float)):
        ax.set_yscale("log")
    if cats is not None:
        ax.set_xticks(range(len(cats)), cats, rotation=20)
    ax.set_xlabel(field)
    ax.set_ylabel(metric, fontsize=8)
    ax.grid(True, alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)


def sweep_figures(rows: list[dict], spec: SweepSpec, directory: Path, metrics=()) -> list[Path]:
    """One PNG per varied field (``sweep_FIELD.png``), a panel per metric; ``sweep_seed.png`` when
    only seeds vary. Returns the paths written."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    ms = chosen_metrics(rows, metrics)
    if not ms:
        return []
    fields = spec.varied or ["seed"]
    n_ok = sum(r["status"] == "ok" for r in rows)
    paths = []
    for f in fields:
        ncol = min(3, len(ms))
        nrow = math.ceil(len(ms) / ncol)
        fig, axes = plt.subplots(nrow, ncol, figsize=(4.6 * ncol, 3.4 * nrow), squeeze=False)
        for ax, m in zip(axes.flat, ms, strict=False):
            metric_panel(ax, rows, f, m, spec)
        for ax in list(axes.flat)[len(ms) :]:
            ax.set_visible(False)
        seeds = len(spec.seeds) or 1
        fig.suptitle(
            f"{Path(spec.scenario).stem}: sweep of {f} ({len(rows)} runs, {seeds} seed(s) each setting, "
            f"{len(rows) - n_ok} failed)" + (", with --benchmark" if spec.benchmark else ""),
            fontsize=10,
        )
        fig.tight_layout()
        p = directory / f"sweep_{f.replace('.', '_')}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    return paths
