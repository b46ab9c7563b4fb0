"""Texel-level geometry of the texture atlas (paper §7 and §7.2): which surface point every texel
stands for, and where a border texel continues across its chart's seam.

- :func:`rasterise` — for every texel centre, the uv triangle containing it and its barycentrics
  (per triangle the texel centres of its bounding box, an edge-function test, vectorised over batches
  of triangles; a centre on an edge shared by two triangles goes to the one it is deeper inside);
- :func:`face_adjacency` — the triangle across each edge of each face (3D topology, ignoring seams);
- :func:`walk` — the straightest path on the surface: from a start point of a triangle, along a
  straight line of that triangle's plane, unfolding each triangle crossed into the plane of the
  previous one (vectorised over walkers; a loop over steps only). It gives the surface point a
  gutter texel stands for: the gutter texel's uv position extrapolated from the nearest chart
  triangle (unclamped barycentrics) is a point of that triangle's plane off the chart; walking there
  across the seam finds the surface point at the same geodesic offset on the neighbouring chart;
- :func:`gutter_links` — that, for every gutter texel, and :func:`chart_texel_at` — the chart texel
  standing for a surface point (the link).

Departure (the paper only says each border texel "links to a corresponding non-boundary texel in a
different map"): the correspondence is this geodesic unfolding rather than the closest surface point
of the extrapolated 3D point. On a smooth surface both agree to second order; at a sharp edge (a
cube) the closest point would pile every gutter texel onto the edge, the walk keeps their spacing.
At an open mesh boundary the walk stops on the boundary.

Coordinates: ``X = uv * S - 0.5`` (texel units), so texel (row i, column j) has its centre at
``X = (j, i)``.
"""
from __future__ import annotations

import numpy as np

from ..constants import ATLAS_BARY_EPS, ATLAS_RASTER_BATCH, ATLAS_WALK_MAX_STEPS


def _bary2(p, tri):
    """``(n, 3)`` barycentrics of 2D points ``p (n, 2)`` in triangles ``tri (n, 3, 2)`` (unclamped;
    degenerate triangles give the first vertex)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    ok = np.abs(det) > 1e-300
    det = np.where(ok, det, 1.0)
    dx, dy = p[:, 0] - a[:, 0], p[:, 1] - a[:, 1]
    l1 = (dx * (c[:, 1] - a[:, 1]) - dy * (c[:, 0] - a[:, 0])) / det
    l2 = ((b[:, 0] - a[:, 0]) * dy - (b[:, 1] - a[:, 1]) * dx) / det
    l1, l2 = np.where(ok, l1, 0.0), np.where(ok, l2, 0.0)
    return np.column_stack([1.0 - l1 - l2, l1, l2])


def rasterise(X: np.ndarray, uv_faces: np.ndarray, S: int, batch: int = ATLAS_RASTER_BATCH):
    """Texel centres inside uv triangles.

    ``X (Va, 2)`` float64 atlas-vertex positions in texel units (centre of texel (i, j) at (j, i)),
    ``uv_faces (F, 3)`` int. Returns ``(face (S, S) int64, -1 = none; bary (S, S, 3) float64`` clipped
    to the triangle and renormalised).
    """
    tri = X[uv_faces]  # (F, 3, 2)
    lo = np.ceil(tri.min(1) - ATLAS_BARY_EPS).astype(np.int64)
    hi = np.floor(tri.max(1) + ATLAS_BARY_EPS).astype(np.int64)
    lo, hi = np.clip(lo, 0, S - 1), np.clip(hi, 0, S - 1)
    nx = np.maximum(hi[:, 0] - lo[:, 0] + 1, 0)
    ny = np.maximum(hi[:, 1] - lo[:, 1] + 1, 0)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    cnt = np.where(np.abs(det) > 1e-12, nx * ny, 0)
    best = np.full(S * S, -np.inf)
    face = np.full(S * S, -1, np.int64)
    bary = np.zeros((S * S, 3))
    cum = np.cumsum(cnt)
    start = 0
    while start < len(cnt):
        base = cum[start - 1] if start else 0
        stop = max(int(np.searchsorted(cum, base + batch, side="right")), start + 1)
        fb = np.arange(start, min(stop, len(cnt)))
        fb = fb[cnt[fb] > 0]
        start = stop
        if not len(fb):
            continue
        rep = np.repeat(fb, cnt[fb])
        k = np.arange(len(rep)) - np.repeat(np.cumsum(cnt[fb]) - cnt[fb], cnt[fb])
        di, dj = np.divmod(k, nx[rep])
        i, j = lo[rep, 1] + di, lo[rep, 0] + dj
        lam = _bary2(np.column_stack([j, i]).astype(np.float64), tri[rep])
        score = lam.min(1)
        ok = score >= -ATLAS_BARY_EPS
        flat, score, lam, rep = i[ok] * S + j[ok], score[ok], lam[ok], rep[ok]
        order = np.lexsort((-score, flat))
        flat, score, lam, rep = flat[order], score[order], lam[order], rep[order]
        first = np.r_[True, flat[1:] != flat[:-1]]
        flat, score, lam, rep = flat[first], score[first], lam[first], rep[first]
        better = score > best[flat]
        fl = flat[better]
        best[fl], face[fl], bary[fl] = score[better], rep[better], lam[better]
    bary = np.clip(bary, 0.0, None)
    bary /= np.maximum(bary.sum(1, keepdims=True), 1e-300)
    return face.reshape(S, S), bary.reshape(S, S, 3)


def face_adjacency(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(adj (F, 3), opp (F, 3))`` int64: ``adj[f, k]`` the face across the edge of ``f`` opposite its
    local vertex ``k`` (-1 on an open boundary), ``opp[f, k]`` the local index in that face of its
    vertex opposite the same edge. Needs a manifold mesh (``check_mesh`` guarantees it)."""
    faces = np.asarray(faces, np.int64)
    F = len(faces)
    e0 = faces[:, [1, 2, 0]].ravel()  # edge opposite local k: (k+1, k+2)
    e1 = faces[:, [2, 0, 1]].ravel()
    key = np.minimum(e0, e1) * (faces.max() + 1) + np.maximum(e0, e1)
    order = np.argsort(key, kind="stable")
    ks = key[order]
    pair = np.flatnonzero(ks[1:] == ks[:-1])
    adj = np.full(3 * F, -1, np.int64)
    opp = np.full(3 * F, -1, np.int64)
    h1, h2 = order[pair], order[pair + 1]
    adj[h1], adj[h2] = h2 // 3, h1 // 3
    opp[h1], opp[h2] = h2 % 3, h1 % 3
    return adj.reshape(F, 3), opp.reshape(F, 3)


def isometric_frame(V: np.ndarray, faces: np.ndarray, f: np.ndarray) -> np.ndarray:
    """``(n, 3, 2)`` positions of the vertices of faces ``f`` in an isometric 2D frame of their plane
    (first vertex at the origin, second on +x, third at +y: counter-clockwise in mesh order)."""
    t = V[faces[f]]
    ab, ac = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    L = np.maximum(np.linalg.norm(ab, axis=1), 1e-300)
    x = np.einsum("ij,ij->i", ab, ac) / L
    y = np.linalg.norm(np.cross(ab, ac), axis=1) / L
    P = np.zeros((len(f), 3, 2))
    P[:, 1, 0] = L
    P[:, 2, 0], P[:, 2, 1] = x, y
    return P


def walk(V: np.ndarray, faces: np.ndarray, adj: np.ndarray, opp: np.ndarray, f0: np.ndarray,
         start: np.ndarray, target: np.ndarray, max_steps: int = ATLAS_WALK_MAX_STEPS):
    """Straightest-path walk on the surface, vectorised over walkers.

    ``f0 (n,)`` start faces; ``start (n, 3)`` barycentrics of the start point in ``f0`` (inside);
    ``target (n, 3)`` unclamped barycentrics in ``f0`` of the end point, a point of ``f0``'s plane.
    Returns ``(face (n,) int64, bary (n, 3) float64)``: the surface point reached after walking the
    straight segment start -> target, unfolding every triangle crossed into the previous one's plane.
    Walks that leave through an open boundary stop there; walks longer than ``max_steps`` triangles
    stop where they are.
    """
    n = len(f0)
    face = np.asarray(f0, np.int64).copy()
    P = isometric_frame(V, faces, face)
    s = np.einsum("nk,nkd->nd", start, P)
    Q = np.einsum("nk,nkd->nd", target, P)
    entry = np.full(n, -1, np.int64)
    out_f = face.copy()
    out_b = np.asarray(start, np.float64).copy()
    act = np.arange(n)
    for _ in range(max_steps):
        if not len(act):
            break
        f, Pa = face[act], P[act]
        ls = np.clip(_bary2(s[act], Pa), 0.0, None)
        lq = _bary2(Q[act], Pa)
        done = lq.min(1) >= -1e-9
        if done.any():
            d = act[done]
            b = np.clip(lq[done], 0.0, None)
            out_f[d], out_b[d] = f[done], b / b.sum(1, keepdims=True)
        act, f, Pa, ls, lq = act[~done], f[~done], Pa[~done], ls[~done], lq[~done]
        if not len(act):
            break
        dl = ls - lq
        t = np.where((lq < 0) & (dl > 0), ls / np.where(dl > 0, dl, 1.0), np.inf)
        ent = entry[act]
        has = np.flatnonzero(ent >= 0)
        t[has, ent[has]] = np.inf  # never leave through the edge just entered
        k = np.argmin(t, axis=1)
        r = np.arange(len(act))
        tk = np.clip(t[r, k], 0.0, 1.0)
        tk = np.where(np.isfinite(t[r, k]), tk, 0.0)
        lx = ls + tk[:, None] * (lq - ls)
        lx[r, k] = 0.0
        lx = np.clip(lx, 0.0, None)
        lx /= np.maximum(lx.sum(1, keepdims=True), 1e-300)
        g = adj[f, k]
        stop = g < 0
        if stop.any():
            d = act[stop]
            out_f[d], out_b[d] = f[stop], lx[stop]
        keep = ~stop
        act, f, Pa, lx, k, g = act[keep], f[keep], Pa[keep], lx[keep], k[keep], g[keep]
        if not len(act):
            break
        r = np.arange(len(act))
        ka, kb = (k + 1) % 3, (k + 2) % 3
        va, vb = faces[f, ka], faces[f, kb]
        pa, pb, pk = Pa[r, ka], Pa[r, kb], Pa[r, k]
        m = opp[f, k]
        fg = faces[g]
        la = np.argmax(fg == va[:, None], axis=1)
        lb = np.argmax(fg == vb[:, None], axis=1)
        vc = fg[r, m]
        e = pb - pa
        L = np.maximum(np.linalg.norm(e, axis=1), 1e-300)
        e = e / L[:, None]
        nrm = np.column_stack([-e[:, 1], e[:, 0]])
        da2 = ((V[vc] - V[va]) ** 2).sum(1)
        db2 = ((V[vc] - V[vb]) ** 2).sum(1)
        x = (da2 - db2 + L * L) / (2.0 * L)
        h = np.sqrt(np.maximum(da2 - x * x, 0.0))
        side = np.sign(np.einsum("nd,nd->n", pk - pa, nrm))
        side = np.where(side == 0, 1.0, side)
        pc = pa + x[:, None] * e - (side * h)[:, None] * nrm
        Pn = np.empty_like(Pa)
        Pn[r, la], Pn[r, lb], Pn[r, m] = pa, pb, pc
        s[act] = np.einsum("nk,nkd->nd", lx, Pa)
        P[act], face[act], entry[act] = Pn, g, m
    if len(act):  # ran out of steps: the last point reached
        ls = np.clip(_bary2(s[act], P[act]), 0.0, None)
        out_f[act], out_b[act] = face[act], ls / np.maximum(ls.sum(1, keepdims=True), 1e-300)
    return out_f, out_b


def closest_in_triangle(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """``(n, 3)`` barycentrics of the point of triangle ``tri (n, 3, 2)`` closest to ``p (n, 2)``."""
    lam = _bary2(p, tri)
    inside = lam.min(1) >= 0
    best = np.full(len(p), np.inf)
    out = np.clip(lam, 0.0, None)
    r = np.arange(len(p))
    for k in range(3):
        a, b = tri[:, k], tri[:, (k + 1) % 3]
        ab = b - a
        t = np.clip(np.einsum("nd,nd->n", p - a, ab) / np.maximum((ab * ab).sum(1), 1e-300), 0.0, 1.0)
        d = p - (a + t[:, None] * ab)
        d2 = (d * d).sum(1)
        sel = ~inside & (d2 < best)
        e = np.zeros((len(p), 3))
        e[r, k], e[r, (k + 1) % 3] = 1.0 - t, t
        out = np.where(sel[:, None], e, out)
        best = np.where(sel, d2, best)
    return out / np.maximum(out.sum(1, keepdims=True), 1e-300)


def point_triangle_dist2(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """``(n,)`` squared 2D distance of ``p (n, 2)`` to the triangles ``tri (n, 3, 2)`` (0 inside)."""
    lam = _bary2(p, tri)
    inside = lam.min(1) >= 0
    best = np.full(len(p), np.inf)
    for k in range(3):
        a, b = tri[:, k], tri[:, (k + 1) % 3]
        ab = b - a
        t = np.clip(np.einsum("nd,nd->n", p - a, ab) / np.maximum((ab * ab).sum(1), 1e-300), 0.0, 1.0)
        d = p - (a + t[:, None] * ab)
        best = np.minimum(best, (d * d).sum(1))
    return np.where(inside, 0.0, best)


def vertex_faces(uv_faces: np.ndarray, n_uv: int) -> np.ndarray:
    """``(Va, d) int64`` faces around each uv vertex, -1 padded."""
    f = np.asarray(uv_faces, np.int64)
    v, fid = f.ravel(), np.repeat(np.arange(len(f)), 3)
    order = np.argsort(v, kind="stable")
    v, fid = v[order], fid[order]
    cnt = np.bincount(v, minlength=n_uv)
    slot = np.arange(len(v)) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    out = np.full((n_uv, max(int(cnt.max(initial=1)), 1)), -1, np.int64)
    out[v, slot] = fid
    return out


def chart_texel_at(X, uv_faces, chart_texel, chart, face_chart, nearest, S, faces, bary) -> np.ndarray:
    """``(n,) int64`` flat index of the chart texel standing for the surface points (``faces``,
    ``bary``): of the four texels around the point's uv, the nearest one of the face's chart; else
    the nearest chart texel to the texel containing the point."""
    q = np.einsum("nk,nkd->nd", bary, X[uv_faces[faces]])  # (x, y) texel units
    base = np.floor(q).astype(np.int64)
    best = np.full(len(q), np.inf)
    out = np.full(len(q), -1, np.int64)
    ct, ch = chart_texel.ravel(), chart.ravel()
    want = face_chart[faces]
    for di in (0, 1):
        for dj in (0, 1):
            i = np.clip(base[:, 1] + di, 0, S - 1)
            j = np.clip(base[:, 0] + dj, 0, S - 1)
            fl = i * S + j
            d2 = (q[:, 0] - j) ** 2 + (q[:, 1] - i) ** 2
            ok = ct[fl] & (ch[fl] == want) & (d2 < best)
            best, out = np.where(ok, d2, best), np.where(ok, fl, out)
    r = np.clip(np.rint(q).astype(np.int64), 0, S - 1)
    fb = nearest.ravel()[r[:, 1] * S + r[:, 0]]
    return np.where(out >= 0, out, fb)


def gutter_links(mesh, X, uvf, tri, face, chart, fch, nearest, gt):
    """For gutter texels ``gt`` (flat): ``(source face, link (n,), walked face, walked bary)``; see
    the module docstrings (nearest uv triangle, unclamped extrapolation, walk, containing texel)."""
    S = int(round(np.sqrt(face.size)))
    V, faces = mesh.vertices, np.asarray(mesh.faces, np.int64)
    p = np.column_stack([gt % S, gt // S]).astype(np.float64)
    cand = vertex_faces(uvf, len(X))[uvf[face[nearest[gt]]]].reshape(len(gt), -1)
    d2 = np.full(cand.shape, np.inf)
    for c in range(cand.shape[1]):  # the uv one-ring of the nearest chart texel's face
        ok = cand[:, c] >= 0
        d2[ok, c] = point_triangle_dist2(p[ok], tri[cand[ok, c]])
    fstar = cand[np.arange(len(gt)), np.argmin(d2, axis=1)]
    lam = _bary2(p, tri[fstar])
    # start at the chart point nearest to the texel (nudged inside): the path leaves the chart
    # about orthogonally, and at an open boundary it stops at the nearest boundary point
    start = 0.999 * closest_in_triangle(p, tri[fstar]) + 0.001 / 3.0
    adj, opp = face_adjacency(faces)
    gf, gb = walk(V, faces, adj, opp, fstar, start, lam)
    lk = chart_texel_at(X, uvf, face >= 0, chart, fch, nearest, S, gf, gb)
    return fstar, lk, gf, gb
