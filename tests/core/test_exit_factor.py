"""The exit factor (process/exit_factor.py): per-vertex rows at the user's resolution, a(r) F a(k).

Synthetic spot samples on a sphere, generated as the module's model says — ``y_sr = a(r) a(s) P_spot(s, r)``
with a darker cap (a painted patch: a = 0.3 in blue) — must give back ``a`` where the cap is sampled, 1
elsewhere; with noise the estimate shrinks towards 1 instead of turning speckled.
"""
from __future__ import annotations

import numpy as np

from disco_core.process.exit_factor import estimate_exit_factor
from disco_core.process.prior import Prior, beam_hits, spot_prior
from disco_core.process.spot_samples import SpotSamples


def _capture(mesh, a_true, rel_noise, seed=0):
    rng = np.random.default_rng(seed)
    prior = Prior(np.array([1.2, 1.5, 1.8]), np.array([0.02, 0.03, 0.05]), 1.3)
    spot_v = np.arange(0, mesh.n_vertices, 3)  # spots at every third vertex, on a face corner
    vf = np.array([np.flatnonzero((mesh.faces == v).any(axis=1))[0] for v in spot_v])
    bary = (mesh.faces[vf] == spot_v[:, None]).astype(float) * 0.8 + 0.2 / 3 * 1.0
    bary /= bary.sum(axis=1, keepdims=True)
    point = np.einsum("sj,sjk->sk", bary, mesh.vertices[mesh.faces[vf]])
    spots = {"point": point, "face": vf, "bary": bary}
    beams = beam_hits(mesh, point, vf, bary, point * 4.0, 0.5)
    P = spot_prior(prior, mesh, beams, np.arange(len(spot_v)))  # (s, N, 3)
    a_s = np.einsum("sj,sjc->sc", bary, a_true[mesh.faces[vf]])
    store = SpotSamples()
    rows = np.arange(mesh.n_vertices)
    for c in range(3):
        y = a_true[None, :, c] * a_s[:, None, c] * P[:, :, c]
        sigma = 1e-4 * P[:, :, c].max()
        y = y * (1 + rel_noise * rng.standard_normal(y.shape)) + sigma * rng.standard_normal(y.shape)
        store.add(0, c, np.arange(len(spot_v)), rows, np.ones(len(rows)), y, None,
                  np.full(len(rows), sigma), np.ones(len(spot_v)))
    store.close()
    q = np.ones((mesh.n_vertices, mesh.n_vertices, 3), np.float32)
    return estimate_exit_factor(mesh, store, spots, beams, prior, q, None)


def test_exit_factor_recovers_a_dark_patch(sphere_mesh):
    mesh = sphere_mesh
    cap = mesh.vertices[:, 2] > 0.6 * mesh.vertices[:, 2].max()
    a_true = np.ones((mesh.n_vertices, 3))
    a_true[cap] = [0.8, 0.5, 0.3]
    ef = _capture(mesh, a_true, 0.0)
    inner = mesh.vertices[:, 2] > 0.8 * mesh.vertices[:, 2].max()
    away = mesh.vertices[:, 2] < 0.2 * mesh.vertices[:, 2].max()
    assert np.all(np.isfinite(ef.a)) and ef.a.shape == (mesh.n_vertices, 3)
    got = np.median(ef.a[inner], axis=0)
    assert np.allclose(got, [0.8, 0.5, 0.3], rtol=0.1), got
    assert np.allclose(np.median(ef.a[away], axis=0), 1.0, atol=0.05)


def test_exit_factor_shrinks_noise_towards_one(sphere_mesh):
    """A homogeneous object measured with 20 % noise per sample (about the Monte Carlo frames' per pixel):
    95 % of the vertices stay within 10 % of 1, and the split-half noise estimate sees the noise."""
    mesh = sphere_mesh
    ef = _capture(mesh, np.ones((mesh.n_vertices, 3)), 0.2, seed=3)
    assert np.all(np.isfinite(ef.a))
    assert np.quantile(np.abs(np.log(ef.a)), 0.95) < 0.1, ef.stats
    assert all(n > 0.02 for n in ef.stats["noise"]), ef.stats
