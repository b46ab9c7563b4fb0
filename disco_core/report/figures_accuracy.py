"""The accuracy-versus-time plot of ``disco bench accuracy`` with its Pareto fronts.

:func:`figure_pareto` draws the rows of :func:`~disco_core.report.accuracy_bench.run_accuracy_bench`:
mean relative RMSE against the ground truth (held-out lights and cameras) over processing CPU time
(left; robust to other jobs on a shared machine), over relighting time per frame (middle) and over
the model's size on disk (right). Each point is labelled ``dimension=value`` and coloured by its
dimension; the Pareto front of each panel (no other point both cheaper and more accurate,
:func:`~disco_core.report.accuracy_bench.pareto_front`) is the staircase through the ringed points.
An axis is logarithmic when its values span more than :data:`LOG_SPAN_X` (times) or
:data:`LOG_SPAN_Y` (errors); overlapping labels move up or down. matplotlib, Agg backend; written
atomically (palette PNG when large, :func:`~disco_core.report.figures.save_figure`).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .figures import _plt, save_figure
from .figures_holefill import DPI, MAX_PNG_BYTES

#: colour per dimension (others: grey)
COLORS = {"base": "black", "vertices": "tab:blue", "views": "tab:orange", "kernel": "tab:green",
          "detail": "tab:brown", "atlas": "tab:cyan", "f_dtype": "tab:purple", "hole_fill": "tab:red"}
#: an axis turns logarithmic when its values span more than this factor (times; errors)
LOG_SPAN_X, LOG_SPAN_Y = 5.0, 2.0
#: label height in axes units
LABEL_STEP = 0.04
PANELS = (("process_cpu_s", "pareto_process", "processing time (CPU s)"),
          ("relight_ms_per_frame", "pareto_relight", "relighting time per frame (ms)"),
          ("model_mb", "pareto_size", "model size on disk (MB)"))


def _staircase(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The front's step line: from each front point (sorted by x) right to the next, then down."""
    o = np.argsort(x, kind="stable")
    x, y = x[o], y[o]
    xs, ys = [x[0]], [y[0]]
    for i in range(1, len(x)):
        xs += [x[i], x[i]]
        ys += [ys[-1], y[i]]
    return np.asarray(xs), np.asarray(ys)


def _labels(ax, x, y, ok, texts) -> None:
    """Label the points; a label that would sit on one already placed moves up or down (alternating,
    in steps of a line, inside the axes) to the nearest free place."""
    ax.autoscale_view()
    to_axes = ax.transData + ax.transAxes.inverted()
    placed: list[tuple[float, float]] = []
    steps = [0.0] + [sgn * k * LABEL_STEP for k in range(1, 12) for sgn in (1, -1)]
    for i in np.flatnonzero(ok):
        px, py = to_axes.transform((x[i], y[i]))
        free = [d for d in steps if 0.0 <= py + d <= 0.95
                and not any(abs(px - qx) < 0.2 and abs(py + d - qy) < LABEL_STEP for qx, qy in placed)]
        dy = free[0] if free else 0.0
        placed.append((px, py + dy))
        ax.annotate(texts[i], (x[i], y[i]), xytext=(px + 0.012, py + dy + 0.012), textcoords="axes fraction",
                    fontsize=7, arrowprops=dict(arrowstyle="-", color="0.6", lw=0.5) if dy else None)


def figure_pareto(path: str | Path, rows: list[dict]) -> Path:
    """Write the error-against-cost PNG of ``rows`` (keys ``dimension``, ``value``, ``process_cpu_s``,
    ``relight_ms_per_frame``, ``model_mb``, ``rel_rmse_mean``; each panel's front from ``pareto_process``
    / ``pareto_relight`` / ``pareto_size`` when present, else computed) to ``path``."""
    from .accuracy_bench import _name, pareto_front

    plt = _plt()
    from matplotlib.ticker import FuncFormatter, LogLocator

    fig, axes = plt.subplots(1, len(PANELS), figsize=(5.2 * len(PANELS), 4.4))
    err = np.array([float(r["rel_rmse_mean"]) for r in rows])
    for ax, (key, front_key, xlabel) in zip(axes, PANELS):
        x = np.array([float(r[key]) for r in rows])
        front = np.array([bool(r[front_key]) for r in rows]) if rows and all(front_key in r for r in rows) \
            else pareto_front(x, err)
        ok = np.isfinite(x) & np.isfinite(err)
        seen = set()
        for i, r in enumerate(rows):
            if ok[i]:
                dim = r["dimension"]
                ax.scatter(x[i], err[i], s=36, color=COLORS.get(dim, "grey"), zorder=3,
                           label=dim if dim not in seen else None)
                seen.add(dim)
        if front.any():
            fx, fy = _staircase(x[front], err[front])
            ax.plot(fx, fy, color="0.35", lw=1.2, ls="--", zorder=2, label="Pareto front")
            ax.scatter(x[front], err[front], s=110, facecolors="none", edgecolors="0.2", lw=1.0, zorder=4)
        for v, axis, set_scale, span in ((x[ok & (x > 0)], ax.xaxis, ax.set_xscale, LOG_SPAN_X),
                                         (err[ok & (err > 0)], ax.yaxis, ax.set_yscale, LOG_SPAN_Y)):
            if v.size > 1 and v.max() > span * v.min():
                set_scale("log")
                axis.set_major_locator(LogLocator(base=10.0, subs=(1.0, 2.0, 5.0)))
                axis.set_major_formatter(FuncFormatter(lambda t, _: f"{t:.3g}"))
                axis.set_minor_formatter(FuncFormatter(lambda t, _: ""))
        ax.set_xlabel(xlabel)
        ax.set_ylabel("relighting error: mean rel. RMSE vs truth")
        ax.grid(True, which="both", alpha=0.3)
        _labels(ax, x, err, ok, [_name(r) for r in rows])
    axes[0].legend(fontsize=7, loc="best")
    fig.suptitle("What accuracy costs (held-out lights and cameras; one dimension varied at a time)",
                 fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path, DPI, MAX_PNG_BYTES)


__all__ = ["figure_pareto", "COLORS"]
