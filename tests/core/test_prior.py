"""The global term's physical prior: fan quadrature, the tabulated kernel, vertex and spot priors, the fit,
and the transport mesh (paper §6, §6.1, §6.2)."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from disco_core.geometry.fan_quadrature import centroid_rule, hat_average, vertex_fans
from disco_core.geometry.mesh import make_mesh
from disco_core.optics.dipole import Material
from disco_core.process.prior import (Prior, beam_hits, fan_moments, rows_from_points, spot_prior,
                                      vertex_prior)

MARBLE = Material.named("marble")
SKIN = Material.named("skin2")


@pytest.fixture(scope="module")
def ball():
    s = trimesh.creation.icosphere(subdivisions=3, radius=15.0)
    return make_mesh(np.asarray(s.vertices), np.asarray(s.faces), "ball")


def brute_hat(mesh, f, p, k, level=80):
    """avg_k f(|y - p|) by a fine centroid rule on every fan face."""
    b, w = centroid_rule(level)
    ind, ff, fc = vertex_fans(mesh)
    s = 0.0
    for sl in range(ind[k], ind[k + 1]):
        q = b @ mesh.vertices[mesh.faces[ff[sl]]]
        s = s + (w * b[:, fc[sl]]) @ f(np.linalg.norm(q - p, axis=1)) * mesh.face_areas[ff[sl]]
    return s / mesh.vertex_areas[k]


def test_hat_average_of_constant_and_linear_is_exact(ball):
    k = np.arange(0, ball.n_vertices, 7)
    p = ball.vertices[(k + 3) % ball.n_vertices]
    assert np.allclose(hat_average(ball, lambda d: np.ones_like(d), p, k), 1.0, atol=1e-12)
    # a function linear in the distance is integrated like the brute-force rule
    got = hat_average(ball, lambda d: d, p, k)
    ref = np.array([brute_hat(ball, lambda d: d, pp, kk) for pp, kk in zip(p, k)])
    assert np.allclose(got, ref, rtol=2e-3)


def test_peaked_kernel_at_the_vertex_and_inside_a_face(ball):
    pr = Prior(SKIN.sigma_s_prime, SKIN.sigma_a, 1.3)  # short diffusion lengths: sharply peaked against the faces
    f = lambda d: pr.radial(d)[:, 2]
    k = np.arange(0, ball.n_vertices, 37)
    got = hat_average(ball, f, ball.vertices[k], k)  # the diagonal: polar rule at the corner
    ref = np.array([brute_hat(ball, f, ball.vertices[kk], kk, level=160) for kk in k])
    assert np.max(np.abs(got / ref - 1)) < 5e-3
    rng = np.random.default_rng(0)
    faces = rng.integers(0, ball.n_faces, 12)
    bary = rng.dirichlet([1, 1, 1], 12)
    pts = np.einsum("nj,njk->nk", bary, ball.vertices[ball.faces[faces]])
    kk = ball.faces[faces, 0]
    got = hat_average(ball, f, pts, kk, faces, bary)  # the face split at the point
    ref = np.array([brute_hat(ball, f, p, v, level=200) for p, v in zip(pts, kk)])
    assert np.max(np.abs(got / ref - 1)) < 1e-2


def test_radial_table_matches_the_closed_form():
    pr = Prior(MARBLE.sigma_s_prime, MARBLE.sigma_a, 1.3)
    d = np.r_[0.0, np.geomspace(1e-3, 150.0, 2000)]
    tab = pr.table()
    assert np.max(np.abs(tab(d) / pr.radial(d) - 1)) < 1e-4
    r, r1, r2 = tab.derivatives(d[10:])
    h = 1e-4
    num1 = (pr.radial(d[10:] + h) - pr.radial(d[10:] - h)) / (2 * h)
    assert np.allclose(r1, num1, rtol=2e-3, atol=1e-12)


def test_fan_moments_of_a_flat_regular_fan():
    ang = np.linspace(0, 2 * np.pi, 7)[:-1]
    v = np.r_[[[0.0, 0.0, 0.0]], np.c_[np.cos(ang), np.sin(ang), np.zeros(6)]]
    f = np.array([[0, i + 1, (i + 1) % 6 + 1] for i in range(6)])
    m = make_mesh(v, f, "hexagon")
    fm = fan_moments(m)
    assert np.allclose(fm.mu[0], 0.0, atol=1e-12)
    # the hat-weighted second moment of a unit regular hexagon's hat: sum over its triangles of
    # A/30 (x_i^2 + x_{i+1}^2 + x_i x_{i+1}) over 6 A/3 = 1/8 per direction
    assert np.allclose(np.diag(fm.cov[0])[:2], 0.125, rtol=1e-9)


@pytest.mark.parametrize("mat", [MARBLE, SKIN])
def test_vertex_prior_against_quadrature(ball, mat):
    pr = Prior(mat.sigma_s_prime, mat.sigma_a, 1.3)
    rows = np.arange(0, ball.n_vertices, 61)
    V = vertex_prior(pr, ball, rows)
    ref = np.stack([hat_average(ball, pr.radial, np.repeat(ball.vertices[r][None], ball.n_vertices, 0),
                                np.arange(ball.n_vertices), channels=3, far_factor=np.inf) for r in rows])
    assert np.all(np.isfinite(V)) and np.all(V > 0)
    energy = (np.abs(V - ref) * ball.vertex_areas[None, :, None]).sum(1) / (ref * ball.vertex_areas[None, :, None]).sum(1)
    assert energy.max() < 2e-3 and np.percentile(np.abs(V / ref - 1), 99) < 5e-3


def test_spot_prior_without_beam_is_the_point_prior(ball):
    pr = Prior(MARBLE.sigma_s_prime, MARBLE.sigma_a, 1.3)
    rng = np.random.default_rng(1)
    faces = rng.integers(0, ball.n_faces, 5)
    bary = rng.dirichlet([2, 2, 2], 5)
    pts = np.einsum("nj,njk->nk", bary, ball.vertices[ball.faces[faces]])
    origins = pts * 8.0  # the projector outside, looking at the ball
    flat = beam_hits(ball, pts, faces, bary, origins, 0.0)
    assert np.allclose(flat.weights.sum(1), 1.0) and np.allclose(flat.cov, 0.0)
    P = spot_prior(pr, ball, flat, np.arange(5))
    ref = rows_from_points(pr, ball, pts[:, None], np.ones((5, 1)), faces[:, None], bary[:, None])
    assert np.allclose(P, ref)
    wide = beam_hits(ball, pts, faces, bary, origins, 1.0)  # a 1 mm beam lowers the peak, not the energy
    Pw = spot_prior(pr, ball, wide, np.arange(5))
    A = ball.vertex_areas
    assert np.allclose((Pw * A[None, :, None]).sum(1), (P * A[None, :, None]).sum(1), rtol=2e-2)
    peak = np.argmax(P[:, :, 2], axis=1)
    assert np.all(Pw[np.arange(5), peak, 2] < P[np.arange(5), peak, 2])
