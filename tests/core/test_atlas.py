"""Texture atlas (paper §7, §7.2): areas, surface points, stretch, gutter links across seams, the
texel graph, sampling, the crash-safe xatlas subprocess, and the bundle round trip.

Ground truth is geometry: the exact sphere and cube, surface integrals by face quadrature, geodesic
distances on the sphere, analytic unfolding across a cube's edges, smooth functions of 3D position.
"""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse import csgraph

from disco_core.errors import MeshError, ProcessingError, SchemaError
from disco_core.geometry.atlas import (Atlas, build_atlas, fill_gutter, sample_atlas, surface_to_uv,
                                       texel_graph, texel_of_surface)
from disco_core.geometry.atlas_build import FAULT_ENV, texture_stretch
from disco_core.geometry.mesh import make_mesh

R = 15.0


def _mesh(tm, name):
    return make_mesh(np.asarray(tm.vertices), np.asarray(tm.faces), name)


@pytest.fixture(scope="module")
def sphere():
    import trimesh

    m = _mesh(trimesh.creation.icosphere(subdivisions=3, radius=R), "sphere")
    return m, build_atlas(m, size=128, gutter=5)


@pytest.fixture(scope="module")
def cube():
    import trimesh

    m = _mesh(trimesh.creation.box(extents=(30.0, 30.0, 30.0)), "cube")
    return m, build_atlas(m, size=128, gutter=5)


def _smooth(p):
    p = np.asarray(p, np.float64)
    return np.sin(p[..., 0] / 4.0) + 0.5 * np.cos(p[..., 1] / 5.0 + 0.3 * p[..., 2] / 3.0)


def _gutter_extrapolation(mesh, atlas):
    """Independent of the code under test: each gutter texel's centre, its nearest uv triangle (brute
    force over all faces) and the unclamped barycentric extrapolation of that triangle to 3D."""
    S = atlas.size
    g = np.flatnonzero(atlas.gutter_texel.ravel())
    p = np.column_stack([(g % S + 0.5) / S, (g // S + 0.5) / S])
    T = atlas.uv[atlas.uv_faces].astype(np.float64)  # (F, 3, 2)
    best = np.full(len(g), np.inf)
    arg = np.zeros(len(g), np.int64)
    for c0 in range(0, len(g), 256):  # bounded memory: 256 texels x all faces at a time
        pc = p[c0:c0 + 256]
        bc, ac = best[c0:c0 + 256], arg[c0:c0 + 256]
        for k in range(3):  # distance to each uv edge (a point outside all charts is nearest to an edge)
            a, b = T[:, k], T[:, (k + 1) % 3]
            ab = b - a
            t = np.clip(np.einsum("gfd,fd->gf", pc[:, None] - a[None], ab) / (ab * ab).sum(1), 0, 1)
            d = np.linalg.norm(pc[:, None] - (a[None] + t[..., None] * ab[None]), axis=2)
            ac[:] = np.where(d.min(1) < bc, d.argmin(1), ac)
            bc[:] = np.minimum(bc, d.min(1))
    A, B, C = T[arg, 0], T[arg, 1], T[arg, 2]
    M = np.stack([B - A, C - A], axis=2)  # (n, 2, 2)
    l12 = np.linalg.solve(M, (p - A)[..., None])[..., 0]
    lam = np.column_stack([1 - l12.sum(1), l12])
    ext = np.einsum("nk,nkd->nd", lam, mesh.vertices[mesh.faces[arg]])
    return g, ext, best * S


# ------------------------------------------------------------------------------------------- stretch

def test_texture_stretch_of_known_maps():
    tri = np.array([[0.0, 0, 0], [3.0, 0, 0], [0.0, 2.0, 0]])
    f = np.array([[0, 1, 2]])
    per, s = texture_stretch(tri, 0.1 * tri[:, :2], f)  # an isometry up to scale: 1
    assert s["l2"] == pytest.approx(1.0) and s["linf_max"] == pytest.approx(1.0)
    per, s = texture_stretch(tri, tri[:, :2] * [2.0, 1.0], f)  # uv stretched 2x along u
    # uv->3D singular values 1 and 1/2, normalised by sqrt(A_uv / A_3d) = sqrt(2)
    assert s["linf_max"] == pytest.approx(np.sqrt(2.0))
    assert s["l2"] == pytest.approx(np.sqrt(1.25))
    assert s["shrink_max"] == pytest.approx(np.sqrt(2.0))  # 1 / (sqrt 2 / 2)
    assert per.shape == (1, 2) and np.all(np.isfinite(per))


def test_stretch_is_bounded_and_measured(sphere):
    m, a = sphere
    assert a.stretch["linf_max"] <= 2.0
    assert 1.0 <= a.stretch["l2"] <= 1.1
    assert a.face_stretch.shape == (m.n_faces, 2) and np.all(a.face_stretch[:, 1] <= 2.0)


# ----------------------------------------------------------------------------------------- chart texels

def test_areas_sum_to_the_mesh_area_and_integrate(sphere):
    m, a = sphere
    assert a.area.sum(dtype=np.float64) == pytest.approx(m.face_areas.sum(), rel=1e-3)
    assert np.all(a.area[~a.chart_texel] == 0) and np.all(a.area[a.chart_texel] > 0)
    # a smooth surface integral against 6-point face quadrature (exact for quadratics)
    g = lambda p: p[..., 2] ** 2 + 3.0 * p[..., 0] + 40.0
    w = np.array([0.109951743655322] * 3 + [0.223381589678011] * 3)
    a1, a2 = 0.816847572980459, 0.091576213509771
    b1, b2 = 0.108103018168070, 0.445948490915965
    L = np.array([[a1, a2, a2], [a2, a1, a2], [a2, a2, a1], [b1, b2, b2], [b2, b1, b2], [b2, b2, b1]])
    tri = m.vertices[m.faces]
    exact = float((m.face_areas[:, None] * w[None] * g(np.einsum("qk,fkd->fqd", L, tri))).sum())
    got = float((a.area[a.chart_texel] * g(a.point[a.chart_texel].astype(np.float64))).sum())
    assert got == pytest.approx(exact, rel=5e-3)


def test_chart_texels_lie_on_the_mesh(sphere):
    m, a = sphere
    ct = a.chart_texel
    p = a.point[ct].astype(np.float64)
    f, b = a.face[ct], a.bary[ct]
    assert np.all(f >= 0) and np.all(b >= 0) and np.allclose(b.sum(1), 1, atol=1e-5)
    sub = np.random.default_rng(0).choice(len(p), 1500, replace=False)
    _, dist, _ = m.trimesh.nearest.on_surface(p[sub])
    assert dist.max() < 1e-3
    r = np.linalg.norm(p, axis=1)  # the icosphere's flat faces sit at most the sagitta inside R
    assert r.max() <= R + 1e-3 and r.min() >= R - 0.1
    assert np.allclose(np.linalg.norm(a.normal[ct], axis=1), 1.0, atol=1e-5)
    # the texel's point is where its uv centre maps to
    S = a.size
    i, j = np.nonzero(ct)
    assert np.allclose(surface_to_uv(a, f, b), np.column_stack([(j + 0.5) / S, (i + 0.5) / S]), atol=1e-5)


# ------------------------------------------------------------------------------------------- gutters

def test_gutter_band_and_chart_gap(sphere):
    from scipy import ndimage

    _, a = sphere
    d = ndimage.distance_transform_cdt(~a.chart_texel, metric="chessboard")
    band = (~a.chart_texel) & (d <= a.gutter)
    assert np.array_equal(band, a.gutter_texel)
    assert a.info["chart_gap_min"] >= 2 * a.gutter - 1
    assert np.array_equal(a.link.ravel()[a.chart_texel.ravel()], np.flatnonzero(a.chart_texel.ravel()))
    assert np.all(a.link[~(a.chart_texel | a.gutter_texel)] == -1)
    assert a.chart_texel.ravel()[a.link[a.gutter_texel]].all()


def test_gutter_links_continue_across_seams_on_the_sphere(sphere):
    from scipy import ndimage

    m, a = sphere
    g, ext, _ = _gutter_extrapolation(m, a)
    truth = ext * (R / np.linalg.norm(ext, axis=1, keepdims=True))  # the sphere's point below it
    got = a.point.reshape(-1, 3)[a.link.ravel()[g]]
    err = np.linalg.norm(got - truth, axis=1) / a.texel_mm
    ring = ndimage.distance_transform_cdt(~a.chart_texel, metric="chessboard").ravel()[g]
    inner = ring < a.gutter  # what a kernel of radius gutter - 1 reaches
    assert err[inner].max() <= 1.5
    # the outermost ring can be as near to another chart as to its own (chart gap 2 gutter - 1)
    assert np.percentile(err, 97) <= 1.5
    # the exact surface point (seam_uv) is far closer than the link texel
    S = a.size
    q = a.seam_uv.reshape(-1, 2)[g] * S - 0.5
    assert np.all(a.chart.ravel()[a.link.ravel()[g]] >= 0) and q.min() >= -0.5
    # gutter texels copy their link's surface data
    assert np.array_equal(a.face.ravel()[g], a.face.ravel()[a.link.ravel()[g]])
    # most gutter texels cross into ANOTHER chart (the seams are real)
    other = a.chart.ravel()[a.link.ravel()[g]] != a.chart.ravel()[g]
    assert other.mean() > 0.5


def test_gutter_links_unfold_across_cube_edges(cube):
    from scipy import ndimage

    m, a = cube
    g, ext, _ = _gutter_extrapolation(m, a)
    h = 15.0
    over = np.abs(ext) - h
    # beyond exactly one edge, inside exactly one face plane (not a corner region, not on an edge line)
    one = ((over > 1e-6).sum(1) == 1) & ((np.abs(over) < 1e-4).sum(1) == 1)
    assert one.sum() > 200
    e, x = ext[one], over[one]
    r = np.arange(len(e))
    ax_out = np.argmax(x, axis=1)  # the coordinate that left the face
    dev = np.abs(np.abs(e) - h)
    dev[r, ax_out] = np.inf
    ax_face = np.argmin(dev, axis=1)  # the face's own axis (the point lies in its plane)
    assert dev[r, ax_face].max() < 1e-4
    truth = e.copy()
    d = x[r, ax_out]
    truth[r, ax_out] = np.sign(e[r, ax_out]) * h
    truth[r, ax_face] = e[r, ax_face] - np.sign(e[r, ax_face]) * d  # folded onto the next face
    got = a.point.reshape(-1, 3)[a.link.ravel()[g[one]]]
    err = np.linalg.norm(got - truth, axis=1) / a.texel_mm
    ring = ndimage.distance_transform_cdt(~a.chart_texel, metric="chessboard").ravel()[g[one]]
    assert err[ring < a.gutter].max() <= 1.5  # the rings a kernel of radius gutter - 1 reaches


def test_gutter_links_stop_at_an_open_boundary():
    from conftest import grid_plane
    from scipy import ndimage

    m = grid_plane(40.0, 4)  # large triangles (~15 texels): the walk must leave orthogonally
    a = build_atlas(m, size=64, gutter=4)
    g, ext, _ = _gutter_extrapolation(m, a)
    truth = np.clip(ext, -20.0, 20.0)  # the plane's nearest point: on its boundary
    got = a.point.reshape(-1, 3)[a.link.ravel()[g]]
    err = np.linalg.norm(got - truth, axis=1) / a.texel_mm
    ring = ndimage.distance_transform_cdt(~a.chart_texel, metric="chessboard").ravel()[g]
    assert err[ring < a.gutter].max() <= 1.0
    assert a.area.sum(dtype=np.float64) == pytest.approx(1600.0, rel=1e-4)


# ------------------------------------------------------------------------------------------- graph

def test_texel_graph_is_connected_and_geodesic(sphere):
    m, a = sphere
    G, ids = texel_graph(a)
    assert G.n == a.n_chart and np.array_equal(ids, np.flatnonzero(a.chart_texel.ravel()))
    assert G.length.max() <= 2.5 * a.texel_mm
    ncomp, _ = csgraph.connected_components(G.W, directed=False)
    assert ncomp == 1  # the seams are bridged: without links every chart would be its own component
    L = sp.csr_matrix((np.r_[G.length, G.length], (np.r_[G.a, G.b], np.r_[G.b, G.a])), shape=(G.n, G.n))
    pts = a.point.reshape(-1, 3)[ids].astype(np.float64)
    src = np.random.default_rng(1).choice(G.n, 4, replace=False)
    dg = csgraph.dijkstra(L, indices=src)
    u = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    geo = R * np.arccos(np.clip(u[src] @ u.T, -1, 1))
    far = geo > 5 * a.texel_mm
    ratio = dg[far] / geo[far]
    # 4-neighbour paths are Manhattan-like (<= sqrt 2); a wrong link would be a shortcut (< 1)
    assert ratio.min() >= 0.97 and ratio.max() <= 1.6


def test_smooth_signal_diffused_on_the_graph_stays_smooth_across_seams(sphere):
    _, a = sphere
    G, ids = texel_graph(a)
    pts = a.point.reshape(-1, 3)[ids].astype(np.float64)
    truth = _smooth(pts)
    v = truth.copy()
    for _ in range(5):  # a few Jacobi smoothing steps of the §6.2 / §7.2 filtering
        v = 0.5 * v + 0.5 * (G.Wn @ v)
    ch = a.chart.ravel()[ids]
    cross = ch[G.a] != ch[G.b]  # graph edges that cross a seam (through a gutter link)
    assert cross.sum() > 100
    seam = np.zeros(G.n, bool)
    seam[G.a[cross]] = seam[G.b[cross]] = True
    err = np.abs(v - truth)
    # near the seams the smoothing error is that of the interior (no jump, no one-sided boundary)
    assert np.percentile(err[seam], 95) <= 1.5 * np.percentile(err[~seam], 95) + 0.01
    # without the links the seam texels filter one-sidedly; with wrong links they average far points
    for b in (G.b[~cross], None):
        keep = ~cross
        if b is None:
            rng = np.random.default_rng(0)
            b = G.b.copy()
            b[cross] = rng.integers(0, G.n, int(cross.sum()))
            keep = np.ones(len(b), bool)
        from disco_core.process.filtering import FilterGraph

        G2 = FilterGraph.from_edges(G.n, np.column_stack([G.a[keep], b]),
                                    np.linalg.norm(pts[G.a[keep]] - pts[b], axis=1))
        w = truth.copy()
        for _ in range(5):
            w = 0.5 * w + 0.5 * (G2.Wn @ w)
        assert np.percentile(np.abs(w - truth)[seam], 95) > 2.0 * np.percentile(err[seam], 95)


def test_sampling_straddling_seams_matches_the_function(sphere):
    m, a = sphere
    tex = np.zeros((a.size, a.size, 1), np.float32)
    tex[a.chart_texel, 0] = _smooth(a.point[a.chart_texel])
    fc = a.face_chart
    # mesh edges whose two faces lie in different charts: sample the edge points from both sides
    e = np.sort(m.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 3, 2), axis=2)
    key = (e[..., 0] * m.n_vertices + e[..., 1]).ravel()
    order = np.argsort(key)
    ks = key[order]
    pair = np.flatnonzero(ks[1:] == ks[:-1])
    f1, f2 = order[pair] // 3, order[pair + 1] // 3
    seam = fc[f1] != fc[f2]
    f1, f2 = f1[seam], f2[seam]
    assert len(f1) > 20
    rng = np.random.default_rng(2)
    t = rng.random(len(f1))
    va = e.reshape(-1, 2)[order[pair][seam]]
    x = (1 - t)[:, None] * m.vertices[va[:, 0]] + t[:, None] * m.vertices[va[:, 1]]

    def bary_of(f, x):
        from disco_core.geometry.raycast import barycentric

        return barycentric(m, f, x)

    s1 = sample_atlas(a, tex, surface_to_uv(a, f1, bary_of(f1, x)))[:, 0]
    s2 = sample_atlas(a, tex, surface_to_uv(a, f2, bary_of(f2, x)))[:, 0]
    truth = _smooth(x)
    # interior points for comparison
    fi = rng.integers(0, m.n_faces, 400)
    bi = rng.dirichlet(np.ones(3), 400)
    xi = np.einsum("nk,nkd->nd", bi, m.vertices[m.faces[fi]])
    ei = np.abs(sample_atlas(a, tex, surface_to_uv(a, fi, bi))[:, 0] - _smooth(xi))
    es = np.abs(np.r_[s1, s2] - np.r_[truth, truth])
    assert np.percentile(es, 95) <= 2.0 * np.percentile(ei, 95) + 0.005
    assert np.abs(s1 - s2).max() < 0.02  # no jump: both sides agree
    # the plain link copy is off by up to a texel at the seam: first order, visibly worse
    l1 = sample_atlas(a, tex, surface_to_uv(a, f1, bary_of(f1, x)), seams="link")[:, 0]
    assert np.percentile(np.abs(l1 - truth), 95) > 2.0 * np.percentile(es, 95)


def test_fill_gutter_and_sampling_are_gutter_aware(sphere):
    _, a = sphere
    S = a.size
    tex = np.full((S, S, 2), 7.0, np.float32)
    tex[~a.chart_texel] = np.nan  # garbage outside the charts must never be read
    filled = fill_gutter(a, np.where(np.isnan(tex), -1.0, tex))
    assert np.all(filled[a.chart_texel | a.gutter_texel] == 7.0)
    uv = np.random.default_rng(3).random((5000, 2))
    uv[:4] = [[0, 0], [1, 1], [0, 1], [1, 0]]
    s = sample_atlas(a, np.where(np.isnan(tex), 0.0, tex), uv)
    assert s.shape == (5000, 2) and s.dtype == np.float32 and np.allclose(s, 7.0)
    s = sample_atlas(a, tex, uv)
    assert np.all(np.isfinite(s))


def test_sampling_matrix_is_sample_atlas(sphere):
    from disco_core.geometry.atlas import sampling_matrix

    _, a = sphere
    S = a.size
    tex = np.random.default_rng(5).random((S, S, 3))
    uv = np.random.default_rng(6).random((3000, 2))
    for seams in ("smooth", "link"):
        M = sampling_matrix(a, uv, seams)
        assert np.allclose(np.asarray(M.sum(1)).ravel(), 1.0)
        assert a.chart_texel.ravel()[M.indices].all()  # reads chart texels only
        assert np.allclose(M @ tex.reshape(S * S, 3), sample_atlas(a, tex, uv, seams=seams), atol=1e-6)


def test_texel_of_surface_is_near_the_point(sphere):
    m, a = sphere
    rng = np.random.default_rng(4)
    f = rng.integers(0, m.n_faces, 2000)
    b = rng.dirichlet(np.ones(3), 2000)
    x = np.einsum("nk,nkd->nd", b, m.vertices[m.faces[f]])
    t = texel_of_surface(a, f, b)
    assert a.chart_texel.ravel()[t].all()
    d = np.linalg.norm(a.point.reshape(-1, 3)[t] - x, axis=1) / a.texel_mm
    assert np.percentile(d, 99) <= 1.2


# ---------------------------------------------------------------------------------- the demo cow

def test_demo_cow_atlas_256():
    from disco_core.simulate.scene import default_scene_path, load_scene

    m = load_scene(default_scene_path()).mesh
    a = build_atlas(m, size=256, gutter=5)
    assert a.area.sum(dtype=np.float64) == pytest.approx(m.face_areas.sum(), rel=1e-3)
    assert a.stretch["linf_max"] <= 2.0
    assert a.info["chart_gap_min"] >= 2 * a.gutter - 1
    assert a.info["link_err_texels_p99"] <= 1.5
    G, _ = texel_graph(a)
    assert csgraph.connected_components(G.W, directed=False)[0] == len(np.unique(m.components))
    assert G.length.max() <= 4.0 * a.texel_mm


# -------------------------------------------------------------------------- subprocess and format

def test_worker_crash_becomes_mesh_error(monkeypatch, sphere):
    m, _ = sphere
    monkeypatch.setenv(FAULT_ENV, "abort")
    with pytest.raises(MeshError, match="crashed"):
        build_atlas(m, size=64)
    monkeypatch.setenv(FAULT_ENV, "hang")
    with pytest.raises(MeshError, match="did not finish"):
        build_atlas(m, size=64, timeout_s=1.0)
    monkeypatch.setenv(FAULT_ENV, "no_xatlas")
    with pytest.raises(ProcessingError, match="pip install xatlas"):
        build_atlas(m, size=64)
    monkeypatch.delenv(FAULT_ENV)
    assert build_atlas(m, size=64).n_chart > 0  # this process survived and still works


def test_bad_arguments_raise(sphere):
    m, _ = sphere
    with pytest.raises(MeshError):
        build_atlas(m, size=8)
    with pytest.raises(MeshError):
        build_atlas(m, size=64, gutter=20)
    with pytest.raises(MeshError, match="below 1"):  # no map meets a bound under an isometry's
        build_atlas(m, size=64, max_stretch=0.9)
    # a sphere cannot be flattened isometrically: the best atlas found, with a warning; strict refuses it
    a = build_atlas(m, size=64, max_stretch=1.0001)
    assert a.info["stretch_ok"] == 0 and "exceeds max_stretch" in a.info["stretch_warning"]
    with pytest.raises(MeshError, match="exceeds max_stretch .* strict_stretch off"):
        build_atlas(m, size=64, max_stretch=1.0001, strict_stretch=True)


def test_round_trip_through_plain_arrays(sphere, tmp_path):
    _, a = sphere
    d = a.to_arrays()
    for k, v in d.items():  # as the bundle stores them: .npy files, no pickles
        np.save(tmp_path / f"{k}.npy", v, allow_pickle=False)
    back = Atlas.from_arrays({p.stem: np.load(p, allow_pickle=False) for p in tmp_path.glob("*.npy")})
    for k in ("uv", "uv_faces", "vmap", "face", "bary", "point", "normal", "chart_texel", "gutter_texel",
              "link", "area", "chart", "face_stretch"):
        x, y = getattr(a, k), getattr(back, k)
        assert x.dtype == y.dtype and np.array_equal(x, y), k
    assert (back.size, back.gutter) == (a.size, a.gutter)
    assert back.stretch == pytest.approx(a.stretch) and back.info == pytest.approx(a.info)
    bad = dict(d)
    del bad["link"]
    with pytest.raises(SchemaError, match="link"):
        Atlas.from_arrays(bad)
    bad = dict(d, point=d["point"][:-1])
    with pytest.raises(SchemaError, match="point"):
        Atlas.from_arrays(bad)
