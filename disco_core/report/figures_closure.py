"""The closure figure (``diagnostics/closure.png``, :mod:`disco_core.process.closure`): how well a model
re-renders its own accepted laser frames (DESIGN.md "Ground truth and honesty"; paper §3.2, §8).

Top row: the ratio model / measured per frame and colour (the full model; the global term alone in
grey; log axis, frames beyond it as triangles on its edge), with the frame noise's ±1 sigma around 1 shaded; the ratio per distance band from the spot
(median and interquartile range per colour). Bottom row: one example frame — measured | model (the same
log scale, frame units) | their ratio on the compared pixels (log2 scale, ±0.5 = ±41 %). matplotlib Agg;
written atomically (:func:`~.figures.save_figure`).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..constants import CHANNELS
from .figures import save_figure

_COLORS = {"r": "#c0392b", "g": "#27ae60", "b": "#2e6fd0"}
#: the per-frame panel's axis spans [1 / CLIP, CLIP]
CLIP = 2.2


def closure_figure(path: str | Path, result, title: str | None = None) -> Path:
    """Write the closure figure of a :class:`~disco_core.process.closure.ClosureResult`; returns ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    T, st = np.asarray(result.frames, np.float64), result.stats
    C = {c: i for i, c in enumerate(result.columns)}
    valid = T[:, C["valid"]] > 0
    color = T[:, C["color"]].astype(np.int64)
    names = st["band_names"]
    fig = plt.figure(figsize=(13.5, 7.6), layout="constrained")
    gs = fig.add_gridspec(2, 3)
    ax0, ax1 = fig.add_subplot(gs[0, :2]), fig.add_subplot(gs[0, 2])
    rng = np.random.default_rng(0)
    lo, hi = 1.0 / CLIP, CLIP
    for ci, c in enumerate(CHANNELS):
        m = valid & (color == ci)
        x = ci + rng.uniform(-0.28, 0.28, int(m.sum()))
        for y, dx, kw in ((T[m, C["ratio_global"]], 0.04, dict(s=9, color="0.65", zorder=1)),
                          (T[m, C["ratio"]], 0.0, dict(s=12, color=_COLORS[c], zorder=2))):
            inside = (y >= lo) & (y <= hi)  # frames beyond the axis drawn as triangles on its edge
            ax0.scatter(x[inside] + dx, y[inside], **kw)
            for side, mk in ((y > hi, "^"), (y < lo, "v")):
                ax0.scatter(x[side] + dx, np.where(y[side] > hi, hi, lo), marker=mk, **kw)
        ax0.scatter([], [], s=12, color=_COLORS[c], label=f"{c}: full model")
        sig = st["noise"]["sigma"].get(c)
        if sig:
            ax0.fill_between([ci - 0.4, ci + 0.4], 1 - sig, 1 + sig, color=_COLORS[c], alpha=0.18, lw=0)
        med = st["ratio"][c]["median"]
        if med is not None:
            ax0.plot([ci - 0.4, ci + 0.4], [med, med], color="k", lw=1.5)
            ax0.annotate(f"{med:.3f}", (ci + 0.42, med), fontsize=8, va="center")
    ax0.scatter([], [], s=9, color="0.65", label="global term alone")
    ax0.axhline(1.0, color="k", lw=0.6, ls=":")
    ax0.set_yscale("log")
    ax0.set_ylim(lo / 1.05, hi * 1.05)
    ticks = [0.5, 0.67, 0.8, 0.9, 1.0, 1.1, 1.25, 1.5, 2.0]
    ax0.set_yticks(ticks, [f"{t:g}" for t in ticks])
    ax0.minorticks_off()
    ax0.set_xticks(range(3), [f"{c} ({st['ratio'][c]['n_frames']} frames)" for c in CHANNELS])
    ax0.set_ylabel("model / measured (total over the compared pixels)")
    ax0.set_title(f"closure: {st['frames']} re-rendered frames (triangles: beyond the axis); shaded: ±1 sigma of "
                  "the frame noise", fontsize=10)
    ax0.legend(fontsize=7, loc="best")
    w = 0.25
    for ci, c in enumerate(CHANNELS):
        for k, n in enumerate(names):
            q = st["bands"][n][c]
            if q["median"] is None:
                continue
            x = k + (ci - 1) * w
            ax1.plot([x, x], [q["q25"], q["q75"]], color=_COLORS[c], lw=4, alpha=0.6)
            ax1.plot([x], [q["median"]], "o", color=_COLORS[c], ms=4)
    ax1.axhline(1.0, color="k", lw=0.6, ls=":")
    ax1.set_yscale("log")
    lo1, hi1 = ax1.get_ylim()
    ticks = [t for t in (0.25, 0.33, 0.5, 0.67, 0.8, 1.0, 1.25, 1.5, 2.0, 3.0, 4.0, 6.0, 10.0) if lo1 <= t <= hi1]
    ax1.set_yticks(ticks, [f"{t:g}" for t in ticks])
    ax1.minorticks_off()
    ax1.set_xticks(range(len(names)), [f"{n} mm" for n in names], fontsize=8)
    ax1.set_ylabel("model / measured in the band")
    ax1.set_title("by distance from the spot: median, IQR", fontsize=10)
    ex = result.example
    if ex is not None:
        axm, axp, axr = (fig.add_subplot(gs[1, i]) for i in range(3))
        used = np.asarray(ex["used"], bool)
        meas, mod = np.asarray(ex["measured"], np.float64), np.asarray(ex["model"], np.float64)
        pos = np.concatenate([meas[used & (meas > 0)], mod[used & (mod > 0)]])
        hi = float(np.percentile(pos, 99.5)) if pos.size else 1.0
        lo = hi * 1e-5
        for a, im, label in ((axm, meas, "measured"), (axp, mod, "model")):
            a.imshow(np.log10(np.clip(im, lo, hi)), cmap="magma", vmin=np.log10(lo), vmax=np.log10(hi))
            a.set_title(f"{label} (log10, 5 decades)", fontsize=9)
        both = used & (meas > 0) & (mod > 0)
        ratio = np.where(both, np.log2(np.maximum(mod, 1e-30) / np.maximum(meas, 1e-30)), np.nan)
        rim = axr.imshow(np.ma.masked_invalid(ratio), cmap="RdBu_r", vmin=-0.5, vmax=0.5)
        fig.colorbar(rim, ax=axr, fraction=0.046, pad=0.02, label="log2(model / measured)")
        axr.set_title(f"view {ex['view']}, {CHANNELS[ex['color']]} laser {ex['laser']}: ratio {ex['ratio']:.3f}",
                      fontsize=9)
        for a in (axm, axp, axr):
            a.set_xticks([])
            a.set_yticks([])
    fig.suptitle(title or st.get("summary", "closure"), fontsize=9)
    return save_figure(fig, path)


__all__ = ["closure_figure"]
