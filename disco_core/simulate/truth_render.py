"""Ground-truth relighting from the material field, and the true throughput F (paper §3 Eq. 1, §6).

This is what the model is scored against: the pipeline never sees it.

**Images** (:func:`truth_image`). For each pixel's own surface point ``x_o`` (one ray per pixel;
the object is the smooth surface the mesh approximates, so normals are the interpolated vertex
normals, as in the virtual rig; ``smooth_normals=False`` shades with the facets' normals instead —
on the demo cow's back light the two truths differ by 27 % RMS, mostly at grazing-lit pixels near
the terminator, which is why rig, truth and model must agree on one)::

    L(x_o) = Ft_o / pi * [ N(x_o) E(x_o) Ft_i(x_o)  +  sum_j Rs(x_j, x_o) E_j Ft_i(x_j) a_j ]

over stratified, area-weighted surface samples ``x_j`` (each triangle regularly subdivided into
``m^2`` sub-triangles, ``m`` chosen per triangle so that all samples cover about the same area
``a_j``; the sample is the sub-triangle's centroid). Eq. 1's integral is split at a radius rho
(``near_radius_mm``, default 2 sample spacings) by *singularity subtraction* rather than by the
hard cut ``|x_j - x_o| > rho`` (whose jump costs ~0.2 % pixel noise that does not shrink with the
sample density, the kernel being nearly scale-free below z_v): the far kernel ``Rs`` is the true
``R_d(x_j, x_o)`` (mean coefficients, boundary transmissions, cracks — :meth:`MaterialField.rd_cross`)
evaluated at a *softened distance* ``r_s^2 = r^2 + rho^2 (1 - r^2/rho^2)^3 / 3`` inside rho (``r``
outside; monotone, C^2 at rho, at least rho/sqrt(3)), smooth enough for the sample quadrature;
the near part adds back what the softening removed, which lives inside the disk of radius rho::

    N(x_o) = ∫_{|x - x_o| < rho} (R_d(r) - R_d(r_s)) dA
           = MaterialField.near_disk(x_o, rho) - ∫_0^rho R_d(r_s(r); p(x_o)) tau_o^2 2 pi r dr

(closed form minus a 32-point Gauss-Legendre radial integral). On a flat homogeneous slab under
uniform light this reproduces the analytic total reflectance to ~0.3 % (tested).

Approximation (documented departure): the near part assumes a *locally flat, locally homogeneous*
neighbourhood with the irradiance of ``x_o`` — true to O(rho / curvature radius), O(rho x gradient
of the coefficients), and exact for irradiance that is linear across the disk. Where it is not —
the terminator and shadow edges sharper than rho — the near part is blurred over rho: measured on
the demo cow's back light (20k samples, rho = 1.2 mm) the brightest, grazing-lit pixels are off
by ~5 % against a 500k-sample, rho = 0.2 mm reference, other pixels by ~0.5 %. Pass more samples
(and a smaller rho follows) where that matters. The tests compare two sample densities.

Cost: the R_d block of a chunk of pixels against all samples is computed once and applied to all
lights at once (a matrix product over the sample axis), in float32 (the sums in float64 are not
needed: relative error ~1e-6).

**True F** (:func:`truth_F`): ``F[r, k] = ∫ hat_k(x) R_d(x, x_r) dA / A_k`` — the hat-function-
weighted average over vertex k's fan that a model's F estimates (the Galerkin convention of §6).
Quadrature on the regular subdivision of each fan triangle (``level^2`` points, weight = hat value
x sub-area); for rows close to a triangle (within ``near_factor`` x its longest edge) the peaked
``R_d`` is integrated with ``near_level^2`` points instead.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from ..dtypes import IMAGE_DTYPE, finite_or_zero
from ..errors import InputError
from ..geometry.frames import Camera
from ..geometry.mesh import Mesh, interpolated_normals
from ..geometry.raycast import first_hits
from ..optics.dipole import dipole_constants, dipole_rd
from ..optics.fresnel import fresnel_transmittance
from ..render.lights import check_lights, irradiance_and_cosine
from .material_field import MaterialField, PointParams

#: default number of surface samples for truth images (the demo cow: ~20k samples, ~0.4 mm^2 each)
TRUTH_SAMPLES = 20000
#: default near radius in sample spacings
NEAR_RADIUS_SPACINGS = 2.0
#: pixel rows x samples per block of the R_d kernel (float32: ~8 MB per temporary)
KERNEL_BLOCK = 2_000_000


@dataclass
class SurfaceSamples:
    """Area-weighted surface samples: ``points (S, 3)``, ``normals (S, 3)`` (face normals),
    ``weights (S,)`` mm^2, ``face (S,)`` int64, ``bary (S, 3)`` in the face."""

    points: np.ndarray
    normals: np.ndarray
    weights: np.ndarray
    face: np.ndarray
    bary: np.ndarray

    @property
    def spacing_mm(self) -> float:
        """Typical distance between neighbouring samples: sqrt of the mean sample area."""
        return float(np.sqrt(np.mean(self.weights))) if len(self.weights) else 0.0


def subdivision_bary(m: int) -> np.ndarray:
    """``(m^2, 3)`` barycentric centroids of the regular subdivision of a triangle into m^2 parts."""
    i, j = np.meshgrid(np.arange(m), np.arange(m), indexing="ij")
    up = (i + j) <= m - 1
    down = (i + j) <= m - 2
    b1 = np.r_[(3 * i[up] + 1), (3 * i[down] + 2)] / (3.0 * m)
    b2 = np.r_[(3 * j[up] + 1), (3 * j[down] + 2)] / (3.0 * m)
    return np.column_stack([1.0 - b1 - b2, b1, b2])


def face_samples(mesh: Mesh, faces, levels) -> SurfaceSamples:
    """Samples on ``faces (f,)`` with per-face subdivision ``levels (f,)`` (each face: level^2 points)."""
    faces = np.asarray(faces, np.int64)
    levels = np.broadcast_to(np.asarray(levels, np.int64), faces.shape)
    pts, nrm, w, fc, bc = [], [], [], [], []
    for m in np.unique(levels):  # a few distinct levels, vectorised over faces
        f = faces[levels == m]
        b = subdivision_bary(int(m))  # (q, 3)
        tri = mesh.vertices[mesh.faces[f]]  # (f, 3, 3)
        pts.append(np.einsum("qj,fjk->fqk", b, tri).reshape(-1, 3))
        nrm.append(np.repeat(mesh.face_normals[f], len(b), axis=0))
        w.append(np.repeat(mesh.face_areas[f] / (m * m), len(b)))
        fc.append(np.repeat(f, len(b)))
        bc.append(np.tile(b, (len(f), 1)))
    if not pts:
        z = np.zeros((0, 3))
        return SurfaceSamples(z, z, np.zeros(0), np.zeros(0, np.int64), z)
    return SurfaceSamples(np.concatenate(pts), np.concatenate(nrm), np.concatenate(w),
                          np.concatenate(fc), np.concatenate(bc))


def surface_samples(mesh: Mesh, n_samples: int = TRUTH_SAMPLES, smooth_normals: bool = True) -> SurfaceSamples:
    """About ``n_samples`` stratified samples of equal area over the whole surface; normals are the
    face normals, or the interpolated vertex normals with ``smooth_normals``."""
    if n_samples < 1:
        raise InputError(f"n_samples = {n_samples}, expected >= 1")
    a_target = mesh.face_areas.sum() / float(n_samples)
    levels = np.maximum(1, np.round(np.sqrt(mesh.face_areas / a_target))).astype(np.int64)
    s = face_samples(mesh, np.arange(mesh.n_faces), levels)
    if smooth_normals:
        s.normals = interpolated_normals(mesh, s.face, s.bary)
    return s


# --------------------------------------------------------------------------------------- kernel

def _sq_dist(xo: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """``(a, b)`` squared distances, float64 (centred to limit cancellation)."""
    c = xi.mean(axis=0) if len(xi) else np.zeros(3)
    a, b = xo - c, xi - c
    r2 = np.einsum("ij,ij->i", a, a)[:, None] + np.einsum("ij,ij->i", b, b)[None, :] - 2.0 * a @ b.T
    return np.maximum(r2, 0.0)


def _homogeneous(p: PointParams, q: PointParams) -> bool:
    s = np.concatenate([p.sigma_s_prime, q.sigma_s_prime]), np.concatenate([p.sigma_a, q.sigma_a])
    return all(np.all(x == x[:1]) for x in s)


def crack_factor(field: MaterialField, xo, xi) -> np.ndarray:
    """``(a, b) float32`` product of the cracks' transmissions for the straight paths x_i[b] -> x_o[a].

    Same rule as :meth:`Crack.factor` (a path crosses the crack's plane inside its disk) without
    ``(a, b, 3)`` temporaries or divisions: with ``u = x_o - c``, ``v = x_i - c`` and the signed
    plane distances ``s_o, s_i`` the crossing point is ``p - c = (s_o v - s_i u) / (s_o - s_i)``, so
    it lies in the disk iff ``s_o^2 |v|^2 + s_i^2 |u|^2 - 2 s_o s_i u.v < R^2 (s_o - s_i)^2``.
    """
    f = np.ones((len(xo), len(xi)), np.float32)
    for c in field.cracks:
        u = np.asarray(xo - c.point, np.float32)
        v = np.asarray(xi - c.point, np.float32)
        nrm = np.asarray(c.normal, np.float32)
        so, si = (u @ nrm)[:, None], (v @ nrm)[None, :]
        uu, vv = np.einsum("ij,ij->i", u, u)[:, None], np.einsum("ij,ij->i", v, v)[None, :]
        sosi = so * si
        lhs = (so * so) * vv + uu * (si * si) - 2.0 * sosi * (u @ v.T)
        dd = so - si
        hit = (sosi < 0) & (lhs < np.float32(c.radius_mm ** 2) * dd * dd)
        f[hit] *= np.float32(c.transmission)
    return f


def softened_r2(r2, rho: float) -> np.ndarray:
    """Squared softened distance ``r^2 + rho^2 (1 - r^2/rho^2)^3`` inside ``rho``, ``r^2`` outside.

    C^2 at ``r = rho`` and never below ``0.78 rho``: the far kernel ``R_d(softened r)`` is smooth
    (no kink for the quadrature), and it differs from ``R_d`` only inside the disk of radius rho.
    """
    r2 = np.asarray(r2, dtype=np.float64)
    if rho <= 0:
        return r2
    t = np.maximum(1.0 - r2 / (rho * rho), 0.0)
    return r2 + (rho * rho) * t * t * t / 3.0


#: Gauss-Legendre order of the near term's radial integral
_NEAR_GL = 32


def near_term(field: MaterialField, xo, po: PointParams, rho: float) -> np.ndarray:
    """``(n, 3)``: ``∫_{|x - x_o| < rho} (R_d(r) - R_d(softened r)) dA`` for a flat, homogeneous
    neighbourhood with the coefficients of x_o — what the softened far kernel leaves out.

    ``MaterialField.near_disk`` (closed form) minus the radial integral of the softened kernel
    (Gauss-Legendre, the integrand is smooth on the scale of rho).
    """
    g, gw = np.polynomial.legendre.leggauss(_NEAR_GL)
    r = 0.5 * rho * (g + 1.0)
    w = 0.5 * rho * gw * 2.0 * np.pi * r  # (q,) mm^2
    re = np.sqrt(softened_r2(r * r, rho))
    rd = dipole_rd(re[None, :, None], po.sigma_s_prime[:, None, :], po.sigma_a[:, None, :], field.eta)  # (n, q, 3)
    soft = np.einsum("nqc,q->nc", rd, w) * po.tau**2
    return np.maximum(field.near_disk(xo, rho, po) - soft, 0.0)


#: elements per sub-block of the dipole evaluation (fits the CPU's L2 cache in float32)
_SUB_BLOCK = 1 << 15


def dipole_kernel(field: MaterialField, xo, po: PointParams, xi, pi: PointParams, soften_mm: float = 0.0,
                  with_tau: bool = True) -> np.ndarray:
    """``(3, a, b) float32``: R_d(x_i[b], x_o[a]) per channel exactly as
    :meth:`MaterialField.rd_cross` defines it (dipole of the mean coefficients, cracks), evaluated
    at the softened distance of :func:`softened_r2` with radius ``soften_mm`` (0: exact). ``with_tau=False`` leaves out the boundary transmissions
    ``tau_i tau_o`` (the caller folds them into its weights). Evaluated in cache-sized sub-blocks
    of rows (memory traffic, not arithmetic, bounds this on a CPU)."""
    xo = np.asarray(xo, float).reshape(-1, 3)
    xi = np.asarray(xi, float).reshape(-1, 3)
    a, b = len(xo), len(xi)
    out = np.empty((3, a, b), np.float32)
    if a == 0 or b == 0:
        return out
    homo = _homogeneous(po, pi)
    _, _, zr1, zv1 = dipole_constants(1.0, 1.0, field.eta)
    zv_over_zr = np.float32(zv1 / zr1)  # 1 + 4A/3, independent of the coefficients
    f32 = lambda x: np.asarray(x, np.float32)
    # per-point halves of the coefficients, so a pair's mean is one addition
    hs_o, ha_o = f32(0.5 * po.sigma_s_prime), f32(0.5 * po.sigma_a)
    hs_i, ha_i = f32(0.5 * pi.sigma_s_prime), f32(0.5 * pi.sigma_a)
    tau_o, tau_i = f32(po.tau), f32(pi.tau)
    rows = max(1, _SUB_BLOCK // b)
    c4pi = np.float32(1.0 / (4.0 * np.pi))
    r2_all = softened_r2(_sq_dist(xo, xi), soften_mm).astype(np.float32)
    crack_all = crack_factor(field, xo, xi) if field.cracks else None
    for r0 in range(0, a, rows):  # cache-sized blocks of rows, vectorised inside
        sl = slice(r0, r0 + rows)
        r2 = r2_all[sl]
        crack = None if crack_all is None else crack_all[sl]
        for c in range(3):  # channels
            if homo:
                ss = hs_o[0, c] + hs_i[0, c]
                sa = ha_o[0, c] + ha_i[0, c]
            else:
                ss = hs_o[sl, c, None] + hs_i[None, :, c]
                sa = ha_o[sl, c, None] + ha_i[None, :, c]
            st = ss + sa
            s_tr = np.sqrt(np.float32(3.0) * sa * st)
            z_r = np.float32(1.0) / st
            acc = None
            for z in (z_r, z_r * zv_over_zr):
                d = np.sqrt(r2 + z * z)
                t = s_tr * d
                term = z * (t + np.float32(1.0)) * np.exp(-t) / (d * d * d)
                acc = term if acc is None else acc + term
            acc *= (ss / st) * c4pi  # alpha' / (4 pi)
            if with_tau:
                acc *= tau_o[sl, c, None] * tau_i[None, :, c]
            if crack is not None:
                acc *= crack
            out[c, sl] = acc
    return out


def _ft(cos, eta: float, fresnel: bool) -> np.ndarray:
    cos = np.asarray(cos, float)
    if not fresnel:
        return (cos > 0).astype(float)
    return np.where(cos > 0, fresnel_transmittance(cos, eta), 0.0)


# --------------------------------------------------------------------------------------- images

def truth_radiance_at(mesh: Mesh, field: MaterialField, lights, points, normals, view_dirs, eta: float | None = None,
                      fresnel: bool = True, n_samples: int = TRUTH_SAMPLES, near_radius_mm: float | None = None,
                      samples: SurfaceSamples | None = None,
                      progress: Callable[[int, int], None] | None = None) -> np.ndarray:
    """True exitant radiance at surface ``points (P, 3)`` with unit ``normals (P, 3)`` towards unit
    ``view_dirs (P, 3)`` (from the point to the viewer): ``(n_lights, P, 3) float64`` mW mm^-2 sr^-1."""
    eta = field.eta if eta is None else float(eta)
    lights = check_lights(mesh, lights)
    xo = np.asarray(points, float).reshape(-1, 3)
    no = np.asarray(normals, float).reshape(-1, 3)
    S = surface_samples(mesh, n_samples) if samples is None else samples
    rho = NEAR_RADIUS_SPACINGS * S.spacing_mm if near_radius_mm is None else float(near_radius_mm)
    if rho <= 0:
        raise InputError(f"near_radius_mm = {rho}, expected > 0")
    # light entering at the samples: E_j Ft_i(x_j) a_j tau_j, (3, S, n_lights) float32
    Es, cs = irradiance_and_cosine(mesh, S.points, S.normals, lights)
    pi_ = field.params(S.points)
    w = Es * (_ft(cs, eta, fresnel) * S.weights[None, :])[..., None] * pi_.tau[None]  # (nL, S, 3)
    W = np.ascontiguousarray(np.transpose(w, (2, 1, 0)), dtype=np.float32)
    # light entering at the pixels' own points (near part)
    Eo, co = irradiance_and_cosine(mesh, xo, no, lights)
    po = field.params(xo)
    near = near_term(field, xo, po, rho)
    B = near[None] * Eo * _ft(co, eta, fresnel)[..., None]  # (nL, P, 3)
    block = max(1, KERNEL_BLOCK // max(len(S.points), 1))
    n_blocks = (len(xo) + block - 1) // block
    for bi, a0 in enumerate(range(0, len(xo), block)):  # blocks of pixels; all samples and lights at once
        sl = slice(a0, a0 + block)
        K = dipole_kernel(field, xo[sl], po.take(sl), S.points, pi_, soften_mm=rho, with_tau=False)
        for c in range(3):
            B[:, sl, c] += (K[c] @ W[c]).T * po.tau[sl, c][None, :]
        if progress is not None:
            progress(bi + 1, n_blocks)
    cos_o = np.abs(np.einsum("ij,ij->i", no, np.asarray(view_dirs, float).reshape(-1, 3)))
    return finite_or_zero(B * (_ft(cos_o, eta, fresnel) / np.pi)[None, :, None])


def truth_image(scene_mesh: Mesh, material_field: MaterialField, lights, camera: Camera, eta: float | None = None,
                fresnel: bool = True, n_samples: int = TRUTH_SAMPLES, near_radius_mm: float | None = None,
                progress: Callable[[int, int], None] | None = None, smooth_normals: bool = True
                ) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth radiance images: ``(images (n_lights, H, W, 3) float32, mask (H, W) bool)``.

    ``eta`` (default: the field's) sets the Fresnel factors; ``fresnel=False`` sets them to 1.
    ``n_samples`` surface samples (about), ``near_radius_mm`` the split radius (default
    ``NEAR_RADIUS_SPACINGS`` = 2 sample spacings). See the module docstring for the method and its
    approximation. Normals (cosines, Fresnel factors, shadow-ray offsets) are the face normals — the
    geometry the virtual rig captures with — or, with ``smooth_normals``, the interpolated vertex
    normals the model is shaded with (a smooth object the mesh approximates).
    """
    lights = check_lights(scene_mesh, lights)
    H, W = camera.height, camera.width
    o, d = camera.all_pixel_rays()
    hit, face, point, bary = first_hits(scene_mesh, o, d)
    idx = np.flatnonzero(hit)
    img = np.zeros((len(lights), H * W, 3), IMAGE_DTYPE)
    if len(idx) and lights:
        nrm = (interpolated_normals(scene_mesh, face[idx], bary[idx]) if smooth_normals
               else scene_mesh.face_normals[face[idx]])
        S = surface_samples(scene_mesh, n_samples, smooth_normals)
        L = truth_radiance_at(scene_mesh, material_field, lights, point[idx], nrm, -d[idx], eta, fresnel,
                              n_samples, near_radius_mm, samples=S, progress=progress)
        img[:, idx] = L
    return img.reshape(len(lights), H, W, 3), hit.reshape(H, W)


# --------------------------------------------------------------------------------------- true F

def _fan_triples(mesh: Mesh, columns: np.ndarray):
    """``(face, corner, column index)`` for every corner of a face that is one of ``columns``."""
    pos = np.full(mesh.n_vertices, -1, np.int64)
    pos[columns] = np.arange(len(columns))
    f, j = np.nonzero(pos[mesh.faces] >= 0)
    return f, j, pos[mesh.faces[f, j]]


def _rd_indexed(field: MaterialField, Y, py: PointParams, iy, X, px: PointParams, ix) -> np.ndarray:
    """``(n, 3) float64`` R_d(Y[iy[n]], X[ix[n]]) for matched pairs, from precomputed point
    parameters (same definition as :meth:`MaterialField.rd_pairs`)."""
    xi, xo = Y[iy], X[ix]
    r2 = np.sum((xi - xo) ** 2, axis=1)[:, None]
    ss = 0.5 * (py.sigma_s_prime[iy] + px.sigma_s_prime[ix])
    sa = 0.5 * (py.sigma_a[iy] + px.sigma_a[ix])
    alpha, s_tr, z_r, z_v = dipole_constants(ss, sa, field.eta)
    rd = 0.0
    for z in (z_r, z_v):
        d = np.sqrt(r2 + z * z)
        rd = rd + z * (1 + s_tr * d) * np.exp(-s_tr * d) / d**3
    rd = rd * alpha / (4 * np.pi) * py.tau[iy] * px.tau[ix]
    for c in field.cracks:
        u, v = xo - c.point, xi - c.point
        so, si = u @ c.normal, v @ c.normal
        lhs = so * so * np.sum(v * v, 1) + si * si * np.sum(u * u, 1) - 2 * so * si * np.sum(u * v, 1)
        hit = (so * si < 0) & (lhs < c.radius_mm ** 2 * (so - si) ** 2)
        rd = rd * np.where(hit, c.transmission, 1.0)[:, None]
    return rd


def truth_F(mesh: Mesh, material_field: MaterialField, columns, level: int = 4, near_level: int = 14,
            near_factor: float = 2.0) -> np.ndarray:
    """True throughput ``(N, len(columns), 3) float64`` mm^-2 for the vertex ``columns``:
    ``F[r, i] = ∫ hat_k R_d(x, x_r) dA / A_k`` with ``k = columns[i]`` (see the module docstring)."""
    field = material_field
    cols = np.asarray(columns, np.int64).reshape(-1)
    N = mesh.n_vertices
    if cols.size and (cols.min() < 0 or cols.max() >= N):
        raise InputError(f"columns must lie in [0, {N}), got [{cols.min()}, {cols.max()}]")
    out = np.zeros((N, len(cols), 3))
    if not cols.size:
        return out
    tf, tj, ti = _fan_triples(mesh, cols)
    A = mesh.vertex_areas[cols]
    fu, finv = np.unique(tf, return_inverse=True)  # faces in any fan, and each triple's face slot
    X = mesh.vertices
    px = field.params(X)

    # coarse: all rows against level^2 points per fan face
    bq = subdivision_bary(level)
    nq = len(bq)
    S = face_samples(mesh, fu, level)
    ps = field.params(S.points)
    # sparse (n_points, n_cols): weight * hat / A for every (point, triple)
    rows_q = (finv[:, None] * nq + np.arange(nq)[None, :]).ravel()
    vals = (S.weights[rows_q] * bq[np.tile(np.arange(nq), len(tf)), np.repeat(tj, nq)] / np.repeat(A[ti], nq))
    Wq = sp.csr_matrix((vals, (rows_q, np.repeat(ti, nq))), shape=(len(S.points), len(cols)))
    blk = max(nq, (KERNEL_BLOCK // max(N, 1)) // nq * nq)
    for q0 in range(0, len(S.points), blk):  # blocks of quadrature points
        sl = slice(q0, q0 + blk)
        K = dipole_kernel(field, X, px, S.points[sl], ps.take(sl))  # (3, N, q) float32
        Wb = Wq[sl].toarray().astype(np.float32)  # (q, n_cols), small
        for c in range(3):
            out[:, :, c] += K[c] @ Wb

    # near rows: replace the coarse quadrature of (face, row) pairs close to the face by a fine one
    tri = X[mesh.faces[fu]]
    cen = tri.mean(axis=1)
    reach = near_factor * np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(axis=1)
    dm = cKDTree(cen).sparse_distance_matrix(cKDTree(X), float(reach.max()), output_type="coo_matrix")
    keep = dm.data < reach[dm.row]
    pf, pr = dm.row[keep], dm.col[keep]  # (face slot, row) pairs
    if len(pf):
        delta = np.zeros((len(pf), 3, 3))  # (pair, corner, channel)
        for b, sign in ((subdivision_bary(near_level), 1.0), (bq, -1.0)):  # fine minus coarse
            nb = len(b)
            Q = face_samples(mesh, fu, int(round(np.sqrt(nb))))  # nb points per face slot, in order
            pq = field.params(Q.points)
            chunk = max(1, 400_000 // nb)
            for p0 in range(0, len(pf), chunk):  # blocks of pairs, vectorised inside
                f_, r_ = pf[p0:p0 + chunk], pr[p0:p0 + chunk]
                iq = (f_[:, None] * nb + np.arange(nb)[None, :]).ravel()
                rd = _rd_indexed(field, Q.points, pq, iq, X, px, np.repeat(r_, nb)).reshape(len(f_), nb, 3)
                wq = Q.weights[f_ * nb]  # (p,) sub-area of the face's points
                delta[p0:p0 + chunk] += sign * np.einsum("pqc,qj,p->pjc", rd, b, wq)
        # scatter to the columns whose fans contain the face: triple (face slot, corner) -> column
        slot_corner = np.full((len(fu), 3), -1, np.int64)
        slot_corner[finv, tj] = ti
        colx = slot_corner[pf]  # (pairs, 3)
        pp, jj = np.nonzero(colx >= 0)
        ci = colx[pp, jj]
        np.add.at(out, (pr[pp], ci), delta[pp, jj] / A[ci][:, None])
    return finite_or_zero(np.maximum(out, 0.0))


__all__ = ["SurfaceSamples", "subdivision_bary", "face_samples", "surface_samples", "dipole_kernel",
           "interpolated_normals", "truth_radiance_at", "truth_image", "truth_F", "TRUTH_SAMPLES", "NEAR_RADIUS_SPACINGS"]
