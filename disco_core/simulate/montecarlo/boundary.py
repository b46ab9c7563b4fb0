"""The object's boundary for the Monte Carlo walk: ray casts, facets, a safe-distance bound.

The truth object *is* its mesh: the physical boundary is the piecewise-planar surface of the
triangles, with their geometric (facet) normals — not the smooth surface the diffusion truth shades
with interpolated normals. Validation scenes give fine (subdivided) truth meshes, so the facets are
small against the mean free path's scale of change. Rays go through Embree (``embreex``), in the
mesh's centred frame (Embree is float32: centring keeps ~4e-6 mm resolution on a 70 mm object).

Two implementations share one interface, so the same walk code runs on both:

- :class:`MeshBoundary`: a closed, consistently oriented triangle mesh (outward normals; a mesh whose
  signed volume is negative is flipped). Connections use its facet planes, barycentric tests and each
  facet's vertex one-ring (the facets that share a vertex with it).
- :class:`SlabBoundary`: the analytic slab ``z_bottom <= z <= 0`` (``z_bottom = -inf``: a half-space)
  used to validate the walk against published values (two facets: 0 = top ``z = 0`` with normal +z,
  1 = bottom with normal -z).

``safe_distance(x)`` is a lower bound of the distance from ``x`` to the boundary (0 where unknown):
a flight shorter than it cannot reach the boundary, so the walk skips its ray cast, and it sets the
depth of the connection roulette. For the mesh it is a grid of ``d_kd(cell centre) - half diagonal -
delta`` (``d_kd``: distance to the nearest of dense surface samples, ``delta`` their covering radius),
a guaranteed bound since the distance is 1-Lipschitz; cells farther than ``SDF_NEAR_CELLS`` cells from the
surface take the (smaller, still guaranteed) bound of a distance transform of the cells that hold samples.
"""
from __future__ import annotations

from dataclasses import dataclass
from itertools import chain

import numpy as np
import scipy.sparse as sp

from ...errors import MeshError
from ...geometry.mesh import Mesh
from .constants import SDF_CELL_MM, SDF_NEAR_CELLS, SDF_SAMPLES_PER_CELL

#: most cells of the safe-distance grid (memory ~ 4 bytes each)
_SDF_MAX_CELLS = 160 ** 3


@dataclass
class Hits:
    """Ray-cast results for ``n`` rays: ``hit (n,) bool``, ``t (n,)`` distance (inf for a miss),
    ``face (n,) int64`` (-1 for a miss), ``normal (n, 3)`` outward unit facet normal (0 for a miss)."""

    hit: np.ndarray
    t: np.ndarray
    face: np.ndarray
    normal: np.ndarray


class SlabBoundary:
    """The slab ``z_bottom <= z <= 0`` (a half-space for ``z_bottom = -inf``), laterally infinite."""

    def __init__(self, thickness_mm: float = np.inf):
        if not thickness_mm > 0:
            raise MeshError(f"slab thickness {thickness_mm} mm", "SlabBoundary", "give a positive thickness")
        self.z_bottom = -float(thickness_mm)
        self._n = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
        self._p = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, self.z_bottom if np.isfinite(self.z_bottom) else -1e300]])
        self.n_faces = 2
        self.scale_mm = 1.0

    def intersect(self, o: np.ndarray, d: np.ndarray, tmax=None) -> Hits:
        n = len(o)
        dz = d[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t_top = np.where(dz != 0, (0.0 - o[:, 2]) / dz, np.inf)
            t_bot = np.where(dz != 0, (self.z_bottom - o[:, 2]) / dz, np.inf) if np.isfinite(self.z_bottom) \
                else np.full(n, np.inf)
        t_top = np.where(t_top > 0, t_top, np.inf)
        t_bot = np.where(np.isfinite(t_bot) & (t_bot > 0), t_bot, np.inf)
        face = np.where(t_top <= t_bot, 0, 1)
        t = np.minimum(t_top, t_bot)
        lim = np.inf if tmax is None else np.asarray(tmax, float)
        hit = np.isfinite(t) & (t <= lim)
        face = np.where(hit, face, -1)
        normal = np.where(hit[:, None], self._n[np.maximum(face, 0)], 0.0)
        return Hits(hit, np.where(hit, t, np.inf), face.astype(np.int64), normal)

    def safe_distance(self, x: np.ndarray) -> np.ndarray:
        d = -x[:, 2]
        if np.isfinite(self.z_bottom):
            d = np.minimum(d, x[:, 2] - self.z_bottom)
        return np.maximum(d, 0.0)

    # -------------------------------------------------- facets (connections)
    def facet_planes(self, face: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(point on the plane (n, 3), outward unit normal (n, 3))`` of ``face (n,)``."""
        return self._p[face], self._n[face]

    def in_facet(self, face: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.ones(len(face), bool)

    def neighbours(self, face: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(row (m,), neighbour face (m,))``: the facets adjacent to each of ``face (n,)`` (none here)."""
        return np.zeros(0, np.int64), np.zeros(0, np.int64)

    def near_edge(self, face: np.ndarray, y: np.ndarray, l_i: np.ndarray, cos_i: np.ndarray) -> np.ndarray:
        """Which exit points could have a second solution on a neighbouring facet (never: one plane)."""
        return np.zeros(len(face), bool)

    def facets_near(self, p: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(row (m,), facet (m,))``: the facets within ``r (n,)`` of the points ``p (n, 3)`` (none: the
        fixed-point search is exact on planes)."""
        return np.zeros(0, np.int64), np.zeros(0, np.int64)


class MeshBoundary:
    """A closed triangle mesh (see the module docstring). ``mesh.faces`` index its vertices (mm)."""

    def __init__(self, mesh: Mesh):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        v = np.asarray(mesh.vertices, np.float64)
        f = np.asarray(mesh.faces, np.int64)
        e = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        _, counts = np.unique(e, axis=0, return_counts=True)
        if np.any(counts != 2):
            raise MeshError(f"{int(np.sum(counts != 2))} edges of the mesh do not border exactly two faces",
                            mesh.name, "the Monte Carlo truth needs a closed (watertight) mesh: repair it")
        tri = v[f]
        vol = float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)
        if abs(vol) <= 0:
            raise MeshError("the mesh encloses no volume", mesh.name, "give a closed solid")
        self.sign = 1.0 if vol > 0 else -1.0
        self.mesh = mesh
        self.vertices, self.faces = v, f
        self.n_faces = len(f)
        self.normals = self.sign * np.asarray(mesh.face_normals, np.float64)
        self.volume_mm3 = abs(vol)
        self.center = 0.5 * (v.min(0) + v.max(0))
        self.scale_mm = float(np.ptp(v, axis=0).max())
        self._scene = rtcore_scene.EmbreeScene()
        TriangleMesh(scene=self._scene, vertices=(v - self.center).astype(np.float32),
                     indices=f.astype(np.int32))
        # facet geometry for barycentric tests
        self._a = tri[:, 0]
        self._e1 = tri[:, 1] - tri[:, 0]
        self._e2 = tri[:, 2] - tri[:, 0]
        d00 = np.einsum("ij,ij->i", self._e1, self._e1)
        d01 = np.einsum("ij,ij->i", self._e1, self._e2)
        d11 = np.einsum("ij,ij->i", self._e2, self._e2)
        self._inv_den = 1.0 / np.maximum(d00 * d11 - d01 * d01, 1e-300)
        self._d = (d00, d01, d11)
        self._nbr = None
        self._sdf = None
        self._cent_tree = None
        # heights of each facet over its three edges (distance of a point to the facet's border)
        edges = np.stack([tri[:, 2] - tri[:, 1], tri[:, 0] - tri[:, 2], tri[:, 1] - tri[:, 0]], axis=1)
        area2 = 2.0 * np.asarray(mesh.face_areas, np.float64)
        self._heights = area2[:, None] / np.maximum(np.linalg.norm(edges, axis=2), 1e-300)
        self._dihedral = None

    # -------------------------------------------------- rays
    def intersect(self, o: np.ndarray, d: np.ndarray, tmax=None) -> Hits:
        """First hits of rays ``o + t d`` (``d`` unit) with ``0 < t <= tmax`` (scalar, ``(n,)`` or None)."""
        n = len(o)
        if n == 0:
            z = np.zeros(0)
            return Hits(np.zeros(0, bool), z, np.zeros(0, np.int64), np.zeros((0, 3)))
        oo = np.ascontiguousarray(o - self.center, dtype=np.float32)
        dd = np.ascontiguousarray(d, dtype=np.float32)
        if tmax is None:
            r = self._scene.run(oo, dd, output=1)
        else:
            lim = np.ascontiguousarray(np.broadcast_to(np.minimum(tmax, 3.0e38), (n,)), dtype=np.float32)
            r = self._scene.run(oo, dd, dists=lim, output=1)
        face = np.asarray(r["primID"], np.int64)
        hit = face >= 0
        t = np.where(hit, np.asarray(r["tfar"], np.float64), np.inf)
        normal = np.zeros((n, 3))
        normal[hit] = self.normals[face[hit]]
        return Hits(hit, t, np.where(hit, face, -1), normal)

    # -------------------------------------------------- safe distance
    def safe_distance(self, x: np.ndarray) -> np.ndarray:
        """``(n,)`` lower bound (mm) of the distance from ``x (n, 3)`` to the surface (0 outside the grid)."""
        if self._sdf is None:
            self._sdf = _SafeGrid.build(self)
        return self._sdf(x)

    # -------------------------------------------------- facets (connections)
    def facet_planes(self, face: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self._a[face], self.normals[face]

    def barycentric(self, face: np.ndarray, y: np.ndarray) -> np.ndarray:
        """``(n, 3)`` barycentric coordinates of ``y`` (on or near the facet's plane), unclipped."""
        v2 = y - self._a[face]
        d00, d01, d11 = (a[face] for a in self._d)
        d20 = np.einsum("ij,ij->i", v2, self._e1[face])
        d21 = np.einsum("ij,ij->i", v2, self._e2[face])
        w1 = (d11 * d20 - d01 * d21) * self._inv_den[face]
        w2 = (d00 * d21 - d01 * d20) * self._inv_den[face]
        return np.column_stack([1.0 - w1 - w2, w1, w2])

    def in_facet(self, face: np.ndarray, y: np.ndarray, slack: float = 0.0) -> np.ndarray:
        return np.all(self.barycentric(face, y) >= -slack, axis=1)

    def near_edge(self, face: np.ndarray, y: np.ndarray, l_i: np.ndarray, cos_i: np.ndarray) -> np.ndarray:
        """``(n,) bool``: exit points ``y`` on ``face`` close enough to the facet's border that a
        neighbouring facet could hold a second refraction point of the same path: the neighbour's
        solution lies within about ``l_i |dt| / cos_i`` of ``y``, with the inner direction's change
        ``|dt| <= 2 |dn|`` bounded by the largest normal angle to the one-ring (safety factor 1.5)."""
        if self._dihedral is None:
            r, nb = self.neighbours(np.arange(self.n_faces))
            ang = np.arccos(np.clip(np.einsum("ij,ij->i", self.normals[r], self.normals[nb]), -1.0, 1.0))
            dmax = np.zeros(self.n_faces)
            np.maximum.at(dmax, r, ang)
            self._dihedral = dmax
        b = np.clip(self.barycentric(face, y), 0.0, 1.0)
        d_edge = np.min(b * self._heights[face], axis=1)
        reach = 3.0 * l_i * self._dihedral[face] / np.maximum(cos_i, 1e-3)
        return d_edge <= reach + 1e-9 * self.scale_mm

    def _spheres(self):
        """The facets' bounding spheres about their centroids, and k-d trees of the centroids (built once):
        ``(groups, centroid (nf, 3), radius (nf,))``, ``groups`` a list of ``(tree, facet ids, largest
        radius)`` — the facets up to twice the median radius, and the larger ones, so that a ball query
        need not search every facet out to the mesh's largest radius."""
        from scipy.spatial import cKDTree

        if self._cent_tree is None:
            cen = (self._a + (self._e1 + self._e2) / 3.0)
            rad = np.linalg.norm(self.vertices[self.faces] - cen[:, None, :], axis=2).max(axis=1)
            small = rad <= 2.0 * np.median(rad)
            groups = [(cKDTree(cen[ids]), ids, float(rad[ids].max()))
                      for ids in (np.flatnonzero(small), np.flatnonzero(~small)) if ids.size]
            self._cent_tree = (groups, cen, rad)
        return self._cent_tree

    def facet_spheres(self, face: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(centroid (n, 3), radius (n,))`` of the facets ``face``: the smallest sphere about the centroid
        that holds the facet."""
        _, cen, rad = self._spheres()
        return cen[face], rad[face]

    def facets_near(self, p: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(row (m,), facet (m,))``: for each point of ``p (n, 3)`` every facet with a point within ``r (n,)``
        mm of it, and a few more (those whose centroid lies within ``r`` plus the facet's circumradius)."""
        groups, cen, rad = self._spheres()
        p = np.asarray(p, float)
        if len(p) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        r = np.broadcast_to(np.asarray(r, float), (len(p),))
        rows, out = [], []
        for tree, ids, rmax in groups:
            lists = tree.query_ball_point(p, r + rmax)
            counts = np.fromiter(map(len, lists), np.int64, len(lists))
            facets = ids[np.fromiter(chain.from_iterable(lists), np.int64, int(counts.sum()))]
            row = np.repeat(np.arange(len(p)), counts)
            keep = np.linalg.norm(cen[facets] - p[row], axis=1) <= r[row] + rad[facets]
            rows.append(row[keep])
            out.append(facets[keep])
        return np.concatenate(rows), np.concatenate(out)

    def neighbours(self, face: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(row (m,), neighbour (m,))``: for each of ``face (n,)`` the other facets sharing a vertex."""
        if self._nbr is None:
            nf, nv = self.n_faces, len(self.vertices)
            vf = sp.csr_matrix((np.ones(3 * nf), (self.faces.ravel(), np.repeat(np.arange(nf), 3))), shape=(nv, nf))
            ff = (vf.T @ vf).tocsr()
            ff.setdiag(0)
            ff.eliminate_zeros()
            self._nbr = ff
        ff = self._nbr
        face = np.asarray(face, np.int64)
        counts = np.diff(ff.indptr)[face]
        rows = np.repeat(np.arange(len(face)), counts)
        starts = ff.indptr[face]
        offs = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
        return rows, ff.indices[np.repeat(starts, counts) + offs].astype(np.int64)


class _SafeGrid:
    """A grid of lower bounds of the distance to the surface (see the module docstring)."""

    def __init__(self, lo, cell, shape, values):
        self.lo, self.cell, self.shape, self.values = lo, cell, np.asarray(shape), values

    @staticmethod
    def build(b: MeshBoundary) -> "_SafeGrid":
        from scipy.ndimage import distance_transform_edt
        from scipy.spatial import cKDTree

        lo = b.vertices.min(0) - 1e-3
        ext = b.vertices.max(0) + 1e-3 - lo
        cell = max(SDF_CELL_MM, float(np.prod(ext) / _SDF_MAX_CELLS) ** (1.0 / 3.0))
        shape = np.maximum(1, np.ceil(ext / cell).astype(np.int64))
        # dense samples: the regular subdivision of every facet with sub-edges <= h
        h = cell / SDF_SAMPLES_PER_CELL
        tri = b.vertices[b.faces]
        edge = np.max(np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2), axis=1)
        levels = np.maximum(1, np.ceil(edge / h).astype(np.int64))
        pts = [b.vertices]
        for m in np.unique(levels):
            f = np.flatnonzero(levels == m)
            i, j = np.meshgrid(np.arange(m + 1), np.arange(m + 1), indexing="ij")
            keep = (i + j) <= m
            bb = np.column_stack([(m - i[keep] - j[keep]), i[keep], j[keep]]) / float(m)
            pts.append(np.einsum("qj,fjk->fqk", bb, tri[f]).reshape(-1, 3))
        pts = np.concatenate(pts)
        delta = h  # covering radius of the samples (sub-edges <= h)
        hd = 0.5 * np.sqrt(3.0) * cell  # half the cell diagonal
        # far from the surface: the distance transform of the cells holding samples (a cell centre is at least
        # edt from every occupied cell's centre, so at least edt - hd - delta from the surface); near it (where
        # the bound matters: flights are ~1 mfp) the exact distance to the nearest sample, by a kd-tree (a
        # kd-tree query from deep inside a closed shell visits most of it: minutes on a 20k-facet sphere)
        occ = np.zeros(tuple(shape), bool)
        ijk = np.clip(np.floor((pts - lo) / cell).astype(np.int64), 0, shape - 1)
        occ[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = True
        dist = (distance_transform_edt(~occ) * cell - hd).ravel()
        g = [lo[k] + cell * (np.arange(shape[k]) + 0.5) for k in range(3)]
        cx, cy, cz = np.meshgrid(*g, indexing="ij")
        centres = np.column_stack([cx.ravel(), cy.ravel(), cz.ravel()])
        near = np.flatnonzero(dist <= SDF_NEAR_CELLS * cell)
        dist[near], _ = cKDTree(pts).query(centres[near], workers=1)
        lb = np.maximum(dist - hd - delta, 0.0).astype(np.float32)
        return _SafeGrid(lo, cell, shape, lb.reshape(shape))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        ijk = np.floor((x - self.lo) / self.cell).astype(np.int64)
        ok = np.all((ijk >= 0) & (ijk < self.shape), axis=1)
        out = np.zeros(len(x))
        i = ijk[ok]
        out[ok] = self.values[i[:, 0], i[:, 1], i[:, 2]]
        return out


__all__ = ["Hits", "SlabBoundary", "MeshBoundary"]
