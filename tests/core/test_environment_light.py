"""The ``environment`` light: its definition, light files and scene tables, the renderer's entry point for
the light entering the surface (exactly ``E * Ft(cos)`` for the one-direction types), and an environment
through ``disco render`` and ``disco evaluate``."""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from disco_core.capture.exr import read_rgb
from disco_core.errors import InputError, SchemaError
from disco_core.geometry.blender_frames import TurntableFrame
from disco_core.geometry.mesh import make_mesh
from disco_core.model.bundle import Model, write_bundle
from disco_core.optics.dipole import Material
from disco_core.render.blender_lights import blender_light
from disco_core.render.lights import (entering_light, fibonacci_directions, irradiance, irradiance_and_cosine,
                                      irradiance_and_entering, transmittance)
from disco_core.render.relight import incident_flux
from disco_core.render.render_cli import render_bundle
from disco_core.simulate.material_field import MaterialField
from disco_core.simulate.scene import load_scene
from disco_core.simulate.truth_throughput import truth_F
from disco_core.specs import LightSpec, check_lights, environment_radiance, load_lights, parse_light_table

SKY = """
[[lights]]
name = "sky"
type = "environment"
radiance = [0.02, 0.025, 0.03]

[[lights]]
name = "sun glow"
type = "environment"
radiance = [0.2, 0.18, 0.15]
lobe_direction = [0.3, -0.4, 0.8]
lobe_sharpness = 6.0
"""


def ball(sub=2, radius=12.0):
    tm = trimesh.creation.icosphere(sub, radius=radius)
    return make_mesh(tm.vertices, tm.faces, "ball")


def test_light_file_with_environments(tmp_path):
    (tmp_path / "sky.toml").write_text(SKY)
    sky, glow = load_lights(tmp_path / "sky.toml")
    assert sky.type == glow.type == "environment" and sky.lobe_sharpness == 0.0 and sky.lobe_direction is None
    np.testing.assert_allclose(glow.lobe_direction, np.array([0.3, -0.4, 0.8]) / np.linalg.norm([0.3, -0.4, 0.8]))
    assert glow.lobe_sharpness == 6.0 and glow.color.tolist() == [0.2, 0.18, 0.15]
    default = parse_light_table({"name": "w", "type": "environment"}, "x.toml")
    assert default.color.tolist() == [1.0, 1.0, 1.0] and default.lobe_sharpness == 0.0


@pytest.mark.parametrize("table, what", [
    ({"lobe_sharpness": 2.0}, "no lobe_direction"),
    ({"radiance": [1.0, -1.0, 1.0]}, "negative"),
    ({"lobe_sharpness": -1.0, "lobe_direction": [0, 0, 1]}, "lobe_sharpness"),
    ({"lobe_direction": [0, 0, 0], "lobe_sharpness": 1.0}, "zero vector"),
    ({"image": "sky.exr"}, "not found"),
])
def test_bad_environment_tables_name_the_file_and_key(table, what):
    with pytest.raises(SchemaError, match=f"sky.toml.*{what}|{what}.*sky.toml"):
        parse_light_table({"name": "w", "type": "environment", **table}, "sky.toml", prefix="lights[0].")


def test_environment_radiance_is_the_lobe():
    d = np.array([0.0, 0.6, 0.8])
    lobe = LightSpec("l", "environment", np.array([2.0, 1.0, 0.5]), lobe_direction=d, lobe_sharpness=5.0)
    L = environment_radiance(lobe, np.stack([d, -d, [1.0, 0.0, 0.0]]))
    np.testing.assert_allclose(L[0], [2.0, 1.0, 0.5])
    np.testing.assert_allclose(L[1], np.exp(-10.0) * np.array([2.0, 1.0, 0.5]))
    np.testing.assert_allclose(L[2], np.exp(-5.0) * np.array([2.0, 1.0, 0.5]))
    # its integral over the sphere: radiance 2 pi (1 - exp(-2 kappa)) / kappa
    w = fibonacci_directions(200000)
    total = environment_radiance(lobe, w).sum(axis=0) * 4.0 * np.pi / len(w)
    np.testing.assert_allclose(total, np.array([2.0, 1.0, 0.5]) * 2 * np.pi * (1 - np.exp(-10.0)) / 5.0, rtol=1e-4)
    uniform = LightSpec("u", "environment", np.array([1.0, 2.0, 3.0]))
    assert np.array_equal(environment_radiance(uniform, w[:5]), np.tile([1.0, 2.0, 3.0], (5, 1)))
    with pytest.raises(InputError, match="not an environment"):
        environment_radiance(LightSpec("p", "point", np.ones(3), position=np.zeros(3)), w[:2])
    with pytest.raises(InputError, match="lobe_direction"):
        check_lights(ball(), [LightSpec("bad", "environment", np.ones(3), lobe_sharpness=2.0)])


def test_entering_light_is_exactly_E_Ft_for_one_direction_lights():
    mesh = ball(3)
    lights = [LightSpec("pt", "point", np.array([900.0, 800.0, 700.0]), position=np.array([30.0, -20.0, 25.0])),
              LightSpec("sp", "spot", np.full(3, 2000.0), position=np.array([-30.0, 0.0, 20.0]), target=np.zeros(3),
                        cone_deg=15.0, blend=0.2),
              LightSpec("sun", "directional", np.array([1.0, 0.5, 0.2]), direction=np.array([0.0, 0.6, -0.8])),
              LightSpec("pr", "projector", np.full(3, 3000.0), position=np.array([0.0, -40.0, 10.0]),
                        target=np.zeros(3), fov_deg=35.0, pattern="edge",
                        pattern_params={"angle_deg": 30.0, "offset": 0.1, "aspect": 1.0})]
    p, n = mesh.vertices, mesh.vertex_normals
    E, cos = irradiance_and_cosine(mesh, p, n, lights)
    for fresnel in (True, False):
        want = E * transmittance(cos, 1.3, fresnel)[..., None]
        assert np.array_equal(entering_light(mesh, p, n, lights, 1.3, fresnel), want)
        E2, e_in = irradiance_and_entering(mesh, p, n, lights, 1.3, fresnel)
        assert np.array_equal(E2, E) and np.array_equal(e_in, want)
    model = Model(mesh, np.zeros((mesh.n_vertices, mesh.n_vertices, 3), np.float32),
                  np.ones((mesh.n_vertices,) * 2, bool), np.ones(mesh.n_vertices, bool),
                  np.ones(mesh.n_vertices, np.float32), 1.3)
    flux = E * (transmittance(cos, 1.3) * mesh.vertex_areas)[..., None]  # the flux before entering_light
    np.testing.assert_allclose(incident_flux(model, lights), flux, rtol=1e-15, atol=0)


def test_environment_entering_light_is_below_its_irradiance_and_cosine_in_range():
    mesh = ball(3)
    sky = LightSpec("sky", "environment", np.ones(3))
    E, cos = irradiance_and_cosine(mesh, mesh.vertices, mesh.vertex_normals, [sky])
    e_in = entering_light(mesh, mesh.vertices, mesh.vertex_normals, [sky], 1.3)
    assert np.all((cos > 0.5) & (cos < 1.0))  # irradiance-weighted mean cosine of a hemisphere: 2/3
    np.testing.assert_allclose(cos, 2.0 / 3.0, rtol=2e-3)
    assert np.all(e_in < E) and np.all(e_in > 0.8 * E)
    assert np.array_equal(entering_light(mesh, mesh.vertices, mesh.vertex_normals, [sky], 1.3, fresnel=False), E)
    np.testing.assert_allclose(irradiance(mesh, mesh.vertices[:5], mesh.vertex_normals[:5], sky,
                                          env_directions=4096), np.pi, rtol=1e-3)


def test_blender_export_refuses_an_environment():
    with pytest.raises(InputError, match="environment light.*world"):
        blender_light(LightSpec("sky", "environment", np.ones(3)), TurntableFrame(np.eye(4), 1000.0))


@pytest.fixture(scope="module")
def ball_model(tmp_path_factory):
    d = tmp_path_factory.mktemp("env")
    mesh = ball()
    field = MaterialField(Material.named("marble", 1.3), eta=1.3)
    N = mesh.n_vertices
    F = truth_F(mesh, field, np.arange(N)).astype(np.float32)
    model = Model(mesh, F, np.ones((N, N), bool), np.ones(N, bool), np.ones(N, np.float32), 1.3)
    return d, write_bundle(d / "ball.disco", model), mesh


def test_disco_render_takes_an_environment(ball_model):
    d, bundle, _ = ball_model
    (d / "sky.toml").write_text(SKY)
    (d / "view.toml").write_text('[camera]\nposition = [-50.0, -55.0, 25.0]\ntarget = [0.0, 0.0, 0.0]\n'
                                 'width = 24\nheight = 20\nfov_x_deg = 32.0\n')
    stats = render_bundle(bundle, [d / "sky.toml"], d / "view.toml", d / "sky.exr")
    img = read_rgb(d / "sky.exr")
    obj = img.sum(axis=2) > 0
    assert stats["lights"] == 2 and obj.sum() == stats["object_pixels"] > 50
    assert np.all(np.isfinite(img)) and img[obj].min() > 0


SCENE = """
schema_version = 1
name = "ball"
effects = ["fresnel"]
[mesh]
path = "ball.ply"
[material]
base = "marble"
eta = 1.3
[rig]
turntable_deg = [0.0]
[rig.camera]
width = 32
height = 32
fov_x_deg = 30.0
[[rig.cameras]]
position = [80.0, 0.0, 0.0]
[rig.projector]
position = [90.0, 10.0, 0.0]
[evaluate.camera]
position = [-50.0, -55.0, 25.0]
target = [0.0, 0.0, 0.0]
width = 16
height = 14
fov_x_deg = 32.0
[[evaluate.lights]]
name = "sky"
type = "environment"
radiance = [0.05, 0.05, 0.05]
lobe_direction = [0.0, 0.0, 1.0]
lobe_sharpness = 2.0
"""


def test_disco_evaluate_takes_an_environment(ball_model, tmp_path):
    from disco_core.render.evaluate import evaluate

    d, bundle, mesh = ball_model
    trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).export(tmp_path / "ball.ply")
    (tmp_path / "scene.toml").write_text(SCENE)
    scene = load_scene(tmp_path / "scene.toml")
    assert scene.eval_lights[0].type == "environment" and scene.eval_lights[0].lobe_sharpness == 2.0
    met = evaluate(bundle, scene, tmp_path / "eval", columns=16, n_samples=1500, figures=False, baselines=False)
    assert json.loads((tmp_path / "eval" / "metrics.json").read_text())["relight.sky.n_pixels"] > 50
    assert met["relight.sky.rel_rmse"] < 0.2, met["relight.sky.rel_rmse"]  # the true F: diffusion floor
