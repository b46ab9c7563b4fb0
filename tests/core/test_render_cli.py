"""``disco render`` end to end on a tiny bundle with the true F: files, pixel values, the ground truth,
error messages that name the file, and the shipped example light and camera on the demo cow."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from disco_core.capture.exr import read_rgb
from disco_core.cli import main
from disco_core.errors import InputError, SchemaError
from disco_core.geometry.mesh import make_mesh
from disco_core.model.bundle import Model, load_bundle, write_bundle
from disco_core.optics.dipole import Material
from disco_core.render.image import load_camera, pixel_hits, render_model_image
from disco_core.render.lights import irradiance
from disco_core.render.relight import relight_vertices
from disco_core.render.render_cli import render_bundle
from disco_core.simulate.material_field import MaterialField
from disco_core.simulate.scene import default_scene_path, load_scene
from disco_core.simulate.truth_render import truth_image
from disco_core.simulate.truth_throughput import truth_F
from disco_core.specs import load_lights, parse_camera_table

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"

SPOT = """
[[lights]]
name = "spot"
type = "spot"
position = [-50.0, -40.0, 25.0]
target = [0.0, 0.0, 0.0]
intensity = [3000.0, 2500.0, 2000.0]
cone_deg = 14.0
blend = 0.3
"""
SUN = """
name = "sun"
type = "directional"
direction = [0.4, 0.5, -0.77]
irradiance = [0.5, 0.6, 0.7]
"""
CAMERA = """
[camera]
position = [-50.0, -55.0, 25.0]
target = [0.0, 0.0, 0.0]
width = 40
height = 36
fov_x_deg = 32.0
"""


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """A 162-vertex marble ball with its true F as float32 and float16 bundles, light and camera files."""
    d = tmp_path_factory.mktemp("render")
    tm = trimesh.creation.icosphere(2, radius=12.0)
    mesh = make_mesh(tm.vertices, tm.faces, "ball")
    field = MaterialField(Material.named("marble", 1.3), eta=1.3)
    N = mesh.n_vertices
    F = truth_F(mesh, field, np.arange(N)).astype(np.float32)
    model = Model(mesh, F, np.ones((N, N), bool), np.ones(N, bool), np.ones(N, np.float32), 1.3)
    paths = {dt: write_bundle(d / f"ball_{dt}.disco", model, dt) for dt in ("float32", "float16")}
    (d / "spot.toml").write_text(SPOT)
    (d / "sun.toml").write_text(SUN)
    (d / "view.toml").write_text(CAMERA)
    return d, paths, mesh, field


def run(d, bundle, *extra, out="relit.exr", lights=("spot.toml", "sun.toml"), camera="view.toml"):
    argv = ["render", str(bundle)]
    for l in lights:
        argv += ["--light", str(d / l)]
    return main(argv + ["--camera", str(d / camera), "--out", str(d / out), *extra])


@pytest.mark.parametrize("f_dtype", ["float32", "float16"])
def test_render_writes_the_relit_image_of_all_lights(setup, f_dtype, capsys):
    d, paths, _, _ = setup
    out = f"relit_{f_dtype}.exr"
    assert run(d, paths[f_dtype], out=out) == 0
    assert '"object_pixels"' in capsys.readouterr().out  # the stats as JSON
    exr, png = d / out, (d / out).with_suffix(".png")
    assert exr.is_file() and png.read_bytes()[:4] == b"\x89PNG"
    img = read_rgb(exr)
    model = load_bundle(paths[f_dtype])
    lights = load_lights(d / "spot.toml") + load_lights(d / "sun.toml")
    cam = load_camera(d / "view.toml")
    expected, mask = render_model_image(model, relight_vertices(model, lights).astype(np.float64).sum(axis=0), cam)
    assert img.shape == (36, 40, 3) and mask.sum() > 300
    np.testing.assert_allclose(img, expected, rtol=1e-5, atol=1e-5 * float(expected.max()))
    # both lights are in the image: it is the sum of the two single-light renders
    singles = [render_model_image(model, relight_vertices(model, [l])[0], cam)[0] for l in lights]
    np.testing.assert_allclose(img, singles[0] + singles[1], rtol=1e-4, atol=1e-5 * float(expected.max()))
    assert singles[0][mask].max() > 0 and singles[1][mask].max() > 0


def test_render_matches_the_ground_truth(setup):
    """A model holding the true F renders what the ground-truth renderer sees (the floor measured in
    test_evaluate: ~5 % RMS on this 162-vertex ball)."""
    d, paths, mesh, field = setup
    stats = render_bundle(paths["float32"], [d / "spot.toml", d / "sun.toml"], d / "view.toml", d / "gt.exr")
    assert stats["pixels"] == 40 * 36 and stats["lights"] == 2 and stats["seconds"] > 0
    img = read_rgb(d / "gt.exr")
    lights = load_lights(d / "spot.toml") + load_lights(d / "sun.toml")
    truth, mask = truth_image(mesh, field, lights, load_camera(d / "view.toml"), n_samples=6000)
    t = truth.sum(axis=0)[mask]
    rel = np.sqrt(np.mean((img[mask] - t) ** 2)) / np.sqrt(np.mean(t**2))
    assert rel < 0.1, rel
    assert stats["object_pixels"] == int(mask.sum())


def test_bad_files_exit_2_naming_the_file(setup, capsys):
    d, paths, _, _ = setup
    (d / "bad.toml").write_text("[[lights]]\nname = 'x'\ntype = 'laser'\nposition = [1, 2, 3]\n")
    assert run(d, paths["float32"], lights=("spot.toml", "bad.toml")) == 2
    err = capsys.readouterr().err
    assert str(d / "bad.toml") in err and "laser" in err
    # a light inside the ball is refused, and the message names its file
    (d / "inside.toml").write_text("name = 'in'\ntype = 'point'\nposition = [0.0, 0.0, 0.0]\n")
    assert run(d, paths["float32"], lights=("inside.toml",)) == 2
    err = capsys.readouterr().err
    assert str(d / "inside.toml") in err and "inside the object" in err
    (d / "nocam.toml").write_text("[camera]\nposition = [50.0, 0.0, 0.0]\nwidth = 16\nheight = 16\nfov_x_deg = 30\n")
    assert run(d, paths["float32"], camera="nocam.toml") == 2
    err = capsys.readouterr().err
    assert str(d / "nocam.toml") in err and "camera.target" in err
    (d / "away.toml").write_text("[camera]\nposition = [50.0, 0.0, 0.0]\ntarget = [100.0, 0.0, 0.0]\n"
                                 "width = 16\nheight = 16\nfov_x_deg = 30\n")
    assert run(d, paths["float32"], camera="away.toml") == 2
    assert "sees none of the object" in capsys.readouterr().err
    (d / "incam.toml").write_text("[camera]\nposition = [1.0, 0.0, 0.0]\ntarget = [5.0, 0.0, 0.0]\n"
                                  "width = 16\nheight = 16\nfov_x_deg = 30\n")
    assert run(d, paths["float32"], camera="incam.toml") == 2  # inside the ball: it would render the interior
    err = capsys.readouterr().err
    assert str(d / "incam.toml") in err and "camera at" in err and "inside the object" in err
    assert run(d, d / "missing.disco") == 2
    assert "missing.disco" in capsys.readouterr().err
    assert not (d / "relit.exr").exists()


def test_terms_and_output_name(setup, capsys):
    d, paths, _, _ = setup
    assert run(d, paths["float32"], "--terms", "local") == 2
    assert "not in this model" in capsys.readouterr().err
    with pytest.raises(InputError, match="OpenEXR"):
        render_bundle(paths["float32"], [d / "spot.toml"], d / "view.toml", d / "relit.png")


def test_parse_camera_table_names_file_and_key():
    spec = parse_camera_table({"position": [1.0, 2, 3], "target": [0, 0, 0], "width": 32, "height": 24,
                               "fov_x_deg": 40}, "view.toml")
    assert (spec.width, spec.height, spec.fov_x_deg) == (32, 24, 40.0) and spec.position.tolist() == [1, 2, 3]
    with pytest.raises(SchemaError, match=r"view.toml.*camera.width"):
        parse_camera_table({"position": [1.0, 2, 3], "target": [0, 0, 0], "height": 24, "fov_x_deg": 40}, "view.toml")
    with pytest.raises(SchemaError, match=r"view.toml.*fov_x_deg"):
        parse_camera_table({"position": [1.0, 2, 3], "target": [0, 0, 0], "width": 32, "height": 24,
                            "fov_x_deg": 400}, "view.toml")


def test_examples_light_and_frame_the_demo_cow():
    mesh = load_scene(default_scene_path()).mesh
    cam = load_camera(EXAMPLES / "view.toml")
    hit = pixel_hits(mesh, cam)[0].reshape(cam.height, cam.width)
    assert 0.1 < hit.mean() < 0.6 and not hit[0].any() and not hit[-1].any()  # the whole cow, framed
    lights = load_lights(EXAMPLES / "spot.toml")
    assert [l.type for l in lights] == ["spot"]
    E = irradiance(mesh, mesh.vertices, mesh.vertex_normals, lights)
    assert 0.1 < np.mean(E[0, :, 0] > 0) < 0.9  # lights part of the cow, from outside
