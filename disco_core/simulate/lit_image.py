"""Radiance images of the lit object: the laser response per pixel and the fully lit image (paper §3.2, §4).

- :func:`rd_weighted_sum` evaluates, for many laser positions at once, the subsurface part of paper
  Eq. 1 at every pixel's own surface point: ``sum_s w_s R_d(x_s, x_o)`` with the ground-truth
  :class:`~disco_core.simulate.material_field.MaterialField`. It is the same formula as
  ``MaterialField.rd_cross`` (dipole with the mean of the two points' coefficients, boundary
  transmissions, cracks), evaluated in float32 on cache-sized tiles and summed over the beam's sub-rays
  on the fly (cracks only where a path crosses a crack plane), which makes it ~20x faster than
  ``rd_cross`` on the demo field and never holds the ``(a, b, 3)`` array. Relative agreement with
  ``rd_cross`` is ~1e-5 (tested); the frames are stored as half floats (~5e-4) anyway.
- :func:`render_lit` is the fully lit image of each view used for silhouette registration (paper §4:
  "two spotlights ... on both sides of the camera"): Lambertian shading with the material's total diffuse
  reflectance as albedo, shadows by ray casting, background 0. It departs from reality on purpose: no
  subsurface glow, since only the silhouette is used.
"""
from __future__ import annotations

import numpy as np

from ..constants import RAY_OFFSET_MM
from ..geometry.frames import Camera
from ..geometry.mesh import Mesh
from ..geometry.raycast import unoccluded_towards
from ..optics.dipole import dipole_total_reflectance
from ..optics.fresnel import diffuse_fresnel_reflectance
from .material_field import MaterialField, PointParams

#: target number of pair elements per tile (float32: ~256 KiB, stays in L2)
_TILE = 1 << 16
#: position of the spot lights of the lit image: this fraction of the camera distance to either side
LIT_LIGHT_OFFSET = 0.35
#: the brightest lit-image pixel is about this fraction of full scale
LIT_EXPOSURE = 0.4
#: shading floor of the lit image (fraction of a frontal spot light): the object's own glow and the room's
#: fill light, so that no visible object pixel is black (a shadowed or grazing part of a translucent
#: object still shows; the silhouette registration needs every object pixel)
LIT_AMBIENT = 0.03


def _crack_factor(field: MaterialField, xi: np.ndarray, xo: np.ndarray) -> np.ndarray | None:
    """``(a, b) float32`` product of crack transmissions (``Crack.factor`` evaluated only where a path
    crosses the crack plane), or ``None`` when no path crosses any crack."""
    out = None
    for c in field.cracks:
        si = (xi - c.point) @ c.normal
        so = (xo - c.point) @ c.normal
        ia, ib = np.nonzero(si[:, None] * so[None, :] < 0)
        if len(ia) == 0:
            continue
        t = si[ia] / (si[ia] - so[ib])
        p = xi[ia] + t[:, None] * (xo[ib] - xi[ia])
        inside = np.linalg.norm(p - c.point, axis=1) < c.radius_mm
        if not inside.any():
            continue
        if out is None:
            out = np.ones((len(xi), len(xo)), np.float32)
        out[ia[inside], ib[inside]] *= np.float32(c.transmission)
    return out


def rd_weighted_sum(field: MaterialField, xi: np.ndarray, wi: np.ndarray, pi: PointParams,
                    xo: np.ndarray, po: PointParams, channels=(0, 1, 2)) -> np.ndarray:
    """``out[k, j, i] = sum_s wi[k, s, c] * R_d(xi[k, s], xo[j])[c]`` for ``c = channels[i]``.

    ``xi (k, S, 3)`` float64 mm entry points (S sub-rays per laser position), ``wi (k, S)`` or ``(k, S, 3)``
    weights (zero for a sub-ray that missed), ``pi`` the :class:`PointParams` of ``xi.reshape(-1, 3)``;
    ``xo (m, 3)`` exit points with params ``po``. Returns ``(k, m, len(channels)) float32`` in mm^-2
    times the weights' unit. Same formula as :meth:`MaterialField.rd_cross`; the cost is proportional
    to the number of channels.
    """
    k, S = xi.shape[:2]
    m = len(xo)
    channels = tuple(int(c) for c in channels)
    out = np.zeros((k, m, len(channels)), np.float32)
    if k == 0 or m == 0:
        return out
    xi_f = xi.reshape(-1, 3)
    c0 = 0.5 * (xi_f.mean(0) + xo.mean(0))  # centre the coordinates: r^2 from a matmul stays accurate
    ai, ao = xi_f - c0, xo - c0
    ni, no = np.einsum("ij,ij->i", ai, ai), np.einsum("ij,ij->i", ao, ao)
    fdr = diffuse_fresnel_reflectance(field.eta)
    kz = np.float32(1.0 + 4.0 * (1.0 + fdr) / (1.0 - fdr) / 3.0)
    f32 = np.float32
    hss_i, hsa_i = (0.5 * pi.sigma_s_prime).astype(f32), (0.5 * pi.sigma_a).astype(f32)
    hss_o, hsa_o = (0.5 * po.sigma_s_prime).astype(f32), (0.5 * po.sigma_a).astype(f32)
    w = np.asarray(wi, dtype=np.float64).reshape(k * S, -1)
    wt = (w * pi.tau).astype(f32)  # entry weight and entry boundary transmission
    tau_o = (po.tau / (4.0 * np.pi)).astype(f32)
    uniform = not field.veins  # constant coefficients: the dipole constants are the same for all pairs
    kc = max(1, min(k, _TILE // max(S * min(m, 4096), 1)))
    mc = max(1, min(m, _TILE // (kc * S)))
    for k0 in range(0, k, kc):
        k1 = min(k, k0 + kc)
        r0, r1 = k0 * S, k1 * S
        for j0 in range(0, m, mc):
            j1 = min(m, j0 + mc)
            r2 = ni[r0:r1, None] + no[None, j0:j1] - 2.0 * (ai[r0:r1] @ ao[j0:j1].T)
            r2 = np.maximum(r2, 0.0).astype(f32)
            crack = _crack_factor(field, xi_f[r0:r1], xo[j0:j1]) if field.cracks else None
            for i, c in enumerate(channels):
                if uniform:
                    ss = hss_i[r0, c] + hss_o[j0, c]
                    sa = hsa_i[r0, c] + hsa_o[j0, c]
                else:
                    ss = np.add.outer(hss_i[r0:r1, c], hss_o[j0:j1, c])
                    sa = np.add.outer(hsa_i[r0:r1, c], hsa_o[j0:j1, c])
                st = ss + sa
                zr = f32(1.0) / st
                s_tr = np.sqrt(f32(3.0) * sa * st)
                rd = _pole(r2, zr, s_tr)
                rd += _pole(r2, zr * kz, s_tr)
                rd *= ss * zr  # alpha'
                rd *= wt[r0:r1, c, None]
                if crack is not None:
                    rd *= crack
                out[k0:k1, j0:j1, i] = rd.reshape(k1 - k0, S, j1 - j0).sum(1) * tau_o[None, j0:j1, c]
    return out


def _pole(r2: np.ndarray, z, s_tr) -> np.ndarray:
    """``z (1 + s_tr d) exp(-s_tr d) / d^3`` with ``d = sqrt(r2 + z^2)`` (one dipole pole), float32."""
    d = np.sqrt(r2 + z * z)
    sd = s_tr * d
    e = np.exp(-sd)
    e *= sd + 1.0
    e *= z
    d3 = d * d
    d3 *= d
    e /= d3
    return e


def render_lit(mesh: Mesh, field: MaterialField, camera: Camera, hit: np.ndarray, points: np.ndarray,
               normals: np.ndarray, value_at_full_scale: float) -> np.ndarray:
    """The fully lit image ``(H, W, 3) float32`` of one view (frame values; background 0).

    ``hit (H*W,) bool`` pixels that see the object, ``points, normals (n_hit, 3)`` their surface points
    and unit normals in world mm. Two point lights sit beside the camera (``LIT_LIGHT_OFFSET`` of its
    distance to the object to the left and right); shading is Lambertian with the albedo
    ``R_total(x) tau(x)^2`` of the ground-truth material, shadows are cast, and never darker than
    ``LIT_AMBIENT`` (glow and fill light).
    """
    img = np.zeros((camera.height * camera.width, 3), np.float32)
    if len(points) == 0:
        return img.reshape(camera.height, camera.width, 3)
    c = camera.center
    dist = float(np.linalg.norm(c - mesh.vertices.mean(0)))
    side = camera.R[0] * LIT_LIGHT_OFFSET * dist
    up = -camera.R[1] * 0.1 * dist
    p = field.params(points)
    albedo = dipole_total_reflectance(p.sigma_s_prime, p.sigma_a, field.eta) * p.tau**2
    shade = np.zeros(len(points))
    for light in (c + side + up, c - side + up):
        to = light - points
        d2 = np.einsum("ij,ij->i", to, to)
        cos = np.einsum("ij,ij->i", normals, to) / np.sqrt(np.maximum(d2, 1e-12))
        lit = cos > 0
        vis = np.zeros(len(points), bool)
        vis[lit] = unoccluded_towards(mesh, points[lit] + normals[lit] * RAY_OFFSET_MM, normals[lit], light)
        shade += np.where(vis, np.maximum(cos, 0.0), 0.0) * dist**2 / np.maximum(d2, 1e-12)
    shade = np.maximum(shade, 2.0 * LIT_AMBIENT)  # the glow / fill-light floor
    val = LIT_EXPOSURE * value_at_full_scale * 0.5 * shade[:, None] * albedo / max(float(albedo.max()), 1e-12)
    img[hit] = val.astype(np.float32)
    return img.reshape(camera.height, camera.width, 3)
