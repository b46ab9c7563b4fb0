"""A bounding volume hierarchy over the truth mesh's triangles for the compiled kernel (:mod:`.kernel`):
built once per mesh, traversed inside numba, so a ray cast costs ~0.3-1 µs without leaving compiled
code (Embree, ``embreex``, stays the reference of :class:`~.boundary.MeshBoundary` and of the numpy walk).

- **Build** (:func:`build_bvh`): top-down binned surface-area heuristic (Wald 2007, "On fast construction
  of SAH-based bounding volume hierarchies", 16 bins over the centroid extent of the longest axis, leaves
  of at most ``BVH_LEAF`` triangles), compiled like the traversal. The triangles are stored in leaf
  order (``tri_a, tri_b, tri_c``) with ``prim`` mapping back to the mesh's face index.
- **Intersection**: the watertight ray/triangle test of Woop, Benthin, Wald 2013 ("Watertight
  ray/triangle intersection", JCGT 2(1)) in float64: a ray through a shared edge or vertex hits at
  least one of the triangles sharing it (no cracks), so a photon cannot slip out between facets.
  Rays are cast in the mesh's centred frame (like Embree's), hits with ``0 < t <= tmax``, both facet
  orientations (the caller judges the side by the facet normal).

Tested against Embree on random rays (same facet, same distance; :mod:`tests.core.test_montecarlo_kernel`).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ...numba_support import njit

#: most triangles in one leaf of the BVH
BVH_LEAF = 4
#: SAH bins per split
_BINS = 16
#: traversal stack depth (a binned-SAH tree of 10^6 triangles is < 40 deep)
STACK = 64


class BVH(NamedTuple):
    """Flattened tree: node ``i`` has the box ``nodes[i] = (lo, hi)``; ``info[i] = (child, start, count)``: an
    inner node (``count == 0``) has the children ``child`` and ``child + 1`` and splits along axis ``start``;
    a leaf holds the triangles ``start : start + count`` of ``tris (n, 9)`` (vertices a, b, c; centred
    frame), whose mesh faces are ``prim``."""

    nodes: np.ndarray
    info: np.ndarray
    tris: np.ndarray
    prim: np.ndarray


@njit(cache=True)
def _build(cmin, cmax, cen, order, lo, hi, child, start, count):  # pragma: no cover - compiled
    n = len(order)
    stack = np.empty((128, 3), np.int64)  # node, begin, end
    stack[0, 0], stack[0, 1], stack[0, 2] = 0, 0, n
    sp = 1
    n_nodes = 1
    bcnt = np.zeros(_BINS, np.int64)
    blo = np.empty((_BINS, 3))
    bhi = np.empty((_BINS, 3))
    rlo = np.empty((_BINS, 3))
    rhi = np.empty((_BINS, 3))
    rcnt = np.zeros(_BINS, np.int64)
    while sp > 0:
        sp -= 1
        node, b, e = stack[sp, 0], stack[sp, 1], stack[sp, 2]
        for k in range(3):
            lo[node, k] = np.inf
            hi[node, k] = -np.inf
        clo = np.full(3, np.inf)
        chi = np.full(3, -np.inf)
        for i in range(b, e):
            p = order[i]
            for k in range(3):
                lo[node, k] = min(lo[node, k], cmin[p, k])
                hi[node, k] = max(hi[node, k], cmax[p, k])
                clo[k] = min(clo[k], cen[p, k])
                chi[k] = max(chi[k], cen[p, k])
        m = e - b
        axis = 0
        for k in range(1, 3):
            if chi[k] - clo[k] > chi[axis] - clo[axis]:
                axis = k
        ext = chi[axis] - clo[axis]
        if m <= BVH_LEAF or ext <= 0.0:
            child[node], start[node], count[node] = -1, b, m
            continue
        # binned SAH along the axis of largest centroid extent
        bcnt[:] = 0
        for j in range(_BINS):
            for k in range(3):
                blo[j, k] = np.inf
                bhi[j, k] = -np.inf
        scale = _BINS / ext
        for i in range(b, e):
            p = order[i]
            j = min(_BINS - 1, int((cen[p, axis] - clo[axis]) * scale))
            bcnt[j] += 1
            for k in range(3):
                blo[j, k] = min(blo[j, k], cmin[p, k])
                bhi[j, k] = max(bhi[j, k], cmax[p, k])
        # sweep from the right: boxes and counts of bins j.._BINS-1
        alo = np.full(3, np.inf)
        ahi = np.full(3, -np.inf)
        c = 0
        for j in range(_BINS - 1, -1, -1):
            for k in range(3):
                alo[k] = min(alo[k], blo[j, k])
                ahi[k] = max(ahi[k], bhi[j, k])
                rlo[j, k] = alo[k]
                rhi[j, k] = ahi[k]
            c += bcnt[j]
            rcnt[j] = c
        best, best_j = np.inf, -1
        alo[:] = np.inf
        ahi[:] = -np.inf
        c = 0
        for j in range(_BINS - 1):
            for k in range(3):
                alo[k] = min(alo[k], blo[j, k])
                ahi[k] = max(ahi[k], bhi[j, k])
            c += bcnt[j]
            if c == 0 or rcnt[j + 1] == 0:
                continue
            dl0, dl1, dl2 = ahi[0] - alo[0], ahi[1] - alo[1], ahi[2] - alo[2]
            dr0, dr1, dr2 = rhi[j + 1, 0] - rlo[j + 1, 0], rhi[j + 1, 1] - rlo[j + 1, 1], rhi[j + 1, 2] - rlo[j + 1, 2]
            cost = c * (dl0 * dl1 + dl1 * dl2 + dl2 * dl0) + rcnt[j + 1] * (dr0 * dr1 + dr1 * dr2 + dr2 * dr0)
            if cost < best:
                best, best_j = cost, j
        # partition (a median split when every centroid falls into one bin)
        mid = b
        if best_j >= 0:
            i, k2 = b, e - 1
            while i <= k2:
                p = order[i]
                if min(_BINS - 1, int((cen[p, axis] - clo[axis]) * scale)) <= best_j:
                    i += 1
                else:
                    order[i], order[k2] = order[k2], order[i]
                    k2 -= 1
            mid = i
        if mid == b or mid == e:
            sub = np.argsort(cen[order[b:e], axis])
            order[b:e] = order[b:e][sub]
            mid = b + m // 2
        c0 = n_nodes
        n_nodes += 2
        child[node], start[node], count[node] = c0, axis, 0  # an inner node's start is its split axis
        stack[sp, 0], stack[sp, 1], stack[sp, 2] = c0, b, mid
        stack[sp + 1, 0], stack[sp + 1, 1], stack[sp + 1, 2] = c0 + 1, mid, e
        sp += 2
    return n_nodes


def build_bvh(vertices: np.ndarray, faces: np.ndarray, center: np.ndarray) -> BVH:
    """The :class:`BVH` of the triangles ``vertices[faces]`` (``(nv, 3)`` mm, ``(nf, 3)`` int), in the frame
    centred on ``center (3,)``."""
    v = np.asarray(vertices, np.float64) - np.asarray(center, np.float64)
    f = np.asarray(faces, np.int64)
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise ValueError(f"faces must be (n, 3) with n > 0, got {f.shape}")
    tri = v[f]
    cmin, cmax = tri.min(axis=1), tri.max(axis=1)
    cen = 0.5 * (cmin + cmax)
    nf = len(f)
    cap = 2 * nf + 1
    lo, hi = np.empty((cap, 3)), np.empty((cap, 3))
    child, start, count = (np.zeros(cap, np.int64) for _ in range(3))
    order = np.arange(nf, dtype=np.int64)
    nn = _build(cmin, cmax, cen, order, lo, hi, child, start, count)
    pad = 1e-9 * (1.0 + float(np.abs(v).max()))  # a box holds its triangles despite rounding in the slab test
    nodes = np.ascontiguousarray(np.concatenate([lo[:nn] - pad, hi[:nn] + pad], axis=1))
    info = np.ascontiguousarray(np.column_stack([child[:nn], start[:nn], count[:nn]]))
    return BVH(nodes, info, np.ascontiguousarray(tri[order].reshape(-1, 9)), order)


@njit(cache=True)
def _box(nodes, i, ox, oy, oz, ix, iy, iz, tmax):
    """Entry distance of the ray into node ``i``'s box (``inf``: missed or beyond ``tmax``)."""
    a = (nodes[i, 0] - ox) * ix
    b = (nodes[i, 3] - ox) * ix
    t0 = min(a, b)
    t1 = max(a, b)
    a = (nodes[i, 1] - oy) * iy
    b = (nodes[i, 4] - oy) * iy
    t0 = max(t0, min(a, b))
    t1 = min(t1, max(a, b))
    a = (nodes[i, 2] - oz) * iz
    b = (nodes[i, 5] - oz) * iz
    t0 = max(t0, min(a, b))
    t1 = min(t1, max(a, b))
    t0 = max(t0, 0.0)
    if t0 <= min(t1, tmax):
        return t0
    return np.inf


@njit(cache=True)
def bvh_cast(nodes, info, tris, prim, stack, ox, oy, oz, dx, dy, dz, tmax, any_hit):  # pragma: no cover
    """The first hit of the ray ``o + t d`` (centred frame, ``d`` unit) with ``0 < t <= tmax``:
    ``(t, face)``, ``(inf, -1)`` for none; ``any_hit``: stop at the first hit found (visibility).
    ``stack (STACK,) int64``: scratch. Watertight triangle test (Woop et al. 2013, module docstring)."""
    # shear constants: kz the dominant axis of d, (kx, ky) the others, swapped to keep the winding
    adx, ady, adz = abs(dx), abs(dy), abs(dz)
    if adx >= ady and adx >= adz:
        kx, ky, kz, dk = 1, 2, 0, dx
    elif ady >= adz:
        kx, ky, kz, dk = 2, 0, 1, dy
    else:
        kx, ky, kz, dk = 0, 1, 2, dz
    if dk < 0.0:
        kx, ky = ky, kx
    dkx = dx if kx == 0 else (dy if kx == 1 else dz)
    dky = dx if ky == 0 else (dy if ky == 1 else dz)
    sz = 1.0 / dk
    sx = dkx * sz
    sy = dky * sz
    # a zero component: a huge finite inverse (no 0 * inf = NaN in the slab test)
    ix = 1.0 / dx if adx > 1e-300 else 1e300
    iy = 1.0 / dy if ady > 1e-300 else 1e300
    iz = 1.0 / dz if adz > 1e-300 else 1e300
    best = tmax
    face = -1
    if _box(nodes, 0, ox, oy, oz, ix, iy, iz, best) == np.inf:
        return np.inf, -1
    sp = 0
    node = 0
    while True:
        cnt = info[node, 2]
        if cnt > 0:
            s0 = info[node, 1]
            for i in range(s0, s0 + cnt):
                ax, ay, az = tris[i, 0] - ox, tris[i, 1] - oy, tris[i, 2] - oz
                bx, by, bz = tris[i, 3] - ox, tris[i, 4] - oy, tris[i, 5] - oz
                cx, cy, cz = tris[i, 6] - ox, tris[i, 7] - oy, tris[i, 8] - oz
                akx = ax if kx == 0 else (ay if kx == 1 else az)
                aky = ax if ky == 0 else (ay if ky == 1 else az)
                akz = ax if kz == 0 else (ay if kz == 1 else az)
                bkx = bx if kx == 0 else (by if kx == 1 else bz)
                bky = bx if ky == 0 else (by if ky == 1 else bz)
                bkz = bx if kz == 0 else (by if kz == 1 else bz)
                ckx = cx if kx == 0 else (cy if kx == 1 else cz)
                cky = cx if ky == 0 else (cy if ky == 1 else cz)
                ckz = cx if kz == 0 else (cy if kz == 1 else cz)
                Ax = akx - sx * akz
                Ay = aky - sy * akz
                Bx = bkx - sx * bkz
                By = bky - sy * bkz
                Cx = ckx - sx * ckz
                Cy = cky - sy * ckz
                U = Cx * By - Cy * Bx
                V = Ax * Cy - Ay * Cx
                W = Bx * Ay - By * Ax
                if (U < 0.0 or V < 0.0 or W < 0.0) and (U > 0.0 or V > 0.0 or W > 0.0):
                    continue
                det = U + V + W
                if det == 0.0:
                    continue
                t = (U * akz + V * bkz + W * ckz) * sz / det
                if t > 0.0 and t <= best:
                    best = t
                    face = i
                    if any_hit:
                        return best, prim[face]
        else:
            c = info[node, 0]
            t_l = _box(nodes, c, ox, oy, oz, ix, iy, iz, best)
            t_r = _box(nodes, c + 1, ox, oy, oz, ix, iy, iz, best)
            if t_l < np.inf and t_r < np.inf:
                if t_l <= t_r:
                    node = c
                    far = c + 1
                else:
                    node = c + 1
                    far = c
                if sp < STACK:
                    stack[sp] = far
                    sp += 1
                continue
            if t_l < np.inf:
                node = c
                continue
            if t_r < np.inf:
                node = c + 1
                continue
        # pop the next node still in front of the nearest hit
        while True:
            if sp == 0:
                if face < 0:
                    return np.inf, -1
                return best, prim[face]
            sp -= 1
            node = stack[sp]
            if _box(nodes, node, ox, oy, oz, ix, iy, iz, best) < np.inf:
                break


@njit(cache=True)
def _ball_box(nodes, i, px, py, pz, r):
    """Whether node ``i``'s box comes within ``r`` of the point ``p`` (centred frame)."""
    ex = max(nodes[i, 0] - px, 0.0, px - nodes[i, 3])
    ey = max(nodes[i, 1] - py, 0.0, py - nodes[i, 4])
    ez = max(nodes[i, 2] - pz, 0.0, pz - nodes[i, 5])
    return ex * ex + ey * ey + ez * ez <= r * r


@njit(cache=True)
def bvh_ball(nodes, info, prim, stack, px, py, pz, r, out):  # pragma: no cover - compiled
    """The mesh faces of the leaves whose boxes come within ``r`` of ``p`` (centred frame), written to ``out``;
    returns how many (at most ``len(out)``; a superset of the faces within ``r``). ``stack (STACK,)``: scratch."""
    n = 0
    if not _ball_box(nodes, 0, px, py, pz, r):
        return 0
    sp = 0
    node = 0
    while True:
        cnt = info[node, 2]
        if cnt > 0:
            s0 = info[node, 1]
            for i in range(s0, s0 + cnt):
                if n < len(out):
                    out[n] = prim[i]
                    n += 1
        else:
            c = info[node, 0]
            a = _ball_box(nodes, c, px, py, pz, r)
            b = _ball_box(nodes, c + 1, px, py, pz, r)
            if a and b:
                if sp < STACK:
                    stack[sp] = c + 1
                    sp += 1
                node = c
                continue
            if a:
                node = c
                continue
            if b:
                node = c + 1
                continue
        if sp == 0:
            return n
        sp -= 1
        node = stack[sp]


@njit(cache=True)
def bvh_cast_many(bvh_nodes, info, tris, prim, o, d, tmax):  # pragma: no cover - compiled
    """Closest hits of many rays (tests): ``(t (n,), face (n,))``."""
    n = len(o)
    t = np.empty(n)
    f = np.empty(n, np.int64)
    stack = np.empty(STACK, np.int64)
    for i in range(n):
        t[i], f[i] = bvh_cast(bvh_nodes, info, tris, prim, stack, o[i, 0], o[i, 1], o[i, 2], d[i, 0], d[i, 1],
                              d[i, 2], tmax[i], False)
    return t, f


__all__ = ["BVH", "BVH_LEAF", "build_bvh", "bvh_cast", "bvh_cast_many"]
