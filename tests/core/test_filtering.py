"""The mesh filtering framework (paper §6.2): exactness on functions the filter must reproduce."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from disco_core.constants import FILTER_MIN_EDGE_REL
from disco_core.geometry.mesh import make_mesh
from disco_core.process.filtering import (FilterGraph, constrained_solve, explicit_fill, group_patterns,
                                          median_irls, solve_dirichlet, symmetrise)


def grid_mesh(n=21, h=1.0):
    """A flat n x n grid of right triangles (all diagonals one way): with 1/e weights every linear
    function is discrete-harmonic at interior vertices — the ground truth of the Laplace fill."""
    yy, xx = np.mgrid[0:n, 0:n]
    v = np.column_stack([xx.ravel() * h, yy.ravel() * h, np.zeros(n * n)])
    i = (yy[:-1, :-1] * n + xx[:-1, :-1]).ravel()
    f = np.r_[np.column_stack([i, i + 1, i + n + 1]), np.column_stack([i, i + n + 1, i + n])]
    return make_mesh(v, f, name="grid")


@pytest.fixture(scope="module")
def grid():
    return grid_mesh()


def linear_columns(mesh, m=6, seed=0):
    rng = np.random.default_rng(seed)
    coef = rng.normal(size=(m, 3, 3))  # column j, plane p: a x + b y + c
    x, y = mesh.vertices[:, 0], mesh.vertices[:, 1]
    return coef[None, :, :, 0] * x[:, None, None] + coef[None, :, :, 1] * y[:, None, None] + coef[None, :, :, 2]


def interior_hole(mesh, centre, radius):
    d = np.linalg.norm(mesh.vertices[:, :2] - np.asarray(centre), axis=1)
    return d < radius


def test_graph_weights_capped_for_sliver_and_zero_edges():
    e = np.array([[0, 1], [1, 2], [2, 3], [0, 3], [1, 1]])
    g = FilterGraph.from_edges(4, e, [1.0, 1e-14, 0.0, 1.0, 5.0])
    assert g.n_edges == 4  # the self edge is dropped
    assert np.all(np.isfinite(g.w)) and g.w.max() <= 1.0 / FILTER_MIN_EDGE_REL + 1e-9
    assert np.all(np.isfinite(g.Wn.data)) and np.allclose(np.asarray(g.Wn.sum(axis=1)).ravel(), 1.0)


def test_direct_reproduces_linear_functions_with_shared_and_distinct_patterns(grid):
    X_true = linear_columns(grid)
    unknown = np.zeros((grid.n_vertices, X_true.shape[1]), bool)
    unknown[:, :3] = interior_hole(grid, (10, 10), 6)[:, None]  # one shared pattern
    unknown[:, 3] = interior_hole(grid, (6, 7), 4)
    unknown[:, 4] = interior_hole(grid, (13, 12), 5)
    X = np.where(unknown[..., None], 0.0, X_true)
    iso, info = solve_dirichlet(FilterGraph.from_mesh(grid), X, unknown)
    assert info["groups"] == 3 and not iso.any()
    np.testing.assert_allclose(X, X_true, atol=1e-9)


def test_explicit_converges_to_the_same_fill(grid):
    X_true = linear_columns(grid, m=2)
    unknown = np.repeat(interior_hole(grid, (10, 10), 4)[:, None], 2, axis=1)
    X = np.where(unknown[..., None], 0.0, X_true)
    _, info = explicit_fill(FilterGraph.from_mesh(grid), X, unknown, iterations=3000, alpha=0.9, tolerance=1e-4)
    assert info["iterations"] < 3000
    np.testing.assert_allclose(X, X_true, atol=1e-3)
    X50 = np.where(unknown[..., None], 0.0, X_true)
    explicit_fill(FilterGraph.from_mesh(grid), X50, unknown, iterations=5, alpha=0.9)
    assert np.abs(X50 - X_true).max() > 10 * np.abs(X - X_true).max()  # few iterations: not there yet


def test_constrained_solve_holds_point_constraints(grid):
    """One factorisation for every column, each with its own fixed points: a linear function whose
    values are given at a few interior points plus the boundary is reproduced exactly."""
    g = FilterGraph.from_mesh(grid)
    hole = interior_hole(grid, (10, 10), 7)
    X_true = linear_columns(grid, m=5, seed=3)
    rng = np.random.default_rng(1)
    cons = np.zeros((grid.n_vertices, 5), bool)
    for j in range(5):
        cons[rng.choice(np.flatnonzero(hole), 4, replace=False), j] = True
    # the constrained values carry a bump that only the constraints can explain
    X_true[cons] += 1.0
    X = np.where(hole[:, None, None] & ~cons[..., None], 0.0, X_true)
    iso, info = constrained_solve(g, X, hole, cons)
    assert not iso.any() and info["constraints_max"] == 4
    np.testing.assert_allclose(X[cons], X_true[cons])
    # the same as solving each column with its constraints as known data
    Y = np.where(hole[:, None, None] & ~cons[..., None], 0.0, X_true)
    solve_dirichlet(g, Y, hole[:, None] & ~cons)
    np.testing.assert_allclose(X, Y, atol=1e-9)


def test_median_irls_resists_an_outlier(grid):
    g = FilterGraph.from_mesh(grid)
    X_true = linear_columns(grid, m=1, seed=5)
    hole = interior_hole(grid, (10, 10), 5)
    rim = np.unique(np.r_[g.a[hole[g.b] & ~hole[g.a]], g.b[hole[g.a] & ~hole[g.b]]])
    X = np.where(hole[:, None, None], 0.0, X_true)
    X[rim[0], 0, :] += 50.0  # one wild known value on the rim
    ls, med = X.copy(), X.copy()
    solve_dirichlet(g, ls, hole[:, None])
    median_irls(g, med, hole[:, None])
    err_ls = np.abs(ls - X_true)[hole].max()
    err_med = np.abs(med - X_true)[hole].max()
    assert err_med < 0.2 * err_ls


def test_explicit_median_runs_and_stays_bounded(grid):
    g = FilterGraph.from_mesh(grid)
    X_true = linear_columns(grid, m=2, seed=2)
    hole = np.repeat(interior_hole(grid, (10, 10), 4)[:, None], 2, axis=1)
    X = np.where(hole[..., None], 0.0, X_true)
    explicit_fill(g, X, hole, iterations=300, alpha=0.5, psi="median")
    assert np.all(np.isfinite(X))
    assert X[hole].min() >= X_true[~hole].min() - 1 and X[hole].max() <= X_true[~hole].max() + 1


def test_disconnected_component_without_data_is_isolated():
    a = trimesh.creation.icosphere(subdivisions=1, radius=5.0)
    b = trimesh.creation.icosphere(subdivisions=1, radius=5.0)
    v = np.r_[a.vertices, b.vertices + [30.0, 0, 0]]
    f = np.r_[a.faces, b.faces + len(a.vertices)]
    mesh = make_mesh(v, f)
    g = FilterGraph.from_mesh(mesh)
    n1 = len(a.vertices)
    unknown = np.zeros((mesh.n_vertices, 1), bool)
    unknown[n1:] = True  # the whole second sphere
    unknown[:5] = True  # and a few vertices of the first
    X = np.ones((mesh.n_vertices, 1, 3))
    X[unknown] = 7.0
    iso, _ = solve_dirichlet(g, X, unknown)
    assert iso[n1:].all() and not iso[:n1].any()
    np.testing.assert_allclose(X[:5], 1.0)
    np.testing.assert_allclose(X[n1:], 7.0)  # untouched: the caller floors it
    iso_e, _ = explicit_fill(g, X.copy(), unknown, iterations=5, alpha=0.9)
    assert np.array_equal(iso_e, iso)


def test_symmetrise_measured_beats_filled_equal_ranks_average():
    X = np.zeros((3, 3, 1))
    rank = np.zeros((3, 3), np.int8)
    X[0, 1], rank[0, 1] = 5.0, 2
    X[1, 0], rank[1, 0] = 1.0, 1
    X[0, 2], rank[0, 2] = 2.0, 1
    X[2, 0], rank[2, 0] = 4.0, 1
    symmetrise(X, rank, block=2)
    assert X[1, 0, 0] == 5.0 and X[0, 1, 0] == 5.0 and rank[1, 0] == 2
    assert X[0, 2, 0] == 3.0 and X[2, 0, 0] == 3.0 and rank[2, 0] == 1
    assert np.array_equal(X[..., 0], X[..., 0].T) and np.array_equal(rank, rank.T)


def test_group_patterns():
    m = np.array([[1, 0, 1], [0, 0, 1], [1, 0, 1], [0, 0, 0]], bool)
    pats, inv, cnt = group_patterns(m)
    assert len(pats) == 3 and np.array_equal(pats[inv], m) and cnt.sum() == 4
