"""``disco render`` in a scene: occluders that cast shadows on the object (exactly where disco_core's ray
casting says), OpenCV cameras (K, R, t as calibration stores them), and the precomputed environment
transfer against the exact per-direction environment on a full model (local term and atlas)."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from local_pebble import pebble_local

from disco_core.capture.exr import read_rgb
from disco_core.errors import InputError, SchemaError
from disco_core.geometry.frames import intrinsics, look_at
from disco_core.geometry.mesh import make_mesh
from disco_core.geometry.raycast import unoccluded_towards
from disco_core.render.env_transfer import EnvironmentTransfer
from disco_core.render.image import load_camera
from disco_core.render.lightmap import light_map, texel_geometry
from disco_core.render.relight import relight_full
from disco_core.render.render_cli import render_bundle
from disco_core.specs import parse_light_table

KEY = parse_light_table({"name": "key", "type": "point", "position": [70.0, -20.0, 40.0],
                         "intensity": [3000.0, 3000.0, 3000.0]}, "test")
SKY = parse_light_table({"name": "sky", "type": "environment", "radiance": [0.4, 0.45, 0.5],
                         "lobe_direction": [0.3, -0.2, 0.93], "lobe_sharpness": 3.0}, "test")


@pytest.fixture(scope="module")
def pebble(tmp_path_factory):
    return pebble_local(tmp_path_factory)


def blocker(center=(35.0, -10.0, 20.0), size=(4.0, 30.0, 30.0)):
    """A slab between the key light and the pebble: it shadows part of the lit side."""
    box = trimesh.creation.box(extents=size)
    box.apply_translation(center)
    return make_mesh(box.vertices, box.faces, "slab")


def test_an_occluder_shadows_exactly_where_ray_casting_says(pebble):
    model = pebble["model"]
    slab = blocker()
    free = light_map(model, [KEY])
    shadowed = light_map(model, [KEY], occluders=[slab])
    P, Nrm, _ = texel_geometry(model.atlas)
    passes = unoccluded_towards(slab, P, Nrm, KEY.position)  # the occluder alone
    lit = free.E[0].reshape(-1, 3)[free.texels].mean(axis=1) > 0
    assert lit.sum() > 1000 and (lit & ~passes).sum() > 200  # the slab shadows a good part of the lit side
    want = free.E[0].reshape(-1, 3)[free.texels] * passes[:, None]
    got = shadowed.E[0].reshape(-1, 3)[shadowed.texels]
    same = np.all(np.isclose(got, want, rtol=1e-6, atol=0), axis=1)
    assert same.mean() > 0.999, same.mean()
    # the relit object is darker, and only by what the shadow took away
    r0, r1 = relight_full(model, [KEY]), relight_full(model, [KEY], occluders=[slab])
    assert r1.global_vertex.sum() < 0.9 * r0.global_vertex.sum()
    assert np.all(r1.global_vertex <= r0.global_vertex + 1e-6 * r0.global_vertex.max())


def test_disco_render_takes_occluders(pebble, tmp_path):
    d = pebble["dir"]
    (tmp_path / "key.toml").write_text('[[lights]]\nname = "key"\ntype = "point"\nposition = [70.0, -20.0, 40.0]\n'
                                       'intensity = [3000.0, 3000.0, 3000.0]\n')
    (tmp_path / "view.toml").write_text('[camera]\nposition = [60.0, -40.0, 30.0]\ntarget = [0.0, 0.0, 0.0]\n'
                                        'width = 40\nheight = 32\nfov_x_deg = 30.0\n')
    trimesh.creation.box(extents=(4.0, 30.0, 30.0)).apply_translation((35.0, -10.0, 20.0)).export(tmp_path / "slab.ply")
    s0 = render_bundle(d / "pebble.disco", [tmp_path / "key.toml"], tmp_path / "view.toml", tmp_path / "free.exr")
    s1 = render_bundle(d / "pebble.disco", [tmp_path / "key.toml"], tmp_path / "view.toml", tmp_path / "shadow.exr",
                       occluder_paths=[tmp_path / "slab.ply"])
    assert s0["occluders"] == 0 and s1["occluders"] == 1 and s0["object_pixels"] == s1["object_pixels"]
    a, b = read_rgb(tmp_path / "free.exr"), read_rgb(tmp_path / "shadow.exr")
    assert b.sum() < 0.9 * a.sum() and np.all(np.isfinite(b))
    with pytest.raises(Exception, match="not found"):
        render_bundle(d / "pebble.disco", [tmp_path / "key.toml"], tmp_path / "view.toml", tmp_path / "x.exr",
                      occluder_paths=[tmp_path / "missing.ply"])


def test_environment_transfer_matches_the_exact_sky_on_a_full_model(pebble):
    model = pebble["model"]
    T = EnvironmentTransfer.build(model, order=8)
    assert EnvironmentTransfer.build(model, order=8) is T  # cached with the model
    exact = relight_full(model, [SKY])
    fast = relight_full(model, [SKY], env_transfer=T)
    for a, b in ((exact.global_vertex, fast.global_vertex), (exact.local_texels, fast.local_texels)):
        a, b = np.asarray(a, float), np.asarray(b, float)
        assert np.sqrt(np.mean((a - b) ** 2)) < 0.01 * np.sqrt(np.mean(a ** 2))
    # a transfer built without the occluder does not serve a render with one
    with pytest.raises(InputError, match="other occluders"):
        light_map(model, [SKY], env_transfer=T, occluders=[blocker()])
    slab = blocker(center=(0.0, 0.0, 25.0), size=(40.0, 40.0, 2.0))  # a roof over the pebble
    Tr = EnvironmentTransfer.build(model, order=8, occluders=[slab])
    roofed = relight_full(model, [SKY], env_transfer=Tr, occluders=[slab])
    roofed_exact = relight_full(model, [SKY], occluders=[slab])
    assert roofed.global_vertex.sum() < 0.8 * fast.global_vertex.sum()
    a, b = np.asarray(roofed_exact.global_vertex, float), np.asarray(roofed.global_vertex, float)
    assert np.sqrt(np.mean((a - b) ** 2)) < 0.02 * np.sqrt(np.mean(a ** 2))


def _camera_files(tmp_path, cx_shift=0.0):
    pos, tgt, w, h, fov = np.array([60.0, -40.0, 30.0]), np.zeros(3), 40, 32, 30.0
    (tmp_path / "look.toml").write_text(f"[camera]\nposition = {pos.tolist()}\ntarget = {tgt.tolist()}\n"
                                        f"width = {w}\nheight = {h}\nfov_x_deg = {fov}\n")
    K = intrinsics(w, h, fov)
    K[0, 2] += cx_shift
    R, t = look_at(pos, tgt)
    (tmp_path / "cv.toml").write_text(f"[camera]\nK = {K.tolist()}\nR = {R.tolist()}\nt = {t.tolist()}\n"
                                      f"width = {w}\nheight = {h}\n")
    return tmp_path / "look.toml", tmp_path / "cv.toml"


def test_an_opencv_camera_renders_as_its_look_at_twin(pebble, tmp_path):
    look, cv = _camera_files(tmp_path)
    a, b = load_camera(look), load_camera(cv)
    np.testing.assert_array_equal(a.K, b.K)
    np.testing.assert_allclose(b.R, a.R, atol=1e-12)
    d = pebble["dir"]
    (tmp_path / "sky.toml").write_text('[[lights]]\nname = "sky"\ntype = "environment"\nradiance = [0.4, 0.4, 0.4]\n')
    render_bundle(d / "pebble.disco", [tmp_path / "sky.toml"], look, tmp_path / "look.exr", terms="global")
    render_bundle(d / "pebble.disco", [tmp_path / "sky.toml"], cv, tmp_path / "cv.exr", terms="global")
    np.testing.assert_allclose(read_rgb(tmp_path / "cv.exr"), read_rgb(tmp_path / "look.exr"), rtol=1e-3, atol=1e-6)
    # the principal point moved 6 pixels right moves the image 6 pixels right
    look, cv = _camera_files(tmp_path, cx_shift=6.0)
    render_bundle(d / "pebble.disco", [tmp_path / "sky.toml"], cv, tmp_path / "shift.exr", terms="global")
    base, shifted = read_rgb(tmp_path / "look.exr"), read_rgb(tmp_path / "shift.exr")
    np.testing.assert_allclose(shifted[:, 6:], base[:, :-6], rtol=1e-3, atol=1e-6)


@pytest.mark.parametrize("edit, match", [
    ("K = [[0.0, 0.0, 20.0], [0.0, 50.0, 16.0], [0.0, 0.0, 1.0]]", "not an intrinsic matrix"),
    ("R = [[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 1.0]]", "not a rotation"),
    ("t = [0.0, 0.0]", "shape"),
    ("fov_x_deg = 30.0", "unknown key 'fov_x_deg'"),
    ("width = 64.5", "whole number"),
])
def test_bad_opencv_cameras_are_named(tmp_path, edit, match):
    _, cv = _camera_files(tmp_path)
    key = edit.split(" =")[0]
    lines = [l for l in cv.read_text().splitlines() if not l.startswith(key + " ")] + [edit]
    cv.write_text("\n".join(lines) + "\n")
    with pytest.raises(SchemaError, match=match) as e:
        load_camera(cv)
    assert str(cv) in str(e.value)
