"""The true throughput F of a material field (paper §6: the Galerkin convention a model's F estimates).

**True F** (:func:`truth_F`): ``F[r, k] = ∫ hat_k(x) R_d(x, x_r) dA / A_k`` — the hat-function-
weighted average over vertex k's fan that a model's F estimates (the Galerkin convention of §6).
Quadrature per fan triangle, in three tiers:

- *coarse*, every row: Dunavant's 7-point degree-5 rule (:func:`triangle_rule`), contracted to the
  three corner moments ``∫ b_j R_d dA`` per (face, row) and scattered to the columns by a sparse
  product (never a dense ``rows x points x columns`` product);
- *near*, rows within ``near_factor`` x the face's longest edge of its centroid: the peaked R_d with
  the ``near_level^2``-point centroid rule instead (fine minus coarse is added);
- *split*, (face, row) pairs that a crack's shadow cuts (the crack factor differs between the face's
  corners and rule points): the ``crack_level^2``-point centroid rule instead — R_d is
  discontinuous there and a polynomial rule does not converge.

Distances for the near and split pairs come from a 3x3 Gram matrix per pair (no gathered point
arrays); all kernels run in float32 (relative error ~1e-6). Accuracy and cost on the demo cow
(256 columns; reference: 256-point coarse and 3136-point near rules on 32 of them): relative error
median 6e-5, 99th percentile 1.0 %, max 9 % on the entries above 1e-8 of their column's peak
(the 16-point centroid rule this replaced: 8e-4, 3.5 %, 37 %), max 32 % (was 73 %) on all entries.
Only the entries below 1e-8 of the peak have a worse 99th percentile (17 %, was 12 %; without the
veins 2.7 %, was 8.3 %): far from a vein column R_d depends exponentially on the vein weight at the
integration point, which changes within a triangle. Time: 2.2-2.8 s (was 7.2-8.3 s) on one core.

The kernel (:func:`~disco_core.simulate.truth_render.dipole_kernel`, float32) is the ground-truth
renderer's; this module only integrates it over the vertices' triangle fans.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from ..dtypes import finite_or_zero
from ..errors import InputError
from ..geometry.mesh import Mesh
from ..optics.dipole import dipole_constants
from .material_field import MaterialField, PointParams
from .truth_render import (KERNEL_BLOCK, _halves, _homogeneous, _rd_channel, crack_factor, dipole_kernel,
                           subdivision_bary)

#: Dunavant's degree-5 rule on a triangle (7 points): barycentric coordinates and weights (sum 1)
_D7_A1, _D7_B1, _D7_W1 = 0.059715871789770, 0.470142064105115, 0.132394152788506
_D7_A2, _D7_B2, _D7_W2 = 0.797426985353087, 0.101286507323456, 0.125939180544827
DUNAVANT7_BARY = np.array([[1 / 3, 1 / 3, 1 / 3],
                           [_D7_A1, _D7_B1, _D7_B1], [_D7_B1, _D7_A1, _D7_B1], [_D7_B1, _D7_B1, _D7_A1],
                           [_D7_A2, _D7_B2, _D7_B2], [_D7_B2, _D7_A2, _D7_B2], [_D7_B2, _D7_B2, _D7_A2]])
DUNAVANT7_WEIGHTS = np.array([0.225, _D7_W1, _D7_W1, _D7_W1, _D7_W2, _D7_W2, _D7_W2])
#: (pair, point) elements per block of the near-field correction of truth_F
_PAIR_BLOCK = 1 << 18


def triangle_rule(level: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Dunavant's 7-point, degree-5 rule on each of the ``level^2`` sub-triangles of the regular
    subdivision of a triangle: ``(bary (7 level^2, 3), weights (7 level^2,))``, weights summing to 1
    (multiply by the triangle's area). Exact for polynomials of degree 5 (``level = 1``)."""
    m = int(level)
    if m < 1:
        raise InputError(f"level = {level}, expected >= 1")
    i, j = np.meshgrid(np.arange(m), np.arange(m), indexing="ij")
    up, down = (i + j) <= m - 1, (i + j) <= m - 2
    # corners of every sub-triangle in (b1, b2) coordinates, (t, 3 corners, 2)
    cu = np.stack([np.c_[i[up], j[up]], np.c_[i[up] + 1, j[up]], np.c_[i[up], j[up] + 1]], axis=1)
    cd = np.stack([np.c_[i[down] + 1, j[down]], np.c_[i[down], j[down] + 1], np.c_[i[down] + 1, j[down] + 1]], axis=1)
    corners = np.concatenate([cu, cd]).astype(float) / m
    b12 = np.einsum("qk,tkd->tqd", DUNAVANT7_BARY, corners).reshape(-1, 2)
    bary = np.column_stack([1.0 - b12.sum(axis=1), b12])
    return bary, np.tile(DUNAVANT7_WEIGHTS, len(corners)) / (m * m)


def _fan_triples(mesh: Mesh, columns: np.ndarray):
    """``(face, corner, column index)`` for every corner of a face that is one of ``columns``."""
    pos = np.full(mesh.n_vertices, -1, np.int64)
    pos[columns] = np.arange(len(columns))
    f, j = np.nonzero(pos[mesh.faces] >= 0)
    return f, j, pos[mesh.faces[f, j]]


class _FaceCracks:
    """Per-face, per-rule-point crack quantities for :func:`_near_moments` (the crossing test of
    :func:`crack_factor` with every term a small matrix product): for each crack the signed plane
    distances of the face corners ``(slots, 3)`` and rule points ``(slots, q)``, the squared distances
    of the points to the crack's centre ``(slots, q)`` and the corners relative to it ``(slots, 3, 3)``."""

    def __init__(self, field: MaterialField, tri: np.ndarray, pts: np.ndarray, bary: np.ndarray):
        self.cracks = field.cracks
        self.bary = bary
        self.data = []
        for c in field.cracks:
            T = tri - c.point
            V = pts - c.point
            self.data.append((T @ c.normal, V @ c.normal, np.einsum("fqk,fqk->fq", V, V), T))

    def factor(self, xr: np.ndarray, f_: np.ndarray) -> np.ndarray | None:
        """``(p, q) float32`` transmissions between rows ``xr (p, 3)`` and the points of faces ``f_ (p,)``."""
        if not self.cracks:
            return None
        out = np.ones((len(xr), len(self.bary)), np.float32)
        for c, (s_corner, s_pts, vv, T) in zip(self.cracks, self.data):
            u = xr - c.point
            so = u @ c.normal  # (p,)
            st = np.flatnonzero((so[:, None] * s_corner[f_] < 0).any(axis=1))  # the side is linear on a face
            if not len(st):
                continue
            fs, s_o, us = f_[st], so[st][:, None], u[st]
            si = s_pts[fs]  # (s, q)
            uv = np.einsum("sjk,sk->sj", T[fs], us) @ self.bary.T  # u . v, (s, q)
            uu = np.einsum("sk,sk->s", us, us)[:, None]
            lhs = s_o * s_o * vv[fs] + si * si * uu - 2.0 * s_o * si * uv
            hit = (s_o * si < 0) & (lhs < c.radius_mm ** 2 * (s_o - si) ** 2)
            out[st] *= np.where(hit, np.float32(c.transmission), np.float32(1.0))
        return out


def _near_moments(field: MaterialField, X: np.ndarray, px: PointParams, tri: np.ndarray, area: np.ndarray,
                  pf: np.ndarray, pr: np.ndarray, bary: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """``(pairs, 3 corners, 3) float64``: ``∫_face hat_j(x) R_d(x, X[row]) / tau(X[row]) dA`` by the rule
    ``(bary, weights)`` for each (face slot ``pf``, row ``pr``) pair.

    Squared distances come from each pair's 3x3 Gram matrix, ``|sum_j b_j (v_j - x_r)|^2 =
    b^T G b`` with ``G = (V - x_r)(V - x_r)^T`` (one small matrix product for all points, no
    gathered point arrays); the kernel runs in float32 in blocks of pairs.
    """
    nb = len(bary)
    pts = np.einsum("qj,fjk->fqk", bary, tri)  # (slots, nb, 3)
    pq = field.params(pts.reshape(-1, 3))
    homo = _homogeneous(px, pq)
    hx = _halves(px)  # (3, N) each
    hq = [h.reshape(3, len(tri), nb) for h in _halves(pq)]
    tau_q = np.ascontiguousarray(np.asarray(pq.tau, float).T.reshape(3, len(tri), nb), dtype=np.float32)
    cracks = _FaceCracks(field, tri, pts, bary)
    bb = (bary[:, :, None] * bary[:, None, :]).reshape(nb, 9)
    hat_w = np.asarray(bary * weights[:, None], np.float32)  # (nb, 3): hat value x rule weight
    _, _, zr1, zv1 = dipole_constants(1.0, 1.0, field.eta)
    zv_over_zr = zv1 / zr1
    res = np.zeros((len(pf), 3, 3))
    chunk = max(1, _PAIR_BLOCK // nb)
    for p0 in range(0, len(pf), chunk):  # blocks of pairs, vectorised inside
        f_, r_ = pf[p0:p0 + chunk], pr[p0:p0 + chunk]
        D = tri[f_] - X[r_][:, None, :]  # (p, 3, 3)
        G = np.einsum("pjk,plk->pjl", D, D).reshape(-1, 9)
        r2 = np.maximum(G @ bb.T, 0.0).astype(np.float32)  # (p, nb)
        crack = cracks.factor(X[r_], f_)
        scale = (area[f_] / (4.0 * np.pi))[:, None]
        for c in range(3):
            if homo:
                args = [h[c].flat[0] for pair in zip(hx, hq) for h in pair]
            else:
                args = [x for h_x, h_q in zip(hx, hq) for x in (h_x[c, r_, None], h_q[c, f_])]
            rd = _rd_channel(r2, *args, zv_over_zr)
            rd *= tau_q[c, f_]
            if crack is not None:
                rd *= crack
            res[p0:p0 + chunk, :, c] = (rd @ hat_w) * scale
    return res


def truth_F(mesh: Mesh, material_field: MaterialField, columns, level: int = 1, near_level: int = 14,
            near_factor: float = 2.0, crack_level: int = 8) -> np.ndarray:
    """True throughput ``(N, len(columns), 3) float64`` mm^-2 for the vertex ``columns``:
    ``F[r, i] = ∫ hat_k R_d(x, x_r) dA / A_k`` with ``k = columns[i]`` (see the module docstring).

    ``level``: subdivision of each fan face for the coarse rule (:func:`triangle_rule`, 7 level^2
    points); ``near_level``: the ``near_level^2``-point centroid rule used instead for the rows
    within ``near_factor`` x the face's longest edge of its centroid; ``crack_level``: the
    ``crack_level^2``-point centroid rule for (face, row) pairs that a crack's shadow cuts (the
    crack factor differs between the face's corners and rule points)."""
    field = material_field
    cols = np.asarray(columns, np.int64).reshape(-1)
    N = mesh.n_vertices
    if cols.size and (cols.min() < 0 or cols.max() >= N):
        raise InputError(f"columns must lie in [0, {N}), got [{cols.min()}, {cols.max()}]")
    if not cols.size:
        return np.zeros((N, 0, 3))
    tf, tj, ti = _fan_triples(mesh, cols)
    A = mesh.vertex_areas[cols]
    fu, finv = np.unique(tf, return_inverse=True)  # faces in any fan, and each triple's face slot
    nf = len(fu)
    X = mesh.vertices
    px = field.params(X)
    tri = X[mesh.faces[fu]]  # (slots, 3, 3)
    area = mesh.face_areas[fu]
    # (face slot, corner) -> column with weight 1 / A_k
    to_cols = sp.csc_matrix((1.0 / A[ti], (ti, finv * 3 + tj)), shape=(len(cols), 3 * nf))
    if field.cracks:  # crack factors between the fan faces' corners and all rows
        fv, fv_inv = np.unique(mesh.faces[fu], return_inverse=True)
        crack_corner = crack_factor(field, X[fv], X)[fv_inv.reshape(nf, 3)]  # (slots, 3, N)
    split = []  # (face slot, row) pairs a crack's shadow cuts

    # coarse: every row against the rule's points on every fan face; moments per (face, corner)
    bq, wq = triangle_rule(level)
    nq = len(bq)
    P = np.einsum("qj,fjk->fqk", bq, tri).reshape(-1, 3)
    ps = field.params(P)
    tau_p = np.asarray(ps.tau, float).reshape(nf, nq, 3)
    hat = (bq * wq[:, None]).T  # (3 corners, nq)
    acc = np.zeros((3, len(cols), N))
    fb = max(1, KERNEL_BLOCK // max(N * nq, 1))
    for f0 in range(0, nf, fb):  # blocks of fan faces; all rows and points of the block at once
        f1 = min(nf, f0 + fb)
        sl = slice(f0 * nq, f1 * nq)
        crack = None
        if field.cracks:
            crack = crack_factor(field, P[sl], X)
            cf = np.concatenate([crack.reshape(f1 - f0, nq, N), crack_corner[f0:f1]], axis=1)
            fs, rs = np.nonzero(cf.min(axis=1) != cf.max(axis=1))
            split.append((fs + f0, rs))
        K = dipole_kernel(field, P[sl], ps.take(sl), X, px, with_tau=False, crack=crack)  # (3, points, N)
        for c in range(3):
            V = (hat[None] * (area[f0:f1, None, None] * tau_p[f0:f1, None, :, c])).astype(np.float32)
            M = np.matmul(V, K[c].reshape(f1 - f0, nq, N))  # (faces, 3 corners, N)
            acc[c] += to_cols[:, 3 * f0:3 * f1] @ M.reshape(-1, N)
    out = np.ascontiguousarray(acc.transpose(2, 1, 0))  # (N, cols, 3)

    # corrections: pairs close to the face (near) and pairs a crack's shadow cuts get a finer rule
    cen = tri.mean(axis=1)
    reach = near_factor * np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(axis=1)
    dm = cKDTree(cen).sparse_distance_matrix(cKDTree(X), float(reach.max()), output_type="coo_matrix")
    keep = dm.data < reach[dm.row]
    near = (dm.row[keep].astype(np.int64), dm.col[keep].astype(np.int64))  # (face slot, row) pairs
    corrections = [(near, subdivision_bary(near_level))]
    if split:
        sf, sr = np.concatenate([s_[0] for s_ in split]), np.concatenate([s_[1] for s_ in split])
        far = ~np.isin(sf * N + sr, near[0] * N + near[1])
        corrections.append(((sf[far], sr[far]), subdivision_bary(crack_level)))
    slot_corner = np.full((nf, 3), -1, np.int64)  # (face slot, corner) -> column
    slot_corner[finv, tj] = ti
    for (pf, pr), fine in corrections:
        if not len(pf):
            continue
        delta = (_near_moments(field, X, px, tri, area, pf, pr, fine, np.full(len(fine), 1.0 / len(fine)))
                 - _near_moments(field, X, px, tri, area, pf, pr, bq, wq))  # (pairs, corner, channel)
        colx = slot_corner[pf]  # (pairs, 3)
        pp, jj = np.nonzero(colx >= 0)
        ci = colx[pp, jj]
        np.add.at(out, (pr[pp], ci), delta[pp, jj] / A[ci][:, None])
    out *= np.asarray(px.tau, float)[:, None, :]  # the rows' boundary transmission
    return finite_or_zero(np.maximum(out, 0.0))


__all__ = ["truth_F", "triangle_rule", "DUNAVANT7_BARY", "DUNAVANT7_WEIGHTS"]
