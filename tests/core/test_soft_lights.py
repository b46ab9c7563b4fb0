"""Soft lights: area lights (rectangle, disk), point and spot lights with a radius and suns with an angle —
their irradiance against closed forms, their penumbrae, their light files, the conversion to and from
Blender lights, and the simulated scenes that refuse them (the truths know ideal lights only)."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from disco_core.errors import SchemaError
from disco_core.geometry.blender_frames import TurntableFrame
from disco_core.geometry.mesh import make_mesh
from disco_core.geometry.occluders import occluder_mesh
from disco_core.render.blender_lights import blender_light, light_spec
from disco_core.render.lights import irradiance, light_samples
from disco_core.specs import parse_light_table

PLANE = make_mesh(np.array([[-200, -200, 0], [200, -200, 0], [200, 200, 0], [-200, 200, 0.0]]),
                  np.array([[0, 1, 2], [0, 2, 3]]), "plane")
UP = np.array([0.0, 0.0, 1.0])


def grid(n=41, half=60.0):
    g = np.linspace(-half, half, n)
    X, Y = np.meshgrid(g, g)
    p = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)
    return p, np.tile(UP, (len(p), 1))


def slab(center=(0.0, 0.0, 50.0), size=(30.0, 30.0, 2.0)):
    b = trimesh.creation.box(extents=size)
    b.apply_translation(center)
    return occluder_mesh(b.vertices, b.faces, "slab")


def light(**kw):
    return parse_light_table({"name": "l", **kw}, "test")


def test_light_samples_are_spread_and_inside():
    d, q = light_samples("disk", 64), light_samples("rectangle", 32, aspect=2.5)
    assert np.all(np.hypot(*d.T) <= 1.0) and np.all(np.abs(q) < 0.5)
    assert abs(d.mean(axis=0)).max() < 0.05 and abs(q.mean(axis=0)).max() < 1e-12  # the grid is symmetric
    assert len(q) == 36 and len(np.unique(q[:, 0])) == 9  # 9 x 4 cells for a 2.5 : 1 rectangle


def test_a_small_area_light_is_a_lambertian_point():
    p, n = grid()
    area = light(type="area", position=[10.0, -5.0, 120.0], direction=[0.2, 0.1, -0.97], size_mm=0.5,
                 intensity=[900.0, 900.0, 900.0])
    E = irradiance(PLANE, p, n, [area])[0][:, 0]
    w = area.position[None] - p
    d = np.linalg.norm(w, axis=1)
    want = 900.0 * np.clip((-w / d[:, None]) @ area.direction, 0, 1) * (w[:, 2] / d) / d ** 2
    np.testing.assert_allclose(E, want, rtol=1e-3)  # the 32 samples spread over 0.5 mm


def test_a_large_area_light_matches_its_integral():
    """A 100 x 40 mm rectangle facing the plane from 80 mm: the 32-sample sum against a fine quadrature."""
    p, n = grid(9, 40.0)
    area = light(type="area", position=[0.0, 0.0, 80.0], direction=[0.0, 0.0, -1.0], shape="rectangle",
                 size_mm=100.0, size_y_mm=40.0, intensity=[1000.0, 1000.0, 1000.0])
    E = irradiance(PLANE, p, n, [area])[0][:, 0]
    u = (np.arange(400) + 0.5) / 400 - 0.5
    qx, qy = np.meshgrid(u * 100.0, u * 40.0)  # right = d x up(+Y) = -X: the rectangle is symmetric anyway
    q = np.stack([qx.ravel(), qy.ravel(), np.full(qx.size, 80.0)], 1)
    w = q[None] - p[:, None]
    d2 = (w ** 2).sum(-1)
    cos = w[..., 2] / np.sqrt(d2)
    want = (1000.0 / len(q)) * (cos * cos / d2).sum(1)
    np.testing.assert_allclose(E, want, rtol=0.02)


@pytest.mark.parametrize("kind", ["point", "spot"])
def test_a_sphere_light_lights_as_its_centre_and_casts_a_penumbra(kind):
    p, n = grid()
    extra = {"target": [0.0, 0.0, 0.0], "cone_deg": 60.0} if kind == "spot" else {}
    hard = light(type=kind, position=[0.0, 0.0, 150.0], intensity=[3000.0] * 3, **extra)
    soft = light(type=kind, position=[0.0, 0.0, 150.0], intensity=[3000.0] * 3, radius_mm=20.0, **extra)
    np.testing.assert_array_equal(irradiance(PLANE, p, n, [soft])[0], irradiance(PLANE, p, n, [hard])[0])
    occ = [slab()]
    Eh, Es = (irradiance(PLANE, p, n, [l], occluders=occ)[0][:, 0] for l in (hard, soft))
    free = irradiance(PLANE, p, n, [hard])[0][:, 0]
    fh, fs = Eh / free, Es / free
    assert set(np.unique(fh.round(9))) <= {0.0, 1.0}  # an ideal light: lit or not
    pen = (fs > 0.02) & (fs < 0.98)
    assert pen.sum() > 40 and (fh == 0).sum() > (fs < 0.02).sum()  # a penumbra eats into the umbra
    assert np.all(np.isclose(fs * 32, np.round(fs * 32), atol=1e-6))  # steps of the 32 light samples


def test_a_sun_with_an_angle_casts_a_penumbra():
    p, n = grid()
    hard = light(type="directional", direction=[0.1, 0.0, -1.0], irradiance=[1.0, 1.0, 1.0])
    soft = light(type="directional", direction=[0.1, 0.0, -1.0], irradiance=[1.0, 1.0, 1.0], angle_deg=10.0)
    occ = [slab()]
    Eh, Es = (irradiance(PLANE, p, n, [l], occluders=occ)[0][:, 0] for l in (hard, soft))
    assert ((Es > 0.02) & (Es < 0.98 * Es.max())).sum() > ((Eh > 0.02) & (Eh < 0.98 * Eh.max())).sum() + 30
    np.testing.assert_allclose(Es.max(), Eh.max(), rtol=1e-12)


@pytest.mark.parametrize("table, match", [
    ({"type": "area", "position": [0, 0, 100.0], "size_mm": 10.0}, "exactly one of 'direction' and 'target'"),
    ({"type": "area", "position": [0, 0, 100.0], "direction": [0, 0, -1.0]}, "size_mm"),
    ({"type": "area", "position": [0, 0, 100.0], "direction": [0, 0, -1.0], "size_mm": 10.0, "shape": "star"},
     "shape"),
    ({"type": "area", "position": [0, 0, 100.0], "direction": [0, 0, -1.0], "size_mm": 10.0, "up": [0, 0, 1.0]},
     "parallel"),
    ({"type": "point", "position": [0, 0, 100.0], "radius_mm": -1.0}, "radius_mm"),
    ({"type": "directional", "direction": [0, 0, -1.0], "angle_deg": 120.0}, "angle_deg"),
])
def test_bad_soft_lights_are_named(table, match):
    with pytest.raises(SchemaError, match=match):
        parse_light_table({"name": "l", **table}, "lights.toml")


def test_soft_lights_go_to_blender_and_back():
    frame = TurntableFrame(np.array([[0.0, -1, 0, 0.2], [1, 0, 0, 0.1], [0, 0, 1, 0], [0, 0, 0, 1]]), 1000.0)
    lights = [light(type="area", position=[10.0, -5.0, 120.0], direction=[0.2, 0.1, -0.97], shape="rectangle",
                    size_mm=60.0, size_y_mm=25.0, up=[0.0, 1.0, 0.0], intensity=[900.0, 800.0, 700.0]),
              light(type="area", position=[0.0, 40.0, 90.0], target=[0.0, 0.0, 0.0], shape="disk", size_mm=30.0,
                    size_y_mm=20.0, intensity=[100.0, 100.0, 100.0]),
              light(type="point", position=[5.0, 5.0, 80.0], radius_mm=12.0, intensity=[50.0, 50.0, 50.0]),
              light(type="directional", direction=[0.3, 0.0, -0.95], angle_deg=3.0, irradiance=[1.0, 1.0, 1.0])]
    for l in lights:
        back = light_spec(blender_light(l, frame), frame)
        assert back.type == l.type
        np.testing.assert_allclose(back.color, l.color, rtol=1e-9)
        for k in ("radius_mm", "angle_deg", "size_mm", "size_y_mm"):
            assert getattr(back, k) == pytest.approx(getattr(l, k), rel=1e-9, abs=1e-12), k
        if l.type == "area":
            assert back.shape == l.shape
            np.testing.assert_allclose(back.direction, l.direction, atol=1e-9)
            p, n = grid(7)
            np.testing.assert_allclose(irradiance(PLANE, p, n, [back])[0], irradiance(PLANE, p, n, [l])[0],
                                       rtol=1e-7, atol=1e-14)


def test_a_simulated_scene_refuses_soft_lights(tmp_path):
    from importlib.resources import files

    from disco_core.simulate.scene import load_scene

    text = (files("disco_core.data") / "demo_scene.toml").read_text()
    text = text.replace('path = "spot.ply"', f'path = "{files("disco_core.data") / "spot.ply"}"')
    text += '\n[[evaluate.lights]]\nname = "softbox"\ntype = "area"\nposition = [0.0, -150.0, 100.0]\n' \
            'target = [0.0, 0.0, 30.0]\nsize_mm = 80.0\nintensity = [1000.0, 1000.0, 1000.0]\n'
    (tmp_path / "scene.toml").write_text(text)
    with pytest.raises(SchemaError, match="ideal lights only"):
        load_scene(tmp_path / "scene.toml")
