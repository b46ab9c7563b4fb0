"""Blender lights <-> disco lights: known placements, units, cones and slides, and round trips (the
Blender tests check the same conventions against Cycles renders)."""
from __future__ import annotations

import numpy as np
import pytest

from disco_core.errors import InputError
from disco_core.geometry.blender_frames import TurntableFrame
from disco_core.render.blender_lights import (BlenderLight, blender_light, fov_from_mapping, light_spec, model_frame,
                                              projector_spot_size, radiance_scale, slide_mapping)
from disco_core.specs.emission import spot_falloff
from disco_core.specs.lights import LightSpec
from disco_core.specs.projector import projector_transmission, slide_aspect


def rot_x(deg):
    a = np.radians(deg)
    m = np.eye(4)
    m[1:3, 1:3] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return m


def placed(m, loc):
    m = m.copy()
    m[:3, 3] = loc
    return m


def test_a_light_turned_about_x_shines_along_plus_y_in_millimetres():
    frame = TurntableFrame.identity(1000.0)  # metres
    bl = BlenderLight("s", "SPOT", placed(rot_x(90.0), [0.1, 0.2, 0.3]), np.array([1.0, 0.5, 0.25]), 100.0,
                      np.radians(40.0), 0.2)
    s = light_spec(bl, frame)
    assert s.type == "spot"
    np.testing.assert_allclose(s.position, [100.0, 200.0, 300.0], atol=1e-9)
    axis = (s.target - s.position) / np.linalg.norm(s.target - s.position)
    np.testing.assert_allclose(axis, [0.0, 1.0, 0.0], atol=1e-12)
    assert s.cone_deg == pytest.approx(20.0) and s.blend == pytest.approx(0.2)
    # 100 W -> 1000 * 100 / (4 pi) mW/sr, times the colour
    np.testing.assert_allclose(s.color, 1e5 / (4 * np.pi) * np.array([1.0, 0.5, 0.25]))


def test_units_follow_the_scene_scale():
    # the same point light 1 unit above a surface: disco's irradiance times radiance_scale / pi x ... is
    # what Cycles gives per Blender unit squared (P / (4 pi d^2)), in metres, millimetres or inches
    for k in (1000.0, 1.0, 25.4):
        frame = TurntableFrame.identity(k)
        s = light_spec(BlenderLight("p", "POINT", placed(np.eye(4), [0, 0, 2.0]), np.ones(3), 50.0), frame)
        E_disco = s.color[0] / (2.0 * k) ** 2  # mW/mm^2 at 2 units
        E_cycles = 50.0 / (4 * np.pi * 2.0**2)  # "W" per unit^2
        assert E_disco * radiance_scale(k) == pytest.approx(E_cycles, rel=1e-12)
        sun = light_spec(BlenderLight("s", "SUN", rot_x(30.0), np.ones(3), 3.0), frame)
        assert sun.color[0] * radiance_scale(k) == pytest.approx(3.0, rel=1e-12)
        np.testing.assert_allclose(sun.direction, [0.0, np.sin(np.radians(30)), -np.cos(np.radians(30))], atol=1e-12)
    assert radiance_scale(1000.0) == 1000.0


def test_a_turned_turntable_frame_moves_the_light():
    tt = placed(np.eye(4), [1.0, 0.0, 0.0])
    tt[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]  # turntable turned 90 deg about +Z, 1 unit along +X
    frame = TurntableFrame(tt, 10.0)  # 1 unit = 1 cm
    s = light_spec(BlenderLight("p", "POINT", placed(np.eye(4), [1.0, 2.0, 3.0]), np.ones(3), 1.0), frame)
    np.testing.assert_allclose(s.position, [20.0, 0.0, 30.0], atol=1e-9)


def test_the_spot_cone_is_half_the_spot_size_with_a_smoothstep_blend():
    bl = BlenderLight("s", "SPOT", np.eye(4), np.ones(3), 1.0, np.radians(50.0), 0.4)
    s = light_spec(bl, TurntableFrame.identity(1000.0))
    c0 = np.cos(np.radians(25.0))
    inner = np.degrees(np.arccos(c0 + 0.4 * (1 - c0)))  # blend: the outer 40 % of the cone in cosine
    ang = np.radians([0.0, inner - 0.1, 24.0, 24.99, 25.01, 60.0])
    dirs = np.stack([np.sin(ang), np.zeros_like(ang), -np.cos(ang)], 1)  # down the local -Z
    f = spot_falloff(s, dirs)
    assert f[0] == 1.0 and f[1] == 1.0 and 0.0 < f[2] < 1.0 and 0.0 < f[3] < 1e-3 and f[4] == 0.0 and f[5] == 0.0


def _slide(h=6, w=9):
    rng = np.random.default_rng(3)
    return rng.random((h, w, 3))


def _projector():
    s = LightSpec("proj", "projector", np.array([3000.0, 2000.0, 1000.0]), position=np.array([10.0, -80.0, 40.0]),
                  target=np.array([0.0, 0.0, 5.0]), up=np.array([0.0, 0.0, 1.0]), fov_deg=30.0, texture="mem:slide")
    s._cache["slide"] = _slide()
    return s


def test_a_textured_spot_projects_its_slide_as_cycles_maps_it():
    spec = _projector()
    frame = TurntableFrame(placed(rot_x(10.0), [0.01, 0.0, 0.0]), 1000.0)
    bl = blender_light(spec, frame)
    assert bl.kind == "SPOT" and bl.spot_blend == 0.0 and bl.spot_size >= projector_spot_size(30.0, 9 / 6)
    kx, ky = bl.slide_mapping
    # points on a wall in front of the projector, lit through the slide
    rng = np.random.default_rng(0)
    pts = spec.target + rng.normal(size=(400, 3)) * [25.0, 1.0, 12.0]
    got = projector_transmission(spec, pts)
    # what Cycles computes: the light-local direction (x, y, z) -> s = kx x/-z + 1/2, t = ky y/-z + 1/2 ->
    # bilinear look-up in the Blender image (row 0 = bottom), 0 outside [0, 1]
    M = frame.object_to_mm(bl.matrix_world)
    R = M[:3, :3] / np.linalg.norm(M[:3, :3], axis=0)
    q = (pts - M[:3, 3]) @ R
    s_, t_ = kx * q[:, 0] / -q[:, 2] + 0.5, ky * q[:, 1] / -q[:, 2] + 0.5
    img = bl.slide
    H, W = img.shape[:2]
    col, row = np.clip(s_ * W - 0.5, 0, W - 1), np.clip(t_ * H - 0.5, 0, H - 1)
    c0, r0 = np.minimum(np.floor(col).astype(int), W - 2), np.minimum(np.floor(row).astype(int), H - 2)
    fc, fr = (col - c0)[:, None], (row - r0)[:, None]
    want = ((1 - fr) * ((1 - fc) * img[r0, c0] + fc * img[r0, c0 + 1]) + fr * ((1 - fc) * img[r0 + 1, c0]
                                                                             + fc * img[r0 + 1, c0 + 1]))
    inside = (s_ >= 0) & (s_ <= 1) & (t_ >= 0) & (t_ <= 1)
    assert inside.sum() > 100 and (~inside).sum() > 20
    np.testing.assert_allclose(got[inside], want[inside], atol=1e-9)
    assert not got[~inside].any()
    # and back: the same projector
    back = light_spec(bl, frame)
    assert back.type == "projector" and back.fov_deg == pytest.approx(30.0)
    np.testing.assert_allclose(back.position, spec.position, atol=1e-9)
    np.testing.assert_allclose(back.color, spec.color, rtol=1e-12)
    np.testing.assert_allclose(projector_transmission(back, pts), got, atol=1e-12)
    assert slide_aspect(back) == pytest.approx(1.5)


@pytest.mark.parametrize("spec", [
    LightSpec("p", "point", np.array([10.0, 20.0, 30.0]), position=np.array([5.0, -3.0, 40.0])),
    LightSpec("s", "spot", np.array([1.0, 1.0, 2.0]), position=np.array([0.0, -90.0, 20.0]),
              target=np.array([5.0, 0.0, 10.0]), cone_deg=12.5, blend=0.3),
    LightSpec("d", "directional", np.array([0.5, 1.0, 0.25]), direction=np.array([0.3, 0.4, -0.866])),
])
def test_round_trip_through_blender_lights(spec):
    for frame in (TurntableFrame.identity(1000.0), TurntableFrame(placed(rot_x(-35.0), [0.2, -0.1, 0.05]), 25.4)):
        back = light_spec(blender_light(spec, frame), frame)
        assert back.type == spec.type and back.name == spec.name
        np.testing.assert_allclose(back.color, spec.color, rtol=1e-12)
        if spec.position is not None:
            np.testing.assert_allclose(back.position, spec.position, atol=1e-9)
        if spec.type == "spot":
            a = (spec.target - spec.position) / np.linalg.norm(spec.target - spec.position)
            b = (back.target - back.position) / np.linalg.norm(back.target - back.position)
            np.testing.assert_allclose(b, a, atol=1e-12)
            assert back.cone_deg == pytest.approx(spec.cone_deg) and back.blend == pytest.approx(spec.blend)
        if spec.type == "directional":
            np.testing.assert_allclose(back.direction, spec.direction / np.linalg.norm(spec.direction), atol=1e-12)


def test_bad_blender_lights_are_refused_with_a_fix():
    frame = TurntableFrame.identity(1000.0)
    with pytest.raises(InputError, match="area"):
        light_spec(BlenderLight("a", "AREA", np.eye(4)), frame)
    m = np.diag([1.0, 2.0, 1.0, 1.0])
    with pytest.raises(InputError, match="non-uniformly"):
        light_spec(BlenderLight("s", "SPOT", m), frame)
    bl = blender_light(_projector(), frame)
    small = BlenderLight(bl.name, "SPOT", bl.matrix_world, bl.color, bl.energy, bl.spot_size * 0.9, 0.0, bl.slide,
                         bl.slide_mapping)
    with pytest.raises(InputError, match="Spot Size to at least"):
        light_spec(small, frame)
    blend = BlenderLight(bl.name, "SPOT", bl.matrix_world, bl.color, bl.energy, bl.spot_size, 0.1, bl.slide,
                         bl.slide_mapping)
    with pytest.raises(InputError, match="Blend to 0"):
        light_spec(blend, frame)
    with pytest.raises(InputError, match="stretches"):
        fov_from_mapping((1.0, 1.0), 1.5, "x")
    with pytest.raises(InputError, match="colour"):
        light_spec(BlenderLight("p", "POINT", np.eye(4), np.array([1.0, -1.0, 0.0])), frame)
    assert fov_from_mapping(slide_mapping(42.0, 2.0), 2.0) == pytest.approx(42.0)


def test_model_frame_maps_world_to_the_objects_millimetres():
    m = placed(rot_x(20.0), [0.3, 0.1, 0.0])
    m[:3, :3] *= 1e-3  # the import's placement: local mm, world metres
    f = model_frame(m)
    assert f.mm_per_unit == pytest.approx(1000.0)
    local = np.array([[1.0, 2.0, 3.0]])
    world = local @ m[:3, :3].T + m[:3, 3]
    np.testing.assert_allclose(f.points_to_mm(world), local, atol=1e-9)
    with pytest.raises(InputError, match="non-uniformly"):
        model_frame(np.diag([1.0, 1.0, 2.0, 1.0]))
