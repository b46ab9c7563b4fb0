"""Hole filling of F (paper §6.2) against the ground-truth material field."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from disco_core.errors import InputError
from disco_core.geometry.mesh import make_mesh
from disco_core.optics.dipole import Material
from disco_core.process.filtering import FilterGraph
from disco_core.process.holefill import FillOptions, fill_holes, floor_planes, from_filter_space, to_filter_space
from disco_core.process.holefill_bench import (bench_holefill, column_mean_baseline, contiguous_hole_rows, log_rmse,
                                               truth_matrix)
from disco_core.simulate.material_field import MaterialField, Veins


def sphere(subdivisions=3, radius=20.0, offset=(0.0, 0.0, 0.0)):
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(s.vertices) + offset, np.asarray(s.faces)


def marble_with_veins():
    d = np.array([1.0, 0.3, 0.2]) / np.linalg.norm([1.0, 0.3, 0.2])
    return MaterialField(Material.named("marble"),
                         veins=(Veins(Material.named("skin2"), d, period_mm=14.0, width_mm=3.0, strength=0.8),))


@pytest.fixture(scope="module")
def problem():
    """Icosphere (642 vertices, r = 20 mm) of veined marble. Holes: caps A (top) and B (side) never
    see each other (rows A missing in columns B and vice versa: no symmetric copy exists), and the
    bottom cap is never lit. Observations carry 5 % log-normal noise."""
    v, f = sphere()
    mesh = make_mesh(v, f, name="sphere")
    F_true = truth_matrix(marble_with_veins(), mesh.vertices)
    N = mesh.n_vertices
    x, z = mesh.vertices[:, 0], mesh.vertices[:, 2]
    lit = z > -12.0
    observed = np.ones((N, N), bool)
    observed[:, ~lit] = False
    A, B = z > 8.0, (x > 8.0) & (z < 4.0)
    observed[np.ix_(A, B)] = False
    observed[np.ix_(B, A)] = False
    rng = np.random.default_rng(1)
    F = np.where(observed[..., None], F_true * np.exp(rng.normal(0.0, 0.05, F_true.shape)), 0.0)
    never = ~lit[:, None] & ~lit[None, :]
    return mesh, F_true, F.astype(np.float32), observed, lit, never


@pytest.fixture(scope="module")
def direct(problem):
    mesh, _, F, observed, lit, _ = problem
    return fill_holes(F, observed, lit, mesh)


def test_direct_fill_against_truth(problem, direct):
    mesh, F_true, F, observed, lit, never = problem
    res = direct
    assert res.F.dtype == np.float32 and res.F.shape == F.shape and np.all(np.isfinite(res.F))
    np.testing.assert_array_equal(res.F, res.F.transpose(1, 0, 2))
    filled = res.filled
    assert filled.sum() > 30_000  # both hole kinds are large
    base = log_rmse(column_mean_baseline(F, observed), F_true, filled)
    e_all = log_rmse(res.F, F_true, filled)
    e_col = log_rmse(res.F, F_true, filled & ~never)
    e_never = log_rmse(res.F, F_true, never)
    near = np.zeros(filled.shape, bool)
    near[mesh.edges[:, 0], mesh.edges[:, 1]] = True
    near |= near.T | np.eye(len(near), dtype=bool)
    e_near = log_rmse(res.F, F_true, never & near)  # diagonal + close points of the never-lit cap
    # measured: all 0.74, columns 0.73, never-lit 0.78, never-lit near field 0.35; baseline 2.85
    assert e_all < 0.85 and e_col < 0.85 and e_never < 0.9 and e_near < 0.45
    assert e_all < 0.35 * base
    # measured entries keep their values (noise averaged with the transpose only)
    o = observed & observed.T
    assert log_rmse(res.F, F_true, o) < 0.06
    assert res.stats["n_floor_entries"] == 0 and res.stats["floor_vertices"] == []


def test_explicit_vs_direct_and_baseline(problem, direct):
    mesh, F_true, F, observed, lit, never = problem
    filled = direct.filled
    e_direct = log_rmse(direct.F, F_true, filled)
    e = {}
    for its in (50, 200):
        res = fill_holes(F, observed, lit, mesh, options=FillOptions(solver="explicit", iterations=its))
        assert np.all(np.isfinite(res.F))
        e[its] = log_rmse(res.F, F_true, filled)
    base = log_rmse(column_mean_baseline(F, observed), F_true, filled)
    # measured: direct 0.7429, explicit 200 0.7430, explicit 50 0.96, baseline 2.85 (642 vertices: the
    # holes are ~12 edges across, so 200 iterations nearly converge; the cow test below has bigger holes)
    assert e_direct <= e[200] + 2e-3 < e[50] < base
    assert e[200] < 0.4 * base


def test_direct_beats_200_explicit_iterations_on_a_contiguous_hole():
    """The demo cow (2930 vertices): 48 columns lit on the back, all rows of the lower 45 % unseen."""
    rows = {r["solver"]: r for r in contiguous_hole_rows(iterations=(200,))}
    e_d, e_e, e_b = (rows[k]["log_rmse_filled"] for k in ("direct", "explicit", "column_mean"))
    # measured: direct 0.35, explicit 200 iterations 2.17, column mean 3.40 (ln units)
    assert e_d < 0.5 and e_d < 0.3 * e_e and e_e < 0.8 * e_b


def test_symmetrisation_copies_and_weights(problem):
    mesh, F_true, _, _, _, _ = problem
    N = mesh.n_vertices
    F = F_true.astype(np.float32)
    observed = np.ones((N, N), bool)
    (a, b), (c, d) = mesh.edges[0], mesh.edges[50]  # near pairs: every channel above the floor
    observed[a, b] = False  # only (b, a) observed: copied
    F[a, b] = 0.0
    F[c, d] *= 2.0  # both observed, different: weighted mean in linear RGB
    w = np.ones((N, N), np.float32)
    w[c, d] = 3.0
    res = fill_holes(F, observed, np.ones(N, bool), mesh, weight=w)
    np.testing.assert_allclose(res.F[a, b], F_true[b, a], rtol=1e-5)
    np.testing.assert_allclose(res.F[c, d], (3 * 2 * F_true[c, d] + F_true[d, c]) / 4, rtol=1e-5)
    np.testing.assert_allclose(res.F[d, c], res.F[c, d])
    assert not res.filled.any()  # everything observed at (r,k) or (k,r)
    assert res.stats["n_symmetry_copies"] == 1


def test_zero_negative_nan_samples_and_120_db(problem):
    mesh, F_true, _, _, _, _ = problem
    N = mesh.n_vertices
    k = 10
    col = np.geomspace(1.0, 1e-6, N)  # a column spanning 120 dB
    F = np.repeat(col[:, None, None], 3, axis=2) * np.ones((1, N, 1))
    F = np.sqrt(F * F.transpose(1, 0, 2)).astype(np.float32)  # symmetric, still 120 dB wide
    observed = np.ones((N, N), bool)
    F[20, k] = 0.0
    F[21, k] = -1e-3
    F[22, k] = np.nan  # counted and masked
    F[40, k] = np.inf
    observed[40, k] = False  # unobserved garbage is ignored
    observed[k, 20] = observed[k, 21] = observed[k, 22] = False
    res = fill_holes(F, observed, np.ones(N, bool), mesh)
    assert np.all(np.isfinite(res.F)) and res.F.min() >= 0
    assert res.stats["n_nonfinite_observed"] == 1
    ok = observed & observed.T
    np.testing.assert_allclose(res.F[ok], F[ok], rtol=2e-5)  # 120 dB round trip
    peak = np.where(np.isfinite(F), F, 0)[..., 1].max(axis=0)  # G dominates the luminance here: all equal
    for r in (20, 21):  # zero and negative -> the floor 1e-7 sqrt(peak_r peak_k)
        np.testing.assert_allclose(res.F[r, k], 1e-7 * np.sqrt(peak[r] * peak[k]), rtol=1e-4)
    assert res.F[22, k, 0] > 0  # NaN sample filled from its neighbours


def test_sliver_edge_mesh():
    v, f = sphere(subdivisions=2, radius=15.0)
    e0 = trimesh.Trimesh(v, f, process=False).edges_unique[0]
    v = v.copy()
    v[e0[1]] = v[e0[0]] + 1e-7 * (v[e0[1]] - v[e0[0]])  # an edge of ~2e-7 mm
    mesh = make_mesh(v, f)
    assert mesh.edge_lengths.min() < 1e-6
    F_true = truth_matrix(marble_with_veins(), mesh.vertices)
    N = mesh.n_vertices
    z = mesh.vertices[:, 2]
    lit = z > -8
    observed = np.ones((N, N), bool)
    observed[:, ~lit] = False
    res = fill_holes(F_true.astype(np.float32), observed, lit, mesh)
    assert np.all(np.isfinite(res.F))
    e = log_rmse(res.F, F_true, res.filled)
    # the same mesh without the sliver (162 vertices, 4.5 mm edges: coarse): measured 0.944 both
    v0, _ = sphere(subdivisions=2, radius=15.0)
    plain = make_mesh(v0, f)
    F0 = truth_matrix(marble_with_veins(), plain.vertices)
    e0 = log_rmse(fill_holes(F0.astype(np.float32), observed, lit, plain).F, F0, res.filled)
    assert e < 1.05 and abs(e - e0) < 0.01


def test_disconnected_component_never_observed_gets_floor():
    v1, f1 = sphere(subdivisions=2, radius=10.0)
    v2, f2 = sphere(subdivisions=1, radius=5.0, offset=(40.0, 0.0, 0.0))
    mesh = make_mesh(np.r_[v1, v2], np.r_[f1, f2 + len(v1)])
    F_true = truth_matrix(marble_with_veins(), mesh.vertices)
    N, n1 = mesh.n_vertices, len(v1)
    observed = np.zeros((N, N), bool)
    observed[:n1, :n1] = True  # the second sphere: never lit, never seen
    lit = np.r_[np.ones(n1, bool), np.zeros(N - n1, bool)]
    for solver in ("direct", "explicit"):
        res = fill_holes(F_true.astype(np.float32), observed, lit, mesh,
                         options=FillOptions(solver=solver, iterations=20))
        assert np.all(np.isfinite(res.F))
        assert res.floored[n1:, n1:].all() and not res.floored[:n1, :n1].any()
        assert res.stats["floor_vertices"] == list(range(n1, N))
        peak = res.F[:n1, :n1].max()
        assert res.F[n1:, n1:].max() <= 1.01e-7 * peak  # the floor, grey
        assert np.allclose(res.F[n1:, n1:, 0], res.F[n1:, n1:, 2], rtol=1e-4)


def test_never_observed_region_and_median(problem):
    """A cap whose rows are never observed in any column and that is never lit: the rows come from
    symmetry (none here), far, diagonal and close-point interpolation; median psi also works."""
    mesh, F_true, _, _, _, _ = problem
    F = F_true.astype(np.float32)
    N = mesh.n_vertices
    z = mesh.vertices[:, 2]
    cap = z < -14
    observed = np.ones((N, N), bool)
    observed[cap, :] = False
    observed[:, cap] = False
    lit = ~cap
    base = log_rmse(column_mean_baseline(F, observed), F_true, ~observed)
    # measured: least squares 0.70 (block of the cap itself 1.16: veins inside it are unknowable),
    # median 1.02 (its L1 far field is flat), column-mean baseline 2.15
    for psi, limit in (("least_squares", 0.8), ("median", 1.15)):
        res = fill_holes(F, observed, lit, mesh, options=FillOptions(psi=psi))
        assert np.all(np.isfinite(res.F)) and res.stats["n_floor_entries"] == 0
        e = log_rmse(res.F, F_true, res.filled)
        assert e < limit and e < 0.55 * base, (psi, e)


def test_median_psi_resists_an_outlier(problem):
    """Rows of the top cap unseen while the bottom is lit, and the other way round; a few known rows
    on the rim of the hole are wild (x1000, hot pixels). Least squares spreads them into the hole,
    the median (psi = sign) does not."""
    mesh, F_true, _, _, _, _ = problem
    N = mesh.n_vertices
    z = mesh.vertices[:, 2]
    top, bottom = z > 8, z < -8
    observed = np.ones((N, N), bool)
    observed[np.ix_(top, bottom)] = False
    observed[np.ix_(bottom, top)] = False
    g = FilterGraph.from_mesh(mesh)
    rim = np.unique(np.r_[g.a[top[g.b] & ~top[g.a]], g.b[top[g.a] & ~top[g.b]]])[::4]
    F = F_true.astype(np.float32).copy()
    F[np.ix_(rim, bottom)] *= 1e3
    F[np.ix_(bottom, rim)] *= 1e3
    errs = {}
    for psi in ("least_squares", "median"):
        res = fill_holes(F, observed, np.ones(N, bool), mesh, options=FillOptions(psi=psi))
        errs[psi] = log_rmse(res.F, F_true, res.filled)
    assert errs["median"] < 0.75 * errs["least_squares"], errs  # measured 0.68 vs 1.13


def test_options_progress_and_bad_input(problem):
    mesh, _, F, observed, lit, _ = problem
    calls = []
    fill_holes(F, observed, lit, mesh, options=FillOptions(color_space="rgb"), progress=lambda i, n: calls.append((i, n)))
    assert calls == [(i, 5) for i in range(1, 6)]
    with pytest.raises(InputError):
        fill_holes(F[:10], observed, lit, mesh)
    with pytest.raises(InputError):
        fill_holes(F, observed, lit, mesh, options=FillOptions(solver="magic"))
    with pytest.raises(InputError):
        fill_holes(F, observed, lit, mesh, options=FillOptions(alpha=2.0))


def test_bench_rows_on_a_small_problem(problem):
    mesh, F_true, F, observed, lit, _ = problem
    rows = bench_holefill(iterations=(5,), problem=(mesh, F_true, F, observed, lit), contiguous=False)
    assert [r["solver"] for r in rows] == ["column_mean", "explicit", "direct"]
    assert rows[2]["log_rmse_filled"] < rows[1]["log_rmse_filled"] < rows[0]["log_rmse_filled"]


@pytest.mark.parametrize("space", ["yuv", "rgb"])
def test_filter_space_round_trip_120_db(space):
    rng = np.random.default_rng(0)
    rgb = 10.0 ** rng.uniform(-6, 0, size=(1000, 3))  # 120 dB per channel and between channels
    planes = to_filter_space(rgb, 1e-9, space)
    np.testing.assert_allclose(from_filter_space(planes, space), rgb, rtol=1e-9)
    bad = np.array([[0.0, -1.0, 1e-3], [-5.0, -5.0, -5.0]])
    out = from_filter_space(to_filter_space(bad, 1e-8, space), space)
    assert np.all(np.isfinite(out)) and np.all(out >= 0)
    np.testing.assert_allclose(out[1], 1e-8, rtol=1e-9)
    np.testing.assert_allclose(floor_planes(np.array([1e-8]), space), to_filter_space([[1e-8] * 3], 1e-8, space))
