"""Laser-spot coverage of a capture: how many spots fall on the object, how many the camera sees, and
how densely they sample the surface against the mesh (paper §4.1: the laser grid; §5: a spot counts
only where the camera sees it; §6.1: F's column k gets samples only from spots on vertex k's fan).

:func:`spot_coverage` reads only the capture (its mesh, its manifest's cameras, projector and laser
grid; optionally its frames), never a truth folder, so processing can report it on a real scan too.
Per view:

- ``recorded``: laser positions the capture holds frames of;
- ``on_object``: of those, the projector rays that hit the capture's mesh;
- ``seen``: hit points inside the image, in front of the camera, on a surface facing it and not
  occluded (:func:`disco_core.geometry.raycast.visible_from`) — the spots the camera can see;
- ``detected`` (``detect=True``): frames of one colour where :func:`disco_core.process.spots.detect_spots`
  finds a visible spot (reads those frames) — it also counts spots behind a contour whose glow reaches
  the visible side, so it can exceed ``seen``;
- ``spacing_mm``: the median distance from each hit point to its nearest neighbour among the view's
  hits — the spot spacing on the surface.

Over the capture: the totals, the median of the views' spacings, the spacing of all turntable
angles' hits together (the turntable moves the lab-fixed grid over the object; the cameras of one
angle share its hits), the mesh's median edge length
and their ratio (spots sparser than vertices: ratio above 1; a real rig with a fine scan sits at 2–3),
and the fraction of vertices whose triangle fan holds at least one hit (the columns of F that can be
measured at all).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..constants import VISIBILITY_TOL_MM
from ..geometry.mesh import interpolated_normals
from ..geometry.raycast import first_hits, visible_from


def _nn_spacing(points: np.ndarray) -> float:
    """Median nearest-neighbour distance (mm) of ``points (n, 3)``; 0 with fewer than two."""
    if len(points) < 2:
        return 0.0
    d, _ = cKDTree(points).query(points, k=2)
    return float(np.median(d[:, 1]))


def spot_coverage(capture, detect: bool = False, color: str = "g") -> dict:
    """The spot-coverage report of a capture folder or :class:`~disco_core.capture.dataset.CaptureDataset`
    (see the module docstring). ``detect``: also count the spots found in the frames of ``color``.
    Returns a plain dict: ``views`` (one dict per view) and the capture-wide keys ``recorded``,
    ``on_object``, ``seen``, ``seen_fraction``, (``detected``), ``spacing_mm``,
    ``spacing_all_views_mm``, ``mesh_vertices``, ``mesh_median_edge_mm``, ``spacing_over_edge``,
    ``vertices_with_spot_fraction``."""
    from ..capture.dataset import CaptureDataset

    ds = capture if isinstance(capture, CaptureDataset) else CaptureDataset(capture)
    mesh = ds.mesh
    grid = ds.manifest.laser_grid
    views, all_hits, lit = [], {}, np.zeros(mesh.n_vertices, bool)
    for view in ds.views:
        lasers = np.asarray(view.lasers, np.int64)
        cam = view.camera
        row = {"view": int(view.index), "camera_index": int(view.camera_index),
               "turntable_deg": float(view.turntable_deg), "recorded": int(lasers.size)}
        if lasers.size:
            o, d = view.projector.rays(grid[lasers])
            hit, face, pts, bary = first_hits(mesh, o, d)
        else:
            hit, face, pts, bary = (np.zeros(0, bool), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)))
        pts, face, bary = pts[hit], face[hit], bary[hit]
        n = interpolated_normals(mesh, face, bary) if len(face) else np.zeros((0, 3))
        uv, depth = cam.project(pts)
        inside = (depth > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] <= cam.width - 0.5) \
            & (uv[:, 1] >= -0.5) & (uv[:, 1] <= cam.height - 0.5)
        seen = np.zeros(len(pts), bool)
        cand = np.flatnonzero(inside)
        if cand.size:
            seen[cand] = visible_from(mesh, pts[cand], cam.center, normals=n[cand], tol_mm=VISIBILITY_TOL_MM)
        row.update(on_object=int(hit.sum()), seen=int(seen.sum()), spacing_mm=_nn_spacing(pts))
        if detect and lasers.size:
            row["detected"] = _detected(ds, view, lasers, color)
        views.append(row)
        all_hits.setdefault(round(float(view.turntable_deg), 6), pts)  # the cameras of one angle share its hits
        lit[mesh.faces[face].ravel()] = True
    edge = float(np.median(mesh.edge_lengths))
    spacings = [r["spacing_mm"] for r in views if r["on_object"] >= 2]
    spacing = float(np.median(spacings)) if spacings else 0.0
    on = sum(r["on_object"] for r in views)
    out = {"views": views, "recorded": sum(r["recorded"] for r in views), "on_object": on,
           "seen": sum(r["seen"] for r in views),
           "seen_fraction": float(sum(r["seen"] for r in views) / on) if on else 0.0,
           "spacing_mm": spacing,
           "spacing_all_views_mm": _nn_spacing(np.vstack(list(all_hits.values()))) if all_hits else 0.0,
           "mesh_vertices": int(mesh.n_vertices), "mesh_median_edge_mm": edge,
           "spacing_over_edge": float(spacing / edge) if edge > 0 else 0.0,
           "vertices_with_spot_fraction": float(lit.mean()) if lit.size else 0.0}
    if detect:
        out["detected"] = sum(r.get("detected", 0) for r in views)
        out["detect_color"] = str(color)
    return out


def _detected(ds, view, lasers: np.ndarray, color: str) -> int:
    """Frames of ``color`` in ``view`` whose spot :func:`~disco_core.process.spots.detect_spots` finds."""
    from ..process.sampling import estimate_noise
    from ..process.spots import detect_spots

    o, d = view.camera.all_pixel_rays()
    bg = np.flatnonzero(~first_hits(ds.mesh, o, d)[0])
    n = 0
    for s in range(0, len(lasers), 256):
        frames = ds.read_frames(view.index, color, lasers[s:s + 256])
        n += int(detect_spots(frames, noise_floor=estimate_noise(frames, bg)).visible.sum())
    return n


def format_spot_coverage(report: dict) -> list[str]:
    """A few lines of text for a report from :func:`spot_coverage`."""
    det = f", {report['detected']} detected in the {report['detect_color']} frames" if "detected" in report else ""
    lines = [f"spots: {report['recorded']} recorded, {report['on_object']} on the mesh, {report['seen']} seen by the "
             f"camera ({100 * report['seen_fraction']:.0f} %){det}",
             f"spot spacing {report['spacing_mm']:.2f} mm per view ({report['spacing_all_views_mm']:.2f} mm over all "
             f"views) vs. median edge {report['mesh_median_edge_mm']:.2f} mm of {report['mesh_vertices']} vertices: "
             f"{report['spacing_over_edge']:.2f} edges; {100 * report['vertices_with_spot_fraction']:.0f} % of the "
             "vertices have a spot on their fan"]
    per = ", ".join(f"v{r['view']} {r['seen']}/{r['on_object']}" for r in report["views"])
    lines.append(f"seen / on the mesh per view: {per}")
    return lines
