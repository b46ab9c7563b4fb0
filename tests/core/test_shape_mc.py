"""The shape factor by photon transport (disco_core/process/shape_mc.py): its walker against a published
value, and the factor against the independent Monte Carlo truth engine and a flat slab."""
from __future__ import annotations

import numpy as np
import trimesh

from disco_core.geometry.mesh import make_mesh
from disco_core.process.prior import Prior, vertex_prior
from disco_core.process.shape_mc import flat_profile, mc_shape_factor


def test_the_walker_reproduces_the_published_semi_infinite_reflectance():
    """An index-matched semi-infinite medium, g = 0, albedo 0.9, a normally incident pencil beam: total diffuse
    reflectance 0.41495 (the value the truth engine is validated against). 200,000 photons: the estimate's
    noise is about 0.3 %; asserted within 1 % (measured: +0.3 %)."""
    _, g, total = flat_profile(0.9, 0.1, 1.0, photons=200_000, seed=1)
    assert abs(total / 0.41495 - 1.0) < 0.01, total
    assert np.all(np.isfinite(g)) and np.all(g >= 0)


def test_the_walk_in_a_limb_carries_the_light_the_truth_engine_says():
    """The limb of test_shape_prior (a capsule 8 mm across, red skin of diffusion length 4.8 mm, η 1.35):
    the truth engine's pencil beams at ten vertices of its side against the dipole times the walk's shape
    factor — two independent implementations of photon transport. The half-space dipole carries 0.72x of
    the truth there, the diffusion solve's factor 0.91x; the walk's must within 8 % (measured: 0.93x at 400
    photons per vertex — its flat half-space, to which the factor is relative, returns 1.7 % more than the
    dipole; the rest is the noise of 400 photons and the one-ring sums on 3 mm hats)."""
    from limb_truth import ETA as eta, SA as sa, SS as ss, limb_truth

    mesh, src, truth, _ = limb_truth()
    prior = Prior(ss, sa, eta)
    sf = mc_shape_factor(mesh, prior, photons_per_vertex=400, seed=2)
    P = vertex_prior(prior, mesh, src)[..., 0]
    shaped = (P * sf.kappa[src, :, 0]) @ mesh.vertex_areas
    assert abs(np.median(shaped / truth) - 1.0) < 0.08, (shaped / truth, sf.stats)
    assert np.allclose(sf.kappa, sf.kappa.transpose(1, 0, 2)) and np.all(np.isfinite(sf.kappa))
    assert sf.stats["far_light_gain_median"][0] > 1.1  # the limb returns more than a half-space
    assert max(sf.stats["leaked_fraction"]) < 1e-3, sf.stats["leaked_fraction"]  # a closed mesh loses ~no photon


def test_a_thick_slab_keeps_the_half_space():
    """The top of a slab four diffusion lengths deep: the walk in the shape is the walk in a half-space, so
    the factor is 1 within its noise (asserted: the median within 10 % at 2-8 mm; measured 1.001, the 10th and
    90th percentiles 0.97 and 1.04 at 200 photons per vertex)."""
    box = trimesh.creation.box((30.0, 30.0, 14.0))
    for _ in range(3):
        box = box.subdivide()
    mesh = make_mesh(box.vertices, box.faces)
    sf = mc_shape_factor(mesh, Prior(np.array([1.0] * 3), np.array([0.03] * 3), 1.3), photons_per_vertex=200, seed=4)
    v = box.vertices
    top = np.nonzero((np.abs(v[:, 2] - v[:, 2].max()) < 1e-6) & (np.abs(v[:, :2]).max(axis=1) < 8.0))[0]
    d = np.linalg.norm(v[top][:, None] - v[top][None], axis=2)
    k = sf.kappa[np.ix_(top, top)][:, :, 0][(d >= 2.0) & (d < 8.0)]
    assert abs(np.median(k) - 1.0) < 0.1, np.median(k)
