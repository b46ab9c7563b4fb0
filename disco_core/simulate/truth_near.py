"""The near field of the ground-truth renderer, with the true irradiance (paper §3 Eq. 1; §8 and
Figure 10: a slide projector's sharp shadow edge).

:mod:`disco_core.simulate.truth_render` splits Eq. 1 at a radius rho by singularity subtraction: a
*softened* far kernel summed over stratified surface samples, plus the near part

    N(x_o) = ∫_{|x - x_o| < rho} (R_d(r) - R_d(r_s)) E(x) Ft_i(x) dA

which holds what the softening removed (``r_s`` is the softened distance of :func:`softened_r2`).
Two ways to evaluate it:

- ``"flat"`` (the backbone issue's): ``E(x) Ft_i(x) ≈ E(x_o) Ft_i(x_o)`` over the disk, so
  ``N = near_term(x_o) E(x_o) Ft_i(x_o)`` with :func:`near_term` in closed form. Exact for
  irradiance linear across the disk; a shadow edge sharper than rho is blurred over rho (the old
  default, kept for comparison).
- ``"quadrature"`` (default): a polar grid on the tangent plane of ``x_o`` within rho —
  Gauss-Legendre in the kernel's *cumulative* variable ``t = W(r) / W(rho)`` with
  ``W(r) = ∫_0^r D(s) 2 pi s ds``, ``D = R_d - R_d(r_s)`` of a reference material (the median
  coefficients of the pixels, channel mean), so that every ring carries about the same share of
  the kernel and a discontinuity of E costs at most one ring's share; the per-pixel, per-channel
  weights are ``D_c(r; x_o) / D_ref(r)`` times the substitution's Jacobian, then rescaled so that
  they sum to :func:`near_term` exactly (so uniform light gives the flat result to rounding).
  Angles are uniform, each ring rotated by the golden ratio against the previous one (a straight
  edge does not line up with all rings). Each grid point is moved onto the surface by a ray cast
  from ``rho`` above the tangent plane back along ``-n`` (Embree); irradiance, shadows and the
  Fresnel factor are those of that surface point with its own (interpolated) normal — the same
  E the far samples see (the truth's own light integration, :mod:`.truth_lights`). A grid point
  whose ray misses, lands farther than rho from the plane or on a facet facing away (a disk
  overhanging an ear's rim or a crease) falls back to
  ``E(x_o) Ft_i(x_o)``, the flat rule. The kernel itself stays the flat, locally homogeneous one
  (distances measured in the tangent plane, coefficients of x_o).

Cost: ``n_r x n_theta`` (default :data:`NEAR_GRID` = 8 x 16) projection rays plus one shadow ray
per light per grid point and pixel, vectorised over pixels x grid points in blocks of
:data:`NEAR_BLOCK` points (docs/rendering.md gives measured accuracy and time).
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..geometry.mesh import Mesh, interpolated_normals
from ..geometry.raycast import first_hits
from ..optics.dipole import dipole_rd
from .material_field import MaterialField, PointParams
from .truth_lights import ft, tangent_basis, truth_entering

#: near-field evaluation modes of the truth renderer
NEAR_FIELD_MODES = ("quadrature", "flat")
#: default near-field grid: rings (Gauss-Legendre in the kernel's cumulative variable) x angles
NEAR_GRID = (8, 16)
#: grid points (pixels x grid points) per block of the near-field quadrature (~100 MB of temporaries)
NEAR_BLOCK = 300_000
#: Gauss-Legendre order of the closed-form near term's radial integral of the softened kernel
_NEAR_GL = 32
#: fine radial grid of the cumulative kernel (node placement only; weights are rescaled exactly)
_CUM_POINTS = 4096
#: a projected grid point counts when its facet's normal has at least this cosine with the pixel's
_MIN_COS_PROJECTED = 0.2


def softened_r2(r2, rho: float) -> np.ndarray:
    """Squared softened distance ``r^2 + rho^2 (1 - r^2/rho^2)^3 / 3`` inside ``rho``, ``r^2`` outside.

    C^2 at ``r = rho`` and never below ``rho / sqrt(3)``: the far kernel ``R_d(softened r)`` is
    smooth (no kink for the quadrature), and it differs from ``R_d`` only inside the disk of radius rho.
    """
    r2 = np.asarray(r2, dtype=np.float64)
    if rho <= 0:
        return r2
    t = np.maximum(1.0 - r2 / (rho * rho), 0.0)
    return r2 + (rho * rho) * t * t * t / 3.0


def _kernel_difference(r, ss, sa, eta: float, rho: float) -> np.ndarray:
    """``R_d(r) - R_d(r_s)`` for distances ``r (..., q, 1)`` and coefficients broadcasting against them."""
    rs = np.sqrt(softened_r2(r * r, rho))
    return np.maximum(dipole_rd(r, ss, sa, eta) - dipole_rd(rs, ss, sa, eta), 0.0)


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


def radial_nodes(field: MaterialField, po: PointParams, rho: float, n_r: int) -> tuple[np.ndarray, np.ndarray]:
    """Rings of the near-field grid: ``(r (n_r,) mm, weight (n_r,) mm^2 / D_ref(r))`` such that
    ``∫_0^rho f(r) D_ref(r) 2 pi r dr ≈ sum_k weight_k D_ref(r_k) f(r_k)`` — Gauss-Legendre in the
    cumulative variable of the reference kernel ``D_ref`` (median coefficients of ``po``, channel mean)."""
    ss = np.median(np.asarray(po.sigma_s_prime, float).reshape(-1, 3), axis=0)
    sa = np.median(np.asarray(po.sigma_a, float).reshape(-1, 3), axis=0)
    rf = rho * (np.arange(_CUM_POINTS) + 0.5) / _CUM_POINTS
    dens = _kernel_difference(rf[:, None], ss[None], sa[None], field.eta, rho).mean(axis=1) * 2.0 * np.pi * rf
    cum = np.concatenate([[0.0], np.cumsum(dens) * (rho / _CUM_POINTS)])
    total = cum[-1]
    if not total > 0:
        raise InputError(f"near-field kernel vanishes for rho = {rho} mm", fix="use a larger near_radius_mm")
    g, gw = np.polynomial.legendre.leggauss(int(n_r))
    t, wt = 0.5 * (g + 1.0), 0.5 * gw
    r = np.interp(t * total, cum, np.r_[0.0, rf + 0.5 * rho / _CUM_POINTS])
    d_ref = _kernel_difference(r[:, None], ss[None], sa[None], field.eta, rho).mean(axis=1)
    # dW/dr = D_ref 2 pi r, so dr = total dt / (D_ref 2 pi r): weight of f(r_k) D_ref(r_k) 2 pi r_k dr
    return r, wt * total / np.maximum(d_ref, 1e-300)


def near_grid(field: MaterialField, xo, no, po: PointParams, rho: float, grid=NEAR_GRID
              ) -> tuple[np.ndarray, np.ndarray]:
    """The near-field grid of pixels ``xo (P, 3)`` with unit normals ``no (P, 3)``:
    ``(points (P, G, 3) mm on the tangent planes, weights (P, G, 3) float64)``, ``G = n_r n_theta``;
    ``sum_g weights[p, g] * e(x_g)`` approximates ``∫_disk (R_d(r) - R_d(r_s)) e(x) dA`` and the
    weights sum to :func:`near_term` exactly."""
    n_r, n_t = (int(v) for v in grid)
    if n_r < 1 or n_t < 1:
        raise InputError(f"near-field grid {grid}", fix="use at least 1 ring and 1 angle, e.g. (8, 16)")
    xo = np.asarray(xo, float).reshape(-1, 3)
    no = np.asarray(no, float).reshape(-1, 3)
    r, w = radial_nodes(field, po, rho, n_r)
    D = _kernel_difference(r[None, :, None], po.sigma_s_prime[:, None, :], po.sigma_a[:, None, :], field.eta, rho)
    wr = D * w[None, :, None] * (po.tau**2)[:, None, :]  # (P, n_r, 3)
    target = near_term(field, xo, po, rho)  # (P, 3)
    s = wr.sum(axis=1)
    wr *= np.where(s > 0, target / np.where(s > 0, s, 1.0), 0.0)[:, None, :]
    phase = np.mod(np.arange(n_r) * 0.6180339887498949, 1.0)
    theta = 2.0 * np.pi * (np.arange(n_t)[None, :] + phase[:, None]) / n_t  # (n_r, n_t)
    t1, t2 = tangent_basis(no)
    cx = (r[:, None] * np.cos(theta)).ravel()  # (G,)
    cy = (r[:, None] * np.sin(theta)).ravel()
    pts = xo[:, None, :] + cx[None, :, None] * t1[:, None, :] + cy[None, :, None] * t2[:, None, :]
    wts = np.repeat(wr / n_t, n_t, axis=1)  # (P, G, 3): ring k's weight spread over its angles
    return pts, wts


def project_to_surface(mesh: Mesh, points, normals, height: float, smooth_normals: bool = True
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Move tangent-plane ``points (m, 3)`` onto the surface along their pixel's unit ``normals (m, 3)``:
    a ray from ``height`` above each point along ``-n``. Returns ``(ok (m,) bool, surface points
    (m, 3), shading normals (m, 3))``; ``ok`` is False where the ray misses, lands more than
    ``height`` from the point, or on a facet facing away from ``n``."""
    p = np.asarray(points, float)
    n = np.asarray(normals, float)
    hit, face, hp, bary = first_hits(mesh, p + height * n, -n)
    ok = hit.copy()
    nrm = np.zeros_like(p)
    if ok.any():
        f = face[ok]
        nrm[ok] = interpolated_normals(mesh, f, bary[ok]) if smooth_normals else mesh.face_normals[f]
        depth = np.einsum("ij,ij->i", p[ok] + height * n[ok] - hp[ok], n[ok])
        good = (np.abs(depth - height) <= height) & (np.einsum("ij,ij->i", nrm[ok], n[ok]) > _MIN_COS_PROJECTED)
        ok[ok] = good
    return ok, np.where(ok[:, None], hp, p), np.where(ok[:, None], nrm, n)


def near_field(mesh: Mesh, field: MaterialField, lights, xo, no, po: PointParams, rho: float, eta: float,
               fresnel: bool = True, mode: str = "quadrature", grid=NEAR_GRID, smooth_normals: bool = True,
               block: int = NEAR_BLOCK) -> np.ndarray:
    """``(n_lights, P, 3) float64``: the near part ``N(x_o)`` of every pixel point ``xo (P, 3)``
    (unit normals ``no``, coefficients ``po``) under every light, mW/mm^2 radiosity before
    ``Ft_o / pi``. ``mode``: ``"quadrature"`` or ``"flat"`` (module docstring); ``lights`` checked
    by the caller."""
    if mode not in NEAR_FIELD_MODES:
        raise InputError(f"near_field = {mode!r}", fix=f"use one of {NEAR_FIELD_MODES}")
    xo = np.asarray(xo, float).reshape(-1, 3)
    no = np.asarray(no, float).reshape(-1, 3)
    flat_in = truth_entering(mesh, xo, no, lights, eta, fresnel)  # (nL, P, 3) light entering at x_o
    if mode == "flat" or len(xo) == 0:
        return near_term(field, xo, po, rho)[None] * flat_in
    G = int(grid[0]) * int(grid[1])
    out = np.zeros((len(lights), len(xo), 3))
    step = max(1, int(block) // G)
    for a0 in range(0, len(xo), step):  # blocks of pixels, vectorised over pixels x grid points
        sl = slice(a0, a0 + step)
        pts, wts = near_grid(field, xo[sl], no[sl], po.take(sl), rho, grid)
        m = pts.shape[0]
        nrep = np.repeat(no[sl], G, axis=0)
        ok, sp_, sn = project_to_surface(mesh, pts.reshape(-1, 3), nrep, rho, smooth_normals)
        E = np.zeros((len(lights), m * G, 3))
        if ok.any():
            E[:, ok] = truth_entering(mesh, sp_[ok], sn[ok], lights, eta, fresnel)
        if not ok.all():  # the flat rule where the disk leaves the surface
            pix = np.repeat(np.arange(m), G)[~ok]
            E[:, ~ok] = flat_in[:, sl][:, pix]
        out[:, sl] = np.einsum("lpgc,pgc->lpc", E.reshape(len(lights), m, G, 3), wts)
    return out


__all__ = ["NEAR_FIELD_MODES", "NEAR_GRID", "NEAR_BLOCK", "ft", "softened_r2", "near_term", "radial_nodes",
           "tangent_basis", "near_grid", "project_to_surface", "near_field"]
