"""PNG figures of a (virtual) capture: what the rig records (paper §3.2, §4; docs/simulation.md).

:func:`write_capture_figures` writes four figures for one capture folder:

- ``sim_frame.png`` — one laser frame of a view, log colour scale with colour bar, the laser spot
  (the central ray's surface hit, projected) marked;
- ``sim_lit.png`` — the fully lit image of the same view (display gamma 2.2);
- ``sim_profile.png`` — the r, g, b frames of that laser position along the image row through the spot
  (log y): the 120 dB range between the quantisation floor and full scale (clipping), the read noise;
- ``sim_coverage.png`` — per view, which mesh vertices the camera sees and which a laser lights, drawn
  as a scatter of the vertices projected orthographically from two fixed viewpoints of the object
  (front and back), plus the union over all views; the counts also go to ``sim_coverage.json``.

Definitions (used by :func:`vertex_coverage`): a vertex is *seen* in a view when it projects inside the
image, faces the camera (vertex normal) and is unoccluded; it is *lit* when a captured laser's central
ray hits one of its faces, i.e. its hat function is non-zero at some laser spot, so the resampling
(§5) gives its column of F a sample. The camera levels (floor, full scale, read noise) come from the
sibling truth folder ``CAPTURE.truth/truth.json`` when it exists (a real capture has none: then the
floor is estimated as the smallest positive frame value and the full-scale line is left out).

matplotlib with the Agg backend, selected inside the function; fixed figure sizes (:data:`FIGURE_PX`)
so that each PNG's pixel size is known; files are written atomically.
"""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from ..capture.dataset import CaptureDataset
from ..constants import CHANNELS
from ..errors import InputError
from ..fsutil import atomic_write_bytes, atomic_write_json, read_json
from ..geometry.raycast import first_hits, visible_from

#: PNG size in pixels (width, height) of each figure: figure size in inches times :data:`DPI`
DPI = 100
FIGURE_IN = {"sim_frame": (5.6, 4.0), "sim_lit": (4.6, 3.8), "sim_profile": (7.0, 4.0)}
FIGURE_PX = {k: (int(round(w * DPI)), int(round(h * DPI))) for k, (w, h) in FIGURE_IN.items()}
#: coverage scatter colours
COVERAGE_COLORS = {"neither": "#c8c8c8", "seen": "#3b75af", "lit": "#ef8636", "both": "#3a9e3e"}
#: the two fixed viewpoints of the coverage scatter: (azimuth, elevation) in degrees, world frame
COVERAGE_VIEWPOINTS = ((-60.0, 25.0), (120.0, 25.0))


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path, colors: int | None = None) -> Path:
    """PNG at :data:`DPI` without tight cropping (the size stays the figure's), written atomically.
    ``colors``: store as a palette PNG of that many colours (scatter plots: ~4x smaller files)."""
    plt = _plt()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    plt.close(fig)
    data = buf.getvalue()
    if colors is not None:
        from PIL import Image

        img = Image.open(io.BytesIO(data)).convert("RGB").quantize(colors=colors)
        buf = io.BytesIO()
        img.save(buf, format="PNG", optimize=True)
        data = buf.getvalue()
    atomic_write_bytes(path, data)
    return path


def coverage_figure_px(n_views: int) -> tuple[int, int]:
    """``(width, height)`` pixels of ``sim_coverage.png`` for ``n_views`` views (+1 panel: the union)."""
    cols, rows = _coverage_grid(n_views + 1)
    return int(round(3.4 * cols * DPI)), int(round((2.1 * rows + 0.6) * DPI))


def _coverage_grid(panels: int) -> tuple[int, int]:
    cols = min(3, panels)
    return cols, -(-panels // cols)


# ------------------------------------------------------------------------------------------- geometry

def laser_spots(ds: CaptureDataset, view: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Central-ray surface hits of the captured lasers of ``view``: ``(hit (k,) bool, face (k,) int64,
    point (k, 3) float64 mm)``, by ray casting the manifest's projector pose and laser grid."""
    v = ds.views[view]
    o, d = v.projector.rays(ds.manifest.laser_grid[v.lasers])
    hit, face, pt, _ = first_hits(ds.mesh, o, d)
    return hit, face, pt


def vertex_coverage(ds: CaptureDataset) -> tuple[np.ndarray, np.ndarray]:
    """``(seen, lit)``, each ``(n_views, n_vertices) bool``: see the module docstring for the definitions."""
    mesh = ds.mesh
    V = mesh.vertices
    seen = np.zeros((len(ds.views), len(V)), bool)
    lit = np.zeros_like(seen)
    for i, v in enumerate(ds.views):
        cam = v.camera
        uv, depth = cam.project(V)
        inside = ((depth > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] < cam.width - 0.5)
                  & (uv[:, 1] >= -0.5) & (uv[:, 1] < cam.height - 0.5))
        seen[i] = inside & visible_from(mesh, V, cam.center, mesh.vertex_normals)
        hit, face, _ = laser_spots(ds, i)
        lit[i, mesh.faces[face[hit]].ravel()] = True
    return seen, lit


def coverage_counts(seen: np.ndarray, lit: np.ndarray) -> list[dict]:
    """Per view (and ``"all"``: seen in some view, lit in some view) the vertex counts of the four
    exclusive classes ``seen`` (only), ``lit`` (only), ``both``, ``neither``."""
    rows = []
    for name, s, l in [(i, seen[i], lit[i]) for i in range(len(seen))] + [("all", seen.any(0), lit.any(0))]:
        rows.append({"view": name, "seen": int((s & ~l).sum()), "lit": int((l & ~s).sum()),
                     "both": int((s & l).sum()), "neither": int((~s & ~l).sum()), "vertices": int(s.size)})
    return rows


def _pick_spot(ds: CaptureDataset, view: int, lit_img: np.ndarray) -> tuple[int, np.ndarray]:
    """Index (into the view's lasers) of a seen spot nearest the silhouette's centroid on bright material
    (lit image at least its median over the silhouette: not on a painted patch), and its ``uv``."""
    v = ds.views[view]
    cam = v.camera
    hit, face, pt = laser_spots(ds, view)
    uv, depth = cam.project(pt)
    ok = (hit & (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= cam.width - 1)
          & (uv[:, 1] >= 0) & (uv[:, 1] <= cam.height - 1))
    ok[ok] = visible_from(ds.mesh, pt[ok], cam.center, ds.mesh.face_normals[face[ok]])
    if not ok.any():
        return 0, uv[0] if len(uv) else np.zeros(2)
    lum = lit_img.mean(-1)
    sil = lum > 0
    px = np.rint(uv[ok]).astype(np.int64)
    bright = lum[px[:, 1], px[:, 0]] >= np.median(lum[sil])
    if bright.any():
        ok[np.flatnonzero(ok)[~bright]] = False
    yy, xx = np.nonzero(sil)
    c = np.array([xx.mean(), yy.mean()]) if len(xx) else np.array([cam.width / 2, cam.height / 2])
    dist = np.where(ok, np.linalg.norm(uv - c, axis=1), np.inf)
    j = int(np.argmin(dist))
    return j, uv[j]


def _levels(capture_dir: Path, frames: np.ndarray) -> dict:
    """Frame-value levels: ``floor`` (quantisation step), ``full`` (clipping, or None), ``read`` (read-noise
    standard deviation, or None), ``db`` (dynamic range, or None)."""
    truth = Path(str(capture_dir) + ".truth") / "truth.json"
    if truth.is_file():
        info = read_json(truth)
        m = info["camera_model"]
        vpr = float(m["value_per_radiance"])
        floor = float(m["floor"]) * vpr
        read = floor * float(m["read_noise"]) if "read_noise" in info.get("effects", []) else None
        return {"floor": floor, "full": float(m["value_at_full_scale"]), "read": read,
                "db": float(m["dynamic_range_db"])}
    pos = frames[frames > 0]
    return {"floor": float(pos.min()) if pos.size else 1.0, "full": None, "read": None, "db": None}


# ------------------------------------------------------------------------------------------- figures

def write_capture_figures(capture_dir: str | Path, out_dir: str | Path, view: int = 0,
                          color: str = "r") -> list[Path]:
    """Write ``sim_frame.png``, ``sim_lit.png``, ``sim_profile.png``, ``sim_coverage.png`` (and the
    counts in ``sim_coverage.json``) for the capture at ``capture_dir`` into ``out_dir``.

    ``view`` and ``color`` pick the frame of figures (a) and (c); the laser is the one whose spot the
    camera sees nearest the middle of the object's silhouette. Returns the four PNG paths in that order.
    """
    plt = _plt()
    from matplotlib.colors import LogNorm

    capture_dir, out_dir = Path(capture_dir), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    ds = CaptureDataset(capture_dir)
    if not 0 <= view < len(ds.views) or color not in CHANNELS:
        raise InputError(f"view {view} / colour {color!r} not in the capture ({len(ds.views)} views, colours "
                         f"{list(CHANNELS)})", str(capture_dir), "pick an existing view and colour")
    v = ds.views[view]
    cam = v.camera
    lit_img = ds.lit_image(view)
    j, uv = _pick_spot(ds, view, lit_img)
    laser = int(v.lasers[j])
    frames = {c: ds.read_frames(view, c, [laser])[0] for c in CHANNELS}
    frame = frames[color]
    lv = _levels(capture_dir, np.stack(list(frames.values())))
    paths = []

    # (a) one laser frame, log scale
    fig, ax = plt.subplots(figsize=FIGURE_IN["sim_frame"], layout="constrained")
    vmax = lv["full"] if lv["full"] is not None else max(float(frame.max()), lv["floor"] * 10)
    cmap = plt.get_cmap("inferno").with_extremes(bad="#1d2b53", under="#1d2b53")
    shown = np.ma.masked_less_equal(frame, 0.0)
    im = ax.imshow(shown, cmap=cmap, norm=LogNorm(vmin=lv["floor"], vmax=vmax), interpolation="nearest")
    ax.plot(uv[0], uv[1], "o", ms=11, mfc="none", mec="#33ff66", mew=1.5, label="laser spot")
    ax.legend(loc="lower right", fontsize=8, framealpha=0.7)
    ax.set_title(f"view {view}, laser {laser}, colour {color}: frame values (log), 0 in dark blue", fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])
    fig.colorbar(im, ax=ax, shrink=0.9, label="frame value")
    paths.append(_save(fig, out_dir / "sim_frame.png"))

    # (b) the lit image
    fig, ax = plt.subplots(figsize=FIGURE_IN["sim_lit"], layout="constrained")
    peak = float(lit_img.max())
    ax.imshow(np.clip(lit_img / peak if peak > 0 else lit_img, 0.0, 1.0) ** (1 / 2.2), interpolation="nearest")
    ax.set_title(f"view {view}: fully lit image (silhouette registration)", fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])
    paths.append(_save(fig, out_dir / "sim_lit.png"))

    # (c) values along the row through the spot
    row = int(np.clip(np.rint(uv[1]), 0, cam.height - 1))
    x = np.arange(cam.width)
    fig, ax = plt.subplots(figsize=FIGURE_IN["sim_profile"], layout="constrained")
    bottom = lv["floor"] / 4
    top = (lv["full"] if lv["full"] is not None else float(max(f.max() for f in frames.values()))) * 4
    if lv["full"] is not None:
        ax.axhspan(lv["floor"], lv["full"], color="#f2f2f2", zorder=0,
                   label=f"camera range ({lv['db']:.0f} dB)" if lv["db"] else "camera range")
        ax.axhline(lv["full"], color="#c00000", lw=1.2, label="full scale (clipping)")
    ax.axhline(lv["floor"], color="#555555", ls="--", lw=1, label="quantisation floor")
    if lv["read"] is not None:
        ax.axhline(lv["read"] * 3, color="#777777", ls=":", lw=1, label="3 x read-noise sigma")
    for c, col in zip(CHANNELS, ("#d62728", "#2ca02c", "#1f77b4")):
        y = frames[c][row].astype(np.float64)
        pos = y > 0
        label = f"{c} frame" + (" (fig. a)" if c == color else "")
        ax.plot(x[pos], y[pos], ".-", color=col, lw=0.8, ms=3, label=label)
        ax.plot(x[~pos], np.full((~pos).sum(), bottom * 1.5), "|", color=col, ms=5)
    ax.axvline(uv[0], color="#33aa55", lw=0.8, ls="-.", label="spot")
    ax.set_yscale("log")
    ax.set_ylim(bottom, top)
    ax.set_xlim(-0.5, cam.width - 0.5)
    ax.set_xlabel(f"pixel column (row {row}); ticks at the bottom: value 0")
    ax.set_ylabel("frame value")
    ax.legend(fontsize=7, loc="upper left", ncol=2, framealpha=0.8)
    ax.set_title(f"view {view}, laser {laser}: values along the row through the spot", fontsize=9)
    paths.append(_save(fig, out_dir / "sim_profile.png"))

    # (d) coverage
    seen, lit = vertex_coverage(ds)
    counts = coverage_counts(seen, lit)
    atomic_write_json(out_dir / "sim_coverage.json", {"definition": "see disco_core.report.figures_sim",
                                                      "views": counts})
    paths.append(_coverage_figure(ds, seen, lit, counts, out_dir / "sim_coverage.png"))
    return paths


def _ortho(mesh, az_deg: float, el_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices projected orthographically from a fixed direction: ``(xy (n, 2), depth (n,), visible (n,))``."""
    a, e = np.radians(az_deg), np.radians(el_deg)
    d = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])  # towards the viewer
    right = np.cross([0.0, 0.0, 1.0], d)
    right /= np.linalg.norm(right)
    up = np.cross(d, right)
    V = mesh.vertices
    c = 0.5 * (V.min(0) + V.max(0))
    radius = float(np.linalg.norm(V - c, axis=1).max())
    vis = visible_from(mesh, V, c + d * 20.0 * radius, mesh.vertex_normals)
    rel = V - c
    return np.column_stack([rel @ right, rel @ up]), rel @ d, vis


def _coverage_figure(ds: CaptureDataset, seen, lit, counts, path: Path) -> Path:
    plt = _plt()
    from matplotlib.lines import Line2D

    mesh = ds.mesh
    sides = [_ortho(mesh, az, el) for az, el in COVERAGE_VIEWPOINTS]
    width = max(float(np.ptp(xy[:, 0])) for xy, _, _ in sides)
    shift = [0.0, 1.15 * width]
    panels = [(i, seen[i], lit[i]) for i in range(len(seen))] + [("all", seen.any(0), lit.any(0))]
    cols, rows = _coverage_grid(len(panels))
    w_px, h_px = coverage_figure_px(len(seen))
    fig, axes = plt.subplots(rows, cols, figsize=(w_px / DPI, h_px / DPI), layout="constrained", squeeze=False)
    palette = np.array([COVERAGE_COLORS[k] for k in ("neither", "seen", "lit", "both")])
    for ax, (name, s, l), cnt in zip(axes.ravel(), panels, counts):
        cls = s.astype(int) + 2 * l.astype(int)  # 0 neither, 1 seen, 2 lit, 3 both
        for (xy, depth, vis), dx in zip(sides, shift):
            idx = np.flatnonzero(vis)
            idx = idx[np.argsort(depth[idx])]  # far first
            ax.scatter(xy[idx, 0] + dx, xy[idx, 1], c=palette[cls[idx]], s=2.5, linewidths=0, rasterized=True)
        ax.set_aspect("equal")
        ax.set_axis_off()
        cam = ds.views[name] if name != "all" else None
        head = (f"view {name} (camera {cam.camera_index}, turntable {cam.turntable_deg:g} deg)" if cam is not None
                else "all views (seen by some camera, lit in some view)")
        ax.set_title(f"{head}\nseen {cnt['seen']}, lit {cnt['lit']}, both {cnt['both']}, neither {cnt['neither']}",
                     fontsize=8)
    for ax in axes.ravel()[len(panels):]:
        ax.set_axis_off()
    handles = [Line2D([], [], ls="", marker="o", color=COVERAGE_COLORS[k], label=lab)
               for k, lab in (("seen", "seen only"), ("lit", "lit only"), ("both", "seen and lit"),
                              ("neither", "neither"))]
    fig.legend(handles=handles, loc="outside lower center", ncol=4, fontsize=8,
               title=f"{mesh.n_vertices} mesh vertices, left: front (azimuth {COVERAGE_VIEWPOINTS[0][0]:g} deg), "
                     f"right: back (azimuth {COVERAGE_VIEWPOINTS[1][0]:g} deg)", title_fontsize=8)
    return _save(fig, path, colors=128)
