"""PNG figures of the evaluation (DESIGN.md "Figures beat prose"; paper Figure 4 and Figure 5).

- :func:`figure_relight` — ground truth, model and their relative error (with a colour bar) under
  one held-out light, from the held-out camera;
- :func:`figure_column` — the paper's Figure 4: one column of F (the response to light entering at
  one vertex) before and after hole filling, drawn on the mesh (log10 of the channel mean,
  Gouraud-interpolated per pixel), missing entries in red, the point of incidence marked.

matplotlib with the Agg backend only (selected inside each function: importing this module never
touches a display). Files are written atomically.
"""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from ..constants import EPS_DIV
from ..fsutil import atomic_write_bytes
from ..geometry.frames import Camera, intrinsics, look_at
from ..geometry.mesh import Mesh
from ..render.image import exposure_for, pixel_hits, tonemap

#: missing entries in Figure 4
MISSING_RGB = (0.85, 0.1, 0.1)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: str | Path, dpi: int = 110, max_bytes: int | None = None) -> Path:
    """Render a matplotlib figure to PNG bytes and write them atomically; closes the figure. Over
    ``max_bytes`` (None: no limit) the PNG is re-encoded with a 256-colour palette."""
    plt = _plt()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    data = buf.getvalue()
    if max_bytes is not None and len(data) > max_bytes:
        from PIL import Image

        img = Image.open(io.BytesIO(data)).convert("RGB").quantize(colors=256)
        buf = io.BytesIO()
        img.save(buf, format="PNG", optimize=True)
        data = buf.getvalue()
    atomic_write_bytes(path, data)
    return Path(path)


def relative_error_map(model, truth, mask, floor_rel: float = 1e-2) -> np.ndarray:
    """``(H, W) float64`` signed ``(model - truth) / truth`` of the channel means over ``mask``
    (0 outside); the denominator is floored at ``floor_rel`` x the truth's peak."""
    m = np.asarray(model, float).mean(axis=-1)
    t = np.asarray(truth, float).mean(axis=-1)
    mask = np.asarray(mask, bool)
    peak = float(t[mask].max()) if mask.any() else 0.0
    den = np.maximum(t, max(floor_rel * peak, EPS_DIV))
    return np.where(mask, (m - t) / den, 0.0)


def figure_relight(path: str | Path, truth, model, mask, title: str = "") -> Path:
    """Three panels: truth, model (same exposure, set by the truth) and the relative error map."""
    plt = _plt()
    mask = np.asarray(mask, bool)
    ex = exposure_for(truth, mask)
    t8, _ = tonemap(truth, mask, ex)
    m8, _ = tonemap(model, mask, ex)
    rel = relative_error_map(model, truth, mask)
    v = float(np.clip(np.percentile(np.abs(rel[mask]), 99) if mask.any() else 0.05, 0.05, 1.0))
    fig, ax = plt.subplots(1, 3, figsize=(11, 3.8))
    ax[0].imshow(t8)
    ax[0].set_title("ground truth")
    ax[1].imshow(m8)
    ax[1].set_title("model (same exposure)")
    im = ax[2].imshow(np.ma.masked_array(rel, ~mask), cmap="RdBu_r", vmin=-v, vmax=v)
    ax[2].set_title("(model - truth) / truth")
    fig.colorbar(im, ax=ax[2], fraction=0.046, pad=0.04)
    for a in ax:
        a.set_xticks([])
        a.set_yticks([])
    if title:
        fig.suptitle(title)
    return save_figure(fig, path)


def column_camera(mesh: Mesh, k: int, size: int = 240, fov_deg: float = 35.0) -> Camera:
    """A camera on vertex ``k``'s normal, looking at it, far enough to see the whole object."""
    x = mesh.vertices[k]
    n = mesh.vertex_normals[k]
    c = 0.5 * (mesh.vertices.max(0) + mesh.vertices.min(0))
    radius = float(np.linalg.norm(mesh.vertices - c, axis=1).max())  # bounding sphere about the box centre
    dist = 1.1 * (radius + 0.5 * float(np.linalg.norm(x - c))) / np.tan(0.5 * np.radians(fov_deg))
    eye = x + n * dist
    R, t = look_at(eye, x)
    return Camera(intrinsics(size, size, fov_deg), R, t, size, size)


def _column_rgb(mesh: Mesh, values, missing, hit, face, bary, vmin: float, vmax: float, cmap):
    """Per-pixel RGB of a log column: Gouraud-interpolated log10 values, red where the nearest
    vertex of the hit face is missing."""
    rgb = np.ones((hit.shape[0], 3))
    idx = np.flatnonzero(hit)
    fv = mesh.faces[face[idx]]
    b = bary[idx]
    val = np.einsum("hj,hj->h", b, values[fv])
    rgb[idx] = cmap(np.clip((val - vmin) / max(vmax - vmin, 1e-12), 0, 1))[:, :3]
    nearest = fv[np.arange(len(idx)), np.argmax(b, axis=1)]
    rgb[idx[missing[nearest]]] = MISSING_RGB
    return rgb


def figure_column(path: str | Path, mesh: Mesh, before, after, missing, k: int, camera: Camera | None = None,
                  title: str = "") -> Path:
    """Figure 4: column ``k`` of F before (``before (N, 3)``, ``missing (N,) bool``) and after
    (``after (N, 3)``) hole filling, log10 of the channel mean in mm^-2, the incidence point marked."""
    plt = _plt()
    cam = column_camera(mesh, k) if camera is None else camera
    hit, face, _, bary, _ = pixel_hits(mesh, cam)
    missing = np.asarray(missing, bool)
    lb = np.log10(np.maximum(np.asarray(before, float).mean(axis=-1), 1e-12))
    la = np.log10(np.maximum(np.asarray(after, float).mean(axis=-1), 1e-12))
    good = la[np.isfinite(la)]
    vmax = float(good.max()) if good.size else 0.0
    vmin = max(float(np.percentile(good, 1)) if good.size else vmax - 4.0, vmax - 6.0)
    cmap = plt.get_cmap("viridis")
    H, W = cam.height, cam.width
    img_b = _column_rgb(mesh, np.where(missing, vmin, lb), missing, hit, face, bary, vmin, vmax, cmap)
    img_a = _column_rgb(mesh, la, np.zeros_like(missing), hit, face, bary, vmin, vmax, cmap)
    uv, depth = cam.project(mesh.vertices[k][None])
    fig, ax = plt.subplots(1, 2, figsize=(8.6, 4.2))
    for a, img, name in ((ax[0], img_b, f"before filling ({int(missing.sum())} of {len(missing)} missing, red)"),
                         (ax[1], img_a, "after filling")):
        a.imshow(img.reshape(H, W, 3))
        if depth[0] > 0:
            a.plot(uv[0, 0], uv[0, 1], marker="*", ms=13, mfc="white", mec="black")
        a.set_title(name, fontsize=9)
        a.set_xticks([])
        a.set_yticks([])
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(vmin, vmax))
    fig.colorbar(sm, ax=ax, fraction=0.03, pad=0.02, label="log10 F (mm^-2)")
    fig.suptitle(title or f"F column of vertex {k} (star: point of incidence)")
    return save_figure(fig, path)


__all__ = ["save_figure", "relative_error_map", "figure_relight", "column_camera", "figure_column", "MISSING_RGB"]


def figure_terms(path: str | Path, model, light, camera: Camera, truth=None, fresnel: bool = True,
                 title: str = "") -> Path:
    """The paper's Figures 10 and 11 for one light: the local term alone, the global term alone, both
    together (and the ground truth ``truth (H, W, 3)`` when given), all at the combined image's exposure.
    The global panel is the global term *alone* (full F, as ``relight_full(terms=("global",))``), not the
    far part the combined image adds to the local term. ``model``: a Model with a local term."""
    from ..render.image import render_model_image
    from ..render.relight import relight_full

    panels = []
    for terms, name in ((("local",), "local term"), (("global",), "global term"), (("local", "global"), "combined")):
        img, mask = render_model_image(model, relight_full(model, [light], terms=terms, fresnel=fresnel), camera, fresnel)
        panels.append((name, img[0] if img.ndim == 4 else img, mask))
    if truth is not None:
        panels.append(("ground truth", np.asarray(truth), panels[-1][2]))
    _, ex = tonemap(panels[2][1], panels[2][2])
    plt = _plt()
    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 3.0))
    for ax, (name, img, mask) in zip(axes, panels):
        ax.imshow(tonemap(img, mask, exposure=ex)[0])
        ax.set_title(name, fontsize=10)
        ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=10)
    return save_figure(fig, path)
