"""Figures of the calibration (docs/calibration.md; paper §4.4): detected ChArUco corners with their
reprojections, silhouettes before / after registration, and the laser drift estimated against the truth.
Matplotlib, Agg backend; every function writes one PNG and returns its path."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..constants import CHANNELS


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def corners_figure(image: np.ndarray, detection, intrinsics, out: Path) -> Path:
    """The board image with its detected corners (circles) and their reprojections under the calibration
    (crosses, residuals x 20)."""
    from .intrinsics import reprojection_errors

    plt = _plt()
    res, proj = reprojection_errors(intrinsics, detection)
    fig, ax = plt.subplots(figsize=(6.4, 4.8 * image.shape[0] / image.shape[1] + 0.4), dpi=110)
    ax.imshow(image, cmap="gray", vmin=0, vmax=255)
    p = detection.image_points
    ax.scatter(p[:, 0], p[:, 1], s=28, facecolors="none", edgecolors="lime", linewidths=1.0, label="detected corners")
    ax.scatter(proj[:, 0], proj[:, 1], s=14, marker="+", color="red", linewidths=0.8, label="reprojected")
    ax.quiver(proj[:, 0], proj[:, 1], res[:, 0] * 20, res[:, 1] * 20, color="yellow", angles="xy", scale_units="xy",
              scale=1, width=0.003, label="residual x 20")
    rms = float(np.sqrt(np.mean(np.sum(res ** 2, axis=1))))
    ax.set_title(f"{detection.name}: {len(p)} ChArUco corners, reprojection RMS {rms:.3f} px", fontsize=9)
    ax.legend(loc="lower right", fontsize=7)
    ax.set_axis_off()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, bbox_inches="tight")
    plt.close(fig)
    return out


def silhouette_figure(lit: np.ndarray, mask: np.ndarray, before: np.ndarray, after: np.ndarray, out: Path,
                      title: str = "") -> Path:
    """Two panels: the lit image with the rendered silhouette outline of the initial pose (left) and of the
    registered pose (right); outlines are the 0.5 contour of the coverage, the image silhouette in cyan."""
    plt = _plt()
    y = lit.mean(axis=2) if lit.ndim == 3 else lit
    fig, axs = plt.subplots(1, 2, figsize=(8.0, 3.4), dpi=120)
    for ax, cov, name in ((axs[0], before, "initial pose"), (axs[1], after, "registered")):
        ax.imshow(y, cmap="gray", vmin=0, vmax=max(float(np.percentile(y, 99.5)), 1e-12))
        ax.contour(mask.astype(float), [0.5], colors="cyan", linewidths=0.8)
        ax.contour(cov, [0.5], colors="red", linewidths=0.8)
        xor = int(np.logical_xor(cov > 0.5, mask).sum())
        ax.set_title(f"{name}: {xor} px differ", fontsize=9)
        ax.set_axis_off()
    if title:
        fig.suptitle(title, fontsize=9)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, bbox_inches="tight")
    plt.close(fig)
    return out


def drift_figure(estimate, truth_curves, out: Path, t_max: float | None = None) -> Path:
    """The relative laser power per colour: the estimate at its reference times (dots) and, with
    ``truth_curves`` (the virtual rig's), the true curve in the same gauge (line)."""
    plt = _plt()
    colors = {"r": "tab:red", "g": "tab:green", "b": "tab:blue"}
    fig, ax = plt.subplots(figsize=(7.0, 3.2), dpi=120)
    for c, name in enumerate(CHANNELS):
        t, f = estimate.t_s[c], estimate.factor[c]
        ax.plot(t, 100 * (f - 1), ".", ms=3, color=colors[name], label=f"{name}: estimated (reference spot)")
        if truth_curves is not None:
            tt = np.linspace(0.0, float(t_max or t.max()), 800)
            true = truth_curves[c](tt) / truth_curves[c](t[:1])
            ax.plot(tt, 100 * (true - 1), "-", lw=0.8, color=colors[name], alpha=0.6, label=f"{name}: true")
    ax.set_xlabel("acquisition time (s)")
    ax.set_ylabel("laser power change (%)")
    ax.set_title("laser drift, relative to each laser's first reference (the white balance)", fontsize=9)
    ax.legend(fontsize=6, ncol=3, loc="best")
    ax.grid(alpha=0.3)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, bbox_inches="tight")
    plt.close(fig)
    return out
