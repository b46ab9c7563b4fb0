"""Per-light cameras of held-out lights (``[evaluate.lights.camera]``): parsing and their use by
``evaluate``; the demo scene's ``shadow_edge`` projector crosses a vein where its camera sees it."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from disco_core.capture.exr import read_rgb
from disco_core.errors import SchemaError
from disco_core.model.bundle import Model, write_bundle
from disco_core.render.evaluate import evaluate
from disco_core.render.image import camera_from_spec, pixel_hits
from disco_core.render.lights import irradiance
from disco_core.geometry.mesh import interpolated_normals
from disco_core.simulate.scene import default_scene_path, load_scene
from disco_core.simulate.truth_throughput import truth_F

SCENE = """
schema_version = 1
name = "ball"
effects = ["fresnel"]
[mesh]
path = "ball.ply"
[material]
base = "marble"
[rig]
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
width = 40
height = 36
fov_x_deg = 32.0
[[evaluate.lights]]
name = "smooth"
type = "directional"
direction = [0.4, 0.5, -0.77]
[[evaluate.lights]]
name = "edge"
type = "projector"
position = [-60.0, -70.0, 30.0]
target = [0.0, 0.0, 0.0]
intensity = [8000.0, 8000.0, 8000.0]
pattern = "edge"
angle_deg = 90.0
[evaluate.lights.camera]
position = [-30.0, -33.0, 15.0]
target = [-5.0, -6.0, 2.0]
width = 24
height = 20
fov_x_deg = 25.0
"""


@pytest.fixture(scope="module")
def ball_scene(tmp_path_factory):
    d = tmp_path_factory.mktemp("ball")
    trimesh.creation.icosphere(2, radius=12.0).export(d / "ball.ply")
    (d / "scene.toml").write_text(SCENE)
    return load_scene(d / "scene.toml"), d


def test_per_light_camera_is_parsed(ball_scene, tmp_path):
    scene, d = ball_scene
    assert set(scene.eval_light_cameras) == {"edge"}
    cam = scene.camera_for("edge")
    assert (cam.width, cam.height, cam.fov_x_deg) == (24, 20, 25.0)
    np.testing.assert_allclose(cam.target, [-5.0, -6.0, 2.0])
    assert scene.camera_for("smooth") is scene.eval_camera
    bad = tmp_path / "bad.toml"
    (tmp_path / "ball.ply").write_bytes((d / "ball.ply").read_bytes())
    bad.write_text(SCENE.replace("width = 24", "width = 2"))
    with pytest.raises(SchemaError, match=r"evaluate\.lights\[1\]\.camera\.width") as e:
        load_scene(bad)
    assert "bad.toml" in str(e.value)


def test_evaluate_scores_a_light_from_its_own_camera(ball_scene, tmp_path):
    scene, _ = ball_scene
    N = scene.mesh.n_vertices
    F = truth_F(scene.mesh, scene.material, np.arange(N)).astype(np.float32)
    m = Model(scene.mesh, F, np.ones((N, N), bool), np.ones(N, bool), np.ones(N, np.float32), scene.material.eta)
    path = write_bundle(tmp_path / "true.disco", m)
    met = evaluate(path, scene, tmp_path / "eval", columns=8, n_samples=4000, figures=False, baselines=False)
    assert read_rgb(tmp_path / "eval" / "truth_smooth.exr").shape == (36, 40, 3)
    assert read_rgb(tmp_path / "eval" / "truth_edge.exr").shape == (20, 24, 3)
    assert read_rgb(tmp_path / "eval" / "model_edge.exr").shape == (20, 24, 3)
    own = camera_from_spec(scene.camera_for("edge"))
    hit = pixel_hits(scene.mesh, own)[0]
    assert met["relight.edge.n_pixels"] == hit.sum() > 100
    assert met["relight.smooth.n_pixels"] > 300
    for name in ("smooth", "edge"):
        assert np.isfinite(met[f"relight.{name}.rel_rmse"]) and met[f"relight.{name}.rel_rmse"] < 1.0


def test_demo_shadow_edge_crosses_a_vein_in_its_camera():
    """The demo's held-out projector: from its own camera the exact edge runs through the view, and
    along it the vein weight of the true material field rises to its band's centre."""
    scene = load_scene(default_scene_path())
    light = next(l for l in scene.eval_lights if l.name == "shadow_edge")
    assert light.type == "projector" and light.pattern == "edge"
    spec = scene.camera_for("shadow_edge")
    assert spec is not scene.eval_camera and (spec.width, spec.height) == (160, 128)
    cam = camera_from_spec(spec)
    hit, face, pt, bary, _ = pixel_hits(scene.mesh, cam)
    H, W = cam.height, cam.width
    idx = np.flatnonzero(hit)
    E = np.zeros(H * W)
    E[idx] = irradiance(scene.mesh, pt[idx], interpolated_normals(scene.mesh, face[idx], bary[idx]), light)[0, :, 1]
    lit = (E > 0).reshape(H, W)
    on = hit.reshape(H, W)
    # pixels at the edge: on the object, lit, with an unlit object neighbour to the right or left
    edge = on & lit & ((on & ~lit)[:, list(range(1, W)) + [W - 1]] | (on & ~lit)[:, [0] + list(range(W - 1))])
    assert edge.sum() > 40 and lit[on].mean() > 0.2 and (~lit[on]).mean() > 0.2
    w = np.zeros(H * W)
    w[idx] = scene.material.veins[0].weight(pt[idx])
    w = w.reshape(H, W)
    vein = scene.material.veins[0].strength
    assert w[edge].max() > 0.95 * vein and w[edge].min() < 0.1 * vein  # across the band, centre to outside
    # the edge is near the camera's centre, where its pixel is ~0.3 mm
    rows, cols = np.nonzero(edge)
    assert abs(np.median(cols) - W / 2) < W / 4
    hit_c = pt.reshape(H, W, 3)[H // 2, W // 2 - 1: W // 2 + 1]
    assert 0.2 < np.linalg.norm(hit_c[1] - hit_c[0]) < 0.45
