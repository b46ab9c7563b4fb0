"""A hand-made, exactly known texture atlas of a flat grid mesh (test helper for the render tests).

The plane ``grid_plane(size, n)`` (z = 0, x and y in [-size/2, size/2]) is cut along x = 0 into two
charts, A (x < 0) and B (x > 0), each mapped isometrically (``texel_mm`` per texel) into the atlas;
B is rotated by 180 degrees, so the seam's two sides are far apart in the atlas and only the links
join them. Gutter texels of the seam link to the texel of the other chart that covers the same surface
point (exactly: the map is isometric); gutter texels off the plane's outer boundary are empty. With
``corner=True`` chart A touches the atlas corner (row 0, column 0): kernels there run off the atlas.

Returns a real :class:`disco_core.geometry.atlas.Atlas`; the charts' placement is in ``atlas.info``
(``cA``, ``cB``, ``r0``, ``W``, ``H``, ``texel_mm``).
"""
from __future__ import annotations

import numpy as np

from conftest import grid_plane
from disco_core.geometry.atlas import Atlas


def locate(x, y, size: float, n: int):
    """Face and barycentrics of plane points (x, y) in ``grid_plane(size, n)``'s triangulation."""
    e = size / (n - 1)
    fx = (np.asarray(x, float) + size / 2) / e
    fy = (np.asarray(y, float) + size / 2) / e
    j = np.clip(np.floor(fx).astype(np.int64), 0, n - 2)
    i = np.clip(np.floor(fy).astype(np.int64), 0, n - 2)
    fx, fy = fx - j, fy - i
    cell = i * (n - 1) + j
    lower = fx >= fy  # triangle (a, b, d)
    face = np.where(lower, cell, cell + (n - 1) ** 2)
    bary = np.where(lower[:, None], np.column_stack([1 - fx, fx - fy, fy]),
                    np.column_stack([1 - fy, fx, fy - fx]))
    return face, bary


def grid_plane_atlas(size_mm: float = 40.0, n: int = 21, texel_mm: float = 0.25, gutter: int = 5,
                     corner: bool = False):
    """``(mesh, atlas)``: the plane and its two-chart atlas (see the module docstring)."""
    mesh = grid_plane(size_mm, n)
    L, h, g = float(size_mm), float(texel_mm), int(gutter)
    W, H = int(round(L / 2 / h)), int(round(L / h))
    cA = 0 if corner else g
    r0 = 0 if corner else g
    cB = cA + W + 2 * g
    S = max(cB + W + g, r0 + H + g)
    ii, jj = np.meshgrid(np.arange(S), np.arange(S), indexing="ij")
    ci, cj = ii + 0.5, jj + 0.5  # texel centres in texel units
    inA = (jj >= cA - g) & (jj < cA + W + g)
    inB = (jj >= cB - g) & (jj < cB + W + g)
    x = np.where(inA, (cj - cA) * h - L / 2, L / 2 - (cj - cB) * h)
    y = np.where(inA, (ci - r0) * h - L / 2, L / 2 - (ci - r0) * h)
    rows_ok = (ii >= r0 - g) & (ii < r0 + H + g)
    dom = (inA | inB) & rows_ok
    on_plane = dom & (np.abs(x) < L / 2) & (np.abs(y) < L / 2)
    chartA = inA & (jj >= cA) & (jj < cA + W) & (ii >= r0) & (ii < r0 + H)
    chartB = inB & (jj >= cB) & (jj < cB + W) & (ii >= r0) & (ii < r0 + H)
    chart_t = chartA | chartB
    gutter_t = on_plane & ~chart_t
    # link: the chart texel covering (x, y)
    jA = np.floor((x + L / 2) / h + cA).astype(np.int64)
    iA = np.floor((y + L / 2) / h + r0).astype(np.int64)
    jB = np.floor((L / 2 - x) / h + cB).astype(np.int64)
    iB = np.floor((L / 2 - y) / h + r0).astype(np.int64)
    li = np.where(x < 0, iA, iB)
    lj = np.where(x < 0, jA, jB)
    link = np.where(on_plane, np.clip(li, 0, S - 1) * S + np.clip(lj, 0, S - 1), -1)
    link[chart_t] = (ii * S + jj)[chart_t]
    face = np.full((S, S), -1, np.int64)
    bary = np.zeros((S, S, 3))
    f, b = locate(x[on_plane], y[on_plane], L, n)
    face[on_plane], bary[on_plane] = f, b
    point = np.zeros((S, S, 3))
    point[..., 0], point[..., 1] = np.where(on_plane, x, 0), np.where(on_plane, y, 0)
    normal = np.zeros((S, S, 3))
    normal[on_plane, 2] = 1.0
    area = np.where(chart_t, h * h, 0.0)
    chart = np.where(chartA, 0, np.where(chartB, 1, -1))
    # atlas vertices: chart A's (x <= 0) then chart B's (x >= 0)
    v = mesh.vertices
    va = np.flatnonzero(v[:, 0] <= 1e-9)
    vb = np.flatnonzero(v[:, 0] >= -1e-9)
    uvA = np.column_stack([(v[va, 0] + L / 2) / h + cA, (v[va, 1] + L / 2) / h + r0]) / S
    uvB = np.column_stack([(L / 2 - v[vb, 0]) / h + cB, (L / 2 - v[vb, 1]) / h + r0]) / S
    uv = np.r_[uvA, uvB].astype(np.float32)
    vmap = np.r_[va, vb].astype(np.int32)
    mapA = np.full(mesh.n_vertices, -1, np.int64)
    mapA[va] = np.arange(len(va))
    mapB = np.full(mesh.n_vertices, -1, np.int64)
    mapB[vb] = len(va) + np.arange(len(vb))
    centroid_x = v[mesh.faces].mean(axis=1)[:, 0]
    uv_faces = np.where((centroid_x < 0)[:, None], mapA[mesh.faces], mapB[mesh.faces]).astype(np.int32)
    atlas = Atlas(S, g, uv, uv_faces, vmap, face.astype(np.int32), bary.astype(np.float32),
                  point.astype(np.float32), normal.astype(np.float32), chart_t, gutter_t,
                  link.astype(np.int32), area.astype(np.float32), chart.astype(np.int32),
                  stretch={"l2": 1.0, "linf_max": 1.0, "linf_p99": 1.0},
                  info={"cA": cA, "cB": cB, "r0": r0, "W": W, "H": H, "texel_mm": h})
    return mesh, atlas


def texel_of(atlas, x: float, y: float) -> int:
    """Flat index of the chart texel covering plane point (x, y)."""
    lay = atlas.info
    L = lay["W"] * 2 * lay["texel_mm"]
    h = lay["texel_mm"]
    if x < 0:
        i, j = int((y + L / 2) // h + lay["r0"]), int((x + L / 2) // h + lay["cA"])
    else:
        i, j = int((L / 2 - y) // h + lay["r0"]), int((L / 2 - x) // h + lay["cB"])
    return i * atlas.size + j


def box_dipole(d, texel_mm: float, material, eta: float = 1.3, q: int = 8) -> np.ndarray:
    """``(n, 3)`` mm^-2: the dipole R_d averaged over a texel-sized square centred at distance ``d``
    (q x q points) — the exact kernel value of a texel of flux (its own texel included)."""
    from disco_core.optics.dipole import dipole_rd

    s = ((np.arange(q) + 0.5) / q - 0.5) * texel_mm
    ox, oy = np.meshgrid(s, s)
    r = np.sqrt((np.asarray(d, float).reshape(-1)[:, None] + ox.ravel()[None]) ** 2 + oy.ravel()[None] ** 2)
    return dipole_rd(r[..., None], material.sigma_s_prime, material.sigma_a, eta).mean(axis=1)


def exact_kernel(texel_mm: float, material, eta: float = 1.3, d_max: float = 8.0):
    """A ``falloff_fn(d, rows)`` for :meth:`LocalOperator.build`: the box-averaged dipole (a table,
    linear interpolation on a 5 um grid)."""
    dg = np.linspace(0.0, d_max, 1601)
    tab = box_dipole(dg, texel_mm, material, eta)

    def fn(d, rows):
        d = np.asarray(d, float)
        return np.column_stack([np.interp(d, dg, tab[:, c], right=0.0) for c in range(3)])

    return fn


def plane_integral(x0, size: float, fn, step: float = 0.025, radius: float | None = None, disk=None) -> np.ndarray:
    """``(3,)``: ``∫ fn(|x - x0|) dA`` over the square plane [-size/2, size/2]^2 (midpoint rule of
    ``step``), only within ``radius`` of ``x0`` when given; ``disk = (R, value (3,))`` replaces the part
    within R of x0 by a known value (a closed-form disk integral)."""
    lo, hi = -size / 2, size / 2
    if radius is not None:
        lo_x, hi_x = max(lo, x0[0] - radius), min(hi, x0[0] + radius)
        lo_y, hi_y = max(lo, x0[1] - radius), min(hi, x0[1] + radius)
    else:
        lo_x = lo_y = lo
        hi_x = hi_y = hi
    gx = lo_x + step * (np.arange(int(np.ceil((hi_x - lo_x) / step))) + 0.5)
    gy = lo_y + step * (np.arange(int(np.ceil((hi_y - lo_y) / step))) + 0.5)
    X, Y = np.meshgrid(gx[gx < hi_x], gy[gy < hi_y])
    r = np.sqrt((X - x0[0]) ** 2 + (Y - x0[1]) ** 2).ravel()
    out = np.zeros(3)
    if disk is not None:
        r = r[r >= disk[0]]
        out = out + np.asarray(disk[1], float)
    return out + fn(r).sum(axis=0) * step * step
