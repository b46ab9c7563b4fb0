"""The resolution the global term can carry: a transport mesh chosen from the scan's spot spacing
(paper §3.1: "The sample location could for example also be determined by adaptively subdividing the
input mesh"; §6.1).

A column of F is only as good as the spots near its vertex. A user's scanned mesh is often much finer
than the laser grid (8k vertices against ~400–1000 spots), and then most columns were never lit and
F costs N^2 memory for detail no measurement holds. So the global term is estimated on a *transport
mesh*: the user's mesh decimated (quadric decimation, ``fast-simplification``) until its median edge
is about the spot spacing (``edge_per_spacing``), and left as it is when it is already that coarse.
The estimate is then carried back to the user's mesh through the barycentric interpolation ``P``
(``N_user x N_transport``, three non-zeros a row): the *residual* is interpolated, the physical prior is
evaluated on the user's mesh itself (:mod:`.residual`), so the near field keeps the user's resolution
and the local term and the detail texture keep theirs on the atlas of the user's mesh (§7, §6.3).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..errors import MeshError
from ..geometry.mesh import Mesh, degenerate_faces, make_mesh
from ..geometry.raycast import first_hits

#: the transport mesh's median edge, in spot spacings
EDGE_PER_SPACING = 1.0
#: the user's mesh is kept when it has at most this many times the transport mesh's vertices
KEEP_FACTOR = 1.25
#: never decimate below this many vertices
MIN_TRANSPORT_VERTICES = 200


@dataclass(frozen=True, eq=False)
class Transport:
    """``mesh``: the transport mesh; ``P (N_user, N_transport)`` CSR barycentric interpolation (rows sum
    to 1; identity when ``mesh`` is the user's mesh, ``same``); ``spacing_mm``: the spot spacing it was
    chosen from; ``info``: what was chosen and why (for the model's statistics and the CLI)."""

    mesh: Mesh
    P: sp.csr_matrix
    same: bool
    spacing_mm: float
    info: dict


def predicted_spot_points(dataset, mesh: Mesh) -> np.ndarray:
    """``(n, 3)`` the distinct points where the calibrated projector rays of every view's lasers meet
    ``mesh`` (mm), before any frame is read."""
    grid = dataset.manifest.laser_grid
    pts = []
    for v in dataset.views:
        if v.lasers.size == 0:
            continue
        o, d = v.projector.rays(grid[v.lasers])
        hit, _, p, _ = first_hits(mesh, o, d)
        pts.append(p[hit])
    if not pts:
        return np.zeros((0, 3))
    return np.unique(np.round(np.concatenate(pts), 4), axis=0)


def nearest_spacing_mm(points: np.ndarray) -> float:
    """Median nearest-neighbour distance of ``points (n, 3)`` (0 with fewer than two)."""
    from scipy.spatial import cKDTree

    if len(points) < 2:
        return 0.0
    d, _ = cKDTree(points).query(points, k=2)
    return float(np.median(d[:, 1]))


#: face counts tried, as fractions of the target, when quadric decimation leaves a degenerate triangle
_DECIMATE_TRIES = (1.0, 0.97, 1.03, 0.94, 1.06)


def decimate(mesh: Mesh, target_vertices: int) -> Mesh:
    """Quadric decimation of ``mesh`` to about ``target_vertices`` (a closed mesh stays closed).

    Quadric decimation can leave a sliver (a zero-area or repeated-vertex triangle) that the mesh check
    refuses; a few nearby face counts are tried, and if each leaves one, the slivers of the first are
    removed (with the vertices they alone used) — a transport mesh only interpolates the residual, so a
    pinhole where a sliver was costs nothing, and a valid scan never fails here."""
    name = f"{mesh.name} (transport)"
    target = max(4, 2 * int(target_vertices) - 4)
    first, last = None, None
    for frac in _DECIMATE_TRIES:
        try:
            tm = mesh.trimesh.simplify_quadric_decimation(face_count=max(4, int(round(target * frac))))
        except ImportError as exc:  # pragma: no cover - a dependency of the project
            raise MeshError(f"mesh decimation needs the fast-simplification package ({exc})", mesh.name,
                            "pip install fast-simplification") from exc
        first = tm if first is None else first
        try:
            return make_mesh(np.asarray(tm.vertices), np.asarray(tm.faces), name=name)
        except MeshError as exc:
            last = exc
    v, f = np.asarray(first.vertices, np.float64), np.asarray(first.faces, np.int64)
    repeated, zero_area = degenerate_faces(v, f)
    f = f[~repeated & ~zero_area]
    used = np.unique(f)
    remap = -np.ones(len(v), np.int64)
    remap[used] = np.arange(len(used))
    try:
        return make_mesh(v[used], remap[f], name=name)
    except MeshError as exc:
        raise MeshError(f"decimation to {target_vertices} vertices gives no valid mesh ({last}; after removing "
                        f"slivers: {exc})", mesh.name, "use --f-resolution mesh or repair the scan's mesh") from exc


def interpolation(user: Mesh, transport: Mesh) -> sp.csr_matrix:
    """``(N_user, N_transport)``: each user vertex as barycentric weights of its closest point on the
    transport mesh."""
    import trimesh

    tm = transport.trimesh
    closest, _, tri = trimesh.proximity.closest_point(tm, user.vertices)
    corners = transport.vertices[transport.faces[tri]]
    bary = trimesh.triangles.points_to_barycentric(corners, closest)
    bary = np.clip(np.nan_to_num(bary, nan=1.0 / 3.0), 0.0, None)
    bary /= np.maximum(bary.sum(axis=1, keepdims=True), 1e-12)
    rows = np.repeat(np.arange(user.n_vertices), 3)
    return sp.csr_matrix((bary.ravel(), (rows, transport.faces[tri].ravel())),
                         shape=(user.n_vertices, transport.n_vertices))


def choose_transport(dataset, mesh: Mesh, mode: str = "auto", edge_per_spacing: float = EDGE_PER_SPACING) -> Transport:
    """The transport mesh for ``mesh`` (the capture's): ``mode = "auto"`` decimates to the spot spacing
    (module docstring), ``"mesh"`` keeps the user's mesh."""
    pts = predicted_spot_points(dataset, mesh)
    spacing = nearest_spacing_mm(pts)
    edge = float(np.median(mesh.edge_lengths))
    area = float(mesh.face_areas.sum())
    target_edge = edge_per_spacing * spacing
    target_n = int(max(MIN_TRANSPORT_VERTICES, round(area / (0.5 * np.sqrt(3.0) * max(target_edge, 1e-6) ** 2))))
    info = {"mode": mode, "spot_spacing_mm": spacing, "spots_predicted": int(len(pts)), "mesh_vertices": mesh.n_vertices,
            "mesh_median_edge_mm": edge, "target_edge_mm": target_edge}
    if mode == "mesh" or mesh.n_vertices <= KEEP_FACTOR * target_n or spacing <= 0:
        info.update(transport_vertices=mesh.n_vertices, decimated=False,
                    reason="the mesh is not finer than the spots" if mode == "auto" else "asked for the mesh")
        return Transport(mesh, sp.identity(mesh.n_vertices, format="csr"), True, spacing, info)
    tmesh = decimate(mesh, target_n)
    info.update(transport_vertices=tmesh.n_vertices, decimated=True,
                transport_median_edge_mm=float(np.median(tmesh.edge_lengths)),
                reason=f"{mesh.n_vertices} vertices for spots {spacing:.2f} mm apart")
    return Transport(tmesh, interpolation(mesh, tmesh), False, spacing, info)


__all__ = ["Transport", "choose_transport", "predicted_spot_points", "nearest_spacing_mm", "decimate",
           "interpolation", "EDGE_PER_SPACING"]
