"""Next-event connections from a vertex inside the medium to a point outside, through the refractive
boundary (paper §3 Eq. 1: the exitant radiance toward a camera is what a laser frame records).

For a vertex ``x`` inside and a point ``c`` outside (a camera centre or a point light) the light path
``x -> y -> c`` refracts at a boundary point ``y`` where Snell's law holds. On a planar facet that
point is unique: with ``h_x``, ``h_c`` the distances of ``x`` and ``c`` from the plane and ``D`` the
distance of their feet, ``y`` lies on the segment of the feet where ``D = h_c tan t_o + h_x tan t_i`` with
``sin t_o = eta sin t_i``: concave and increasing in ``w = tan t_o``, so Newton from ``w = 0`` converges
monotonically (5 steps to 1e-13 typically; :func:`plane_refraction`). The facet is found as in Walter, Zhao, Novák, Bala 2009 ("Single scattering in refractive
media with triangle mesh boundaries"), here by a fixed-point search: solve on a facet, cast the ray
``x -> y``, take the facet it hits, repeat; then the facet's vertex one-ring is tested too, because near
an edge a point can have a solution on each of two facets (a convex edge's overlap wedge); and then
(``neighbours=2``, the default) every facet within
``CONNECT_BALL_FACTOR`` straight-path lengths (at least ``CONNECT_BALL_MIN_MM``, at most
``CONNECT_BALL_MAX_MM``) of where the straight path ``x -> c`` leaves the object. Each solution whose ray
from ``x`` reaches its facet first contributes; the fixed point's verifying ray is unlimited, since it
meets the facet's plane only at ``y``. With a verifying ray limited to ``|y - x|`` and without the ball,
the search missed 6–9 % of the connections' weight inside the thin-limbed validation figure: a
refraction point on the plane's extension *inside* the object (the ray to it hits nothing), a cycle
between two facets whose solutions lie in each other's part of the plane, a second solution a few facets
away on a curved part. The unlimited ray alone finds 99.93 % of it, the ball the rest (99.999 %); the
directional connection's ball, which needs no refraction solve, is searched at ``neighbours=1`` already
(99.5 % without it). ``tests/core/test_montecarlo_connect.py`` solves on every facet to check.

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

from .constants import (BARY_SLACK, CONNECT_BALL_FACTOR, CONNECT_BALL_MAX_MM, CONNECT_BALL_MIN_MM, CONNECT_DEPTH_MFP,
                        CONNECT_ITERATIONS, REFRACT_NEWTON_STEPS, SURFACE_EPS_MM)
from .medium import Medium
from .optics import fresnel_dielectric, hg_phase, refract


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
    # unknown: w = tan of the outer angle. D = h_c w + h_x tan(t_i(w)) with sin t_i = sin t_o / eta is
    # concave and increasing in w, so Newton from w = 0 climbs monotonically to the root (no overshoot)
    w = np.zeros_like(D)
    for _ in range(REFRACT_NEWTON_STEPS):
        q = 1.0 + w * w
        S = w / (eta * np.sqrt(q))
        a = 1.0 - S * S
        G = hc * w + hx * S / np.sqrt(a) - D
        dG = hc + hx / (eta * q * np.sqrt(q) * a * np.sqrt(a))
        wn = w - G / dG
        step = np.abs(wn - w)
        w = wn
        if np.all(step <= 1e-13 * (1.0 + w)):
            break
    S = w / (eta * np.sqrt(1.0 + w * w))
    r = np.minimum(hx * S / np.sqrt(1.0 - S * S), D)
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


def _ball_radius(t_straight: np.ndarray) -> np.ndarray:
    """Radius (mm) of the search around the straight path's exit, from that path's length (module docstring)."""
    return np.clip(CONNECT_BALL_FACTOR * t_straight, CONNECT_BALL_MIN_MM, CONNECT_BALL_MAX_MM)


def _may_hold_exit(boundary, x: np.ndarray, c: np.ndarray, face: np.ndarray, eta: float) -> np.ndarray:
    """``(m,) bool``: whether ``face`` can hold the refraction point of ``x -> c`` (``(m, 3)`` each): x behind
    its plane, c in front, and the segment the point must lie on — from x's foot towards c's foot, no
    farther than ``h_x tan(theta_c)`` nor than c's foot — within the facet's circumradius of its centroid
    (``kernel_connect._may_hold_exit``; a facet it rejects needs no solve)."""
    p0, nf = boundary.facet_planes(face)
    h_x = -np.einsum("ij,ij->i", x - p0, nf)
    h_c = np.einsum("ij,ij->i", c - p0, nf)
    cen, rad = boundary.facet_spheres(face)
    foot = x + h_x[:, None] * nf
    g = c - h_c[:, None] * nf - foot
    D = np.linalg.norm(g, axis=1)
    e = g / np.maximum(D, 1e-300)[:, None]
    reach = np.minimum(D, h_x / np.sqrt(eta * eta - 1.0)) if eta > 1.0 else D
    q = cen - foot
    t = np.clip(np.einsum("ij,ij->i", q, e), 0.0, reach)
    d2 = np.einsum("ij,ij->i", q - t[:, None] * e, q - t[:, None] * e)
    R = rad * (1.0 + 1e-6) + 1e-6
    return (h_x > 0) & (h_c > 0) & (d2 <= R * R)


def find_exits(boundary, medium: Medium, x: np.ndarray, c: np.ndarray, neighbours: int = 2):
    """All refraction points of the paths ``x[k] -> c[k]`` (``(n, 3)`` each; ``x`` inside, ``c`` outside):
    ``(row (m,), face (m,), y (m, 3))``, each verified (the ray from ``x`` reaches its facet first)."""
    n = len(x)
    rows_out, faces_out, y_out = [], [], []
    d0 = c - x
    d0 /= np.linalg.norm(d0, axis=1, keepdims=True)
    h = boundary.intersect(x, d0)
    straight_hit, straight_t = h.hit, h.t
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
        # unlimited: the ray meets f's plane only at y, so reaching f first verifies y; where y lies on the
        # plane's extension inside the object (a concave part, a thin limb) the facet it does reach is the
        # next guess (a cast limited to |y - x| found nothing there and lost the path)
        h2 = boundary.intersect(x[live], u)
        same = h2.face == f
        rows_out.append(live[same])
        faces_out.append(f[same])
        y_out.append(y[same])
        done[live[same]] = True
        nxt = ~same & h2.hit
        live, f = live[nxt], h2.face[nxt]
    if neighbours:
        # rows to test on the one-ring: unverified ones, and verified ones near their facet's border
        near = np.zeros(n, bool)
        if rows_out:
            vr, vf, vy = np.concatenate(rows_out), np.concatenate(faces_out), np.concatenate(y_out)
            li = np.linalg.norm(vy - x[vr], axis=1)
            _, nfv = boundary.facet_planes(vf)
            ci = -np.einsum("ij,ij->i", x[vr] - vy, nfv) / np.maximum(li, 1e-300)
            near[vr[boundary.near_edge(vf, vy, li, ci)]] = True
        cand = np.flatnonzero((last >= 0) & (near | ~done))
        if cand.size:
            r_idx, nb = boundary.neighbours(last[cand])
            rr = cand[r_idx]
            nv = cand[~done[cand]]  # the iteration's own facet, where it did not verify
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
    if neighbours >= 2:
        # every facet near the straight path's exit (module docstring): the fixed point and the one-ring miss
        # refraction points a few facets away (a cycle between two facets, a second solution on a curved part)
        sr = np.flatnonzero(straight_hit)
        if sr.size:
            p = x[sr] + straight_t[sr, None] * d0[sr]
            r_idx, nb = boundary.facets_near(p, _ball_radius(straight_t[sr]))
            rr = sr[r_idx]
            if rr.size:
                may = _may_hold_exit(boundary, x[rr], c[rr], nb, medium.eta)
                rr, nb = rr[may], nb[may]
                y, ok, _ = _solve_on(boundary, medium, x[rr], c[rr], nb)
                ok &= boundary.in_facet(nb, y, BARY_SLACK)
                rr, nb, y = rr[ok], nb[ok], y[ok]
                if rr.size:
                    u = y - x[rr]
                    L = np.linalg.norm(u, axis=1)
                    u /= np.maximum(L, 1e-300)[:, None]
                    v = boundary.intersect(x[rr], u, L + 10 * SURFACE_EPS_MM).face == nb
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
            occluders=(), neighbours: int = 2) -> Connections:
    """Connect vertices ``x (n, 3)`` (photons travelling along ``d_in (n, 3)``, HG ``g``) to the outside
    points ``c (n, 3)`` or ``(3,)``; see the module docstring (``neighbours``: 0 the fixed point alone,
    1 with the one-ring, 2 also the ball). No roulette here (the caller's)."""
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
    val = hg_phase(gg, np.einsum("ij,ij->i", d_in[row], t))
    eta = medium.eta
    if eta != 1.0:
        val *= 1.0 - fresnel_dielectric(cos_i, 1.0 / eta)
    val *= generalized_geometry(l_i, l_o, cos_i, cos_o, eta)
    val *= medium.transmittance(xr, y - t * SURFACE_EPS_MM, rng)
    tau = medium.boundary_tau(y)
    if tau is not None:
        val *= tau
    return Connections(row, y, face, t, o, val)


def connect_directional(boundary, medium: Medium, x: np.ndarray, d_in: np.ndarray, g, ell: np.ndarray, rng,
                        occluders=(), neighbours: int = 2) -> Connections:
    """Connect vertices ``x (n, 3)`` to a directional light travelling along unit ``ell (3,)``: on a facet
    with normal ``n`` the light refracts into the fixed inner direction ``t(n)``; the facet is the one
    the ray from ``x`` against ``t`` reaches first (fixed-point search as in :func:`find_exits`, then the
    one-ring). ``value`` = ``p F_t(cos_o) (cos_o / cos_i) T tau``: the inner irradiance (perpendicular
    to the refracted beam) per unit irradiance of the light, times the phase function (sr^-1), divided by
    ``eta^2``: the camera side's radiance factor ``1 / eta^2``, folded in here as :func:`connect`'s ``G``
    folds it in for a point light (``G`` is ``1 / eta^2`` times the point light's ``d omega / dA``).
    ``out`` is ``-ell`` (towards the light), ``t`` the unit direction from ``x`` to the exit ``y``."""
    n = len(x)
    if n == 0:
        return Connections.empty()
    ell = np.asarray(ell, float) / np.linalg.norm(ell)
    eta = medium.eta
    L = np.broadcast_to(ell, (n, 3))

    def inner(face):
        _, nf = boundary.facet_planes(face)
        cos_o = -(nf @ ell)
        if eta != 1.0:
            t_in, _ = refract(np.broadcast_to(ell, nf.shape).copy(), nf, eta)
        else:
            t_in = np.broadcast_to(ell, nf.shape).copy()
        return -t_in, nf, cos_o  # from x towards the exit

    rows, faces, ys = [], [], []
    h = boundary.intersect(x, -L)
    straight_hit, straight_t = h.hit, h.t
    live = np.flatnonzero(h.hit)
    f = h.face[live]
    last = np.full(n, -1, np.int64)
    done = np.zeros(n, bool)
    for _ in range(CONNECT_ITERATIONS):
        if not live.size:
            break
        u, nf, cos_o = inner(f)
        ok = cos_o > 0
        live, f, u = live[ok], f[ok], u[ok]
        last[live] = f
        h2 = boundary.intersect(x[live], u)
        same = h2.face == f
        rows.append(live[same])
        faces.append(f[same])
        ys.append(x[live[same]] + h2.t[same, None] * u[same])
        done[live[same]] = True
        nxt = ~same & h2.hit
        live, f = live[nxt], h2.face[nxt]
    if neighbours:
        cand = np.flatnonzero(last >= 0)
        if cand.size:
            r_idx, nb = boundary.neighbours(last[cand])
            rr = np.concatenate([cand[r_idx], cand[~done[cand]]])
            nb = np.concatenate([nb, last[cand[~done[cand]]]])
            if rr.size:
                u, nf, cos_o = inner(nb)
                p0, _ = boundary.facet_planes(nb)
                den = np.einsum("ij,ij->i", u, nf)
                s = np.where(den > 0, np.einsum("ij,ij->i", p0 - x[rr], nf) / np.where(den > 0, den, 1.0), -1.0)
                y = x[rr] + s[:, None] * u
                ok = (cos_o > 0) & (s > 0) & boundary.in_facet(nb, y, BARY_SLACK)
                rr, nb, u = rr[ok], nb[ok], u[ok]
                if rr.size:
                    h3 = boundary.intersect(x[rr], u)
                    v = h3.face == nb
                    rows.append(rr[v])
                    faces.append(nb[v])
                    ys.append(x[rr[v]] + h3.t[v, None] * u[v])
        # every facet near the straight path's exit, as in find_exits
        sr = np.flatnonzero(straight_hit)
        if sr.size:
            r_idx, nb = boundary.facets_near(x[sr] - straight_t[sr, None] * ell,
                                             _ball_radius(straight_t[sr]))
            rr = sr[r_idx]
            if rr.size:
                u, nf, cos_o = inner(nb)
                p0, _ = boundary.facet_planes(nb)
                den = np.einsum("ij,ij->i", u, nf)
                s = np.where(den > 0, np.einsum("ij,ij->i", p0 - x[rr], nf) / np.where(den > 0, den, 1.0), -1.0)
                y = x[rr] + s[:, None] * u
                ok = (cos_o > 0) & (s > 0) & boundary.in_facet(nb, y, BARY_SLACK)
                rr, nb, u, s = rr[ok], nb[ok], u[ok], s[ok]
                if rr.size:
                    v = boundary.intersect(x[rr], u, s + 10 * SURFACE_EPS_MM).face == nb
                    rows.append(rr[v])
                    faces.append(nb[v])
                    ys.append(x[rr[v]] + s[v, None] * u[v])
    if not rows:
        return Connections.empty()
    row, face, y = np.concatenate(rows), np.concatenate(faces), np.concatenate(ys)
    key = row * (boundary.n_faces + 1) + face
    _, first = np.unique(key, return_index=True)
    row, face, y = row[first], face[first], y[first]
    u, nf, cos_o = inner(face)
    cos_i = np.einsum("ij,ij->i", u, nf)
    ys = y + nf * SURFACE_EPS_MM
    out = np.broadcast_to(-ell, (len(row), 3)).copy()
    vis = ~boundary.intersect(ys, out).hit
    for occ in occluders:
        vis &= ~occ.intersect(ys, out).hit
    good = vis & (cos_i > 0) & (cos_o > 0)
    row, face, y, u, nf, cos_o, cos_i = row[good], face[good], y[good], u[good], nf[good], cos_o[good], cos_i[good]
    if not row.size:
        return Connections.empty()
    gg = g if np.ndim(g) == 0 else np.asarray(g)[row]
    val = hg_phase(gg, np.einsum("ij,ij->i", d_in[row], u)) * cos_o / cos_i
    if eta != 1.0:
        val *= (1.0 - fresnel_dielectric(cos_o, eta)) / (eta * eta)
    val *= medium.transmittance(x[row], y - u * SURFACE_EPS_MM, rng)
    tau = medium.boundary_tau(y)
    if tau is not None:
        val *= tau
    return Connections(row, y, face, u, np.broadcast_to(-ell, (len(row), 3)).copy(), val)


__all__ = ["plane_refraction", "generalized_geometry", "Connections", "roulette", "find_exits", "connect",
           "connect_directional"]
