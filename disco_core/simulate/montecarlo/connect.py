"""Next-event connections from a vertex inside the medium to a point outside, through the refractive
boundary (paper §3 Eq. 1: the exitant radiance toward a camera is what a laser frame records).

For a vertex ``x`` inside and a point ``c`` outside (a camera centre or a point light) the light path
``x -> y -> c`` refracts at a boundary point ``y`` where Snell's law holds. On a planar facet that
point is unique: with ``h_x``, ``h_c`` the distances of ``x`` and ``c`` from the plane and ``D`` the
distance of their feet, ``y`` lies on the segment of the feet at the root ``r`` of the monotone
``eta r / sqrt(r^2 + h_x^2) - (D - r) / sqrt((D - r)^2 + h_c^2)`` (:func:`plane_refraction`, safeguarded
Newton). The facet is found as in Walter, Zhao, Novák, Bala 2009 ("Single scattering in refractive
media with triangle mesh boundaries"), here by a fixed-point search: solve on a facet, cast the ray
``x -> y``, take the facet it hits, repeat; then the facet's vertex one-ring is tested too, because near
an edge a point can have a solution on each of two facets (a convex edge's overlap wedge) — each
solution whose ray from ``x`` reaches its facet first contributes.

The contribution of a solution, per unit power scattered at ``x``, is the irradiance it delivers at
``c`` (perpendicular to the ray), ``p(d_in . t) T(x, y) F_t(y) tau(y) G``, with the phase function
``p``, the transmittance ``T`` (ratio tracking, cracks), the Fresnel transmittance out of the medium,
the coating and the generalised geometry term of one planar refraction (derived in
``docs/montecarlo.md``; Walter et al. 2009, Eq. 9)::

    G = 1 / ((l_i + eta l_o) (l_i cos t_o / cos t_i + eta l_o cos t_i / cos t_o))

(``l_i = |y - x|``, ``l_o = |c - y|``, ``t_i``, ``t_o`` the angles to the facet normal inside and out;
``eta = 1`` gives ``1 / (l_i + l_o)^2``). By reciprocity the same term serves a point light at ``c``
lighting ``x``. Visibility of ``c`` from ``y`` is a ray cast (the object, and for lights their
occluders).

Connection roulette (unbiased, weight 1/q): a vertex deeper than ``CONNECT_DEPTH_MFP`` mean free
paths below the boundary (safe distance) connects with probability ``exp(-(sigma_t,min depth - 3))``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .constants import BARY_SLACK, CONNECT_DEPTH_MFP, CONNECT_ITERATIONS, REFRACT_NEWTON_STEPS, SURFACE_EPS_MM
from .medium import Medium
from .optics import fresnel_dielectric, hg_eval


def plane_refraction(x: np.ndarray, c: np.ndarray, p0: np.ndarray, n: np.ndarray, eta: float):
    """The refraction point on planes through ``p0`` with outward unit normals ``n`` (all ``(m, 3)``) of
    the path from ``x`` (inside: behind the plane) to ``c`` (outside: in front of it) in a medium of
    relative index ``eta``. Returns ``(y (m, 3), ok (m,) bool, h_x, h_c, r, D)``; ``ok`` is False where
    ``x`` is not behind or ``c`` not in front of the plane."""
    h_x = -np.einsum("ij,ij->i", x - p0, n)
    h_c = np.einsum("ij,ij->i", c - p0, n)
    ok = (h_x > 0) & (h_c > 0)
    xf = x + h_x[:, None] * n
    cf = c - h_c[:, None] * n
    dv = cf - xf
    D = np.linalg.norm(dv, axis=1)
    e = dv / np.maximum(D, 1e-300)[:, None]
    hx = np.where(ok, h_x, 1.0)
    hc = np.where(ok, h_c, 1.0)
    if eta == 1.0:
        r = D * hx / (hx + hc)
    else:
        lo, hi = np.zeros_like(D), D.copy()
        r = D * hx / (hx + eta * hc)
        live = np.flatnonzero(ok & (D > 0))
        for _ in range(REFRACT_NEWTON_STEPS):
            if not live.size:
                break
            rl, Dl, hxl, hcl = r[live], D[live], hx[live], hc[live]
            a = np.sqrt(rl * rl + hxl * hxl)
            q = Dl - rl
            b = np.sqrt(q * q + hcl * hcl)
            f = eta * rl / a - q / b
            df = eta * hxl * hxl / (a * a * a) + hcl * hcl / (b * b * b)
            pos = f > 0
            hi[live] = np.where(pos, rl, hi[live])
            lo[live] = np.where(pos, lo[live], rl)
            rn = rl - f / df
            bad = ~((rn > lo[live]) & (rn < hi[live]))
            rn = np.where(bad, 0.5 * (lo[live] + hi[live]), rn)
            conv = np.abs(rn - rl) <= 1e-12 * (Dl + hxl + hcl)
            r[live] = rn
            live = live[~conv]
    y = xf + r[:, None] * e
    return y, ok, hx, hc, r, D


def generalized_geometry(l_i, l_o, cos_i, cos_o, eta: float) -> np.ndarray:
    """``G`` of one planar refraction (module docstring), mm^-2."""
    return 1.0 / ((l_i + eta * l_o) * (l_i * cos_o / cos_i + eta * l_o * cos_i / cos_o))


@dataclass
class Connections:
    """Solutions of a batch of connections: ``row (m,)`` index of the vertex, ``y (m, 3)`` exit point,
    ``face (m,)``, ``t (m, 3)`` unit inner direction x -> y, ``out (m, 3)`` unit outer direction y -> c,
    ``value (m,)`` = p T F_t tau G / q (mm^-2 sr^-1 ... per unit scattered power: the irradiance at c
    per mW scattered at the vertex, divided by the roulette probability)."""

    row: np.ndarray
    y: np.ndarray
    face: np.ndarray
    t: np.ndarray
    out: np.ndarray
    value: np.ndarray

    @staticmethod
    def empty() -> "Connections":
        z3 = np.zeros((0, 3))
        return Connections(np.zeros(0, np.int64), z3, np.zeros(0, np.int64), z3, z3, np.zeros(0))


def roulette(boundary, medium: Medium, x: np.ndarray, rng, depth_mfp: float = CONNECT_DEPTH_MFP,
             base: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """``(kept rows, their probability q)``: vertices at safe depth ``z`` connect with probability
    ``base * min(1, exp(-(sigma_t,min z - depth_mfp)))``."""
    z = boundary.safe_distance(x)
    q = base * np.minimum(1.0, np.exp(-(medium.sigma_t_min * z - depth_mfp)))
    keep = rng.random(len(x)) < q
    return np.flatnonzero(keep), q[keep]


def _solve_on(boundary, medium, x, c, face):
    p0, nf = boundary.facet_planes(face)
    y, ok, hx, hc, r, D = plane_refraction(x, c, p0, nf, medium.eta)
    return y, ok, nf


def find_exits(boundary, medium: Medium, x: np.ndarray, c: np.ndarray, neighbours: bool = True):
    """All refraction points of the paths ``x[k] -> c[k]`` (``(n, 3)`` each; ``x`` inside, ``c`` outside):
    ``(row (m,), face (m,), y (m, 3))``, each verified (the ray from ``x`` reaches its facet first)."""
    n = len(x)
    rows_out, faces_out, y_out = [], [], []
    d0 = c - x
    d0 /= np.linalg.norm(d0, axis=1, keepdims=True)
    h = boundary.intersect(x, d0)
    live = np.flatnonzero(h.hit)
    f = h.face[live]
    last = np.full(n, -1, np.int64)
    done = np.zeros(n, bool)
    for _ in range(CONNECT_ITERATIONS):
        if not live.size:
            break
        y, ok, _ = _solve_on(boundary, medium, x[live], c[live], f)
        live, f, y = live[ok], f[ok], y[ok]
        last[live] = f
        u = y - x[live]
        L = np.linalg.norm(u, axis=1)
        u /= np.maximum(L, 1e-300)[:, None]
        h2 = boundary.intersect(x[live], u, L + 10 * SURFACE_EPS_MM)
        same = h2.face == f
        rows_out.append(live[same])
        faces_out.append(f[same])
        y_out.append(y[same])
        done[live[same]] = True
        nxt = ~same & h2.hit
        live, f = live[nxt], h2.face[nxt]
    if neighbours:
        cand = np.flatnonzero(last >= 0)
        if cand.size:
            r_idx, nb = boundary.neighbours(last[cand])
            rr = cand[r_idx]
            # the iteration's own facet, where it did not verify
            nv = cand[~done[cand]]
            rr = np.concatenate([rr, nv])
            nb = np.concatenate([nb, last[nv]])
            if rr.size:
                y, ok, _ = _solve_on(boundary, medium, x[rr], c[rr], nb)
                ok &= boundary.in_facet(nb, y, BARY_SLACK)
                rr, nb, y = rr[ok], nb[ok], y[ok]
                if rr.size:
                    u = y - x[rr]
                    L = np.linalg.norm(u, axis=1)
                    u /= np.maximum(L, 1e-300)[:, None]
                    h3 = boundary.intersect(x[rr], u, L + 10 * SURFACE_EPS_MM)
                    v = h3.face == nb
                    rows_out.append(rr[v])
                    faces_out.append(nb[v])
                    y_out.append(y[v])
    if not rows_out:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3))
    row = np.concatenate(rows_out)
    face = np.concatenate(faces_out)
    y = np.concatenate(y_out)
    # one solution per (row, facet): the neighbour pass may repeat an iteration's verified facet
    key = row * (boundary.n_faces + 1) + face
    _, first = np.unique(key, return_index=True)
    return row[first], face[first], y[first]


def connect(boundary, medium: Medium, x: np.ndarray, d_in: np.ndarray, g, c: np.ndarray, rng,
            occluders=(), neighbours: bool = True) -> Connections:
    """Connect vertices ``x (n, 3)`` (photons travelling along ``d_in (n, 3)``, HG ``g``) to the outside
    points ``c (n, 3)`` or ``(3,)``; see the module docstring. No roulette here (the caller's)."""
    n = len(x)
    c = np.broadcast_to(np.asarray(c, float), (n, 3))
    if n == 0:
        return Connections.empty()
    row, face, y = find_exits(boundary, medium, x, c, neighbours)
    if not row.size:
        return Connections.empty()
    xr, cr = x[row], c[row]
    _, nf = boundary.facet_planes(face)
    t = y - xr
    l_i = np.linalg.norm(t, axis=1)
    t /= np.maximum(l_i, 1e-300)[:, None]
    o = cr - y
    l_o = np.linalg.norm(o, axis=1)
    o /= np.maximum(l_o, 1e-300)[:, None]
    cos_i = np.einsum("ij,ij->i", t, nf)
    cos_o = np.einsum("ij,ij->i", o, nf)
    good = (cos_i > 0) & (cos_o > 0) & (l_i > 0)
    # visibility of c from y (the object; occluders of lights)
    ys = y + nf * SURFACE_EPS_MM
    vis = ~boundary.intersect(ys, o, l_o).hit
    for occ in occluders:
        vis &= ~occ.intersect(ys, o, l_o).hit
    good &= vis
    row, face, y, t, o, xr = row[good], face[good], y[good], t[good], o[good], xr[good]
    l_i, l_o, cos_i, cos_o = l_i[good], l_o[good], cos_i[good], cos_o[good]
    if not row.size:
        return Connections.empty()
    gg = g if np.ndim(g) == 0 else np.asarray(g)[row]
    val = hg_eval(gg, np.einsum("ij,ij->i", d_in[row], t))
    eta = medium.eta
    if eta != 1.0:
        val *= 1.0 - fresnel_dielectric(cos_i, 1.0 / eta)
    val *= generalized_geometry(l_i, l_o, cos_i, cos_o, eta)
    val *= medium.transmittance(xr, y - t * SURFACE_EPS_MM, rng)
    tau = medium.boundary_tau(y)
    if tau is not None:
        val *= tau
    return Connections(row, y, face, t, o, val)


__all__ = ["plane_refraction", "generalized_geometry", "Connections", "roulette", "find_exits", "connect"]
