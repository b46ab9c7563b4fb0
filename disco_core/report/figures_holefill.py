"""PNG figures of §6.2's hole filling: what accuracy costs in time, and one column of F (Figure 4).

:func:`write_holefill_figures` draws the rows of
:func:`~disco_core.process.holefill_bench.bench_holefill` (and, given a
:class:`~disco_core.process.holefill_bench.ColumnCase`, one column of F):

- ``holefill_tradeoff.png`` — log-RMSE of the filled entries (against the material field's truth)
  over seconds, log time axis, one panel per case (``realistic``: the demo cow's rig mask, whole
  :func:`~disco_core.process.holefill.fill_holes`; ``contiguous_hole``: one large hole, the column
  filter alone). The paper's explicit iteration is a line through its iteration counts (labelled),
  the direct solve of its steady state a star, the column-mean baseline a dashed line. Marked: the
  paper's scheme (the explicit iteration; the paper gives no iteration count, the mark sits on
  ``FillOptions().iterations`` when it was run, else on the largest count) and this project's
  default (the direct solve). The rows also go to ``holefill_tradeoff.json``.
- ``holefill_column.png`` — the paper's Figure 4 with the truth beside it: column k drawn on the
  mesh from a camera on vertex k's normal (log10 of the channel mean, Gouraud-interpolated; missing
  rows red; star: the point of incidence) before filling, after filling and the truth, the error
  ``log10(after / truth)``, and the column over the distance to x_k (observed, filled and true
  entries). Values are floored at ``LOG_FLOOR_REL`` times the column's true peak, as in the
  benchmark's log-RMSE (nothing below it is measurable).

matplotlib with the Agg backend (selected inside the functions); files are written atomically and
stored as palette PNGs when that keeps them under :data:`MAX_PNG_BYTES`.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..fsutil import atomic_write_json
from ..render.image import pixel_hits
from .figures import MISSING_RGB, _column_rgb, column_camera, save_figure

#: each figure's PNG stays below this size (docs/figures)
MAX_PNG_BYTES = 200_000
DPI = 100
CASE_TITLES = {"realistic": "realistic mask (demo cow, whole fill_holes)",
               "contiguous_hole": "one contiguous hole (48 columns, column filter only)"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def figure_tradeoff(path: str | Path, rows: list[dict], default_iterations: int | None = None) -> Path:
    """``holefill_tradeoff.png`` from bench rows (see the module docstring)."""
    from ..process.holefill import FillOptions

    plt = _plt()
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    its_default = FillOptions().iterations if default_iterations is None else int(default_iterations)
    cases = [c for c in CASE_TITLES if any(r["case"] == c for r in rows)]
    cases += sorted({r["case"] for r in rows} - set(cases))
    fig, axes = plt.subplots(1, max(len(cases), 1), figsize=(5.2 * max(len(cases), 1), 4.0), squeeze=False)
    for ax, case in zip(axes[0], cases):
        rs = [r for r in rows if r["case"] == case]
        ex = sorted((r for r in rs if r["solver"] == "explicit"), key=lambda r: r["iterations"])
        di = [r for r in rs if r["solver"] == "direct"]
        base = [r for r in rs if r["solver"] == "column_mean"]
        secs = [max(float(r["seconds"]), 1e-3) for r in ex + di]
        if ex:
            x = [max(float(r["seconds"]), 1e-3) for r in ex]
            y = [float(r["log_rmse_filled"]) for r in ex]
            ax.plot(x, y, "o-", color="#3b75af", label="explicit iteration: the paper's choice (§6.2)")
            for r, xi, yi in zip(ex, x, y):
                ax.annotate(f"{r['iterations']} it.", (xi, yi), textcoords="offset points", xytext=(5, 5),
                            fontsize=8, color="#3b75af")
            mark = next((r for r in ex if r["iterations"] == its_default), None)
            if mark is not None:
                ax.plot(max(float(mark["seconds"]), 1e-3), float(mark["log_rmse_filled"]), "s", ms=13, mfc="none",
                        mec="#3b75af", mew=1.8, label=f"FillOptions(solver='explicit') default ({its_default} it.)")
        for r in di:
            ax.plot(max(float(r["seconds"]), 1e-3), float(r["log_rmse_filled"]), "*", ms=16, color="#d62728",
                    mec="black", label="direct solve of its steady state (default)")
        for r in base:
            ax.axhline(float(r["log_rmse_filled"]), ls="--", color="0.5", label="column mean (baseline)")
        ax.set_xscale("log")
        ax.xaxis.set_major_locator(LogLocator(base=10.0, subs=(1.0, 2.0, 5.0)))
        ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.xaxis.set_minor_formatter(NullFormatter())
        if secs:
            lo, hi = min(secs), max(secs)
            ax.set_xlim(lo / 2.0, hi * 2.0)
        top = max([float(r["log_rmse_filled"]) for r in rs] + [0.1])
        ax.set_ylim(0.0, 1.45 * top)  # room for the legend above the baseline
        ax.set_xlabel("seconds (this machine)")
        ax.set_ylabel("log-RMSE of filled entries (ln units)")
        ax.set_title(CASE_TITLES.get(case, case), fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8, loc="upper right", framealpha=0.9)
    fig.suptitle("Hole filling (§6.2): what accuracy costs in time", fontsize=11)
    fig.tight_layout()
    return save_figure(fig, path, DPI, MAX_PNG_BYTES)


def _crop(hit: np.ndarray, H: int, W: int, margin: int = 6) -> tuple[slice, slice]:
    """Rows and columns of the image around the object's pixels (a common crop for every panel)."""
    m = hit.reshape(H, W)
    if not m.any():
        return slice(0, H), slice(0, W)
    r, c = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
    return (slice(max(r[0] - margin, 0), min(r[-1] + margin + 1, H)),
            slice(max(c[0] - margin, 0), min(c[-1] + margin + 1, W)))


def figure_column_truth(path: str | Path, case, size: int = 260, floor_rel: float | None = None) -> Path:
    """``holefill_column.png`` for a :class:`~disco_core.process.holefill_bench.ColumnCase`.

    Values are floored at ``floor_rel`` (default ``LOG_FLOOR_REL``) times the true column's peak, the
    level below which nothing is measurable (as in the benchmark's log-RMSE)."""
    from ..constants import LOG_FLOOR_REL

    plt = _plt()
    mesh, k = case.mesh, int(case.k)
    cam = column_camera(mesh, k, size=size)
    hit, face, _, bary, _ = pixel_hits(mesh, cam)
    H, W = cam.height, cam.width
    rs, cs = _crop(hit, H, W)
    missing = np.asarray(case.missing, bool)
    truth = np.asarray(case.truth, float).mean(axis=-1)
    fl = (LOG_FLOOR_REL if floor_rel is None else float(floor_rel)) * max(float(truth.max()), 1e-300)
    lg = lambda F: np.log10(np.maximum(np.asarray(F, float).mean(axis=-1), fl))
    la, lt, lb = lg(case.after), lg(case.truth), lg(case.before)
    vmax = float(max(la.max(), lt.max()))
    vmin = float(np.log10(fl))
    cmap = plt.get_cmap("viridis")
    none = np.zeros_like(missing)
    err = la - lt
    e_lim = 1.0
    ecm = plt.get_cmap("RdBu_r")
    panels = [(_column_rgb(mesh, np.where(missing, vmin, lb), missing, hit, face, bary, vmin, vmax, cmap),
               f"before ({int(missing.sum())}/{len(missing)} missing: red)"),
              (_column_rgb(mesh, la, none, hit, face, bary, vmin, vmax, cmap), f"after ({case.solver} solve)"),
              (_column_rgb(mesh, lt, none, hit, face, bary, vmin, vmax, cmap), "truth"),
              (_column_rgb(mesh, np.clip(err, -e_lim, e_lim), none, hit, face, bary, -e_lim, e_lim, ecm),
               "log10(after / truth), decades")]
    uv, depth = cam.project(mesh.vertices[k][None])
    fig = plt.figure(figsize=(16.5, 3.7))
    gs = fig.add_gridspec(1, 9, width_ratios=[1, 1, 1, 0.05, 0.3, 1, 0.05, 0.45, 1.7], wspace=0.12)
    slots = [0, 1, 2, 5]
    for (img, name), slot in zip(panels, slots):
        ax = fig.add_subplot(gs[0, slot])
        ax.imshow(img.reshape(H, W, 3)[rs, cs])
        if depth[0] > 0:
            ax.plot(uv[0, 0] - cs.start, uv[0, 1] - rs.start, marker="*", ms=12, mfc="white", mec="black")
        ax.set_title(name, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.colorbar(plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(vmin, vmax)), cax=fig.add_subplot(gs[0, 3]),
                 label="log10 F (mm^-2)")
    fig.colorbar(plt.cm.ScalarMappable(cmap=ecm, norm=plt.Normalize(-e_lim, e_lim)), cax=fig.add_subplot(gs[0, 6]))
    ax = fig.add_subplot(gs[0, 8])
    d = np.linalg.norm(mesh.vertices - mesh.vertices[k], axis=1)
    ax.plot(d[~missing], lb[~missing], ".", ms=2.5, color="#3b75af", label="observed")
    ax.plot(d[missing], la[missing], ".", ms=2.5, color="#ef8636", label="filled")
    ax.plot(d[missing], lt[missing], ".", ms=1.2, color="black", alpha=0.6, label="truth (missing rows)")
    ax.set_ylim(vmin - 0.3, vmax + 0.3)
    ax.set_xlabel("distance to x_k (mm)")
    ax.set_ylabel("log10 F (mm^-2)")
    ax.set_title("the column over distance", fontsize=9)
    ax.legend(fontsize=8, markerscale=4)
    ax.grid(True, alpha=0.3)
    rms = float(np.sqrt(np.mean((np.log(10.0) * err[missing]) ** 2))) if missing.any() else 0.0
    fig.suptitle(f"F column of vertex {k} (light in at the star) before and after hole filling; log-RMSE of the "
                 f"filled rows {rms:.2f} ln units (floor {LOG_FLOOR_REL if floor_rel is None else floor_rel:g} "
                 "x peak)", fontsize=10)
    return save_figure(fig, path, DPI, MAX_PNG_BYTES)


def write_holefill_figures(rows: list[dict], out_dir: str | Path, column=None) -> list[Path]:
    """Write ``holefill_tradeoff.png`` (+ ``.json``) from the bench ``rows`` and, when ``column`` (a
    :class:`~disco_core.process.holefill_bench.ColumnCase`) is given, ``holefill_column.png`` into
    ``out_dir``. Returns the PNG paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [figure_tradeoff(out / "holefill_tradeoff.png", rows)]
    atomic_write_json(out / "holefill_tradeoff.json", {"rows": rows})
    if column is not None:
        paths.append(figure_column_truth(out / "holefill_column.png", column))
    return paths


__all__ = ["write_holefill_figures", "figure_tradeoff", "figure_column_truth", "MAX_PNG_BYTES", "MISSING_RGB"]
