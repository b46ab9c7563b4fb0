"""Image environments (an equirectangular HDRI): the mapping, the cells' energy, light files and their
errors, the per-direction integration against every pixel as its own directional light (the brute-force
sum), and the precomputed spherical-harmonic transfer (rotation exact, error against the exact path)."""
from __future__ import annotations

import numpy as np
import pytest

from disco_core.capture.exr import write_rgb
from disco_core.constants import RAY_OFFSET_MM
from disco_core.errors import InputError, SchemaError
from disco_core.geometry.mesh import load_mesh
from disco_core.geometry.raycast import any_hit
from disco_core.render.lights import entering_light, fibonacci_directions
from disco_core.render.sh import rotate_z, sh_basis
from disco_core.specs import check_lights, environment_cells, load_lights, parse_light_table
from disco_core.specs.environment_map import equirect_uv, image_radiance, pixel_directions, rotation_z

H, W = 64, 128


def sky_image(sun=(0.5, -0.3, 0.6), sun_deg=4.0, sun_value=60.0):
    """A sky gradient, a dark ground and a small bright sun: ``(H, W, 3) float32``, top row first."""
    w, _ = pixel_directions(H, W)
    sky = np.where(w[:, 2] > 0, 0.2 + 0.3 * w[:, 2], 0.05)[:, None] * np.array([0.6, 0.8, 1.0])
    s = np.asarray(sun, float) / np.linalg.norm(sun)
    sky = sky + (w @ s > np.cos(np.radians(sun_deg)))[:, None] * sun_value
    return sky.reshape(H, W, 3).astype(np.float32)


@pytest.fixture(scope="module")
def sky(tmp_path_factory):
    p = tmp_path_factory.mktemp("env") / "sky.exr"
    img = sky_image()
    write_rgb(p, img, storage="float")
    return p, img


@pytest.fixture(scope="module")
def cow():
    from importlib.resources import files

    return load_mesh(files("disco_core.data") / "spot.ply", unit="m", up="y", center=True, target_size_mm=60.0)


def test_mapping_is_cycles_equirectangular():
    # measured on a Cycles render of a gradient world (docs/rendering.md): +X looks at the centre column,
    # +Y at u = 0.25, -Y at u = 0.75, the zenith at the top row
    u, v = equirect_uv(np.array([[1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0], [0, 0, 1.0], [0.7071, 0, 0.7071]]))
    np.testing.assert_allclose(u[:3], [0.5, 0.25, 0.75], atol=1e-12)
    np.testing.assert_allclose(v, [0.5, 0.5, 0.5, 1.0, 0.75], atol=1e-4)
    w, om = pixel_directions(H, W)
    assert abs(om.sum() - 4 * np.pi) < 1e-9 and np.all(om > 0)
    assert w.reshape(H, W, 3)[0, :, 2].min() > 0.99  # file row 0 is the zenith
    # a pixel's own direction reads back its own value; the rotation turns the lookup about +Z
    img = np.random.default_rng(1).random((H, W, 3)).astype(np.float32)
    np.testing.assert_allclose(image_radiance(img, w), img.reshape(-1, 3), rtol=1e-5)
    np.testing.assert_allclose(image_radiance(img, w @ rotation_z(30.0), 30.0), img.reshape(-1, 3), rtol=1e-5)


def test_cells_keep_the_energy_and_put_a_sun_where_it_is():
    img = sky_image(sun_deg=3.0)
    dirs = fibonacci_directions(512)
    w, om = pixel_directions(H, W)
    total = (img.reshape(-1, 3) * om[:, None]).sum(axis=0)
    for rot in (0.0, 75.0):
        from disco_core.specs.environment_map import cell_integrals

        power, cen = cell_integrals(img, dirs, rot)
        np.testing.assert_allclose(power.sum(axis=0), total, rtol=1e-9)
        np.testing.assert_allclose(np.linalg.norm(cen, axis=1), 1.0, atol=1e-9)
        sun = np.array([0.5, -0.3, 0.6]) / np.linalg.norm([0.5, -0.3, 0.6])
        sun_world = rotation_z(rot).T @ sun  # L(w) = img(Rz w)
        k = np.argmax(power.sum(axis=1))
        assert np.degrees(np.arccos(np.clip(cen[k] @ sun_world, -1, 1))) < 2.0  # the cell centre is ~6 deg off
        assert np.degrees(np.arccos(np.clip(dirs[k] @ sun_world, -1, 1))) < 8.0


def test_light_file_reads_an_image_relative_to_itself(tmp_path, sky):
    path, img = sky
    (tmp_path / "hdri").mkdir()
    write_rgb(tmp_path / "hdri" / "sky.exr", img, storage="float")
    f = tmp_path / "world.toml"
    f.write_text('[[lights]]\nname = "world"\ntype = "environment"\nimage = "hdri/sky.exr"\nstrength = 2.0\n'
                 'rotation_deg = 30.0\nradiance = [1.0, 0.5, 0.25]\n')
    (l,) = load_lights(f)
    assert l.image == str(tmp_path / "hdri" / "sky.exr") and l.strength == 2.0 and l.rotation_deg == 30.0
    power, _ = environment_cells(l, fibonacci_directions(256))
    w, om = pixel_directions(H, W)
    np.testing.assert_allclose(power.sum(axis=0), (img.reshape(-1, 3) * om[:, None]).sum(0) * [2.0, 1.0, 0.5],
                               rtol=1e-6)


@pytest.mark.parametrize("table, match", [
    ({"image": "nope.exr"}, "not found"),
    ({"image": "sky.png"}, "neither .exr nor .hdr"),
    ({"image": "sky.exr", "lobe_sharpness": 3.0}, "has no lobe"),
    ({"image": "sky.exr", "strength": -1.0}, "strength"),
    ({"image": "sky.exr", "zoom": 2.0}, "zoom"),
])
def test_bad_image_environments_are_named(tmp_path, sky, table, match):
    write_rgb(tmp_path / "sky.exr", sky[1], storage="float")
    (tmp_path / "sky.png").write_bytes(b"")
    with pytest.raises(SchemaError, match=match):
        parse_light_table({"name": "w", "type": "environment", **table}, "world.toml", tmp_path)


@pytest.mark.parametrize("bad", ["nan", "negative"])
def test_a_corrupt_image_is_refused_naming_the_file(tmp_path, cow, sky, bad):
    img = sky[1].copy()
    img[3, 7, 1] = np.nan if bad == "nan" else -1.0
    p = tmp_path / "sky.exr"
    if bad == "nan":  # our writer refuses NaN: write it as another program would
        import OpenEXR

        chans = {c: np.ascontiguousarray(img[..., i]) for i, c in enumerate("RGB")}
        with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, chans) as f:
            f.write(str(p))
    else:
        write_rgb(p, img, storage="float")
    l = parse_light_table({"name": "w", "type": "environment", "image": "sky.exr"}, "world.toml", tmp_path)
    with pytest.raises(InputError, match="negative, NaN or Inf") as e:
        check_lights(cow, [l])
    assert str(p) in str(e.value) and "row 3, column 7" in str(e.value)


def brute_force_entering(mesh, img, rot, fresnel_eta=None):
    """Every pixel of the image a directional light of its solid angle, with self-shadowing: the exact
    integral of the piecewise-constant image (no Fresnel)."""
    w, om = pixel_directions(*img.shape[:2])
    wd = w @ rotation_z(rot)
    p, n = mesh.vertices, mesh.vertex_normals
    c = np.clip(n @ wd.T, 0.0, None)
    i, k = np.nonzero(c > 0)
    blocked = any_hit(mesh, p[i] + n[i] * RAY_OFFSET_MM * 10 + wd[k] * RAY_OFFSET_MM, wd[k])
    c[i[blocked], k[blocked]] = 0.0
    return c @ (np.asarray(img, np.float64).reshape(-1, 3) * om[:, None])


@pytest.mark.parametrize("rot", [0.0, 40.0])
def test_image_sky_matches_every_pixel_as_a_directional_light(cow, sky, rot):
    path, img = sky
    l = parse_light_table({"name": "w", "type": "environment", "image": str(path), "rotation_deg": rot}, "t")
    got = entering_light(cow, cow.vertices, cow.vertex_normals, [l], 1.33, fresnel=False)[0]
    want = brute_force_entering(cow, img, rot)
    rel = np.sqrt(np.mean((got - want) ** 2)) / np.sqrt(np.mean(want ** 2))
    assert rel < 0.01, rel  # measured 0.4 % (2048 cells); 1.1 % with 1024
    np.testing.assert_allclose(got.mean(axis=0), want.mean(axis=0), rtol=0.003)


def test_sh_basis_is_orthonormal_and_rotates_exactly():
    d = fibonacci_directions(20000)
    Y = sh_basis(d, 6)
    G = Y.T @ Y * 4 * np.pi / len(d)
    assert np.abs(G - np.eye(len(G))).max() < 1e-4
    a = np.array([0.6, 0.3, 0.74]) / np.linalg.norm([0.6, 0.3, 0.74])
    c = Y.T @ np.exp(3 * (d @ a)) * 4 * np.pi / len(d)
    c_rot = Y.T @ np.exp(3 * ((d @ rotation_z(35.0)) @ a)) * 4 * np.pi / len(d)  # f(Rz^T w)
    np.testing.assert_allclose(rotate_z(c, 35.0), c_rot, atol=2e-4 * np.abs(c).max())


def test_transfer_of_a_rotated_image_equals_the_image_rotated(sky):
    from disco_core.render.env_transfer import environment_coefficients

    path, img = sky
    l0 = parse_light_table({"name": "w", "type": "environment", "image": str(path), "rotation_deg": 0.0}, "t")
    l1 = parse_light_table({"name": "w", "type": "environment", "image": str(path), "rotation_deg": 90.0}, "t")
    c0, c1 = environment_coefficients(l0, 6), environment_coefficients(l1, 6)
    # a quarter turn of the equirectangular image is a shift by W/4 columns: L1(w) = img(Rz(90) w)
    lr = parse_light_table({"name": "w", "type": "environment", "image": str(path)}, "t")
    lr._cache["env_image"] = np.roll(img, W // 4, axis=1)  # world +X sees the image at +Y (u = 0.25)
    np.testing.assert_allclose(c1, environment_coefficients(lr, 6), atol=1e-6 * np.abs(c0).max())
    assert not np.allclose(c0, c1, atol=1e-3 * np.abs(c0).max())


def test_transfer_matches_the_exact_integration_for_a_smooth_sky(cow):
    from disco_core.render.env_transfer import environment_coefficients, transfer_at

    l = parse_light_table({"name": "sky", "type": "environment", "radiance": [0.5, 0.6, 0.7],
                           "lobe_direction": [-0.3, -0.5, 0.81], "lobe_sharpness": 3.0}, "t")
    T = transfer_at(cow, cow.vertices, cow.vertex_normals, 1.33, order=8)
    got = T @ environment_coefficients(l, 8)
    want = entering_light(cow, cow.vertices, cow.vertex_normals, [l], 1.33)[0]
    rel = np.sqrt(np.mean((got - want) ** 2)) / np.sqrt(np.mean(want ** 2))
    assert rel < 0.03, rel
    np.testing.assert_allclose(got.mean(axis=0), want.mean(axis=0), rtol=0.01)
