"""The Blender world as disco's environment light: a Cycles render of a white diffuse sphere under an HDRI
world (Environment Texture behind a Mapping node's Z rotation) agrees pixel by pixel with disco_core's
irradiance / pi of the light the extension reads from that world — which holds the equirectangular mapping,
the rotation and the units — and worlds disco cannot read are reported."""
from __future__ import annotations

import math

import numpy as np
import pytest

import bpy
from mathutils import Vector

from disco_core.geometry.blender_frames import TurntableFrame
from disco_core.geometry.mesh import make_mesh
from disco_core.render.blender_lights import radiance_scale, world_light
from disco_core.render.lights import irradiance

from .conftest import material_tree, white_material

R_BU = 0.05  # sphere radius, Blender units (metres): 50 mm
N_PX = 40
ORTHO = 0.12


def sky_pixels(H=16, W=32):
    """An HDRI in Blender's row order (row 0 = bottom): a colour that turns with the azimuth, brighter
    towards the zenith, and a bright patch (a small sun) at azimuth ~60 deg, elevation ~30 deg."""
    v = (np.arange(H) + 0.5) / H
    u = (np.arange(W) + 0.5) / W
    lon = (0.5 - u) * 2 * np.pi
    img = np.zeros((H, W, 4), np.float32)
    img[..., 0] = (0.6 + 0.4 * np.cos(lon))[None, :] * (0.3 + 0.7 * v[:, None])
    img[..., 1] = (0.6 + 0.4 * np.sin(lon))[None, :] * (0.3 + 0.7 * v[:, None])
    img[..., 2] = 0.5 * (0.3 + 0.7 * v[:, None])
    i0, j0 = int(0.66 * H), int((0.5 - np.radians(60.0) / (2 * np.pi)) * W)
    img[i0:i0 + 2, j0:j0 + 2, :3] = 12.0
    img[..., 3] = 1.0
    return img


def hdri_world(rotation_deg: float, strength: float = 1.5):
    img = bpy.data.images.new("sky", 32, 16, float_buffer=True)
    img.colorspace_settings.name = "Linear Rec.709"  # before the pixels: a new colour space regenerates them
    img.pixels.foreach_set(sky_pixels().ravel())
    world = bpy.data.worlds.new("hdri")
    bpy.context.scene.world = world
    nt = material_tree(world)
    for n in list(nt.nodes):
        nt.nodes.remove(n)
    out = nt.nodes.new("ShaderNodeOutputWorld")
    bg = nt.nodes.new("ShaderNodeBackground")
    bg.inputs["Strength"].default_value = strength
    tex = nt.nodes.new("ShaderNodeTexEnvironment")
    tex.image, tex.interpolation = img, "Closest"
    mapping = nt.nodes.new("ShaderNodeMapping")
    mapping.inputs["Rotation"].default_value = (0.0, 0.0, math.radians(rotation_deg))
    coord = nt.nodes.new("ShaderNodeTexCoord")
    nt.links.new(coord.outputs["Generated"], mapping.inputs["Vector"])
    nt.links.new(mapping.outputs["Vector"], tex.inputs["Vector"])
    nt.links.new(tex.outputs["Color"], bg.inputs["Color"])
    nt.links.new(bg.outputs["Background"], out.inputs["Surface"])
    return world, nt


def white_sphere():
    bpy.ops.mesh.primitive_uv_sphere_add(segments=96, ring_count=48, radius=R_BU)
    obj = bpy.context.active_object
    obj.name = "ball"
    for p in obj.data.polygons:
        p.use_smooth = True
    obj.data.materials.append(white_material())
    cam = bpy.data.cameras.new("view")
    cam.type, cam.ortho_scale = "ORTHO", ORTHO
    co = bpy.data.objects.new("view", cam)
    co.location = (0.3, -0.35, 0.2)
    co.rotation_mode = "QUATERNION"
    co.rotation_quaternion = (-co.location).normalized().to_track_quat("-Z", "Y")
    bpy.context.scene.collection.objects.link(co)
    bpy.context.scene.camera = co
    return obj, co


def sphere_pixels(co):
    """Per pixel (row 0 at the top): the analytic hit point (mm) and normal of the ortho camera's ray on the
    sphere, and the pixels well inside the silhouette."""
    M = np.array(co.matrix_world, np.float64)
    g = (np.arange(N_PX) + 0.5) / N_PX * ORTHO - ORTHO / 2
    X, Y = np.meshgrid(g, -g)
    o = (M[:3, :3] @ np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)])).T + M[:3, 3]
    d = -M[:3, 2] / np.linalg.norm(M[:3, 2])
    b = o @ d
    c = np.einsum("ij,ij->i", o, o) - R_BU ** 2
    disc = b * b - c
    inside = disc > (0.15 * R_BU) ** 2  # off the silhouette by a margin
    t = -b - np.sqrt(np.maximum(disc, 0.0))
    p = o + t[:, None] * d
    n = p / np.linalg.norm(p, axis=1, keepdims=True)
    return p * 1000.0, n, inside.reshape(N_PX, N_PX)


def test_cycles_lights_a_diffuse_sphere_as_disco_reads_the_world(disco, tmp_path):
    rot = 35.0
    hdri_world(rot)
    _, co = white_sphere()
    frame = TurntableFrame.identity(1000.0)
    world = disco.disco_addon.lights_io.read_world(bpy.context.scene)
    assert world.rotation_z_deg == pytest.approx(rot) and world.strength == pytest.approx(1.5)
    spec = world_light(world, frame)
    assert spec.type == "environment" and spec.image.startswith("blender-world:")
    layers = disco.disco_addon.cycles_render.render_layers(bpy.context, tmp_path / "ball.exr", N_PX, N_PX, 64,
                                                           {"ball"}, keep_world=True)
    img = layers["Combined"][..., :3].astype(np.float64)
    pts, nrm, inside = sphere_pixels(co)
    ball = make_mesh(*_icosphere(R_BU * 1000.0), "ball")
    scale = radiance_scale(1000.0)

    def predicted(light):
        return irradiance(ball, pts, nrm, [light])[0].reshape(N_PX, N_PX, 3) / np.pi * scale

    want = predicted(spec)
    assert inside.sum() > 400
    ratio = np.median(img[inside] / want[inside])
    assert ratio == pytest.approx(1.0, abs=0.03), ratio
    rel = np.sqrt(np.mean((img[inside] - want[inside]) ** 2)) / np.sqrt(np.mean(want[inside] ** 2))
    assert rel < 0.06, rel
    # the test tells the mapping apart: the sky turned the other way, or mirrored, is far off
    from disco_core.specs.lights import LightSpec

    for wrong in (-rot, rot + 180.0):
        bad = LightSpec("w", "environment", spec.color, image=spec.image, rotation_deg=wrong)
        bad._cache["env_image"] = spec._cache["env_image"]
        w2 = predicted(bad)
        rel_bad = np.sqrt(np.mean((img[inside] - w2[inside]) ** 2)) / np.sqrt(np.mean(w2[inside] ** 2))
        assert rel_bad > 3 * rel, (wrong, rel_bad, rel)


def _icosphere(radius_mm):
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=4, radius=radius_mm)
    return np.asarray(s.vertices), np.asarray(s.faces)


def test_a_plain_colour_world_is_a_uniform_sky(disco):
    world = bpy.data.worlds.new("grey")
    bpy.context.scene.world = world
    nt = material_tree(world)
    bg = next(n for n in nt.nodes if n.type == "BACKGROUND")
    bg.inputs["Color"].default_value = (0.2, 0.3, 0.4, 1.0)
    bg.inputs["Strength"].default_value = 2.0
    w = disco.disco_addon.lights_io.read_world(bpy.context.scene)
    spec = world_light(w, TurntableFrame.identity(1000.0))
    np.testing.assert_allclose(spec.color, np.array([0.4, 0.6, 0.8]) * 1000.0 / 1000.0 ** 2, rtol=1e-6)
    assert spec.image is None and spec.lobe_sharpness == 0.0
    bg.inputs["Strength"].default_value = 0.0
    assert world_light(disco.disco_addon.lights_io.read_world(bpy.context.scene), TurntableFrame.identity()) is None


@pytest.mark.parametrize("case, match", [("sky", "Sky Texture"), ("noise", "Noise Texture"),
                                         ("no image", "no image"), ("mapping", "more than turn")])
def test_worlds_disco_cannot_read_are_reported(disco, case, match):
    world, nt = hdri_world(10.0)
    bg = next(n for n in nt.nodes if n.type == "BACKGROUND")
    tex = next(n for n in nt.nodes if n.type == "TEX_ENVIRONMENT")
    if case == "sky":
        nt.links.new(nt.nodes.new("ShaderNodeTexSky").outputs["Color"], bg.inputs["Color"])
    elif case == "noise":
        nt.links.new(nt.nodes.new("ShaderNodeTexNoise").outputs["Color"], bg.inputs["Color"])
    elif case == "no image":
        tex.image = None
    else:
        next(n for n in nt.nodes if n.type == "MAPPING").inputs["Scale"].default_value = (2.0, 1.0, 1.0)
    with pytest.raises(disco.disco_core.errors.InputError, match=match) as e:  # the extension's own class
        disco.disco_addon.lights_io.read_world(bpy.context.scene)
    assert "hdri" in str(e.value)
