"""The compiled walk's next-event connections through the refractive boundary (:mod:`.kernel`; the numpy
twin is :mod:`.connect`, whose docstring derives them): the planar refraction solve, the refraction-path
search (fixed point, one-ring, the ball near the straight exit with its cull) and the connections to a point
(a camera, a point, spot or projector light) and to a directional light. The array layouts are
:mod:`.kernel`'s docstring's.
"""
from __future__ import annotations

import math

import numpy as np

from .bvh import STACK, bvh_ball
from .constants import BARY_SLACK, CONNECT_ITERATIONS, REFRACT_NEWTON_STEPS, SURFACE_EPS_MM
from .kernel_boundary import boundary_tau, cast, in_facet, near_edge, transmittance
from .kernel_scalar import fresnel, hg_phase, refract
from ...numba_support import njit

#: most refraction solutions kept per connection (the iteration's facet and its one-ring)
MAXSOL = 64
#: most candidate facets of one connection's ball search (find_exits)
BALL_FACETS = 16384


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
