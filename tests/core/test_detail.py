"""The detail texture T_rho (paper §6.3) on the simulated pebble, against the ground truth."""
from __future__ import annotations

import numpy as np
import pytest

from local_pebble import DETAIL_STRENGTH, gouraud, pebble_local

from disco_core.geometry.atlas import sample_atlas
from disco_core.process.detail import DetailAccumulator, finish_detail


@pytest.fixture(scope="module")
def pebble(tmp_path_factory):
    return pebble_local(tmp_path_factory)


def _texels(m):
    ch = np.flatnonzero(m.atlas.chart_texel.ravel())
    return ch, m.atlas.point.reshape(-1, 3)[ch].astype(np.float64), m.atlas.face.ravel()[ch], \
        m.atlas.bary.reshape(-1, 3)[ch]


def test_painted_patch_shows_darker(pebble):
    """The truth's exit transmission tau(x) (the painted patch) relative to what Gouraud interpolation of its
    vertex values gives — the detail the mesh cannot carry — is what T_rho recovers."""
    m, field = pebble["model"], pebble["scene"].material
    ch, x, f, b = _texels(m)
    tau_t = field.params(x).tau
    truth = tau_t / gouraud(m.mesh, f, b, field.params(m.mesh.vertices).tau)

    # the measured ratio, before the default strength scaled its logarithm
    T = np.exp(np.log(m.T_rho.reshape(-1, 3)[ch].astype(np.float64)) / DETAIL_STRENGTH)
    near = np.linalg.norm(x - field.patches[0].center, axis=1) < 7.0
    for c in range(3):
        dark = near & (truth[:, c] < 0.7)
        bright = near & (truth[:, c] > 1.3)
        assert dark.sum() > 50 and bright.sum() > 30
        assert np.median(T[dark, c]) < 0.8 and np.median(T[bright, c]) > 1.15, c
    for c in range(3):  # measured: 0.88 / 0.80 / 0.74 (blue also carries the vein's colour)
        assert np.corrcoef(np.log(truth[near, c]), np.log(T[near, c]))[0, 1] > 0.65
    # the darkest texels are inside the patch
    g = T[:, 1]
    darkest = np.argsort(g)[:50]
    assert np.median(np.linalg.norm(x[darkest] - field.patches[0].center, axis=1)) < field.patches[0].radius_mm + 1


def test_radiosity_at_vertices_is_unchanged(pebble):
    """T_rho looked up (bilinearly, as the renderer does) at every atlas vertex is 1: a relit vertex keeps
    the global term's radiosity."""
    m = pebble["model"]
    Tv = sample_atlas(m.atlas, m.T_rho, m.atlas.uv).astype(np.float64)
    dev = np.abs(Tv - 1.0)
    assert np.median(dev) < 1e-3 and np.percentile(dev, 99) < 0.03
    st = pebble["stats"]["local"]["detail"]
    assert st["vertex_chart_max_dev"] < 1e-3
    # the renderer's global term at a vertex position, T_rho(x) * sum_j beta_j F[j, k], for one column
    F = np.asarray(m.F[:, 100, :], np.float64) * m.F_scale
    at_v = F[m.atlas.vmap] * Tv
    rel = np.abs(at_v - F[m.atlas.vmap]) / np.maximum(F[m.atlas.vmap], 1e-30)
    assert np.percentile(rel, 99) < 0.03


def test_unseen_texels_are_one_and_everything_is_finite(pebble):
    from disco_core.model.kernels import FLAG_UNSEEN

    m = pebble["model"]
    ch, x, _, _ = _texels(m)
    assert np.all(np.isfinite(m.T_rho)) and m.T_rho.dtype == np.float32
    T = m.T_rho.reshape(-1, 3)[ch]
    unseen = (m.kernel_flags.ravel()[ch] & FLAG_UNSEEN) > 0
    assert unseen.sum() > 100
    # no data there: 1 up to the normalisation at the vertices (which follows the seen neighbours)
    assert np.median(np.abs(T[unseen] - 1.0)) < 0.02
    assert np.all((T > 0.2) & (T < 5.0))


def test_normalisation_keeps_detail_and_removes_what_F_carries(pebble):
    """finish_detail on known ratios: a constant ratio is what F already carries (T = 1); a texel-scale
    bump between the vertices stays; no sample at all gives exactly 1."""
    m = pebble["model"]
    a = m.atlas
    ch, x, f, b = _texels(m)
    acc = DetailAccumulator(ch.size)
    T0, st0 = finish_detail(acc, a, ch, clamp=4.0, mesh=m.mesh)
    assert np.all(T0[a.chart_texel] == 1.0) and st0["texels_measured_fraction"] == 0.0
    acc.wsum[:] = 1.0
    acc.lsum[:] = np.log(2.0)
    T1, _ = finish_detail(acc, a, ch, clamp=4.0, mesh=m.mesh)
    assert np.allclose(T1[a.chart_texel], 1.0, atol=2e-3)
    # a smooth field linear on the mesh is all "carried by F": T = 1; a bump narrower than a triangle stays
    centre = x[np.argmax(b.min(axis=1))]  # a texel deep inside its triangle
    bump = 1.0 + 1.5 * np.exp(-0.5 * (np.linalg.norm(x - centre, axis=1) / 0.3) ** 2)
    lin = gouraud(m.mesh, f, b, 1.0 + 0.01 * m.mesh.vertices[:, 0])
    acc.lsum[:] = np.log(bump * lin)[:, None]
    T2, st2 = finish_detail(acc, a, ch, clamp=4.0, mesh=m.mesh)
    T2c = T2.reshape(-1, 3)[ch, 1]
    far = np.linalg.norm(x - centre, axis=1) > 3.0
    assert np.percentile(np.abs(T2c[far] - 1.0), 99) < 0.01
    assert T2c[np.argmin(np.linalg.norm(x - centre, axis=1))] > 2.0
    assert st2["vertex_chart_max_dev"] < 1e-3
