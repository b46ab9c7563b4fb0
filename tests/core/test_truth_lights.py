"""The ground truth's own light integration against the model renderer's, and against closed forms.

The two are written apart (``disco_core/simulate/truth_lights.py``, ``disco_core/render/lights.py``)
from the same light definitions (``disco_core/specs``), so agreement here is a genuine cross-check
of shadows, cosines, spot cones, slides and the environment's quadratures.
"""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from disco_core.geometry.mesh import interpolated_normals, make_mesh
from disco_core.optics.fresnel import fresnel_transmittance
from disco_core.render.lights import irradiance_and_entering
from disco_core.simulate.scene import default_scene_path, load_scene
from disco_core.simulate.truth_lights import hemisphere_grid, truth_irradiance, truth_irradiance_and_entering
from disco_core.specs.lights import LightSpec


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def _ball(sub=4, radius=15.0):
    tm = trimesh.creation.icosphere(sub, radius=radius)
    return make_mesh(tm.vertices, tm.faces, "ball")


@pytest.fixture(scope="module")
def cow():
    return load_scene(default_scene_path()).mesh


def every_light(c, R):
    """One light of every type around a centre ``c`` at scale ``R`` (the bounding radius)."""
    return [LightSpec("point", "point", np.array([1e4, 8e3, 6e3]), position=c + R * np.array([1.5, -2.0, 1.2])),
            LightSpec("spot", "spot", np.full(3, 2e4), position=c + R * np.array([-2.0, -1.5, 1.0]), target=c,
                      cone_deg=12.0, blend=0.3),
            LightSpec("directional", "directional", np.array([1.0, 0.9, 0.8]), direction=_unit([-0.4, 0.7, -0.6])),
            LightSpec("projector", "projector", np.full(3, 2e4), position=c + R * np.array([2.0, 1.0, 1.5]), target=c,
                      fov_deg=40.0, pattern="checker", pattern_params={"cells": 6, "aspect": 1.0}),
            LightSpec("sky", "environment", np.ones(3)),
            LightSpec("lobe", "environment", np.array([1.0, 0.8, 0.6]), lobe_direction=_unit([0.3, -0.5, 0.8]),
                      lobe_sharpness=6.0)]


def surface_points(mesh, n=1500, seed=0):
    """The vertices with their normals, and random points inside faces with interpolated normals:
    ``(points, shading normals, facet normals)`` (a vertex's "facet" normal is its own normal)."""
    rng = np.random.default_rng(seed)
    f = rng.integers(0, mesh.n_faces, n)
    b = rng.dirichlet(np.ones(3), n)
    p = np.einsum("nj,njk->nk", b, mesh.vertices[mesh.faces[f]])
    return (np.r_[mesh.vertices, p], np.r_[mesh.vertex_normals, interpolated_normals(mesh, f, b)],
            np.r_[mesh.vertex_normals, mesh.face_normals[f]])


def ambiguous(light, p, n, facet):
    """Points whose shading normal faces a one-direction light that their facet faces away from: any
    shadow ray from there grazes the facet, and whether it clears it depends on its offset."""
    if light.type == "directional":
        w = np.broadcast_to(-_unit(light.direction), p.shape)
    else:
        w = light.position - p
        w = w / np.linalg.norm(w, axis=1, keepdims=True)
    return (np.einsum("ij,ij->i", n, w) > 0) & (np.einsum("ij,ij->i", facet, w) <= 0)


def _rel(a, b):
    return float(np.sqrt(np.mean((a - b) ** 2)) / np.sqrt(np.mean(b ** 2)))


#: relative RMS agreement, truth vs renderer: one direction per light (the same closed form, shadows from
#: different rays: measured exact, 0 of ~4400 points differ, once the ambiguous points are left out), an
#: environment on the cow (the two quadratures' self-shadowing error: measured 0.41 % / 0.45 %) and on the
#: convex sphere (no shadows: 0.01 % / 0.02 %)
TOL = {"single": 1e-9, "cow_env": 0.01, "sphere_env": 1e-3}


@pytest.mark.parametrize("which", ["cow", "sphere"])
def test_truth_and_renderer_agree_for_every_light_type(which, cow):
    mesh = cow if which == "cow" else _ball()
    c = mesh.vertices.mean(axis=0)
    R = float(np.linalg.norm(mesh.vertices - c, axis=1).max())
    lights = every_light(c, R)
    p, n, facet = surface_points(mesh)
    E, Ein = irradiance_and_entering(mesh, p, n, lights, 1.3)
    T, Tin = truth_irradiance_and_entering(mesh, p, n, lights, 1.3)
    for i, l in enumerate(lights):
        assert np.all(np.isfinite(T[i])) and np.all(T[i] >= 0)
        keep = np.ones(len(p), bool)
        if l.type == "environment":
            tol = TOL[f"{which}_env"]
        else:
            tol = TOL["single"]
            keep = ~ambiguous(l, p, n, facet)
            assert keep.mean() > 0.99, (l.name, int((~keep).sum()))  # a few terminator points on a crease
        assert _rel(E[i][keep], T[i][keep]) <= tol, (l.name, _rel(E[i][keep], T[i][keep]))
        assert _rel(Ein[i][keep], Tin[i][keep]) <= tol, (l.name, _rel(Ein[i][keep], Tin[i][keep]))
    # the lights are not trivially zero, and shadows exist on the cow
    assert all(T[i].mean() > 0 for i in range(len(lights)))
    if which == "cow":
        sky = lights.index(next(l for l in lights if l.name == "sky"))
        assert T[sky].min() < 0.8 * np.pi  # self-shadowed
        assert (T[0] == 0).mean() > 0.3  # the point light leaves the far side dark


def test_furnace_uniform_sky_on_a_convex_object():
    """A uniform sky on a sphere: E = pi L everywhere, and the entering light is the hemisphere
    integral of Ft cos (1D quadrature)."""
    ball = _ball()
    sky = LightSpec("furnace", "environment", np.array([1.0, 2.0, 0.5]))
    E, Ein = truth_irradiance_and_entering(ball, ball.vertices, ball.vertex_normals, [sky], 1.3)
    np.testing.assert_allclose(E[0], np.pi * np.array([1.0, 2.0, 0.5])[None].repeat(len(E[0]), 0), rtol=1e-12)
    mu = (np.arange(200000) + 0.5) / 200000
    ref = 2.0 * np.pi * np.mean(fresnel_transmittance(mu, 1.3) * mu)
    np.testing.assert_allclose(Ein[0, :, 0], ref, rtol=1e-6)
    Er, Erin = irradiance_and_entering(ball, ball.vertices, ball.vertex_normals, [sky], 1.3)
    np.testing.assert_allclose(Er[0, :, 0], np.pi, rtol=2e-3)
    np.testing.assert_allclose(Erin[0, :, 0], ref, rtol=2e-3)


def test_environment_shadow_of_a_sphere_above_a_point():
    """A sphere of radius r at distance D on a point's normal hides a cap of half angle asin(r/D):
    E = pi L (1 - (r/D)^2) (the cap's cosine-weighted solid angle is pi sin^2)."""
    big = trimesh.creation.icosphere(4, radius=10.0)
    small = trimesh.creation.icosphere(4, radius=4.0)
    D = 20.0
    v = np.r_[big.vertices, small.vertices + [0.0, 0.0, 10.0 + D]]
    mesh = make_mesh(v, np.r_[big.faces, small.faces + len(big.vertices)], "two balls")
    p, n = np.array([[0.0, 0.0, 10.0]]), np.array([[0.0, 0.0, 1.0]])
    sky = LightSpec("sky", "environment", np.ones(3))
    expected = np.pi * (1.0 - (4.0 / D) ** 2)  # the mesh's inscribed sphere is a bit smaller: within 1 %
    T = truth_irradiance(mesh, p, n, [sky], env_grid=(64, 128))[0, 0, 0]
    E = irradiance_and_entering(mesh, p, n, [sky], 1.3, env_directions=8192)[0][0, 0, 0]
    assert T == pytest.approx(expected, rel=0.01) and E == pytest.approx(expected, rel=0.01)


def test_hemisphere_grid_integrates_the_cosine_measure():
    d, w = hemisphere_grid(16, 32)
    assert d.shape == (512, 3) and np.allclose(np.linalg.norm(d, axis=1), 1.0) and np.all(d[:, 2] > 0)
    assert w.sum() == pytest.approx(1.0)
    # pi sum w f = ∫ f cos dw: f = cos -> 2 pi / 3, f = x^2 -> pi / 4
    assert np.pi * (w * d[:, 2]).sum() == pytest.approx(2.0 * np.pi / 3.0, rel=1e-12)
    assert np.pi * (w * d[:, 0] ** 2).sum() == pytest.approx(np.pi / 4.0, rel=1e-9)
