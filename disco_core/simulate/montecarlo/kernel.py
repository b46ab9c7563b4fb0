"""The compiled walk: the same transport as :mod:`.walk` and :mod:`.connect`, one photon at a time in numba
(``[montecarlo] kernel = "numba"``, the default; the numpy path stays the reference, ``kernel = "numpy"``).

Why: the numpy walk spends its time on per-batch overhead of ever smaller arrays (a connection is a dozen
numpy calls on a few hundred rows, ~30 µs each). Here a photon's whole life — delta tracking, the
boundary (:mod:`.bvh` ray casts, Fresnel, Snell), survival biasing, roulette, and at every real collision
the camera or light connections through the refractive boundary (the fixed-point facet search and the
one-ring test of :func:`~.connect.find_exits`, the planar refraction solve, the generalised geometry term,
visibility) — runs in compiled code, photons in parallel over the cores (chunks of photons on threads, each call
releasing the GIL; numba's ``prange`` cannot pass the named tuples of arrays into a parallel loop body).

The estimators are the numpy path's, term for term (docs/montecarlo.md, "Method"); only the random
numbers differ. Per-photon random streams (:mod:`.kernel_scalar`, with the scalar optics; SplitMix64, Steele, Lea, Flood 2014, seeded by a hash of the
walk's seed and the photon's index) make a run independent of the thread count and deterministic per
seed; photons are grouped into chunks that own whole sources (``src``), so every tally a chunk writes
(``images[src]``, ``escaped[src]``, ...) is its own: no races, no atomics, a fixed summation order.

Geometry, medium and tallies arrive as a few packed arrays built by :mod:`.fast` (the only caller): numba
passes a named tuple of ~30 arrays to a non-inlined function at ~250 ns a call (reference counts of every
member), a plain array at ~1 ns, so the hot functions take only the arrays they read:

- ``gp`` (float64): boundary type (0 mesh, 1 slab), slab bottom, mesh centre (3), scale, safe-grid origin
  (3), cell, shape (3), the ball search's radius: factor, least and most (constants ``CONNECT_BALL_*``);
  ``sdf`` the grid's lower bounds (float32, C order);
- ``fac (nf, 32)``: facet point a (3), normal (3), edges e1, e2 (6), d00, d01, d11, 1/den (barycentrics),
  heights over the three edges (3), largest normal angle to the one-ring, unused (4), then one 64-byte
  line for the search's cull: normal (3), its offset n.a, centroid (3), bounding radius about it;
  ``nbp, nbi`` the one-rings (CSR);
- the BVH ``nodes, info, tris, prim`` (:mod:`.bvh`) and ``stk``, its traversal stack;
- ``mp`` (float64): sigma_s, sigma_a, g, eta, majorant, sigma_t,min, homogeneous; ``veins, patches, cracks``;
- ``hp`` (float64): scatter mode, connection probability, depth (mfp), neighbours, pixels per image; the
  cameras, lights and their tallies (:class:`~.fast.KHooks`).
"""
from __future__ import annotations

import math

import numpy as np

from .bvh import STACK, bvh_ball, bvh_cast
from .constants import (BARY_SLACK, CONNECT_ITERATIONS, MAX_STEPS, REFRACT_NEWTON_STEPS, RR_WEIGHT_MIN,
                        RR_WEIGHT_SURVIVE, SURFACE_EPS_MM)
from .kernel_scalar import _TWO_PI, fresnel, hg_phase, hg_sample, rand, rand_exp, refract, seed_stream
from ...constants import EPS_LENGTH_MM
from ...numba_support import njit

#: most refraction solutions kept per connection (the iteration's facet and its one-ring)
MAXSOL = 64
#: most candidate facets of one connection's ball search (find_exits)
BALL_FACETS = 16384

# counters of a chunk (kernel -> WalkStats / hooks)
C_STEPS, C_COLL, C_REAL, C_BHIT, C_CASTS, C_LEAK, C_TRUNC, C_RR, C_CONN, C_SOL = range(10)
N_COUNTERS = 10

# scatter modes
MODE_NONE, MODE_CAMERAS, MODE_LIGHTS = 0, 1, 2
# light kinds of MODE_LIGHTS
L_POINT, L_SPOT, L_DIRECTIONAL, L_PROJECTOR = 0, 1, 2, 3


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
@njit(cache=True)
def plane_refraction(xx, xy, xz, cx, cy, cz, px, py, pz, nx, ny, nz, eta):
    """:func:`~.connect.plane_refraction` for one path: ``(ok, yx, yy, yz)``."""
    h_x = -((xx - px) * nx + (xy - py) * ny + (xz - pz) * nz)
    h_c = (cx - px) * nx + (cy - py) * ny + (cz - pz) * nz
    if not (h_x > 0.0 and h_c > 0.0):
        return False, 0.0, 0.0, 0.0
    fx, fy, fz = xx + h_x * nx, xy + h_x * ny, xz + h_x * nz
    gx, gy, gz = cx - h_c * nx - fx, cy - h_c * ny - fy, cz - h_c * nz - fz
    D = math.sqrt(gx * gx + gy * gy + gz * gz)
    inv = 1.0 / max(D, 1e-300)
    ex, ey, ez = gx * inv, gy * inv, gz * inv
    w = 0.0
    for _ in range(REFRACT_NEWTON_STEPS):
        q = 1.0 + w * w
        sq = math.sqrt(q)
        S = w / (eta * sq)
        a = 1.0 - S * S
        sa = math.sqrt(a)
        G = h_c * w + h_x * S / sa - D
        dG = h_c + h_x / (eta * q * sq * a * sa)
        wn = w - G / dG
        step = abs(wn - w)
        w = wn
        if step <= 1e-13 * (1.0 + w):
            break
    S = w / (eta * math.sqrt(1.0 + w * w))
    r = min(h_x * S / math.sqrt(1.0 - S * S), D)
    return True, fx + r * ex, fy + r * ey, fz + r * ez


@njit(cache=True)
def _solve_verify(gp, nodes, info, tris, prim, stk, fac, eta, xx, xy, xz, cx, cy, cz, f, check_facet):
    """Refraction point on facet ``f`` and whether the ray from x reaches ``f`` first there:
    ``(solved, verified, hit face, yx, yy, yz)``."""
    ok, yx, yy, yz = plane_refraction(xx, xy, xz, cx, cy, cz, fac[f, 0], fac[f, 1], fac[f, 2], fac[f, 3], fac[f, 4],
                                      fac[f, 5], eta)
    if not ok:
        return False, False, -1, 0.0, 0.0, 0.0
    if check_facet and not in_facet(gp, fac, f, yx, yy, yz, BARY_SLACK):
        return False, False, -1, 0.0, 0.0, 0.0
    ux, uy, uz = yx - xx, yy - xy, yz - xz
    L = math.sqrt(ux * ux + uy * uy + uz * uz)
    iL = 1.0 / max(L, 1e-300)
    # unlimited where y may lie off the facet (connect.find_exits): the ray meets f's plane only at y
    lim = L + 10.0 * SURFACE_EPS_MM if check_facet else np.inf
    _, f2 = cast(gp, nodes, info, tris, prim, stk, xx, xy, xz, ux * iL, uy * iL, uz * iL, lim, False)
    return True, f2 == f, f2, yx, yy, yz


@njit(cache=True)
def _may_hold_exit(fac, f, xx, xy, xz, cx, cy, cz, tan_c):
    """Whether facet ``f`` can hold the refraction point of the path x -> c, from its cache line
    ``fac[f, 24:32]`` alone (normal, offset, centroid, bounding radius). The point lies on the facet's
    plane, x behind it and c in front, on the segment from x's foot towards c's foot, no farther than
    ``h_x tan(theta_c)`` (the critical angle, ``tan_c``) nor than c's foot: False when the plane test fails
    or the segment passes the facet's bounding sphere — no refraction solve needed."""
    nx, ny, nz = fac[f, 24], fac[f, 25], fac[f, 26]
    h_x = fac[f, 27] - (xx * nx + xy * ny + xz * nz)
    h_c = cx * nx + cy * ny + cz * nz - fac[f, 27]
    if not (h_x > 0.0 and h_c > 0.0):
        return False
    fx, fy, fz = xx + h_x * nx, xy + h_x * ny, xz + h_x * nz
    gx, gy, gz = cx - h_c * nx - fx, cy - h_c * ny - fy, cz - h_c * nz - fz
    D = math.sqrt(gx * gx + gy * gy + gz * gz)
    qx, qy, qz = fac[f, 28] - fx, fac[f, 29] - fy, fac[f, 30] - fz
    if D > 0.0:
        t = min(max((qx * gx + qy * gy + qz * gz) / D, 0.0), min(D, h_x * tan_c)) / D
        qx, qy, qz = qx - t * gx, qy - t * gy, qz - t * gz
    R = fac[f, 31] * (1.0 + 1e-6) + 1e-6
    return qx * qx + qy * qy + qz * qz <= R * R


@njit(cache=True)
def _add_solution(sol_f, sol_y, ns, f, yx, yy, yz):
    for i in range(ns):
        if sol_f[i] == f:
            return ns
    if ns < MAXSOL:
        sol_f[ns] = f
        sol_y[ns, 0], sol_y[ns, 1], sol_y[ns, 2] = yx, yy, yz
        ns += 1
    return ns


@njit(cache=True)
def find_exits(gp, nodes, info, tris, prim, stk, fac, nbp, nbi, eta, xx, xy, xz, cx, cy, cz, neighbours, sol_f,
               sol_y):
    """:func:`~.connect.find_exits` for one path: the number of verified refraction points, written to
    ``sol_f (MAXSOL,)``, ``sol_y (MAXSOL, 3)``."""
    dx, dy, dz = cx - xx, cy - xy, cz - xz
    L = math.sqrt(dx * dx + dy * dy + dz * dz)
    dx, dy, dz = dx / L, dy / L, dz / L
    t0, f = cast(gp, nodes, info, tris, prim, stk, xx, xy, xz, dx, dy, dz, np.inf, False)
    f0 = f
    ns = 0
    last = -1
    done = False
    if f >= 0:
        for _ in range(CONNECT_ITERATIONS):
            ok, same, f2, yx, yy, yz = _solve_verify(gp, nodes, info, tris, prim, stk, fac, eta, xx, xy, xz, cx, cy, cz,
                                                     f, False)
            if not ok:
                break
            last = f
            if same:
                ns = _add_solution(sol_f, sol_y, ns, f, yx, yy, yz)
                done = True
                break
            if f2 < 0:
                break
            f = f2
    if neighbours >= 1 and last >= 0 and gp[0] == 0.0:
        near = False
        if done:
            yx, yy, yz = sol_y[0, 0], sol_y[0, 1], sol_y[0, 2]
            ux, uy, uz = yx - xx, yy - xy, yz - xz
            li = math.sqrt(ux * ux + uy * uy + uz * uz)
            ci = (ux * fac[last, 3] + uy * fac[last, 4] + uz * fac[last, 5]) / max(li, 1e-300)
            near = near_edge(gp, fac, last, yx, yy, yz, li, ci)
        if near or not done:
            a, b = nbp[last], nbp[last + 1]
            for j in range(a, b + (0 if done else 1)):
                nb = nbi[j] if j < b else last
                ok, same, _, yx, yy, yz = _solve_verify(gp, nodes, info, tris, prim, stk, fac, eta, xx, xy, xz, cx, cy,
                                                        cz, nb, True)
                if ok and same:
                    ns = _add_solution(sol_f, sol_y, ns, nb, yx, yy, yz)
    if neighbours >= 2 and f0 >= 0 and gp[0] == 0.0:
        # every facet near the straight path's exit (connect.find_exits): the ball's leaves, the second half of
        # ``stk`` as the traversal's stack (the casts below use the first)
        r = min(max(gp[14], gp[13] * t0), gp[15])
        cand = stk[2 * STACK:]
        nc = bvh_ball(nodes, info, prim, stk[STACK:2 * STACK], xx + t0 * dx - gp[2], xy + t0 * dy - gp[3],
                      xz + t0 * dz - gp[4], r, cand)
        tan_c = 1.0 / math.sqrt(eta * eta - 1.0) if eta > 1.0 else np.inf
        for j in range(nc):
            g = cand[j]
            if not _may_hold_exit(fac, g, xx, xy, xz, cx, cy, cz, tan_c):
                continue
            ok, same, _, yx, yy, yz = _solve_verify(gp, nodes, info, tris, prim, stk, fac, eta, xx, xy, xz, cx, cy, cz,
                                                    g, True)
            if ok and same:
                ns = _add_solution(sol_f, sol_y, ns, g, yx, yy, yz)
    return ns


@njit(cache=True)
def connect_point(gp, nodes, info, tris, prim, stk, fac, nbp, nbi, mp, veins, patches, cracks, xx, xy, xz, ix, iy,
                  iz, cx, cy, cz, neighbours, st, sol_f, sol_y, sol_v):
    """:func:`~.connect.connect` for one vertex (travelling along ``i``) and outside point ``c``: the number
    of contributing exits, with ``sol_y`` and ``sol_v`` (value = p F_t G T tau) filled."""
    eta = mp[3]
    ns = find_exits(gp, nodes, info, tris, prim, stk, fac, nbp, nbi, eta, xx, xy, xz, cx, cy, cz, neighbours, sol_f,
                    sol_y)
    nv = 0
    e = SURFACE_EPS_MM
    for s in range(ns):
        f = sol_f[s]
        yx, yy, yz = sol_y[s, 0], sol_y[s, 1], sol_y[s, 2]
        nx, ny, nz = fac[f, 3], fac[f, 4], fac[f, 5]
        tx, ty, tz = yx - xx, yy - xy, yz - xz
        l_i = math.sqrt(tx * tx + ty * ty + tz * tz)
        k = 1.0 / max(l_i, 1e-300)
        tx, ty, tz = tx * k, ty * k, tz * k
        ox, oy, oz = cx - yx, cy - yy, cz - yz
        l_o = math.sqrt(ox * ox + oy * oy + oz * oz)
        k = 1.0 / max(l_o, 1e-300)
        ox, oy, oz = ox * k, oy * k, oz * k
        cos_i = tx * nx + ty * ny + tz * nz
        cos_o = ox * nx + oy * ny + oz * nz
        if not (cos_i > 0.0 and cos_o > 0.0 and l_i > 0.0):
            continue
        tv, _ = cast(gp, nodes, info, tris, prim, stk, yx + nx * e, yy + ny * e, yz + nz * e, ox, oy, oz, l_o, True)
        if tv < np.inf:
            continue
        val = hg_phase(mp[2], ix * tx + iy * ty + iz * tz)
        if eta != 1.0:
            val *= 1.0 - fresnel(cos_i, 1.0 / eta)
        val *= 1.0 / ((l_i + eta * l_o) * (l_i * cos_o / cos_i + eta * l_o * cos_i / cos_o))
        val *= transmittance(mp, veins, cracks, xx, xy, xz, yx - tx * e, yy - ty * e, yz - tz * e, st)
        if patches.shape[0]:
            val *= boundary_tau(patches, yx, yy, yz)
        sol_y[nv, 0], sol_y[nv, 1], sol_y[nv, 2] = yx, yy, yz
        sol_f[nv] = f
        sol_v[nv] = val
        nv += 1
    return nv


@njit(cache=True)
def _inner(fac, eta, f, lx, ly, lz):
    """Directional light along ``l``: the inner direction from a vertex towards its exit on facet ``f``
    and the outer cosine ``(ux, uy, uz, cos_o)``."""
    nx, ny, nz = fac[f, 3], fac[f, 4], fac[f, 5]
    cos_o = -(nx * lx + ny * ly + nz * lz)
    if eta != 1.0:
        tx, ty, tz, _ = refract(lx, ly, lz, nx, ny, nz, eta)
    else:
        tx, ty, tz = lx, ly, lz
    return -tx, -ty, -tz, cos_o


@njit(cache=True)
def connect_directional(gp, nodes, info, tris, prim, stk, fac, nbp, nbi, mp, veins, patches, cracks, xx, xy, xz, ix,
                        iy, iz, lx, ly, lz, neighbours, st, sol_f, sol_y, sol_v):
    """:func:`~.connect.connect_directional` for one vertex and a light travelling along unit ``l``."""
    eta = mp[3]
    ns = 0
    last = -1
    done = False
    t0, f = cast(gp, nodes, info, tris, prim, stk, xx, xy, xz, -lx, -ly, -lz, np.inf, False)
    f0 = f
    if f >= 0:
        for _ in range(CONNECT_ITERATIONS):
            ux, uy, uz, cos_o = _inner(fac, eta, f, lx, ly, lz)
            if not cos_o > 0.0:
                break
            last = f
            t2, f2 = cast(gp, nodes, info, tris, prim, stk, xx, xy, xz, ux, uy, uz, np.inf, False)
            if f2 == f:
                ns = _add_solution(sol_f, sol_y, ns, f, xx + t2 * ux, xy + t2 * uy, xz + t2 * uz)
                done = True
                break
            if f2 < 0:
                break
            f = f2
    if neighbours >= 1 and last >= 0 and gp[0] == 0.0:
        a, b = nbp[last], nbp[last + 1]
        for j in range(a, b + (0 if done else 1)):
            nb = nbi[j] if j < b else last
            ux, uy, uz, cos_o = _inner(fac, eta, nb, lx, ly, lz)
            den = ux * fac[nb, 3] + uy * fac[nb, 4] + uz * fac[nb, 5]
            s = -1.0
            if den > 0.0:
                s = ((fac[nb, 0] - xx) * fac[nb, 3] + (fac[nb, 1] - xy) * fac[nb, 4] + (fac[nb, 2] - xz) * fac[nb, 5]) / den
            if not (cos_o > 0.0 and s > 0.0):
                continue
            if not in_facet(gp, fac, nb, xx + s * ux, xy + s * uy, xz + s * uz, BARY_SLACK):
                continue
            t3, f3 = cast(gp, nodes, info, tris, prim, stk, xx, xy, xz, ux, uy, uz, np.inf, False)
            if f3 == nb:
                ns = _add_solution(sol_f, sol_y, ns, nb, xx + t3 * ux, xy + t3 * uy, xz + t3 * uz)
    if neighbours >= 1 and f0 >= 0 and gp[0] == 0.0:  # every facet near the straight exit (find_exits)
        cand = stk[2 * STACK:]
        nc = bvh_ball(nodes, info, prim, stk[STACK:2 * STACK], xx - t0 * lx - gp[2], xy - t0 * ly - gp[3],
                      xz - t0 * lz - gp[4], min(max(gp[14], gp[13] * t0), gp[15]), cand)
        for j in range(nc):
            nb = cand[j]
            ux, uy, uz, cos_o = _inner(fac, eta, nb, lx, ly, lz)
            den = ux * fac[nb, 3] + uy * fac[nb, 4] + uz * fac[nb, 5]
            if not (cos_o > 0.0 and den > 0.0):
                continue
            s = ((fac[nb, 0] - xx) * fac[nb, 3] + (fac[nb, 1] - xy) * fac[nb, 4] + (fac[nb, 2] - xz) * fac[nb, 5]) / den
            if not s > 0.0:
                continue
            if not in_facet(gp, fac, nb, xx + s * ux, xy + s * uy, xz + s * uz, BARY_SLACK):
                continue
            _, f3 = cast(gp, nodes, info, tris, prim, stk, xx, xy, xz, ux, uy, uz, s + 10.0 * SURFACE_EPS_MM, False)
            if f3 == nb:
                ns = _add_solution(sol_f, sol_y, ns, nb, xx + s * ux, xy + s * uy, xz + s * uz)
    nv = 0
    e = SURFACE_EPS_MM
    for s_ in range(ns):
        f = sol_f[s_]
        yx, yy, yz = sol_y[s_, 0], sol_y[s_, 1], sol_y[s_, 2]
        ux, uy, uz, cos_o = _inner(fac, eta, f, lx, ly, lz)
        nx, ny, nz = fac[f, 3], fac[f, 4], fac[f, 5]
        cos_i = ux * nx + uy * ny + uz * nz
        if not (cos_i > 0.0 and cos_o > 0.0):
            continue
        tv, _ = cast(gp, nodes, info, tris, prim, stk, yx + nx * e, yy + ny * e, yz + nz * e, -lx, -ly, -lz, np.inf,
                     True)
        if tv < np.inf:
            continue
        val = hg_phase(mp[2], ix * ux + iy * uy + iz * uz) * cos_o / cos_i
        if eta != 1.0:
            val *= (1.0 - fresnel(cos_o, eta)) / (eta * eta)
        val *= transmittance(mp, veins, cracks, xx, xy, xz, yx - ux * e, yy - uy * e, yz - uz * e, st)
        if patches.shape[0]:
            val *= boundary_tau(patches, yx, yy, yz)
        sol_y[nv, 0], sol_y[nv, 1], sol_y[nv, 2] = yx, yy, yz
        sol_f[nv] = f
        sol_v[nv] = val
        nv += 1
    return nv


# ---------------------------------------------------------------------------------------------- hooks
@njit(cache=True)
def _spot_falloff(L, dx, dy, dz):
    c = dx * L[4] + dy * L[5] + dz * L[6]
    c0, width = L[7], L[8]
    if width <= 0.0:
        return 1.0 if c >= c0 else 0.0
    t = min(max((c - c0) / width, 0.0), 1.0)
    return t * t * (3.0 - 2.0 * t)


@njit(cache=True)
def _slide_edge(L, dx, dy, dz):
    """A projector's ``edge`` slide (disco_core.specs.projector) along unit ``d`` from it: 1 on the lit side of
    the edge inside the frustum, else 0."""
    z = dx * L[4] + dy * L[5] + dz * L[6]
    if not z > EPS_LENGTH_MM:
        return 0.0
    s = 1.0 / (z * L[20])
    u = (dx * L[14] + dy * L[15] + dz * L[16]) * s
    v = (dx * L[17] + dy * L[18] + dz * L[19]) * s
    if abs(u) > 1.0 or abs(v) > L[21]:
        return 0.0
    return 1.0 if u * L[22] + v * L[23] > L[24] else 0.0


@njit(cache=True)
def scatter(gp, nodes, info, tris, prim, stk, fac, nbp, nbi, mp, veins, patches, cracks, hp, cams, images, lights,
            light_img, src, xx, xy, xz, ix, iy, iz, ww, st, sol_f, sol_y, sol_v, cnt):
    """The hooks at a real collision kept by the connection roulette (``ww``: the weight after the albedo,
    over the roulette's probability): connections to the cameras (``MODE_CAMERAS``,
    :class:`~.camera.CameraHooks`) or the lights (``MODE_LIGHTS``, the backward gather)."""
    nb = int(hp[3])  # the search level (connect.connect's neighbours)
    if hp[0] == MODE_CAMERAS:
        ncam = cams.shape[0]
        npix = int(hp[4])
        for ci in range(ncam):
            C = cams[ci]
            cnt[C_CONN] += 1
            nv = connect_point(gp, nodes, info, tris, prim, stk, fac, nbp, nbi, mp, veins, patches, cracks, xx, xy, xz,
                               ix, iy, iz, C[21], C[22], C[23], nb, st, sol_f, sol_y, sol_v)
            cnt[C_SOL] += nv
            for s in range(nv):
                yx, yy, yz = sol_y[s, 0], sol_y[s, 1], sol_y[s, 2]
                px = C[9] * yx + C[10] * yy + C[11] * yz + C[18]
                py = C[12] * yx + C[13] * yy + C[14] * yz + C[19]
                pz = C[15] * yx + C[16] * yy + C[17] * yz + C[20]
                zz = pz if abs(pz) >= 1e-12 else 1e-12
                u = np.rint((C[0] * px + C[1] * py + C[2] * pz) / zz)
                v = np.rint((C[3] * px + C[4] * py + C[5] * pz) / zz)
                if not (pz > 0.0 and u >= 0.0 and u < C[24] and v >= 0.0 and v < C[25]):
                    continue
                ddx, ddy, ddz = yx - C[21], yy - C[22], yz - C[23]
                cos = min(max(pz / max(math.sqrt(ddx * ddx + ddy * ddy + ddz * ddz), 1e-300), 1e-6), 1.0)
                omega = cos * cos * cos / (C[0] * C[4])
                pix = int(v) * int(C[24]) + int(u)
                images[(src * ncam + ci) * npix + pix] += ww * sol_v[s] / omega
    elif hp[0] == MODE_LIGHTS:
        for li in range(lights.shape[0]):
            L = lights[li]
            kind = int(L[0])
            if kind == L_DIRECTIONAL:
                nv = connect_directional(gp, nodes, info, tris, prim, stk, fac, nbp, nbi, mp, veins, patches, cracks,
                                         xx, xy, xz, ix, iy, iz, L[9], L[10], L[11], nb, st, sol_f, sol_y, sol_v)
            else:
                nv = connect_point(gp, nodes, info, tris, prim, stk, fac, nbp, nbi, mp, veins, patches, cracks, xx, xy,
                                   xz, ix, iy, iz, L[1], L[2], L[3], nb, st, sol_f, sol_y, sol_v)
            cnt[C_CONN] += 1
            cnt[C_SOL] += nv
            acc = 0.0
            for s in range(nv):
                le = L[12]
                if kind == L_SPOT or kind == L_PROJECTOR:
                    dx, dy, dz = sol_y[s, 0] - L[1], sol_y[s, 1] - L[2], sol_y[s, 2] - L[3]
                    dn = math.sqrt(dx * dx + dy * dy + dz * dz)
                    if kind == L_SPOT:
                        le *= _spot_falloff(L, dx / dn, dy / dn, dz / dn)
                    else:
                        le *= _slide_edge(L, dx / dn, dy / dn, dz / dn)
                acc += sol_v[s] * le
            light_img[int(L[13]), src] += ww * acc


@njit(cache=True)
def escape(gp, nodes, info, tris, prim, stk, envs, light_img, face_tally, src, yx, yy, yz, nx, ny, nz, dx, dy, dz, w,
           face):
    """The hooks where a photon leaves: the per-face tally (slab validation) and environment lights."""
    if face_tally.shape[0]:
        face_tally[face, src] += w
    E = envs
    if E.shape[0]:
        e = SURFACE_EPS_MM
        tv, _ = cast(gp, nodes, info, tris, prim, stk, yx + nx * e, yy + ny * e, yz + nz * e, dx, dy, dz, np.inf, True)
        if tv < np.inf:
            return
        for i in range(E.shape[0]):
            rad = E[i, 0]
            if E[i, 1] > 0.0:
                c = min(max(dx * E[i, 2] + dy * E[i, 3] + dz * E[i, 4], -1.0), 1.0)
                rad *= math.exp(E[i, 1] * (c - 1.0))
            light_img[int(E[i, 5]), src] += w * rad


# ---------------------------------------------------------------------------------------------- the walk
@njit(cache=True)
def walk_photon(gp, sdf, nodes, info, tris, prim, stk, fac, nbp, nbi, mp, veins, patches, cracks, hp, cams, images,
                lights, envs, light_img, face_tally, k, pos, dirs, wts, w0s, src, use_safe, st, sol_f, sol_y, sol_v,
                cnt, escaped, absorbed, rec):
    """Walk photon ``k`` of the batch until it is absorbed (roulette) or leaves (:func:`~.walk.walk`)."""
    px, py, pz = pos[k, 0], pos[k, 1], pos[k, 2]
    dx, dy, dz = dirs[k, 0], dirs[k, 1], dirs[k, 2]
    w, w0, s_ = wts[k], w0s[k], src[k]
    sigma_s, sigma_a, g, eta, mu, st_min = mp[0], mp[1], mp[2], mp[3], mp[4], mp[5]
    homogeneous = mp[6] != 0.0
    mode = hp[0]
    q0, depth_mfp = hp[1], hp[2]
    mean = 1.0 / mu
    has_cracks = cracks.shape[0] > 0
    has_patches = patches.shape[0] > 0
    rec_on = rec.shape[0] > 0
    e = SURFACE_EPS_MM
    steps = 0
    n_coll = n_real = n_bhit = n_cast = 0
    while w > 0.0:
        steps += 1
        n_coll += 1
        s = rand_exp(st, mean)
        tb, face = np.inf, -1
        if (not use_safe) or s >= safe_distance(gp, sdf, px, py, pz):
            n_cast += 1
            tb, face = cast(gp, nodes, info, tris, prim, stk, px, py, pz, dx, dy, dz, s, False)
        hit = face >= 0
        step = tb if hit else s
        nx_, ny_, nz_ = px + step * dx, py + step * dy, pz + step * dz
        if has_cracks:
            w *= crack_factor(cracks, px, py, pz, nx_, ny_, nz_)
        px, py, pz = nx_, ny_, nz_
        if w > 0.0 and not hit:
            real = True
            if homogeneous:
                alb = sigma_s / (sigma_s + sigma_a)
            else:
                ss, sa = coefficients(mp, veins, px, py, pz)
                stt = ss + sa
                real = rand(st) * mu < stt
                alb = ss / stt
            if real:
                n_real += 1
                absorbed[s_] += w * (1.0 - alb)
                w *= alb
                if mode != MODE_NONE:
                    # connection roulette by depth (connect.roulette): the safe distance of the new vertex
                    zc = safe_distance(gp, sdf, px, py, pz)
                    q = q0 * min(1.0, math.exp(-(st_min * zc - depth_mfp)))
                    if rand(st) < q:
                        scatter(gp, nodes, info, tris, prim, stk, fac, nbp, nbi, mp, veins, patches, cracks, hp, cams,
                                images, lights, light_img, s_, px, py, pz, dx, dy, dz, w / q, st, sol_f, sol_y, sol_v,
                                cnt)
                dx, dy, dz = hg_sample(dx, dy, dz, g, st)
        elif w > 0.0:
            n_bhit += 1
            nx, ny, nz = fac[face, 3], fac[face, 4], fac[face, 5]
            cos = dx * nx + dy * ny + dz * nz
            if cos <= 0.0:
                cnt[C_LEAK] += 1
                w = 0.0
            else:
                refl = False
                if eta != 1.0:
                    refl = rand(st) < fresnel(cos, 1.0 / eta)
                if refl:
                    dx, dy, dz = dx - 2.0 * cos * nx, dy - 2.0 * cos * ny, dz - 2.0 * cos * nz
                    px, py, pz = px - nx * e, py - ny * e, pz - nz * e
                else:
                    if eta != 1.0:
                        tx, ty, tz, _ = refract(dx, dy, dz, nx, ny, nz, 1.0 / eta)
                    else:
                        tx, ty, tz = dx, dy, dz
                    wt = w
                    if has_patches:
                        wt *= boundary_tau(patches, px, py, pz)
                    escaped[s_] += wt
                    if face_tally.shape[0] or envs.shape[0]:
                        escape(gp, nodes, info, tris, prim, stk, envs, light_img, face_tally, s_, px, py, pz, nx, ny,
                               nz, tx, ty, tz, wt, face)
                    if rec_on:
                        rec[k, 0], rec[k, 1], rec[k, 2] = px, py, pz
                        rec[k, 3], rec[k, 4], rec[k, 5] = tx, ty, tz
                        rec[k, 6], rec[k, 7] = wt, face
                    w = 0.0
        if w > 0.0 and w < RR_WEIGHT_MIN * w0:
            ws = RR_WEIGHT_SURVIVE * w0
            if rand(st) * ws < w:
                w = ws
            else:
                cnt[C_RR] += 1
                w = 0.0
        if steps >= MAX_STEPS and w > 0.0:
            cnt[C_TRUNC] += 1
            w = 0.0
    cnt[C_COLL] += n_coll
    cnt[C_REAL] += n_real
    cnt[C_BHIT] += n_bhit
    cnt[C_CASTS] += n_cast
    if steps > cnt[C_STEPS]:
        cnt[C_STEPS] = steps


@njit(cache=True, nogil=True)
def walk_chunk(gp, sdf, nodes, info, tris, prim, fac, nbp, nbi, mp, veins, patches, cracks, hp, cams, images, lights,
               envs, light_img, face_tally, pos, dirs, wts, w0s, src, order, chunk_ptr, c, seed, use_safe, escaped,
               absorbed, counters, rec):  # pragma: no cover - compiled
    """Walk the photons ``order[chunk_ptr[c]:chunk_ptr[c + 1]]`` of chunk ``c`` (a chunk owns its photons'
    sources; chunks run on threads in parallel, the GIL released). ``seed`` (uint64) and the photon's
    batch index seed its stream. ``counters (n_chunks, N_COUNTERS)``; ``rec (n, 8)`` (or ``(0, 8)``):
    escape records ``(y, d_out, w, face)`` for interreflection (``w = 0``: none)."""
    st = np.empty(1, np.uint64)
    stk = np.empty(2 * STACK + BALL_FACETS, np.int64)  # cast stack, ball stack, ball candidates
    sol_f = np.empty(MAXSOL, np.int64)
    sol_y = np.empty((MAXSOL, 3))
    sol_v = np.empty(MAXSOL)
    cnt = np.zeros(N_COUNTERS, np.int64)
    for j in range(chunk_ptr[c], chunk_ptr[c + 1]):
        k = order[j]
        st[0] = seed_stream(seed, np.uint64(k))
        walk_photon(gp, sdf, nodes, info, tris, prim, stk, fac, nbp, nbi, mp, veins, patches, cracks, hp, cams, images,
                    lights, envs, light_img, face_tally, k, pos, dirs, wts, w0s, src, use_safe, st, sol_f, sol_y, sol_v,
                    cnt, escaped, absorbed, rec)
    for i in range(N_COUNTERS):
        counters[c, i] = cnt[i]


__all__ = ["walk_chunk", "connect_point", "connect_directional", "find_exits", "plane_refraction", "fresnel",
           "refract", "hg_sample", "hg_phase", "seed_stream", "rand", "cast", "safe_distance", "MAXSOL", "N_COUNTERS"]
