"""The compiled walk's boundary and medium primitives (:mod:`.kernel`; the numpy twins are
:mod:`.boundary` and :mod:`.medium`): ray casts through the engine's BVH, the safe distance, a point's
facet and its distance to the facet's border, the medium's coefficients, patches, cracks and the ratio-tracked
transmittance. The array layouts are :mod:`.kernel`'s docstring's.
"""
from __future__ import annotations

import math

import numpy as np

from .bvh import bvh_cast
from .kernel_scalar import _TWO_PI, rand_exp
from ...numba_support import njit

# ---------------------------------------------------------------------------------------------- boundary
# the argument groups, in this order wherever they appear:
#   B = gp, nodes, info, tris, prim, stk          (ray casts)
#   F = fac, nbp, nbi                              (facets, one-rings)
#   M = mp, veins, patches, cracks                 (medium)
#   S = st, sol_f, sol_y, sol_v                    (random stream, solution scratch)
@njit(cache=True)
def cast(gp, nodes, info, tris, prim, stk, ox, oy, oz, dx, dy, dz, tmax, any_hit):
    """First boundary hit ``(t, face)`` (``(inf, -1)``: none) of ``o + t d``, ``0 < t <= tmax``."""
    if gp[0] == 0.0:
        return bvh_cast(nodes, info, tris, prim, stk, ox - gp[2], oy - gp[3], oz - gp[4], dx, dy, dz, tmax, any_hit)
    # the slab z_bottom <= z <= 0 (SlabBoundary.intersect)
    zb = gp[1]
    t_top = np.inf
    t_bot = np.inf
    if dz != 0.0:
        t = -oz / dz
        if t > 0.0:
            t_top = t
        if zb > -np.inf:
            t = (zb - oz) / dz
            if t > 0.0:
                t_bot = t
    if t_top <= t_bot:
        t, f = t_top, 0
    else:
        t, f = t_bot, 1
    if t < np.inf and t <= tmax:
        return t, f
    return np.inf, -1


@njit(cache=True)
def safe_distance(gp, sdf, x, y, z):
    """:meth:`~.boundary.MeshBoundary.safe_distance` (the grid) or the slab's exact distance."""
    if gp[0] == 1.0:
        d = -z
        if gp[1] > -np.inf:
            d = min(d, z - gp[1])
        return max(d, 0.0)
    cell = gp[9]
    i = int(math.floor((x - gp[6]) / cell))
    j = int(math.floor((y - gp[7]) / cell))
    k = int(math.floor((z - gp[8]) / cell))
    n0, n1, n2 = int(gp[10]), int(gp[11]), int(gp[12])
    if i < 0 or j < 0 or k < 0 or i >= n0 or j >= n1 or k >= n2:
        return 0.0
    return float(sdf[(i * n1 + j) * n2 + k])


@njit(cache=True)
def _bary(fac, f, yx, yy, yz):
    vx, vy, vz = yx - fac[f, 0], yy - fac[f, 1], yz - fac[f, 2]
    d20 = vx * fac[f, 6] + vy * fac[f, 7] + vz * fac[f, 8]
    d21 = vx * fac[f, 9] + vy * fac[f, 10] + vz * fac[f, 11]
    w1 = (fac[f, 14] * d20 - fac[f, 13] * d21) * fac[f, 15]
    w2 = (fac[f, 12] * d21 - fac[f, 13] * d20) * fac[f, 15]
    return 1.0 - w1 - w2, w1, w2


@njit(cache=True)
def in_facet(gp, fac, f, yx, yy, yz, slack):
    if gp[0] == 1.0:
        return True
    b0, b1, b2 = _bary(fac, f, yx, yy, yz)
    return b0 >= -slack and b1 >= -slack and b2 >= -slack


@njit(cache=True)
def near_edge(gp, fac, f, yx, yy, yz, l_i, cos_i):
    """:meth:`~.boundary.MeshBoundary.near_edge` for one exit point (never on the slab)."""
    if gp[0] == 1.0:
        return False
    b0, b1, b2 = _bary(fac, f, yx, yy, yz)
    d_edge = min(min(max(b0, 0.0), 1.0) * fac[f, 16], min(max(b1, 0.0), 1.0) * fac[f, 17])
    d_edge = min(d_edge, min(max(b2, 0.0), 1.0) * fac[f, 18])
    reach = 3.0 * l_i * fac[f, 19] / max(cos_i, 1e-3)
    return d_edge <= reach + 1e-9 * gp[5]


# ---------------------------------------------------------------------------------------------- medium
@njit(cache=True)
def coefficients(mp, veins, x, y, z):
    """``(sigma_s, sigma_a)`` at a point (:meth:`~.medium.Medium.coefficients`)."""
    ss, sa = mp[0], mp[1]
    V = veins
    for i in range(V.shape[0]):
        s = x * V[i, 0] + y * V[i, 1] + z * V[i, 2]
        s += V[i, 5] * math.sin(_TWO_PI * (x * V[i, 6] + y * V[i, 7] + z * V[i, 8]) / V[i, 9])
        ph = s % V[i, 3]
        dist = min(ph, V[i, 3] - ph)
        q = dist / (0.5 * V[i, 4])
        wv = V[i, 10] * math.exp(-0.5 * q * q)
        ss = (1.0 - wv) * ss + wv * V[i, 11]
        sa = (1.0 - wv) * sa + wv * V[i, 12]
    return ss, sa


@njit(cache=True)
def boundary_tau(P, x, y, z):
    """The coating's transmission at a boundary point (1 without patches)."""
    t = 1.0
    for i in range(P.shape[0]):
        dx, dy, dz = x - P[i, 0], y - P[i, 1], z - P[i, 2]
        d = math.sqrt(dx * dx + dy * dy + dz * dz)
        s = min(max((P[i, 3] - d) / max(P[i, 4], 1e-6) + 0.5, 0.0), 1.0)
        t *= 1.0 - s * s * (3.0 - 2.0 * s) * (1.0 - P[i, 5])
    return t


@njit(cache=True)
def crack_factor(C, ax, ay, az, bx, by, bz):
    f = 1.0
    for i in range(C.shape[0]):
        s0 = (ax - C[i, 0]) * C[i, 3] + (ay - C[i, 1]) * C[i, 4] + (az - C[i, 2]) * C[i, 5]
        s1 = (bx - C[i, 0]) * C[i, 3] + (by - C[i, 1]) * C[i, 4] + (bz - C[i, 2]) * C[i, 5]
        if s0 * s1 < 0.0:
            t = s0 / (s0 - s1)
            qx = ax + t * (bx - ax) - C[i, 0]
            qy = ay + t * (by - ay) - C[i, 1]
            qz = az + t * (bz - az) - C[i, 2]
            if math.sqrt(qx * qx + qy * qy + qz * qz) < C[i, 6]:
                f *= C[i, 7]
    return f


@njit(cache=True)
def transmittance(mp, veins, cracks, ax, ay, az, bx, by, bz, st):
    """:meth:`~.medium.Medium.transmittance` of one segment: exact or ratio tracking, times cracks."""
    ux, uy, uz = bx - ax, by - ay, bz - az
    L = math.sqrt(ux * ux + uy * uy + uz * uz)
    if mp[6] != 0.0:
        T = math.exp(-(mp[0] + mp[1]) * L)
    else:
        T = 1.0
        if L > 0.0:
            ux, uy, uz = ux / L, uy / L, uz / L
            t = 0.0
            mu = mp[4]
            mean = 1.0 / mu
            while True:
                t += rand_exp(st, mean)
                if t >= L:
                    break
                ss, sa = coefficients(mp, veins, ax + t * ux, ay + t * uy, az + t * uz)
                T *= 1.0 - (ss + sa) / mu
                if T <= 0.0:
                    break
    if cracks.shape[0]:
        T *= crack_factor(cracks, ax, ay, az, bx, by, bz)
    return T


# ---------------------------------------------------------------------------------------------- connections
