"""The light map (paper §3.1, §8): irradiance at the chart texels of the atlas with shadows, the flux
through each texel and its hat projection onto the vertices — against known geometry and light."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from grid_atlas import grid_plane_atlas, texel_of
from disco_core.errors import InputError
from disco_core.geometry.atlas import build_atlas
from disco_core.geometry.mesh import make_mesh
from disco_core.model.bundle import Model
from disco_core.optics.fresnel import fresnel_transmittance
from disco_core.render.lightmap import chart_texels, hat_matrix, light_map, light_map_figure
from disco_core.render.relight import incident_flux
from disco_core.specs.lights import LightSpec


def model_of(mesh, atlas, eta=1.3) -> Model:
    N = mesh.n_vertices
    return Model(mesh, np.zeros((N, N, 3), np.float32), np.ones((N, N), bool), np.ones(N, bool),
                 np.ones(N, np.float32), eta, atlas=atlas)


@pytest.fixture(scope="module")
def plane():
    mesh, atlas = grid_plane_atlas(40.0, 21, 0.25)
    return model_of(mesh, atlas)


@pytest.fixture(scope="module")
def ball():
    tm = trimesh.creation.icosphere(2, radius=12.0)
    mesh = make_mesh(tm.vertices, tm.faces, "ball")
    return model_of(mesh, build_atlas(mesh, 128))


def sun(direction, irr=(1.0, 0.8, 0.6)):
    d = np.asarray(direction, float)
    return LightSpec("sun", "directional", np.asarray(irr, float), direction=d / np.linalg.norm(d))


def test_uniform_light_on_the_plane(plane):
    atlas = plane.atlas
    d = np.array([0.3, 0.0, -1.0]) / np.linalg.norm([0.3, 0.0, -1.0])
    lm = light_map(plane, [sun(d)])
    S = atlas.size
    cos = -d[2]
    ft = fresnel_transmittance(np.array([cos]), 1.3)[0]
    E = lm.E[0]
    assert E.shape == (S, S, 3) and E.dtype == np.float32
    want_E = np.broadcast_to(cos * np.array([1.0, 0.8, 0.6]), E[atlas.chart_texel].shape)
    np.testing.assert_allclose(E[atlas.chart_texel], want_E, rtol=1e-5)
    assert np.all(E[~atlas.chart_texel] == 0)  # gutter texels own no area, empty ones nothing
    ids = chart_texels(atlas)
    assert lm.flux.shape == (1, len(ids), 3) and np.array_equal(lm.texels, ids)
    total = lm.flux[0].sum(0, dtype=np.float64)
    np.testing.assert_allclose(total, cos * ft * 1600.0 * np.array([1.0, 0.8, 0.6]), rtol=1e-5)
    # hat projection: conserves flux exactly, and gives E Ft A_k for uniform light (texel quadrature of
    # the hat integral A_k: edges are 8 texels long here)
    np.testing.assert_allclose(lm.vertex_flux[0].sum(0), lm.flux[0].sum(0, dtype=np.float64), rtol=1e-5)
    want = cos * ft * plane.mesh.vertex_areas[:, None] * np.array([1.0, 0.8, 0.6])
    np.testing.assert_allclose(lm.vertex_flux[0], want, rtol=0.02)
    np.testing.assert_allclose(lm.vertex_flux[0], incident_flux(plane, [sun(d)])[0], rtol=0.02)


def test_projector_edge_is_sharp_on_the_texels(plane):
    atlas = plane.atlas
    I = 2.0e4
    proj = LightSpec("edge", "projector", np.full(3, I), position=np.array([0.0, 0.0, 100.0]), target=np.zeros(3),
                     up=np.array([0.0, 1.0, 0.0]), fov_deg=40.0, pattern="edge",
                     pattern_params={"angle_deg": 0.0, "offset": 0.0})
    lm = light_map(plane, [proj], fresnel=False)
    for x in (-3.1, -0.2, 0.2, 0.6, 7.3):
        t = texel_of(atlas, x, 2.3)
        p = atlas.point.reshape(-1, 3)[t].astype(float)
        r2 = p[0] ** 2 + p[1] ** 2 + 100.0**2
        want = I * (100.0 / np.sqrt(r2)) / r2 if p[0] > 0 else 0.0  # I cos / d^2 on the lit side
        np.testing.assert_allclose(lm.E[0].reshape(-1, 3)[t], want, rtol=1e-5, atol=1e-12)


def test_shadows_and_a_real_atlas(ball):
    atlas = ball.atlas
    pt = LightSpec("pt", "point", np.full(3, 5000.0), position=np.array([0.0, 0.0, 60.0]))
    lm = light_map(ball, [pt])
    ids = chart_texels(atlas)
    p = atlas.point.reshape(-1, 3)[ids].astype(float)
    n = atlas.normal.reshape(-1, 3)[ids].astype(float)
    to_l = np.array([0.0, 0.0, 60.0]) - p
    d = np.linalg.norm(to_l, axis=1)
    cos = np.einsum("ij,ij->i", n, to_l / d[:, None])
    E = lm.E[0].reshape(-1, 3)[ids, 0]
    lit = cos > 0.3  # (grazing texels may be shadowed by the neighbouring facets of the polygonal ball)
    np.testing.assert_allclose(E[lit], 5000.0 * cos[lit] / d[lit] ** 2, rtol=1e-4)
    assert np.all(E[p[:, 2] < -1.0] == 0)  # the lower half is in the ball's own shadow
    # the hat projection against the vertex relight (E_k Ft A_k at the vertices): same total
    ref = incident_flux(ball, [pt])[0]
    np.testing.assert_allclose(lm.vertex_flux[0].sum(0), ref.sum(0), rtol=0.02)
    H = hat_matrix(ball.mesh, atlas)
    np.testing.assert_allclose(np.asarray(H.sum(axis=0)).ravel(), 1.0, rtol=1e-5)  # barycentrics sum to 1
    np.testing.assert_allclose(H @ atlas.area.ravel()[ids], ball.mesh.vertex_areas, rtol=0.15)


def test_hard_cases(ball, plane, tmp_path):
    off = LightSpec("off", "point", np.zeros(3), position=np.array([0.0, 0.0, 60.0]))
    lm = light_map(ball, [off, sun([0, 0, -1], (0, 0, 0))])
    assert not lm.E.any() and not lm.flux.any() and not lm.vertex_flux.any()
    inside = LightSpec("in", "point", np.full(3, 100.0), position=np.array([0.0, 0.0, 1.0]))
    with pytest.raises(InputError, match="inside the object"):
        light_map(ball, [inside])
    with pytest.raises(InputError, match="no texture atlas"):
        light_map(model_of(ball.mesh, None), [off])
    png = light_map_figure(tmp_path / "lm.png", light_map(ball, [sun([0.4, 0.3, -1.0])]), ball.atlas)
    assert png.stat().st_size > 2000
