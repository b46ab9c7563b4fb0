"""A "scanned" mesh of the truth's surface for realistic validation captures (DESIGN.md "Ground truth
and honesty": the user's mesh is a scan with its own tessellation, not the truth's mesh).

The paper's objects were laser-scanned and meshed with commercial tools (§4.3); its processing works
on that mesh, "where each triangle represents a similar surface area" (§6.1), never on the surface
the light actually met. :func:`scan_mesh` makes such a mesh from the truth's:

1. **Base**: the truth mesh split uniformly (midpoint subdivision keeps its surface exactly) until it
   has at least ``SCAN_BASE_FACTOR`` times the target vertex count.
2. **Decimation** (``method = "decimate"``): quadric decimation (``fast-simplification``) to the
   target count, its collapsed-but-unmerged vertex pairs welded (:func:`_weld`) and its slivers moved
   apart along the surface. Its tessellation is the decimator's: irregular, often anisotropic.
3. **Isotropic remesh** (``method = "isotropic"``, the default): the decimated mesh is then improved by
   rounds of Delaunay edge flips (:func:`flip_edges`, vectorised over an independent set of edges)
   and tangential relaxation (each vertex moves halfway to its neighbours' centroid within its
   tangent plane) with every vertex projected back onto the truth's surface; moves that would turn
   a triangle over are undone. A simple, robust stand-in for Botsch & Kobbelt's split / collapse /
   flip / relax remesher: the vertex count is set by the decimation, the shape of the triangles by
   the flips and the relaxation.
4. **Scanner noise** (``noise_mm``): a displacement along the vertex normal, Gaussian with standard
   deviation ``noise_mm`` at every vertex, smoothed along the surface by a Gaussian kernel of
   ``noise_correlation_mm`` (Euclidean distance, pairs weighted by the agreement of their normals so
   that the two sides of a thin part do not move together): normals stay plausible.

The result is checked to be a closed, consistently oriented manifold that passes
:func:`disco_core.geometry.mesh.check_mesh`; an isotropic remesh that fails is replaced by the plain
decimation (and says so). :func:`surface_distances` measures how far the scan is from the truth.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..constants import (EPS_LENGTH_MM, SCAN_BASE_FACTOR, SCAN_COINCIDENT_DECIMALS, SCAN_DISTANCE_SAMPLES,
                         SCAN_FLIP_MIN_COS, SCAN_REMESH_ROUNDS)
from ..errors import MeshError
from ..geometry.mesh import Mesh, make_mesh
from .realism_config import ScanMeshSpec


def target_vertices(mesh: Mesh, spec: ScanMeshSpec) -> int:
    """The scan's vertex count: ``spec.vertices``, or for ``spec.edge_mm`` the count of an equilateral
    closed mesh of that edge over the surface (``V ~ 2 A / (sqrt(3) e^2)``)."""
    if spec.vertices is not None:
        return int(spec.vertices)
    area = float(mesh.face_areas.sum())
    return max(20, int(round(2.0 * area / (np.sqrt(3.0) * float(spec.edge_mm) ** 2))))


def closed_manifold_problem(faces: np.ndarray) -> str | None:
    """Why ``faces (m, 3)`` are not a closed, consistently oriented 2-manifold (None when they are):
    every undirected edge must border exactly two faces, every directed edge appear once."""
    f = np.asarray(faces, np.int64)
    he = f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    _, cnt = np.unique(np.sort(he, axis=1), axis=0, return_counts=True)
    if np.any(cnt != 2):
        return f"{int(np.sum(cnt == 1))} boundary and {int(np.sum(cnt > 2))} non-manifold edges"
    _, dcnt = np.unique(he, axis=0, return_counts=True)
    if np.any(dcnt != 1):
        return f"{int(np.sum(dcnt > 1))} edges where neighbouring faces disagree in orientation"
    if len(np.unique(np.sort(f, axis=1), axis=0)) != len(f):
        return "repeated faces"
    return None


def _face_normals(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(unit normals (m, 3), areas (m,))`` of faces ``f`` over vertices ``v``."""
    c = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    a = np.linalg.norm(c, axis=1)
    return c / np.maximum(a, EPS_LENGTH_MM)[:, None], 0.5 * a


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    n, a = _face_normals(v, f)
    out = np.zeros_like(v)
    for k in range(3):
        np.add.at(out, f[:, k], n * a[:, None])
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), EPS_LENGTH_MM)


def _base(mesh: Mesh, n_target: int) -> tuple[np.ndarray, np.ndarray]:
    """The truth mesh split by midpoint subdivision until it has ``SCAN_BASE_FACTOR * n_target``
    vertices (at most 6 rounds); its surface is the truth's."""
    import trimesh

    v, f = mesh.vertices.copy(), mesh.faces.copy()
    for _ in range(6):
        if len(v) >= SCAN_BASE_FACTOR * n_target:
            break
        v, f = trimesh.remesh.subdivide(v, f)
    return np.asarray(v, np.float64), np.asarray(f, np.int64)


def _decimate(v: np.ndarray, f: np.ndarray, n_target: int, euler: int, where: str) -> tuple[np.ndarray, np.ndarray]:
    """Quadric decimation to about ``n_target`` vertices (faces ``2 V - 2 chi`` for a closed mesh of
    Euler characteristic ``euler``). ``fast_simplification`` is called directly: trimesh's wrapper
    merges the vertices the decimator puts at one position, which makes edges non-manifold."""
    try:
        from fast_simplification import simplify
    except ImportError as exc:  # pragma: no cover - a declared dependency
        raise MeshError(f"mesh decimation needs the fast-simplification package ({exc})", where,
                        "pip install fast-simplification") from exc
    faces = max(4, 2 * int(n_target) - 2 * int(euler))
    if faces >= len(f):
        return v, f
    dv, df = simplify(np.ascontiguousarray(v, np.float64), np.ascontiguousarray(f, np.int64), target_count=faces)
    return _weld(np.asarray(dv, np.float64), np.asarray(df, np.int64))


def _weld(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices at one position (to ``SCAN_COINCIDENT_DECIMALS``), drop the faces that collapse
    and the vertices no face uses. The decimator leaves collapsed edges as coincident vertex pairs with
    zero-area faces between them; welded, the mesh is the closed manifold it describes."""
    _, first, inv = np.unique(np.round(v, SCAN_COINCIDENT_DECIMALS), axis=0, return_index=True,
                              return_inverse=True)
    g = np.asarray(inv).reshape(-1)[f]
    g = g[(g[:, 0] != g[:, 1]) & (g[:, 1] != g[:, 2]) & (g[:, 0] != g[:, 2])]
    w = v[first]
    used = np.zeros(len(w), bool)
    used[g.ravel()] = True
    remap = np.cumsum(used) - 1
    return w[used], remap[g]


def coincident_vertices(v: np.ndarray, decimals: int = SCAN_COINCIDENT_DECIMALS) -> np.ndarray:
    """``(n,) bool``: vertices at the same position (to ``decimals`` digits of a mm) as another one;
    a mesh file reader that merges them (``load_mesh``) would make the mesh non-manifold."""
    _, inv, cnt = np.unique(np.round(v, decimals), axis=0, return_inverse=True, return_counts=True)
    return cnt[np.asarray(inv).reshape(-1)] > 1


def _edge_pairs(f: np.ndarray):
    """For a closed manifold: per undirected edge ``(a, b, c, d, f1, f2)`` — ``f1 = (a, b, c)`` in its
    cyclic order, ``f2 = (b, a, d)``: ``c`` and ``d`` are the vertices opposite the edge."""
    m = len(f)
    he = f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    opp = f[:, [2, 0, 1]].reshape(-1)
    face = np.repeat(np.arange(m), 3)
    key = np.sort(he, axis=1)
    order = np.lexsort((key[:, 1], key[:, 0]))
    h1, h2 = order[0::2], order[1::2]
    return he[h1, 0], he[h1, 1], opp[h1], opp[h2], face[h1], face[h2]


def flip_edges(v: np.ndarray, f: np.ndarray, passes: int = 3) -> tuple[np.ndarray, int]:
    """Delaunay edge flips on a closed manifold mesh: an edge whose two opposite angles sum to more
    than pi is replaced by the other diagonal of its quad, where the quad is nearly flat
    (``SCAN_FLIP_MIN_COS``), both new triangles face the old way, the new edge is not already an edge and
    no vertex drops below valence 3. Each pass flips an independent set of edges (no two share a
    face, best angle sum first), vectorised. Returns ``(faces, flips)``; vertices do not move."""
    f = np.asarray(f, np.int64).copy()
    n = len(v)
    total = 0
    for _ in range(int(passes)):
        a, b, c, d, f1, f2 = _edge_pairs(f)
        pa, pb, pc, pd = v[a], v[b], v[c], v[d]

        def angle(p, q, r):  # angle at p between q and r
            u, w = q - p, r - p
            cs = np.einsum("ij,ij->i", u, w) / np.maximum(np.linalg.norm(u, axis=1) * np.linalg.norm(w, axis=1),
                                                           EPS_LENGTH_MM)
            return np.arccos(np.clip(cs, -1.0, 1.0))

        pri = angle(pc, pa, pb) + angle(pd, pa, pb) - np.pi
        fn, _ = _face_normals(v, f)
        n1, n2 = fn[f1], fn[f2]
        new1 = np.column_stack([d, b, c])
        new2 = np.column_stack([a, d, c])
        m1, ar1 = _face_normals(v, new1)
        m2, ar2 = _face_normals(v, new2)
        nsum = n1 + n2
        scale = np.maximum(np.linalg.norm(pa - pb, axis=1), EPS_LENGTH_MM) ** 2
        valence = np.bincount(np.r_[a, b], minlength=n)
        edge_keys = np.minimum(a, b) * n + np.maximum(a, b)
        new_keys = np.minimum(c, d) * n + np.maximum(c, d)
        cand = ((pri > 1e-6) & (np.einsum("ij,ij->i", n1, n2) >= SCAN_FLIP_MIN_COS)
                & (np.einsum("ij,ij->i", m1, nsum) > 0) & (np.einsum("ij,ij->i", m2, nsum) > 0)
                & (ar1 > 1e-3 * scale) & (ar2 > 1e-3 * scale) & (valence[a] > 3) & (valence[b] > 3)
                & ~np.isin(new_keys, edge_keys))
        idx = np.flatnonzero(cand)
        if idx.size == 0:
            break
        p = pri[idx] + 1e-12 * np.arange(idx.size)  # unique priorities: no ties between neighbours
        best = np.full(len(f), -np.inf)
        np.maximum.at(best, f1[idx], p)
        np.maximum.at(best, f2[idx], p)
        idx = idx[(p == best[f1[idx]]) & (p == best[f2[idx]])]
        _, first = np.unique(new_keys[idx], return_index=True)  # one flip per new edge
        idx = idx[np.sort(first)]
        dec = np.bincount(np.r_[a[idx], b[idx]], minlength=n)
        low = (valence - dec) < 3
        idx = idx[~(low[a[idx]] | low[b[idx]])]
        if idx.size == 0:
            break
        g = f.copy()
        g[f1[idx]] = new1[idx]
        g[f2[idx]] = new2[idx]
        if closed_manifold_problem(g) is not None:  # a conflict the tests above missed: keep the last good mesh
            break
        f = g
        total += int(idx.size)
    return f, total


def _project(truth_tm, points: np.ndarray) -> np.ndarray:
    """Closest points ``(n, 3)`` on the truth's surface."""
    from trimesh.proximity import closest_point

    q, _, _ = closest_point(truth_tm, points)
    return np.asarray(q, np.float64)


def _relax(v: np.ndarray, f: np.ndarray, truth_tm, step: float = 0.5, movable: np.ndarray | None = None) -> np.ndarray:
    """One tangential relaxation step of the ``movable`` vertices (default all), projected onto the
    truth; moves that turn a face over (normal against its previous one) or shrink it below a tenth
    of its area are undone."""
    n = len(v)
    e = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    e = np.unique(e, axis=0)
    A = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n)).tocsr()
    deg = np.maximum(np.asarray(A.sum(axis=1)).ravel(), 1.0)
    centroid = (A @ v) / deg[:, None]
    vn = _vertex_normals(v, f)
    dv = centroid - v
    dv -= np.einsum("ij,ij->i", dv, vn)[:, None] * vn
    if movable is not None:
        dv[~movable] = 0.0
    new = v.copy()
    sel = np.arange(n) if movable is None else np.flatnonzero(movable)
    new[sel] = _project(truth_tm, v[sel] + step * dv[sel])
    n0, a0 = _face_normals(v, f)
    flat = a0 <= 1e-9 * max(float(np.median(a0)), EPS_LENGTH_MM)  # degenerate before: judged by its corners
    ref = np.where(flat[:, None], vn[f].sum(axis=1), n0)
    ref /= np.maximum(np.linalg.norm(ref, axis=1, keepdims=True), EPS_LENGTH_MM)
    for _ in range(4):
        n1, a1 = _face_normals(new, f)
        bad = (np.einsum("ij,ij->i", ref, n1) < 0.5) | (a1 < 0.1 * a0) | (flat & (a1 <= a0))
        if not bad.any():
            break
        back = np.unique(f[bad].ravel())
        new[back] = v[back]
    return new


def _noise(v: np.ndarray, f: np.ndarray, sigma: float, corr: float, rng: np.random.Generator) -> np.ndarray:
    """Smooth normal displacement of standard deviation ``sigma`` (mm) at each vertex, correlated over
    ``corr`` (mm) along the surface (see the module docstring)."""
    from scipy.spatial import cKDTree

    vn = _vertex_normals(v, f)
    tree = cKDTree(v)
    D = tree.sparse_distance_matrix(tree, max_distance=3.0 * corr, output_type="coo_matrix")
    off = D.row != D.col
    r, c, d = D.row[off], D.col[off], D.data[off]
    w = np.exp(-0.5 * (d / corr) ** 2) * np.clip(np.einsum("ij,ij->i", vn[r], vn[c]), 0.0, 1.0)
    n = len(v)
    W = (sp.coo_matrix((w, (r, c)), shape=(n, n)) + sp.identity(n)).tocsr()
    z = rng.standard_normal(n)
    norm = np.sqrt(np.asarray(W.multiply(W).sum(axis=1)).ravel())
    s = (W @ z) / np.maximum(norm, EPS_LENGTH_MM) * float(sigma)
    return v + s[:, None] * vn


def scan_mesh(truth: Mesh, spec: ScanMeshSpec, rng: np.random.Generator) -> tuple[Mesh, dict]:
    """A scanned mesh of ``truth``'s surface per ``spec`` (see the module docstring).

    Returns ``(mesh, info)``; ``info`` holds the method used, the target and final vertex counts, the
    flips made and a ``note`` when the isotropic remesh fell back to the plain decimation. Raises
    ``MeshError`` when the truth is not a closed manifold (a scan of an open surface is not modelled)
    or the result is not a valid closed mesh.
    """
    where = f"realism.scan_mesh of {truth.name}"
    why = closed_manifold_problem(truth.faces)
    if why is not None:
        raise MeshError(f"the truth mesh is not a closed, oriented manifold ({why})", where,
                        "the realism stage scans closed objects only: repair the scene's mesh")
    n_target = target_vertices(truth, spec)
    euler = truth.n_vertices - len(truth.edges) + truth.n_faces
    bv, bf = _base(truth, n_target)
    v, f = _decimate(bv, bf, n_target, euler, where)
    if len(v) < n_target and len(bv) > n_target:  # the weld (see _decimate) removed some: ask once for more
        v, f = _decimate(bv, bf, int(round(n_target * n_target / max(len(v), 1))), euler, where)
    info = {"method": spec.method, "target_vertices": int(n_target), "base_vertices": int(len(bv)), "flips": 0}
    why = closed_manifold_problem(f)
    if why is not None:
        raise MeshError(f"the decimated scan is not a closed manifold ({why})", where,
                        "ask for more vertices (realism.scan_mesh.vertices or a smaller edge_mm)")
    if spec.method == "isotropic":
        v_dec, f_dec = v.copy(), f.copy()
        truth_tm = truth.trimesh
        try:
            v = _project(truth_tm, v)
            for _ in range(SCAN_REMESH_ROUNDS):
                f, nflip = flip_edges(v, f)
                info["flips"] += nflip
                v = _relax(v, f, truth_tm)
            why = closed_manifold_problem(f)
            if why is None:
                make_mesh(v, f, where)
        except MeshError as exc:
            why = str(exc)
        if why is not None:
            v, f = v_dec, f_dec
            info.update(method="decimate", note=f"isotropic remesh failed ({why}); the plain decimation is used")
    for _ in range(20):  # the decimator can put vertices at one position: move them apart along the surface
        bad = _degenerate_vertices(v, f)
        if not bad.any():
            break
        v = _relax(v, f, truth.trimesh, movable=bad)
    if spec.noise_mm > 0:
        v = _noise(v, f, spec.noise_mm, spec.noise_correlation_mm, rng)
    mesh = make_mesh(v, f, f"{truth.name}_scan")
    why = closed_manifold_problem(mesh.faces)
    if why is None and coincident_vertices(mesh.vertices).any():
        why = f"{int(coincident_vertices(mesh.vertices).sum())} vertices share a position"
    if why is not None:  # pragma: no cover - the steps above keep it closed
        raise MeshError(f"the scan is not a closed manifold ({why})", where, "ask for more vertices")
    info.update(vertices=mesh.n_vertices, faces=mesh.n_faces)
    return mesh, info


def _degenerate_vertices(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """``(n,) bool``: vertices that share a position with another or belong to a sliver (area under
    ``1e-6`` of the median face area)."""
    _, a = _face_normals(v, f)
    out = coincident_vertices(v)
    out[f[a < 1e-6 * float(np.median(a))].ravel()] = True
    return out


def _surface_samples(mesh: Mesh, n: int, rng: np.random.Generator) -> np.ndarray:
    """``(n + V, 3)`` area-uniform random points on ``mesh`` plus its vertices."""
    a = mesh.face_areas
    face = rng.choice(mesh.n_faces, size=int(n), p=a / a.sum())
    r1, r2 = rng.random(int(n)), rng.random(int(n))
    s = np.sqrt(r1)
    bary = np.column_stack([1.0 - s, s * (1.0 - r2), s * r2])
    pts = np.einsum("nj,njk->nk", bary, mesh.vertices[mesh.faces[face]])
    return np.vstack([pts, mesh.vertices])


def surface_distances(scan: Mesh, truth: Mesh, rng: np.random.Generator,
                      n_samples: int = SCAN_DISTANCE_SAMPLES) -> dict:
    """Distances (mm) between two surfaces from ``n_samples`` area-uniform points (plus the vertices)
    of each, to the other's closest point: per direction ``mean``, ``rms``, ``p95``, ``max``; both
    together ``rms_mm`` and ``hausdorff_mm`` (the larger maximum)."""
    from trimesh.proximity import closest_point

    out = {}
    both = []
    for name, a, b in (("scan_to_truth", scan, truth), ("truth_to_scan", truth, scan)):
        p = _surface_samples(a, n_samples, rng)
        _, d, _ = closest_point(b.trimesh, p)
        d = np.asarray(d, np.float64)
        both.append(d)
        out[name] = {"mean_mm": float(d.mean()), "rms_mm": float(np.sqrt(np.mean(d ** 2))),
                     "p95_mm": float(np.percentile(d, 95)), "max_mm": float(d.max())}
    d = np.concatenate(both)
    out["rms_mm"] = float(np.sqrt(np.mean(d ** 2)))
    out["hausdorff_mm"] = float(max(out["scan_to_truth"]["max_mm"], out["truth_to_scan"]["max_mm"]))
    return out


def mesh_summary(mesh: Mesh) -> dict:
    """Vertex / face counts, area, median / min / max edge length (mm)."""
    e = mesh.edge_lengths
    return {"vertices": mesh.n_vertices, "faces": mesh.n_faces, "area_mm2": float(mesh.face_areas.sum()),
            "median_edge_mm": float(np.median(e)), "min_edge_mm": float(e.min()), "max_edge_mm": float(e.max())}
