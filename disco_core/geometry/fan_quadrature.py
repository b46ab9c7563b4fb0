"""Hat-function averages of radial kernels over vertex fans (paper §6: "linear shape functions over
triangular elements with hat functions at incident light locations").

The global term's entries are hat-weighted averages of a response over a vertex's fan: for a point
``p`` and a vertex ``k`` with hat ``h_k`` (1 at ``x_k``, 0 on the fan's rim) and ``A_k = ∫ h_k dA``,

    avg_k f(p) = ∫ h_k(y) f(|y - p|) dA(y) / A_k .

:func:`fan_quadrature` yields a quadrature of this average for many ``(point, vertex)`` pairs at once
as ``(pair, distance, weight)`` triples (weights of a pair sum to 1), so a caller can evaluate any
radial ``f`` directly (:func:`hat_average`) or bin the distances into a radial grid for a fit. The
rule is chosen per (pair, fan face), vectorised over pairs:

- the point lies *in* the face (``point_faces``): the face is split at ``p`` into three triangles
  with a polar rule graded towards ``p`` (exact in the limit of any peak width: a laser spot's
  response is peaked within ``1/sigma_t`` of it, far below the edge length);
- the point is a corner of the face (a vertex point, ``avg_k f(x_r)``): the polar rule at that corner;
- the face is near (centroid within ``NEAR_FACTOR`` longest edges): Dunavant's rule on its
  ``NEAR_LEVEL^2`` sub-triangles;
- far (beyond ``FAR_FACTOR`` longest edges): Strang's 3-point degree-2 rule;
- otherwise Dunavant's 7-point degree-5 rule.

Used by the physical prior of the global term (:mod:`disco_core.process.prior`). Shapes: points
``(n, 3) float64`` mm, vertices and faces ``(n,) int64``.
"""
from __future__ import annotations

from typing import Callable, Iterator

import numpy as np

from ..errors import InputError
from .mesh import Mesh

#: faces whose centroid is within this many longest edges of the point get the fine rule
NEAR_FACTOR = 2.0
#: ... and beyond this many, the 3-point rule
FAR_FACTOR = 5.0
#: the fine rule: Dunavant's rule on each of the NEAR_LEVEL^2 regular sub-triangles (degree 5 on each)
NEAR_LEVEL = 2
#: polar rule: Gauss-Legendre panels in the radial parameter s (graded towards the corner), POLAR_S
#: points each, POLAR_T points in the angle
POLAR_PANELS = (0.0, 1e-3, 1e-2, 0.1, 0.4, 1.0)
POLAR_S, POLAR_T = 6, 10
#: (pair, rule point) elements per block
_BLOCK = 1 << 20

_D7_A1, _D7_B1, _D7_W1 = 0.059715871789770, 0.470142064105115, 0.132394152788506
_D7_A2, _D7_B2, _D7_W2 = 0.797426985353087, 0.101286507323456, 0.125939180544827
#: Dunavant's degree-5 rule (7 points): barycentrics and weights (sum 1)
DUNAVANT7 = (np.array([[1 / 3, 1 / 3, 1 / 3], [_D7_A1, _D7_B1, _D7_B1], [_D7_B1, _D7_A1, _D7_B1],
                       [_D7_B1, _D7_B1, _D7_A1], [_D7_A2, _D7_B2, _D7_B2], [_D7_B2, _D7_A2, _D7_B2],
                       [_D7_B2, _D7_B2, _D7_A2]]),
             np.array([0.225, _D7_W1, _D7_W1, _D7_W1, _D7_W2, _D7_W2, _D7_W2]))
#: Strang's degree-2 rule (3 points)
STRANG3 = (np.array([[2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3]]), np.full(3, 1.0 / 3.0))


def centroid_rule(m: int) -> tuple[np.ndarray, np.ndarray]:
    """Centroids of the regular subdivision into ``m^2`` triangles: ``(bary (m^2, 3), weights (m^2,))``."""
    i, j = np.meshgrid(np.arange(m), np.arange(m), indexing="ij")
    up, down = (i + j) <= m - 1, (i + j) <= m - 2
    b1 = np.r_[(3 * i[up] + 1), (3 * i[down] + 2)] / (3.0 * m)
    b2 = np.r_[(3 * j[up] + 1), (3 * j[down] + 2)] / (3.0 * m)
    return np.column_stack([1.0 - b1 - b2, b1, b2]), np.full(m * m, 1.0 / (m * m))


def subdivided_rule(m: int) -> tuple[np.ndarray, np.ndarray]:
    """Dunavant's 7-point rule on each of the ``m^2`` regular sub-triangles: ``(bary (7 m^2, 3), weights)``."""
    i, j = np.meshgrid(np.arange(m), np.arange(m), indexing="ij")
    up, down = (i + j) <= m - 1, (i + j) <= m - 2
    cu = np.stack([np.c_[i[up], j[up]], np.c_[i[up] + 1, j[up]], np.c_[i[up], j[up] + 1]], axis=1)
    cd = np.stack([np.c_[i[down] + 1, j[down]], np.c_[i[down], j[down] + 1], np.c_[i[down] + 1, j[down] + 1]], axis=1)
    corners = np.concatenate([cu, cd]).astype(float) / m  # (t, 3, 2) in (b1, b2)
    b, w = DUNAVANT7
    b12 = np.einsum("qk,tkd->tqd", b, corners).reshape(-1, 2)
    return np.column_stack([1.0 - b12.sum(axis=1), b12]), np.tile(w, len(corners)) / (m * m)


def polar_st() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The polar rule's ``(s, t, weight)`` on the unit corner triangle ``x = s ((1 - t) e1 + t e2)``,
    weights (``2 s ds dt``) summing to 1."""
    gs, ws = np.polynomial.legendre.leggauss(POLAR_S)
    gt, wt = np.polynomial.legendre.leggauss(POLAR_T)
    lo, hi = np.asarray(POLAR_PANELS[:-1]), np.asarray(POLAR_PANELS[1:])
    s = (0.5 * (hi - lo)[:, None] * (gs[None, :] + 1.0) + lo[:, None]).ravel()
    w_s = (0.5 * (hi - lo)[:, None] * ws[None, :]).ravel()
    S, T = np.meshgrid(s, 0.5 * (gt + 1.0), indexing="ij")
    w = 2.0 * S * w_s[:, None] * (0.5 * wt)[None, :]
    return S.ravel(), T.ravel(), w.ravel()


def corner_rule(m: int) -> tuple[np.ndarray, np.ndarray]:
    """The polar rule at corner ``m`` of a triangle: ``(bary (q, 3), weights (q,))``."""
    s, t, w = polar_st()
    bary = np.zeros((s.size, 3))
    bary[:, m] = 1.0 - s
    bary[:, (m + 1) % 3] = s * (1.0 - t)
    bary[:, (m + 2) % 3] = s * t
    return bary, w


def vertex_fans(mesh: Mesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertex -> incident faces as CSR: ``(indptr (N+1,), face (3F,), corner (3F,))``."""
    flat = mesh.faces.ravel()
    order = np.argsort(flat, kind="stable")
    indptr = np.zeros(mesh.n_vertices + 1, np.int64)
    indptr[1:] = np.cumsum(np.bincount(flat, minlength=mesh.n_vertices))
    return indptr, order // 3, order % 3


def _split_rule(point_bary: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The face split at a point of barycentrics ``point_bary (p, 3)`` into its three sub-triangles, each
    with the polar rule at the point: ``(bary (p, 3q, 3), weight (p, 3q))`` — weights are the
    sub-triangles' area fractions (= the point's barycentric opposite each) times the rule's."""
    s, t, w = polar_st()
    q = s.size
    p = len(point_bary)
    bary = np.empty((p, 3, q, 3))
    weight = np.empty((p, 3, q))
    eye = np.eye(3)
    for i in range(3):  # the sub-triangle (point, corner i+1, corner i+2): area fraction = point_bary[i]
        a, b = eye[(i + 1) % 3], eye[(i + 2) % 3]
        edge = (1.0 - t)[:, None] * a + t[:, None] * b  # (q, 3)
        bary[:, i] = (1.0 - s)[None, :, None] * point_bary[:, None, :] + s[None, :, None] * edge[None]
        weight[:, i] = point_bary[:, i:i + 1] * w[None, :]
    return bary.reshape(p, 3 * q, 3), weight.reshape(p, 3 * q)


def fan_quadrature(mesh: Mesh, points, vertices, point_faces=None, point_bary=None,
                   far_factor: float = FAR_FACTOR) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Yield blocks ``(pair (q,) int64, distance (q,) mm, weight (q,))``: ``avg_k f(p_e) = sum over the
    pair's elements of weight * f(distance)`` for ``p_e = points[e]``, ``k = vertices[e]`` (module
    docstring). ``point_faces (n,)``/``point_bary (n, 3)``: the face a point lies in and its
    barycentrics there (``-1``: not on the mesh, or a vertex point). ``far_factor``: faces beyond this many
    longest edges get the 3-point rule (``inf``: never — for kernels that decay within a face)."""
    X = mesh.vertices
    P = np.asarray(points, np.float64).reshape(-1, 3)
    K = np.asarray(vertices, np.int64).reshape(-1)
    if len(P) != len(K):
        raise InputError(f"{len(P)} points and {len(K)} vertices: one vertex per point expected")
    if K.size and (K.min() < 0 or K.max() >= mesh.n_vertices):
        raise InputError(f"vertices must lie in [0, {mesh.n_vertices})")
    pf = np.full(len(P), -1, np.int64) if point_faces is None else np.asarray(point_faces, np.int64).reshape(-1)
    indptr, fan_face, fan_corner = vertex_fans(mesh)
    deg = indptr[K + 1] - indptr[K]
    e = np.repeat(np.arange(len(K)), deg)  # one element per (pair, fan face)
    start = np.repeat(indptr[K] - np.r_[0, np.cumsum(deg)[:-1]], deg)
    slot = start + np.arange(len(e))
    f, j = fan_face[slot], fan_corner[slot]  # the face and the corner that is vertex k
    faces = mesh.faces[f]
    tri = X[faces]  # (m, 3, 3)
    p = P[e]
    longest = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(axis=1)
    scale = mesh.face_areas[f] / mesh.vertex_areas[K[e]]  # area_f / A_k
    inside = pf[e] == f
    d2 = np.sum((tri - p[:, None, :]) ** 2, axis=2)  # (m, 3)
    tiny = (1e-9 * longest)[:, None] ** 2
    corner = np.where((d2 <= tiny).any(axis=1) & ~inside, np.argmin(d2, axis=1), -1)
    dist = np.linalg.norm(tri.mean(axis=1) - p, axis=1)
    rest = ~inside & (corner < 0)
    near = rest & (dist < NEAR_FACTOR * longest)
    far = rest & (dist >= far_factor * longest)
    rules = [(rest & ~near & ~far, DUNAVANT7), (near, subdivided_rule(NEAR_LEVEL)), (far, STRANG3)]
    rules += [(corner == m, corner_rule(m)) for m in range(3)]
    for sel, (b, w) in rules:
        idx = np.flatnonzero(sel)
        step = max(1, _BLOCK // len(b))
        for p0 in range(0, len(idx), step):  # blocks of (pair, face) elements, vectorised inside
            ii = idx[p0:p0 + step]
            pts = np.einsum("qj,mjk->mqk", b, tri[ii])
            yield (np.broadcast_to(e[ii, None], (len(ii), len(b))).ravel(),
                   np.linalg.norm(pts - p[ii, None, :], axis=2).ravel(),
                   (scale[ii, None] * w[None, :] * b[:, j[ii]].T).ravel())
    idx = np.flatnonzero(inside)
    if idx.size:
        if point_bary is None:
            raise InputError("points inside faces need their barycentrics (point_bary)")
        pb = np.asarray(point_bary, np.float64).reshape(-1, 3)[e[idx]]
        nq = 3 * polar_st()[0].size
        step = max(1, _BLOCK // nq)
        for p0 in range(0, len(idx), step):
            ii, pbi = idx[p0:p0 + step], pb[p0:p0 + step]
            b, w = _split_rule(pbi)  # (m, 3q, 3), (m, 3q)
            pts = np.einsum("mqj,mjk->mqk", b, tri[ii])
            hat = np.take_along_axis(b, j[ii][:, None, None], axis=2)[..., 0]
            yield (np.broadcast_to(e[ii, None], w.shape).ravel(), np.linalg.norm(pts - p[ii, None, :], axis=2).ravel(),
                   (scale[ii, None] * w * hat).ravel())


def face_quadrature(mesh: Mesh, points, faces, point_faces=None, point_bary=None
                    ) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Yield blocks ``(pair (q,), distance (q,), corner_weight (q, 3))`` for pairs ``(points[e], faces[e])``:
    ``∫_f b_j(y) f(|y - p|) dA = sum over the pair's elements of corner_weight[:, j] * f(distance)``
    (the three hat moments of one face, not divided by any vertex area), with the rules of
    :func:`fan_quadrature` (split at a point inside the face, polar at a corner, fine near, Dunavant's
    rule elsewhere — no 3-point rule: callers use it for the faces near a point)."""
    X = mesh.vertices
    P = np.asarray(points, np.float64).reshape(-1, 3)
    f = np.asarray(faces, np.int64).reshape(-1)
    pf = np.full(len(P), -1, np.int64) if point_faces is None else np.asarray(point_faces, np.int64).reshape(-1)
    tri = X[mesh.faces[f]]
    area = mesh.face_areas[f]
    longest = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(axis=1)
    inside = pf == f
    d2 = np.sum((tri - P[:, None, :]) ** 2, axis=2)
    corner = np.where((d2 <= (1e-9 * longest)[:, None] ** 2).any(axis=1) & ~inside, np.argmin(d2, axis=1), -1)
    dist = np.linalg.norm(tri.mean(axis=1) - P, axis=1)
    rest = ~inside & (corner < 0)
    near = rest & (dist < NEAR_FACTOR * longest)
    rules = [(rest & ~near, DUNAVANT7), (near, subdivided_rule(NEAR_LEVEL))]
    rules += [(corner == m, corner_rule(m)) for m in range(3)]
    for sel, (b, w) in rules:
        idx = np.flatnonzero(sel)
        step = max(1, _BLOCK // len(b))
        for p0 in range(0, len(idx), step):
            ii = idx[p0:p0 + step]
            pts = np.einsum("qj,mjk->mqk", b, tri[ii])
            cw = area[ii, None, None] * (w[:, None] * b)[None]  # (m, q, 3)
            yield (np.broadcast_to(ii[:, None], (len(ii), len(b))).ravel(),
                   np.linalg.norm(pts - P[ii, None, :], axis=2).ravel(), cw.reshape(-1, 3))
    idx = np.flatnonzero(inside)
    if idx.size:
        if point_bary is None:
            raise InputError("points inside faces need their barycentrics (point_bary)")
        pb_all = np.asarray(point_bary, np.float64).reshape(-1, 3)
        nq = 3 * polar_st()[0].size
        step = max(1, _BLOCK // nq)
        for p0 in range(0, len(idx), step):
            ii = idx[p0:p0 + step]
            b, w = _split_rule(pb_all[ii])  # (m, 3q, 3), (m, 3q)
            pts = np.einsum("mqj,mjk->mqk", b, tri[ii])
            cw = area[ii, None, None] * w[..., None] * b
            yield (np.broadcast_to(ii[:, None], w.shape).ravel(), np.linalg.norm(pts - P[ii, None, :], axis=2).ravel(),
                   cw.reshape(-1, 3))


def hat_average(mesh: Mesh, f: Callable[[np.ndarray], np.ndarray], points, vertices, point_faces=None,
                point_bary=None, channels: int | None = None, far_factor: float = FAR_FACTOR) -> np.ndarray:
    """``avg_k f(p)`` for every pair: ``(n,)`` or, when ``f`` returns ``(q, channels)``, ``(n, channels)``."""
    n = len(np.asarray(vertices).reshape(-1))
    out = np.zeros((n,) if channels is None else (n, channels))
    for e, d, w in fan_quadrature(mesh, points, vertices, point_faces, point_bary, far_factor):
        v = f(d)
        if channels is None:
            out += np.bincount(e, w * v, n)
        else:
            for c in range(channels):
                out[:, c] += np.bincount(e, w * v[:, c], n)
    return out


__all__ = ["fan_quadrature", "face_quadrature", "hat_average", "vertex_fans", "centroid_rule", "corner_rule", "polar_st",
           "DUNAVANT7", "STRANG3", "NEAR_FACTOR", "FAR_FACTOR"]
