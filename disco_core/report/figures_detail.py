"""The recovered detail texture T_rho drawn as the paper's Figure 7 (right): "color coded version of the green
channel: blue areas become darker, red areas become brighter, green areas remain unchanged" (§6.3).

The atlas image of ``ln T_rho`` (green channel by default) on a blue-green-red map centred at 1, the range
symmetric in log (``±ln 2`` unless given); texels outside the charts and their gutters are white. A second
panel shows the histogram of ``T_rho`` over the chart texels. matplotlib Agg; written atomically.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .figures import save_figure

DPI = 100


def detail_figure(path: str | Path, atlas, T_rho: np.ndarray, channel: int = 1, log_range: float = float(np.log(2.0)),
                  title: str | None = None) -> Path:
    """Write the colour-coded detail texture ``T_rho (S, S, 3)`` of ``atlas`` as PNG; returns ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    T = np.asarray(T_rho, np.float64)[..., channel]
    chart = np.asarray(atlas.chart_texel, bool)
    lg = np.log(np.clip(T, 1e-6, 1e6))
    img = np.ma.masked_where(~chart, lg)
    cmap = matplotlib.colormaps["jet"].with_extremes(bad="white")
    fig, ax = plt.subplots(1, 2, figsize=(11, 5), gridspec_kw={"width_ratios": [1.25, 1]}, layout="constrained")
    im = ax[0].imshow(img, cmap=cmap, vmin=-log_range, vmax=log_range, interpolation="nearest", origin="upper")
    ax[0].set_title(f"T_rho, channel {'RGB'[channel]}: blue darker, red brighter")
    ax[0].set_xticks([])
    ax[0].set_yticks([])
    cb = fig.colorbar(im, ax=ax[0], fraction=0.046, pad=0.04)
    ticks = np.linspace(-log_range, log_range, 5)
    cb.set_ticks(ticks)
    cb.set_ticklabels([f"{np.exp(t):.2f}" for t in ticks])
    vals = T[chart]
    ax[1].hist(np.log(np.clip(vals, 1e-6, 1e6)), bins=80, color="tab:green")
    ax[1].set_xlabel("ln T_rho (chart texels)")
    ax[1].set_ylabel("texels")
    q = np.percentile(vals, [5, 50, 95]) if vals.size else np.ones(3)
    ax[1].set_title(f"5/50/95 %: {q[0]:.2f} / {q[1]:.2f} / {q[2]:.2f}")
    if title:
        fig.suptitle(title, fontsize=10)
    return save_figure(fig, path, DPI)
