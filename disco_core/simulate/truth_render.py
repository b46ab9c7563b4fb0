"""Ground-truth relighting from the material field, and the true throughput F (paper §3 Eq. 1, §6).

This is what the model is scored against: the pipeline never sees it. Its lights are integrated by
its own code (:mod:`.truth_lights`: shadows, cosines, Fresnel factors, environment directions), not
by the model renderer's :mod:`disco_core.render.lights`.

**Images** (:func:`truth_image`). For each pixel's own surface point ``x_o`` (one ray per pixel;
the object is the smooth surface the mesh approximates, so normals are the interpolated vertex
normals, as in the virtual rig; ``smooth_normals=False`` shades with the facets' normals instead —
on the demo cow's back light the two truths differ by 27 % RMS, mostly at grazing-lit pixels near
the terminator, which is why rig, truth and model must agree on one)::

    L(x_o) = Ft_o / pi * [ N(x_o)  +  sum_j Rs(x_j, x_o) E_j Ft_i(x_j) a_j ]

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

    N(x_o) = ∫_{|x - x_o| < rho} (R_d(r) - R_d(r_s)) E(x) Ft_i(x) dA

evaluated by :mod:`disco_core.simulate.truth_near`: by default (``near_field="quadrature"``) on a
polar grid on the tangent plane (8 rings x 16 angles, Gauss-Legendre in the kernel's cumulative
variable) whose points are moved onto the surface and lit with shadows, so a shadow edge inside
the disk stays sharp; ``near_field="flat"`` is the backbone issue's rule ``E(x) = E(x_o)``, with
``∫ (R_d(r) - R_d(r_s)) dA`` in closed form (``MaterialField.near_disk`` minus a 32-point
Gauss-Legendre radial integral), which blurs an edge over rho. On a flat homogeneous slab under
uniform light both reproduce the analytic total reflectance to ~0.3 % (tested).

**Sharp light in the far sum.** A sample's E is a point value; where a shadow, slide or frustum
edge crosses its cell the whole cell lands on one side. :func:`refine_at_edges` finds such cells
(the light at 9 points of each cell differs by more than 10 % of the light's brightest) and splits
each into its lit and unlit part, found on ``edge_refine^2`` = 64 points, each part a sample at its
own centroid (on the demo cow 300-900 of 20.7k cells per light). Against the analytic profile of
a lit half-plane on a slab (tested) the rendered profile is within 1.4 % of the lit plateau (RMS
0.35 %), the flat near part with unsplit samples off by 13-18 % at the edge.

Approximations (documented departures): the near part's kernel assumes a *locally flat, locally
homogeneous* neighbourhood (distances in the tangent plane, the coefficients of ``x_o``) — true to
O(rho / curvature radius) and O(rho x gradient of the coefficients); the light itself is sampled
on the surface. Measured on the demo cow (docs/rendering.md: 1200 random pixels per light against
an 80k-sample reference with finer edge splitting) the default truth is within ~0.5 % RMS for
every held-out light, ``shadow_edge`` included (the flat near part: 1.9 % RMS, 12 % at the edge).

Cost: the R_d block of a chunk of pixels against all samples is computed once and applied to all
lights at once (a matrix product over the sample axis), in float32 (the sums in float64 are not
needed: relative error ~1e-6).

**True F**: :func:`truth_F` (in :mod:`disco_core.simulate.truth_throughput`, re-exported here)
integrates the same kernel over the vertices' triangle fans.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..dtypes import IMAGE_DTYPE, finite_or_zero
from ..errors import InputError
from ..geometry.frames import Camera
from ..geometry.mesh import Mesh, interpolated_normals
from ..geometry.raycast import first_hits
from ..optics.dipole import dipole_constants
from ..specs.check import check_lights
from .material_field import MaterialField, PointParams
from .truth_lights import ft as _ft
from .truth_lights import truth_entering
from .truth_near import NEAR_FIELD_MODES, NEAR_GRID, near_term, softened_r2
from .truth_near import near_field as near_field_part

#: default number of surface samples for truth images (the demo cow: ~20k samples, ~0.4 mm^2 each)
TRUTH_SAMPLES = 20000
#: default near radius in sample spacings
NEAR_RADIUS_SPACINGS = 2.0
#: default edge refinement: a surface sample whose cell a sharp light edge crosses is resampled at q^2
#: points and split into its lit and unlit parts (:func:`refine_at_edges`)
EDGE_REFINE = 8
#: ... where the entering light of the cell's parts differs by more than this fraction of the light's brightest
SPLIT_CONTRAST = 0.1
#: pixel rows x samples per block of the R_d kernel (float32: ~8 MB per temporary)
KERNEL_BLOCK = 2_000_000


@dataclass
class SurfaceSamples:
    """Area-weighted surface samples: ``points (S, 3)``, ``normals (S, 3)`` (face normals),
    ``weights (S,)`` mm^2, ``face (S,)`` int64, ``bary (S, 3)`` in the face, ``level (S,)`` int64
    the subdivision level of the sample's face (the sample is the centroid of one of its face's
    ``level^2`` sub-triangles; None when unknown, which turns off :func:`refine_at_edges`)."""

    points: np.ndarray
    normals: np.ndarray
    weights: np.ndarray
    face: np.ndarray
    bary: np.ndarray
    level: np.ndarray | None = None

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
    pts, nrm, w, fc, bc, lv = [], [], [], [], [], []
    for m in np.unique(levels):  # a few distinct levels, vectorised over faces
        f = faces[levels == m]
        b = subdivision_bary(int(m))  # (q, 3)
        tri = mesh.vertices[mesh.faces[f]]  # (f, 3, 3)
        pts.append(np.einsum("qj,fjk->fqk", b, tri).reshape(-1, 3))
        nrm.append(np.repeat(mesh.face_normals[f], len(b), axis=0))
        w.append(np.repeat(mesh.face_areas[f] / (m * m), len(b)))
        fc.append(np.repeat(f, len(b)))
        bc.append(np.tile(b, (len(f), 1)))
        lv.append(np.full(len(f) * len(b), m, np.int64))
    if not pts:
        z = np.zeros((0, 3))
        return SurfaceSamples(z, z, np.zeros(0), np.zeros(0, np.int64), z, np.zeros(0, np.int64))
    return SurfaceSamples(np.concatenate(pts), np.concatenate(nrm), np.concatenate(w),
                          np.concatenate(fc), np.concatenate(bc), np.concatenate(lv))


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


def sub_cells(samples: SurfaceSamples, q: int) -> np.ndarray:
    """``(S, q^2, 3)`` barycentrics (in each sample's face) of the centroids of the ``q^2`` equal parts
    of each sample's sub-triangle (the level ``level * q`` subdivision nests inside level ``level``)."""
    if samples.level is None:
        raise InputError("surface samples without subdivision levels", fix="make them with surface_samples()")
    m = samples.level.astype(np.float64)[:, None]
    xy = samples.bary[:, 1:] * m  # (S, 2) in units of 1/m: the cell's lower corner + (1/3, 1/3) or (2/3, 2/3)
    ij = np.floor(xy + 1e-9)
    up = (xy - ij).sum(axis=1) < 1.0
    c0 = np.where(up[:, None], ij, ij + [1.0, 0.0])
    c1 = np.where(up[:, None], ij + [1.0, 0.0], ij + [0.0, 1.0])
    c2 = np.where(up[:, None], ij + [0.0, 1.0], ij + [1.0, 1.0])
    corners = np.stack([c0, c1, c2], axis=1) / m[:, :, None]  # (S, 3 corners, 2)
    b12 = np.einsum("qj,sjk->sqk", subdivision_bary(int(q)), corners)
    return np.concatenate([1.0 - b12.sum(axis=2, keepdims=True), b12], axis=2)


def _entering(mesh: Mesh, samples: SurfaceSamples, q: int, lights, eta: float, fresnel: bool, smooth_normals: bool):
    """The ``q^2`` parts of each sample's cell: ``(bary (S q^2, 3), face, points, normals, e (nL, S, q^2, 3))``
    with ``e`` the entering light ``E Ft_i`` at the parts' centroids."""
    b = sub_cells(samples, q).reshape(-1, 3)
    f = np.repeat(samples.face, q * q)
    p = np.einsum("nj,njk->nk", b, mesh.vertices[mesh.faces[f]])
    n = interpolated_normals(mesh, f, b) if smooth_normals else mesh.face_normals[f]
    e = truth_entering(mesh, p, n, lights, eta, fresnel)
    e = e.reshape(len(e), len(samples.points), q * q, 3)
    return b, f, p, n, e


def refine_at_edges(mesh: Mesh, samples: SurfaceSamples, e_in: np.ndarray, lights, eta: float, fresnel: bool,
                    q: int = EDGE_REFINE, smooth_normals: bool = True) -> tuple[SurfaceSamples, np.ndarray, int]:
    """Split each sample whose cell a sharp light edge crosses into its lit and its unlit part.

    Point-sampling E at a centroid assigns a straddling cell wholly to one side; weighted by the
    softened kernel near x_o that error limits the far sum at an edge (and a cell's *mean* E at its
    centroid is biased, towards the lit side). Here ``e_in (n_lights, S, 3)`` (``E Ft_i`` at each
    sample) is compared with the light at the 9 part centroids of each cell; a cell is split where,
    for some light, they differ by more than :data:`SPLIT_CONTRAST` of that light's brightest
    sample (a shadow, slide or frustum edge — not the smooth fall to the terminator). A split cell
    is resampled at ``q^2`` part centroids, each part classed per light as bright or dark (above or
    below the middle of the cell's range), and the parts of one class combination merge into one
    sample at their mean position with their area and mean light: typically two samples, each
    where its half of the cell really is. Returns ``(samples (level None: not refinable again),
    e_in, n_split)``.
    """
    if q <= 1 or samples.level is None or len(samples.points) == 0 or len(e_in) == 0:
        return samples, e_in, 0
    nL = len(e_in)
    e3 = _entering(mesh, samples, 3, lights, eta, fresnel, smooth_normals)[4]
    scale = e_in.max(axis=(1, 2))[:, None, None]  # (nL, 1, 1): the light's brightest entering light
    rng = np.maximum(e3.max(axis=2), e_in[:, :, None].max(axis=2)) - np.minimum(e3.min(axis=2), e_in)
    split = np.any(rng > SPLIT_CONTRAST * scale, axis=(0, 2)) & bool(np.any(scale > 0))
    if not split.any():
        return samples, e_in, 0
    cells = np.flatnonzero(split)
    sub = SurfaceSamples(samples.points[cells], samples.normals[cells], samples.weights[cells], samples.face[cells],
                         samples.bary[cells], samples.level[cells])
    b, f, p, n, e = _entering(mesh, sub, q, lights, eta, fresnel, smooth_normals)  # e (nL, c, q^2, 3)
    lum = e.sum(axis=3)  # (nL, c, q^2)
    mid = 0.5 * (lum.max(axis=2, keepdims=True) + lum.min(axis=2, keepdims=True))
    bright = (lum > mid).astype(np.int64)  # per light and part
    key = np.zeros(lum.shape[1:], np.int64)
    for l in range(nL):  # loop over lights: the class combination of each part
        key |= bright[l] << (l % 40)
    cell = np.repeat(np.arange(len(cells)), q * q)
    groups, inv, counts = np.unique(cell * (1 << 40) + key.ravel(), return_inverse=True, return_counts=True)
    inv = inv.ravel()
    g_cell = groups >> 40
    mean = lambda v: np.add.reduceat(v[np.argsort(inv, kind="stable")], np.r_[0, np.cumsum(counts)[:-1]]) / (
        counts.reshape((-1,) + (1,) * (v.ndim - 1)))
    g_bary = mean(b)
    g_face = samples.face[cells][g_cell]
    g_pts = np.einsum("gj,gjk->gk", g_bary, mesh.vertices[mesh.faces[g_face]])
    g_nrm = interpolated_normals(mesh, g_face, g_bary) if smooth_normals else mesh.face_normals[g_face]
    g_w = samples.weights[cells][g_cell] * counts / float(q * q)
    g_e = mean(np.transpose(e, (1, 2, 0, 3)).reshape(len(cell), nL, 3))  # (G, nL, 3)
    keep = ~split
    out = SurfaceSamples(np.r_[samples.points[keep], g_pts], np.r_[samples.normals[keep], g_nrm],
                         np.r_[samples.weights[keep], g_w], np.r_[samples.face[keep], g_face],
                         np.r_[samples.bary[keep], g_bary], None)
    e_new = np.concatenate([e_in[:, keep], np.transpose(g_e, (1, 0, 2))], axis=1)
    return out, e_new, int(split.sum())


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
    Only pairs on opposite sides of the plane are tested (the two blocks ``s_o > 0 > s_i`` and
    ``s_o < 0 < s_i``).
    """
    xo = np.asarray(xo, float).reshape(-1, 3)
    xi = np.asarray(xi, float).reshape(-1, 3)
    f = np.ones((len(xo), len(xi)), np.float32)
    for c in field.cracks:
        u = np.asarray(xo - c.point, np.float32)
        v = np.asarray(xi - c.point, np.float32)
        nrm = np.asarray(c.normal, np.float32)
        so_all, si_all = u @ nrm, v @ nrm
        uu_all, vv_all = np.einsum("ij,ij->i", u, u), np.einsum("ij,ij->i", v, v)
        for ia, ib in ((so_all > 0, si_all < 0), (so_all < 0, si_all > 0)):  # the two opposite-side blocks
            ia, ib = np.flatnonzero(ia), np.flatnonzero(ib)
            if not len(ia) or not len(ib):
                continue
            so, si = so_all[ia, None], si_all[None, ib]
            sosi = so * si
            lhs = (so * so) * vv_all[None, ib] + uu_all[ia, None] * (si * si) - 2.0 * sosi * (u[ia] @ v[ib].T)
            dd = so - si
            hit = lhs < np.float32(c.radius_mm ** 2) * dd * dd
            if hit.any():
                blk = np.ix_(ia, ib)
                f[blk] = np.where(hit, f[blk] * np.float32(c.transmission), f[blk])
    return f


#: elements per sub-block of the dipole evaluation (fits the CPU's L2 cache in float32)
_SUB_BLOCK = 1 << 15


def _halves(p: PointParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-point halves of the coefficients, ``(3, n) float32`` each, so that a pair's mean needs one
    addition: ``sigma_s'/2``, ``sigma_t/2`` and ``3 sigma_a / 2`` (for ``sigma_tr^2 = 3 sigma_a sigma_t``)."""
    ss, sa = np.asarray(p.sigma_s_prime, float), np.asarray(p.sigma_a, float)
    f = lambda x: np.ascontiguousarray(x.T, dtype=np.float32)
    return f(0.5 * ss), f(0.5 * (ss + sa)), f(1.5 * sa)


def _rd_channel(r2, hs_a, hs_b, ht_a, ht_b, ha3_a, ha3_b, zv_over_zr) -> np.ndarray:
    """``4 pi R_d`` of one channel (no boundary transmissions, no cracks), float32, shaped like ``r2``.

    ``r2``: squared distances (mm^2, float32); the coefficient halves of the two points (see
    :func:`_halves`) broadcast against it (numpy float32 scalars for a homogeneous set of pairs).
    Jensen's dipole with ``alpha' = sigma_s'/sigma_t``, ``z_r = 1/sigma_t``, ``z_v = z_r (1 + 4A/3)``,
    written with few array passes: ``sum_z z (1 + sigma_tr d) e^{-sigma_tr d} / d^3`` times alpha'.
    """
    one = np.float32(1.0)
    st = ht_a + ht_b
    zr = one / st
    nstr = -np.sqrt((ha3_a + ha3_b) * st)  # -sigma_tr
    zr2 = zr * zr
    acc = None
    for k in (one, np.float32(zv_over_zr)):  # the real and the virtual source
        d2 = r2 + (zr2 if k == one else zr2 * (k * k))
        d = np.sqrt(d2)
        t = nstr * d  # -sigma_tr d
        term = (one - t) * np.exp(t)
        d2 *= d
        term /= d2
        term *= zr if k == one else zr * k
        if acc is None:
            acc = term
        else:
            acc += term
    acc *= (hs_a + hs_b) * zr  # alpha'
    return acc


def dipole_kernel(field: MaterialField, xo, po: PointParams, xi, pi: PointParams, soften_mm: float = 0.0,
                  with_tau: bool = True, crack: np.ndarray | None = None) -> np.ndarray:
    """``(3, a, b) float32``: R_d(x_i[b], x_o[a]) per channel exactly as
    :meth:`MaterialField.rd_cross` defines it (dipole of the mean coefficients, cracks), evaluated
    at the softened distance of :func:`softened_r2` with radius ``soften_mm`` (0: exact).
    ``with_tau=False`` leaves out the boundary transmissions ``tau_i tau_o`` (the caller folds them
    into its weights). Evaluated in cache-sized sub-blocks of rows (memory traffic, not arithmetic,
    bounds this on a CPU). The field's R_d is symmetric, so ``dipole_kernel(f, y, py, x, px)`` is
    the transpose of ``dipole_kernel(f, x, px, y, py)``. ``crack``: the ``(a, b)`` result of
    :func:`crack_factor` when the caller has it already."""
    xo = np.asarray(xo, float).reshape(-1, 3)
    xi = np.asarray(xi, float).reshape(-1, 3)
    a, b = len(xo), len(xi)
    out = np.empty((3, a, b), np.float32)
    if a == 0 or b == 0:
        return out
    homo = _homogeneous(po, pi)
    _, _, zr1, zv1 = dipole_constants(1.0, 1.0, field.eta)
    zv_over_zr = np.float32(zv1 / zr1)  # 1 + 4A/3, independent of the coefficients
    ho, hi = _halves(po), _halves(pi)
    tau_o = np.ascontiguousarray(np.asarray(po.tau, float).T, dtype=np.float32)  # (3, a)
    tau_i = np.ascontiguousarray(np.asarray(pi.tau, float).T, dtype=np.float32)
    c4pi = np.float32(1.0 / (4.0 * np.pi))
    rows = max(1, _SUB_BLOCK // b)
    r2_all = softened_r2(_sq_dist(xo, xi), soften_mm).astype(np.float32)
    crack_all = None if not field.cracks else crack_factor(field, xo, xi) if crack is None else crack
    for r0 in range(0, a, rows):  # cache-sized blocks of rows, vectorised inside
        sl = slice(r0, r0 + rows)
        r2 = r2_all[sl]
        for c in range(3):  # channels
            if homo:
                args = [h[c, 0] for pair in zip(ho, hi) for h in pair]
            else:
                args = [x for h_o, h_i in zip(ho, hi) for x in (h_o[c, sl, None], h_i[c, None, :])]
            acc = _rd_channel(r2, *args, zv_over_zr)
            if with_tau:
                acc *= (c4pi * tau_o[c, sl, None]) * tau_i[c, None, :]
            else:
                acc *= c4pi
            if crack_all is not None:
                acc *= crack_all[sl]
            out[c, sl] = acc
    return out


# --------------------------------------------------------------------------------------- images

def truth_radiance_at(mesh: Mesh, field: MaterialField, lights, points, normals, view_dirs, eta: float | None = None,
                      fresnel: bool = True, n_samples: int = TRUTH_SAMPLES, near_radius_mm: float | None = None,
                      samples: SurfaceSamples | None = None,
                      progress: Callable[[int, int], None] | None = None, near_field: str = "quadrature",
                      near_grid: tuple[int, int] = NEAR_GRID, smooth_normals: bool = True,
                      edge_refine: int = EDGE_REFINE) -> np.ndarray:
    """True exitant radiance at surface ``points (P, 3)`` with unit ``normals (P, 3)`` towards unit
    ``view_dirs (P, 3)`` (from the point to the viewer): ``(n_lights, P, 3) float64`` mW mm^-2 sr^-1.

    ``near_field``: ``"quadrature"`` (default: the near disk integrated with the true irradiance on
    a ``near_grid`` = (rings, angles) polar grid, :mod:`.truth_near`) or ``"flat"`` (the disk lit
    like x_o). ``edge_refine`` q: surface samples whose cell a light edge crosses are split into
    their lit and unlit parts, found on q^2 points (:func:`refine_at_edges`; 1: off). ``smooth_normals``: shading normals of the near-field
    grid points and split samples (interpolated, or the facets'; the given samples keep their own).
    """
    eta = field.eta if eta is None else float(eta)
    lights = check_lights(mesh, lights)
    if near_field not in NEAR_FIELD_MODES:
        raise InputError(f"near_field = {near_field!r}", fix=f"use one of {NEAR_FIELD_MODES}")
    xo = np.asarray(points, float).reshape(-1, 3)
    no = np.asarray(normals, float).reshape(-1, 3)
    S = surface_samples(mesh, n_samples, smooth_normals) if samples is None else samples
    rho = NEAR_RADIUS_SPACINGS * S.spacing_mm if near_radius_mm is None else float(near_radius_mm)
    if rho <= 0:
        raise InputError(f"near_radius_mm = {rho}, expected > 0")
    # light entering at the samples: E_j Ft_i(x_j) a_j tau_j, (3, S, n_lights) float32
    e_in = truth_entering(mesh, S.points, S.normals, lights, eta, fresnel)
    S, e_in, _ = refine_at_edges(mesh, S, e_in, lights, eta, fresnel, int(edge_refine), smooth_normals)
    pi_ = field.params(S.points)
    w = e_in * S.weights[None, :, None] * pi_.tau[None]  # (nL, S, 3)
    W = np.ascontiguousarray(np.transpose(w, (2, 1, 0)), dtype=np.float32)
    # the near part: what the softened far kernel leaves out, inside rho of each pixel's point
    po = field.params(xo)
    B = near_field_part(mesh, field, lights, xo, no, po, rho, eta, fresnel, near_field, near_grid, smooth_normals)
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
                progress: Callable[[int, int], None] | None = None, smooth_normals: bool = True,
                near_field: str = "quadrature", near_grid: tuple[int, int] = NEAR_GRID,
                edge_refine: int = EDGE_REFINE) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth radiance images: ``(images (n_lights, H, W, 3) float32, mask (H, W) bool)``.

    ``eta`` (default: the field's) sets the Fresnel factors; ``fresnel=False`` sets them to 1.
    ``n_samples`` surface samples (about), ``near_radius_mm`` the split radius (default
    ``NEAR_RADIUS_SPACINGS`` sample spacings); ``near_field``, ``near_grid`` and ``edge_refine``
    as in :func:`truth_radiance_at`. See the module docstring for the
    method and its approximation. Normals (cosines, Fresnel factors, shadow-ray offsets) are the
    face normals — the geometry the virtual rig captures with — or, with ``smooth_normals``, the
    interpolated vertex normals the model is shaded with (a smooth object the mesh approximates).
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
                              n_samples, near_radius_mm, samples=S, progress=progress, near_field=near_field,
                              near_grid=near_grid, smooth_normals=smooth_normals, edge_refine=edge_refine)
        img[:, idx] = L
    return img.reshape(len(lights), H, W, 3), hit.reshape(H, W)


def __getattr__(name: str):
    """``truth_F`` and ``triangle_rule`` live in :mod:`.truth_throughput` (imported on first use: it
    imports this module's kernel)."""
    if name in ("truth_F", "triangle_rule"):
        from . import truth_throughput

        return getattr(truth_throughput, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["SurfaceSamples", "subdivision_bary", "face_samples", "surface_samples", "sub_cells", "refine_at_edges",
           "dipole_kernel", "crack_factor", "softened_r2", "near_term", "interpolated_normals", "truth_radiance_at",
           "truth_image", "TRUTH_SAMPLES", "NEAR_RADIUS_SPACINGS", "NEAR_GRID", "EDGE_REFINE", "SPLIT_CONTRAST",
           "NEAR_FIELD_MODES", "KERNEL_BLOCK"]
