"""The prior in the object's own shape (disco_core/process/shape_prior.py): the voxel diffusion solve
against closed forms, and the shape factor where the half-space dipole is right and where it is not."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from disco_core.geometry.mesh import make_mesh
from disco_core.optics.fresnel import diffuse_fresnel_reflectance
from disco_core.process.residual import cap_local_excess, column_totals
from disco_core.process.shape_prior import (KAPPA_MIN, flat_reference, operator, shape_factor, stencil,
                                            voxelize)

#: a red-like channel (diffusion length 3.1 mm) and a short one (0.9 mm)
SS, SA, ETA = np.array([1.0, 1.0, 1.2]), np.array([0.03, 0.03, 0.3]), 1.3


def _mesh(tm: trimesh.Trimesh, rotation: float = 0.4):
    R = trimesh.transformations.rotation_matrix(rotation, [1.0, 0.3, 0.2])[:3, :3]
    return make_mesh(tm.vertices @ R.T, tm.faces)


def test_the_solver_gives_the_closed_form_escape_from_a_sphere():
    """A point source at the centre of a sphere of radius a with the boundary condition
    phi'(a) = -phi(a) / z_b: phi = (e^(-mu r) + C sinh(mu r)) / (4 pi D r), mu = sqrt(sigma_a / D), and the
    escaping fraction is a^2 phi(a) 4 pi D / z_b (measured: the solve within 0.2 % of it)."""
    a, D, sa = 8.0, 0.3, 0.02
    fdr = diffuse_fresnel_reflectance(ETA)
    z_b = 2.0 * (1.0 + fdr) / (1.0 - fdr) * D
    mesh = make_mesh(*(lambda s: (s.vertices * a, s.faces))(trimesh.creation.icosphere(subdivisions=4)))
    vol = voxelize(mesh, 0.5)
    A = operator(vol, D, sa, z_b)
    S, inside = stencil(vol, np.zeros((1, 3)))
    assert inside[0] == pytest.approx(1.0)
    import scipy.sparse.linalg as spla

    phi = spla.spsolve(A, np.asarray(S.todense()).ravel())
    leak = D * vol.h ** 2 * vol.wall_cos / (vol.wall_dist + z_b)
    escaped = float(np.sum(leak * phi[vol.wall_voxel]))
    absorbed = float(np.sum(sa * vol.h ** 3 * phi))
    assert escaped + absorbed == pytest.approx(1.0, rel=1e-6)  # the solve conserves energy
    mu = np.sqrt(sa / D)
    g0, g0p = np.exp(-mu * a) / a, -mu * np.exp(-mu * a) / a - np.exp(-mu * a) / a ** 2
    g1, g1p = np.sinh(mu * a) / a, mu * np.cosh(mu * a) / a - np.sinh(mu * a) / a ** 2
    C = -(g0p + g0 / z_b) / (g1p + g1 / z_b)
    assert escaped == pytest.approx(a * a * (g0 + C * g1) / z_b, rel=0.01)
    # the half-space's extrapolated-boundary shortcut (phi = 0 at a + z_b) is 3 % off here: not what is solved
    assert abs(escaped / (mu * (a + z_b) / np.sinh(mu * (a + z_b))) - 1.0) > 0.02


def test_the_flat_reference_approaches_the_dipole_where_the_grid_resolves_it():
    from disco_core.optics.dipole import dipole_rd

    st = SS[0] + SA[0]
    D = 1.0 / (3.0 * st)
    fdr = diffuse_fresnel_reflectance(ETA)
    z_b = 2.0 * (1.0 + fdr) / (1.0 - fdr) * D
    d, g = flat_reference(0.6, D, SA[0], z_b, 1.0 / st, 14.0)
    rd = dipole_rd(d, SS[0], SA[0], ETA)
    mid = (d > 3.0) & (d < 12.0)  # beyond the source's voxels, before the box's walls
    assert np.all(np.abs(g[mid] / rd[mid] - 1.0) < 0.2)


@pytest.fixture(scope="module")
def slabs():
    """A thick slab (4 diffusion lengths of the long channel deep) and a thin one (under one)."""
    out = {}
    for name, t in (("thick", 14.0), ("thin", 4.0)):
        box = trimesh.creation.box((30.0, 30.0, t))
        for _ in range(3):
            box = box.subdivide()
        out[name] = (box, _mesh(box), shape_factor(_mesh(box), SS, SA, ETA, max_voxels=12_000))
    return out


def _top_pairs(box, lo, hi):
    v = box.vertices
    top = np.nonzero((np.abs(v[:, 2] - v[:, 2].max()) < 1e-6) & (np.abs(v[:, :2]).max(axis=1) < 8.0))[0]
    d = np.linalg.norm(v[top][:, None] - v[top][None], axis=2)
    return top, (d >= lo) & (d < hi)


def test_a_thick_flat_slab_keeps_the_half_space_dipole(slabs):
    box, _, sf = slabs["thick"]
    top, sel = _top_pairs(box, 2.0, 8.0)
    k = sf.kappa[np.ix_(top, top)][:, :, 0][sel]
    assert 0.85 < np.median(k) < 1.15  # the grid's own error largely cancels in the ratio
    assert sf.stats["skipped"][2] is not None  # 0.9 mm diffusion length on a coarser grid: no factor
    assert np.all(sf.kappa[:, :, 2] == 1.0)


def test_a_thin_slab_lets_through_what_a_half_space_sends_back(slabs):
    """A slab thinner than the diffusion length: light that a half-space would return to the lit side at a
    distance leaves through the far side instead, and more of it leaves in all (less is absorbed)."""
    box, _, sf = slabs["thin"]
    top, sel = _top_pairs(box, 4.0, 8.0)
    k = sf.kappa[np.ix_(top, top)][:, :, 0][sel]
    assert np.median(k) < 0.9
    v = box.vertices
    a = np.argmin(np.linalg.norm(v - [0.0, 0.0, v[:, 2].max()], axis=1))
    b = np.argmin(np.linalg.norm(v - [0.0, 0.0, v[:, 2].min()], axis=1))
    assert sf.kappa[a, b, 0] > 1.5  # straight through: more than the dipole's straight line
    assert sf.stats["far_light_gain_median"][0] > 1.1
    assert np.allclose(sf.kappa, sf.kappa.transpose(1, 0, 2))  # reciprocity


def test_the_same_inputs_solve_once_and_the_result_is_read_only(slabs):
    _, mesh, _ = slabs["thin"]
    first = shape_factor(mesh, SS, SA, ETA, max_voxels=5_000)
    again = shape_factor(make_mesh(mesh.vertices.copy(), mesh.faces.copy()), SS, SA, ETA, max_voxels=5_000)
    assert first.stats["cached"] is False and again.stats["cached"] is True and again.kappa is first.kappa
    with pytest.raises(ValueError):
        again.kappa[0, 0, 0] = 2.0  # a shared result cannot be changed by one of its users
    other = shape_factor(mesh, SS, SA * 1.5, ETA, max_voxels=5_000)  # another material: solved again
    assert other.stats["cached"] is False and not np.array_equal(other.kappa, first.kappa)


def test_two_separate_bodies_exchange_no_light():
    a = trimesh.creation.box((10.0, 10.0, 10.0))
    b = a.copy()
    b.apply_translation([11.5, 0.0, 0.0])  # 1.5 mm of air between them
    both = trimesh.util.concatenate([a.subdivide().subdivide(), b.subdivide().subdivide()])
    mesh = make_mesh(both.vertices, both.faces)
    sf = shape_factor(mesh, SS, SA, ETA, max_voxels=20_000)
    na = len(a.subdivide().subdivide().vertices)
    v = mesh.vertices
    facing_a = np.nonzero(v[:na, 0] > 4.99)[0]
    facing_b = na + np.nonzero(v[na:, 0] < 6.51)[0]
    k = sf.kappa[np.ix_(facing_a, facing_b)][:, :, 0]
    # the half-space dipole would bridge the gap in a straight line (a few vertices on the boxes' edges are
    # too thin for the grid to say, and keep the dipole: factor 1)
    assert np.mean(k <= 2 * KAPPA_MIN) > 0.8  # measured 0.88


def test_a_column_far_above_its_neighbours_is_capped_symmetrically():
    mesh = make_mesh(*(lambda s: (s.vertices * 10.0, s.faces))(trimesh.creation.icosphere(subdivisions=2)))
    N = mesh.n_vertices
    d = np.linalg.norm(mesh.vertices[:, None] - mesh.vertices[None], axis=2)
    F = np.repeat(np.exp(-d / 2.0)[..., None], 3, axis=2).astype(np.float32) * 0.05
    F[:, 7] *= 4.0
    F[7, :] *= 4.0
    before = column_totals(F, mesh.vertex_areas)
    F, st = cap_local_excess(F, mesh, radius_mm=6.0, factor=1.5)
    after = column_totals(F, mesh.vertex_areas)
    assert st["columns_capped"][0] >= 1
    med = np.median(after[d[7] <= 6.0, 0])  # its neighbourhood's median, after
    assert after[7, 0] <= 1.5 * med * 1.02
    assert after[7, 0] < 0.6 * before[7, 0]
    assert np.allclose(F, F.transpose(1, 0, 2))
    far = d[7] > 16.0  # columns away from the capped one are untouched
    assert np.allclose(after[far], before[far], rtol=1e-3)
    assert np.all(np.isfinite(F))


def test_a_limb_returns_the_light_the_monte_carlo_truth_says():
    """Against the independent truth: a capsule 8 mm across (a leg) in a red skin (diffusion length 4.8 mm,
    η 1.35). Pencil beams enter at ten vertices along its side; the Monte Carlo walk (no diffusion anywhere)
    says how much of each comes out, as a total diffuse reflectance (Fresnel divided out at both ends, as F
    holds it). A limb thinner than the diffusion length lets out far more than a half-space, which
    absorbs what diffuses away from the surface: the half-space dipole on the same mesh must fall short, and
    the prior in the limb's own shape must carry it, within 12 % (on a grid of 6,000 voxels, for time).
    Measured: the truth 1.39x the half-space dipole, the shape prior 0.91x the truth."""
    from limb_truth import ETA as eta, SA as sa, SS as ss, limb_truth

    from disco_core.process.prior import Prior, vertex_prior

    mesh, src, truth, walks = limb_truth()
    P = vertex_prior(Prior(ss, sa, eta), mesh, src)[..., 0]  # (10, N)
    kappa = np.asarray(shape_factor(mesh, ss, sa, eta, max_voxels=6000).kappa)[src, :, 0]
    half = P @ mesh.vertex_areas
    shaped = (P * kappa) @ mesh.vertex_areas
    assert np.median(truth / half) > 1.3, (truth, half)
    assert abs(np.median(shaped / truth) - 1.0) < 0.12, (shaped, truth)
    assert np.all(np.isfinite(shaped)) and walks[0].leaked == 0
