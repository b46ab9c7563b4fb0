"""Blender lights rendered by Cycles on a white diffuse plane (radiance = irradiance / pi) against disco's
irradiance of the lights the extension reads back: a spot's cone and blend, a projector's slide and its
orientation, an area light, and a sphere light's penumbra behind a slab (the units included)."""
from __future__ import annotations

import numpy as np
import pytest

import bpy

from disco_core.geometry.blender_frames import TurntableFrame
from disco_core.geometry.mesh import make_mesh
from disco_core.render.blender_lights import blender_light, light_spec, radiance_scale
from disco_core.render.lights import irradiance
from disco_core.specs.lights import LightSpec
from disco_core.specs.projector import slide_uv

from .conftest import slide, white_material


def _white_plane():
    me = bpy.data.meshes.new("plane")
    me.from_pydata([(-0.1, -0.1, 0), (0.1, -0.1, 0), (0.1, 0.1, 0), (-0.1, 0.1, 0)], [], [(0, 1, 2, 3)])
    obj = bpy.data.objects.new("plane", me)
    bpy.context.scene.collection.objects.link(obj)
    me.materials.append(white_material())
    cam = bpy.data.cameras.new("top")
    cam.type, cam.ortho_scale = "ORTHO", 0.2
    co = bpy.data.objects.new("top", cam)
    co.location = (0.0, 0.0, 0.5)
    bpy.context.scene.collection.objects.link(co)
    bpy.context.scene.camera = co
    return obj


def _plane_pixels(n: int):
    """The 200 mm plane in disco's mm, the pixel centres of the ortho camera's ``n x n`` view of it (row 0 at
    the top) and their normals."""
    g = (np.arange(n) + 0.5) / n * 200.0 - 100.0
    X, Y = np.meshgrid(g, -g)
    pts = np.stack([X.ravel(), Y.ravel(), np.zeros(n * n)], 1)
    plane = make_mesh(np.array([[-100, -100, 0], [100, -100, 0], [100, 100, 0], [-100, 100, 0.0]]),
                      np.array([[0, 1, 2], [0, 2, 3]]), "plane")
    return plane, pts, np.tile([0.0, 0.0, 1.0], (n * n, 1))


@pytest.mark.parametrize("kind", ["spot", "projector"])
def test_cycles_renders_blender_lights_as_disco_lights_them(disco, tmp_path, kind):
    """A white diffuse plane (radiance = E / pi) under a Blender spot with a soft edge, or a projector
    with a random slide: Cycles' pixels are disco's irradiance / pi x radiance_scale."""
    _white_plane()
    frame = TurntableFrame.identity(1000.0)
    if kind == "spot":
        spec = LightSpec("s", "spot", np.full(3, 3000.0), position=np.array([20.0, -10.0, 150.0]),
                         target=np.array([0.0, 10.0, 0.0]), cone_deg=17.0, blend=0.4)
    else:
        spec = LightSpec("p", "projector", np.full(3, 3000.0), position=np.array([30.0, -60.0, 140.0]),
                         target=np.array([0.0, 0.0, 0.0]), up=np.array([0.0, 1.0, 0.0]), fov_deg=40.0, texture="mem")
        spec._cache["slide"] = slide(9, 12, 7)
    disco.disco_addon.lights_io.add_light(bpy.context, blender_light(spec, frame))
    n = 48
    layers = disco.disco_addon.cycles_render.render_layers(bpy.context, tmp_path / "plane.exr", n, n, 4, {"plane"})
    img = layers["Combined"][..., :3].astype(np.float64)
    plane, pts, up = _plane_pixels(n)
    E = irradiance(plane, pts, up, [spec])[0].reshape(n, n, 3)
    want = E / np.pi * radiance_scale(1000.0)
    peak = want.max()
    lit = want.max(-1) > 0.05 * peak
    assert lit.sum() > 200 and (~lit).sum() > 100
    if kind == "projector":  # Cycles' linear look-up with Clip fades to black over the slide's outer half texel,
        # disco's clamps: compare inside the slide (the test of the orientation is the random slide itself)
        uv, inside = slide_uv(spec, pts)
        H, W = spec._cache["slide"].shape[:2]
        core = inside & (np.abs(uv[:, 0]) < 1 - 2.0 / W) & (np.abs(uv[:, 1]) < (1 - 2.0 / H) * H / W)
        lit &= core.reshape(n, n)
        far = ~inside & ((np.abs(uv[:, 0]) > 1 + 2.0 / W) | (np.abs(uv[:, 1]) > (1 + 2.0 / H) * H / W))
        assert far.sum() > 100 and np.abs(img[far.reshape(n, n)]).max() < 1e-3 * peak
    np.testing.assert_allclose(np.median(img[lit] / want[lit]), 1.0, atol=0.01)
    err = np.abs(img - want).max(-1)
    assert np.percentile(err[lit], 97) < 0.03 * peak, np.percentile(err[lit], [50, 90, 97, 100]) / peak
    if kind == "spot":
        assert np.abs(img[want.max(-1) == 0]).max() < 0.02 * peak


@pytest.mark.parametrize("kind", ["area", "sphere"])
def test_cycles_renders_soft_lights_as_disco_lights_them(disco, tmp_path, kind):
    """A white diffuse plane under a tilted rectangular area light, or under a sphere light (Radius 15 mm)
    with a slab casting a soft shadow: Cycles' pixels are disco's irradiance / pi (32 light samples)."""
    from disco_core.geometry.occluders import occluder_mesh
    from disco_core.specs.lights import parse_light_table

    _white_plane()
    frame = TurntableFrame.identity(1000.0)
    occ = []
    if kind == "area":
        spec = parse_light_table({"name": "a", "type": "area", "position": [25.0, -15.0, 110.0],
                                  "target": [0.0, 5.0, 0.0], "shape": "rectangle", "size_mm": 60.0,
                                  "size_y_mm": 25.0, "intensity": [900.0, 900.0, 900.0]}, "test")
    else:
        spec = parse_light_table({"name": "s", "type": "point", "position": [0.0, 0.0, 150.0], "radius_mm": 15.0,
                                  "intensity": [3000.0, 3000.0, 3000.0]}, "test")
        bpy.ops.mesh.primitive_cube_add(size=1.0, location=(0.01, 0.0, 0.06))
        box = bpy.context.active_object
        box.name = "slab"
        box.scale = (0.03, 0.03, 0.004)
        bpy.context.view_layer.update()
        v = np.array([box.matrix_world @ p.co for p in box.data.vertices], np.float64) * 1000.0
        box.data.calc_loop_triangles()
        occ = [occluder_mesh(v, np.array([t.vertices[:] for t in box.data.loop_triangles]), "slab")]
    bl = blender_light(spec, frame)
    obj = disco.disco_addon.lights_io.add_light(bpy.context, bl)
    back = light_spec(disco.disco_addon.lights_io.read_light(obj), frame)  # what the extension reads back
    assert back.type == spec.type and float(back.radius_mm) == pytest.approx(float(spec.radius_mm), rel=1e-5)
    n = 48
    layers = disco.disco_addon.cycles_render.render_layers(bpy.context, tmp_path / "plane.exr", n, n, 64, {"plane"},
                                                           casters={"slab"} if occ else ())
    img = layers["Combined"][..., :3].astype(np.float64)
    plane, pts, up = _plane_pixels(n)
    E = irradiance(plane, pts, up, [back], occluders=occ)[0].reshape(n, n, 3)
    want = E / np.pi * radiance_scale(1000.0)
    peak = want.max()
    lit = want.max(-1) > 0.3 * peak
    np.testing.assert_allclose(np.median(img[lit] / want[lit]), 1.0, atol=0.02)
    err = np.abs(img - want).max(-1)
    assert np.percentile(err, 95) < 0.06 * peak, np.percentile(err, [50, 90, 95, 100]) / peak
    if kind == "sphere":  # a penumbra, not a hard edge: disco's and Cycles' agree in it
        ideal = irradiance(plane, pts, up,
                           [LightSpec("p", "point", back.color, position=back.position)], occluders=occ)[0]
        free = irradiance(plane, pts, up,
                          [LightSpec("p", "point", back.color, position=back.position)])[0]
        frac = (E.reshape(-1, 3)[:, 0] / np.maximum(free[:, 0], 1e-300)).reshape(n, n)
        pen = (frac > 0.1) & (frac < 0.9)
        assert pen.sum() > 30 and np.all(np.isin((ideal[:, 0] / np.maximum(free[:, 0], 1e-300)).round(6), (0, 1)))
        np.testing.assert_allclose(img[pen].mean() / want[pen].mean(), 1.0, atol=0.06)
