"""Triangle meshes in millimetres: loading, validation, adjacency, areas (paper §6: the mesh is
the domain of the global term F; vertex one-rings and edge lengths drive the filtering of §6.2).

Shapes: ``vertices (n, 3) float64`` in mm, ``faces (m, 3) int64``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from ..constants import EPS_AREA_MM2, EPS_LENGTH_MM
from ..errors import MeshError

#: scale factors from a unit name to millimetres
UNIT_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "in": 25.4}

#: rotations from a file's "up" axis to the turntable frame's +Z
_UP_TO_Z = {
    "z": np.eye(3),
    "y": np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]),  # (x, y, z) -> (x, -z, y)
}


@dataclass(eq=False)
class Mesh:
    """A validated, closed or open, manifold triangle mesh in millimetres."""

    vertices: np.ndarray  # (n, 3) float64, mm
    faces: np.ndarray  # (m, 3) int64
    name: str = "mesh"
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    @cached_property
    def face_normals(self) -> np.ndarray:
        """(m, 3) float64 unit normals (outward for a consistently oriented mesh)."""
        v = self.vertices[self.faces]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        ln = np.linalg.norm(n, axis=1, keepdims=True)
        return n / np.maximum(ln, EPS_AREA_MM2)

    @cached_property
    def face_areas(self) -> np.ndarray:
        """(m,) float64 triangle areas in mm^2."""
        v = self.vertices[self.faces]
        return 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)

    @cached_property
    def vertex_areas(self) -> np.ndarray:
        """(n,) float64 — one third of the area of the incident triangles (the hat-function integral)."""
        a = np.zeros(self.n_vertices)
        np.add.at(a, self.faces.ravel(), np.repeat(self.face_areas / 3.0, 3))
        return a

    @cached_property
    def vertex_normals(self) -> np.ndarray:
        """(n, 3) float64 area-weighted unit vertex normals."""
        n = np.zeros((self.n_vertices, 3))
        w = self.face_normals * self.face_areas[:, None]
        for k in range(3):
            np.add.at(n, self.faces[:, k], w)
        ln = np.linalg.norm(n, axis=1, keepdims=True)
        return n / np.maximum(ln, EPS_LENGTH_MM)

    @cached_property
    def edges(self) -> np.ndarray:
        """(e, 2) int64 unique undirected edges, ``edges[:, 0] < edges[:, 1]``."""
        e = np.sort(self.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        return np.unique(e, axis=0)

    @cached_property
    def edge_lengths(self) -> np.ndarray:
        """(e,) float64 edge lengths in mm, floored at ``EPS_LENGTH_MM``."""
        d = self.vertices[self.edges[:, 0]] - self.vertices[self.edges[:, 1]]
        return np.maximum(np.linalg.norm(d, axis=1), EPS_LENGTH_MM)

    @cached_property
    def adjacency(self) -> sp.csr_matrix:
        """(n, n) symmetric CSR, entry = edge length in mm (one-ring neighbourhood, §6.2)."""
        e, w, n = self.edges, self.edge_lengths, self.n_vertices
        a = sp.coo_matrix((np.r_[w, w], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n))
        return a.tocsr()

    @cached_property
    def components(self) -> np.ndarray:
        """(n,) int64 connected-component label per vertex."""
        _, labels = sp.csgraph.connected_components(self.adjacency, directed=False)
        return labels.astype(np.int64)

    @cached_property
    def trimesh(self):
        """A ``trimesh.Trimesh`` view (for ray casting with Embree and proximity queries)."""
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False, validate=False)

    @property
    def extents(self) -> np.ndarray:
        return self.vertices.max(0) - self.vertices.min(0)


def interpolated_normals(mesh: "Mesh", face, bary) -> np.ndarray:
    """``(n, 3)`` unit shading normals: vertex normals interpolated with barycentric ``bary (n, 3)`` in
    ``face (n,)``. The object's surface is the smooth surface the mesh approximates: the virtual rig,
    the ground truth and processing all use these normals (never the facets' own)."""
    n = np.einsum("hj,hjk->hk", np.asarray(bary, float), mesh.vertex_normals[mesh.faces[np.asarray(face)]])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def degenerate_faces(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(repeated, zero_area)`` ``(m,) bool`` for faces ``f (m, 3)`` of vertices ``v (n, 3)``: a face that
    names a vertex twice, and one of area at most ``EPS_AREA_MM2 x`` (the mesh's extent)^2 (the two tests of
    :func:`check_mesh`)."""
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    scale = max(float(np.ptp(v, axis=0).max()), 1e-12)
    return repeated, area <= EPS_AREA_MM2 * scale**2


def check_mesh(vertices, faces, where: str = "mesh") -> tuple[np.ndarray, np.ndarray]:
    """Validate and return ``(vertices float64 (n,3), faces int64 (m,3))``.

    Rejects (``MeshError``): wrong shapes, NaN/Inf, out-of-range indices, repeated indices in a face,
    zero-area triangles, non-manifold edges (shared by more than two faces), unreferenced vertices.
    Open boundaries and several connected components are allowed.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 3:
        raise MeshError(f"vertices have shape {v.shape}, expected (n>=3, 3)", where)
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] < 1:
        raise MeshError(f"faces have shape {f.shape}, expected (m>=1, 3) triangles", where,
                        "triangulate the mesh before use")
    f = f.astype(np.int64)
    if not np.all(np.isfinite(v)):
        raise MeshError("vertex coordinates contain NaN or Inf", where)
    if f.min() < 0 or f.max() >= len(v):
        raise MeshError(f"face indices out of range [0, {len(v)})", where)
    bad, deg = degenerate_faces(v, f)
    if bad.any():
        raise MeshError(f"{int(bad.sum())} faces repeat a vertex (first: face {int(np.argmax(bad))})", where,
                        "remove degenerate faces")
    if deg.any():
        raise MeshError(f"{int(deg.sum())} zero-area faces (first: face {int(np.argmax(deg))})", where,
                        "remove or repair degenerate triangles")
    e = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    if (counts > 2).any():
        raise MeshError(f"{int((counts > 2).sum())} non-manifold edges (shared by more than two faces)", where,
                        "repair the mesh so that every edge borders at most two triangles")
    used = np.zeros(len(v), bool)
    used[f.ravel()] = True
    if not used.all():
        raise MeshError(f"{int((~used).sum())} vertices are not used by any face", where,
                        "remove unreferenced vertices")
    return v, f


def make_mesh(vertices, faces, name: str = "mesh") -> Mesh:
    """Build a validated :class:`Mesh` from arrays already in millimetres."""
    v, f = check_mesh(vertices, faces, where=name)
    return Mesh(v, f, name=name)


def read_triangles_file(path: str | Path, unit: str, fix_missing: str):
    """The trimesh of a PLY/OBJ/STL file with at least one triangle (``trimesh.load``, no processing), after
    checking that the file exists (``fix_missing`` says where its path came from) and ``unit`` is known.
    Raises ``MeshError`` naming the file."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise MeshError("mesh file not found", str(path), fix_missing)
    if unit not in UNIT_TO_MM:
        raise MeshError(f"unknown unit {unit!r}", str(path), f"use one of {sorted(UNIT_TO_MM)}")
    try:
        tm = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many kinds; name the file and keep the cause
        raise MeshError(f"cannot read mesh: {exc}", str(path)) from exc
    if not hasattr(tm, "faces") or len(tm.faces) == 0:
        raise MeshError("file holds no triangles", str(path))
    return tm


def load_mesh(path: str | Path, unit: str = "mm", scale: float | None = None, up: str = "z",
              center: bool = False, target_size_mm: float | None = None) -> Mesh:
    """Load a PLY/OBJ/STL mesh and convert it once to millimetres in the turntable frame.

    ``unit`` names the file's unit (``mm``, ``cm``, ``m``, ``in``); ``scale`` multiplies after it.
    ``target_size_mm`` instead rescales so the largest extent has that size. ``up`` is the file's up
    axis (``z`` or ``y``), turned onto +Z. ``center`` puts the bounding-box centre of x, y on the
    turntable axis and the lowest point on z = 0.
    """
    path = Path(path)
    if up not in _UP_TO_Z:
        raise MeshError(f"unknown up axis {up!r}", str(path), "use 'z' or 'y'")
    tm = read_triangles_file(path, unit, "check the path in the scene or manifest")
    faces, nv = np.asarray(tm.faces), len(tm.vertices)
    if faces.min() < 0 or faces.max() >= nv:  # before trimesh indexes with them
        raise MeshError(f"a face names vertex {int(faces.max()) if faces.max() >= nv else int(faces.min())} of "
                        f"{nv}", str(path), "repair the mesh file")
    if not np.all(np.isfinite(np.asarray(tm.vertices, np.float64))):
        raise MeshError("vertex coordinates hold NaN or Inf", str(path), "repair the mesh file")
    tm.merge_vertices()
    v = np.asarray(tm.vertices, dtype=np.float64) @ _UP_TO_Z[up].T
    v = v * UNIT_TO_MM[unit] * (1.0 if scale is None else float(scale))
    if target_size_mm is not None:
        v = v * (float(target_size_mm) / max(float(np.ptp(v, axis=0).max()), 1e-12))
    if center:
        c = 0.5 * (v.max(0) + v.min(0))
        v = v - np.array([c[0], c[1], v[:, 2].min()])
    return make_mesh(v, np.asarray(tm.faces), name=path.stem)
