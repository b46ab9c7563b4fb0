"""Relight and Compare through the installed extension, on a small simulated and processed pebble (the
smoke run's model: local term, T_rho, ground truth beside the capture).

- the images and attributes the DISCO Translucency node reads equal disco_core's own relight of the
  same lights;
- Blender lights <-> disco lights: a round trip through real light objects (including a projector's
  node tree; Cycles renders of the lights on a white plane are in ``test_cycles_lights.py``);
- scene objects shadow the model, live relighting follows a moved lamp and every frame of an animation,
  and cameras go to OpenCV's form and back;
- a small Cycles render of the relit object has the pixel statistics of disco_core's
  render_model_image from the same camera; the twin has the fitted parameters; the measured model is
  closer to the ground truth than the homogeneous twin;
- errors become reports; the node's menu entry goes with the extension.
"""
from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest

import bpy
from mathutils import Matrix, Vector

from disco_core.geometry.blender_frames import TurntableFrame
from disco_core.geometry.frames import Camera, intrinsics, look_at
from disco_core.model.bundle import load_bundle
from disco_core.render.blender_lights import blender_light, light_spec, model_frame
from disco_core.render.cycles_twin import twin_from_fit
from disco_core.render.dipole_fit import fit_dipole
from disco_core.render.image import render_model_image
from disco_core.render.relight import relight_full
from disco_core.specs.lights import LightSpec

from .conftest import material_tree, slide

ROOT = Path(__file__).resolve().parents[2]
MODULE = "bl_ext.user_default.disco"
_spec = importlib.util.spec_from_file_location("blender_smoke", ROOT / "tools" / "blender_smoke.py")
smoke = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(smoke)


@pytest.fixture(scope="module")
def pebble(tmp_path_factory) -> Path:
    return smoke.build_pebble(tmp_path_factory.mktemp("pebble"))


def lights():
    proj = LightSpec("proj", "projector", np.array([900.0, 700.0, 500.0]), position=np.array([45.0, -40.0, 30.0]),
                     target=np.array([0.0, 0.0, 0.0]), up=np.array([0.0, 0.0, 1.0]), fov_deg=28.0, texture="mem")
    proj._cache["slide"] = slide()
    return [LightSpec("spot", "spot", np.array([600.0, 500.0, 400.0]), position=np.array([-40.0, -50.0, 35.0]),
                      target=np.array([0.0, 2.0, 0.0]), cone_deg=18.0, blend=0.25),
            proj,
            LightSpec("sun", "directional", np.array([0.02, 0.03, 0.02]), direction=np.array([0.2, 0.5, -0.84]))]


def import_model(bundle, moved=True):
    bpy.context.scene.unit_settings.scale_length = 1.0
    assert bpy.ops.disco.import_model(directory=str(bundle)) == {"FINISHED"}
    obj = bpy.context.view_layer.objects.active
    if moved:  # wherever the artist puts it, lights are taken in its own millimetres
        obj.matrix_world = Matrix.Translation((0.3, -0.1, 0.05)) @ Matrix.Rotation(0.7, 4, "Z") @ obj.matrix_world
    return obj


def add_lights(disco, obj, specs):
    frame = model_frame(np.array(obj.matrix_world))
    return [disco.disco_addon.lights_io.add_light(bpy.context, blender_light(s, frame)) for s in specs], frame


def image_pixels(img):
    w, h = img.size
    a = np.empty(w * h * 4, np.float32)
    img.pixels.foreach_get(a)
    return a.reshape(h, w, 4)


def test_the_node_reads_disco_cores_relight_of_the_same_lights(disco, pebble):
    obj = import_model(pebble)
    bpy.context.view_layer.objects.active = obj
    specs = lights()
    add_lights(disco, obj, specs)
    assert bpy.ops.disco.relight() == {"FINISHED"}
    model = load_bundle(pebble)
    want = relight_full(model, specs).summed()
    me = obj.data
    g = np.empty(len(me.vertices) * 4, np.float32)
    me.color_attributes["disco_global"].data.foreach_get("color", g)
    g = g.reshape(-1, 4)
    peak = float(want.global_vertex.max())
    assert peak > 0 and np.all(g[:, 3] == 1.0)
    np.testing.assert_allclose(g[:, :3], want.global_vertex[0], rtol=1e-3, atol=1e-5 * peak)
    loc = image_pixels(bpy.data.images[f"{obj.name}.disco_local"])
    lpeak = float(want.local_texels.max())
    assert lpeak > 0
    np.testing.assert_allclose(loc[..., :3], want.local_texels[0], rtol=1e-3, atol=1e-5 * lpeak)
    # the material: the node, its images, IOR = eta and the radiance scale of a metre scene
    mat = me.materials[0]
    node = next(n for n in mat.node_tree.nodes if n.bl_idname == "DISCO_ShaderNodeTranslucency")
    assert node.detail_image.name == f"{obj.name}.T_rho" and node.local_image.name == f"{obj.name}.disco_local"
    assert node.inputs["IOR"].default_value == pytest.approx(model.eta)
    assert node.inputs["Strength"].default_value == pytest.approx(1000.0)
    assert node.node_tree.nodes["global"].attribute_name == "disco_global"
    rec = obj["disco_relight"]
    assert list(rec["types"]) == ["projector", "spot", "directional"] or sorted(rec["types"]) == \
        ["directional", "projector", "spot"]
    print(f"relight in Blender: {rec['seconds_relight']:.3f} s for {len(rec['lights'])} lights")


def test_a_scene_object_shadows_the_model_as_disco_cores_ray_casting_says(disco, pebble):
    """A box between the spot light and the model (any mesh object that renders) darkens the relit model
    exactly as disco_core's relight with that box as an occluder; the twin and rig objects do not count."""
    from disco_core.geometry.occluders import occluder_mesh

    obj = import_model(pebble)
    bpy.context.view_layer.objects.active = obj
    spot = lights()[0]
    add_lights(disco, obj, [spot])
    frame = model_frame(np.array(obj.matrix_world))
    assert bpy.ops.disco.relight() == {"FINISHED"}
    me = obj.data
    free = np.empty(len(me.vertices) * 4, np.float32)
    me.color_attributes["disco_global"].data.foreach_get("color", free)
    # a box halfway between the spot and the model, in the model's millimetres
    centre = frame.points_from_mm(0.5 * spot.position[None])[0]  # Blender world coordinates
    bpy.ops.mesh.primitive_cube_add(size=0.012, location=[float(x) for x in centre])  # 12 mm (1 m per unit)
    box = bpy.context.active_object
    bpy.context.view_layer.objects.active = obj
    assert bpy.ops.disco.relight() == {"FINISHED"}
    shadowed = np.empty_like(free)
    me.color_attributes["disco_global"].data.foreach_get("color", shadowed)
    assert list(obj["disco_relight"]["occluders"]) == [box.name]
    # disco_core with the same box (its evaluated vertices in the model's mm)
    v = np.array([box.matrix_world @ p.co for p in box.data.vertices], np.float64)
    box.data.calc_loop_triangles()
    tris = np.array([t.vertices[:] for t in box.data.loop_triangles], np.int64)
    occ = occluder_mesh(frame.points_to_mm(v), tris, "box")
    model = load_bundle(pebble)
    want = relight_full(model, [spot], occluders=[occ]).summed().global_vertex[0]
    got, before = shadowed.reshape(-1, 4)[:, :3], free.reshape(-1, 4)[:, :3]
    peak = float(want.max())
    np.testing.assert_allclose(got, want, rtol=1e-3, atol=1e-5 * peak)
    assert got.sum() < 0.95 * before.sum()  # the box takes light away


def _global_attribute(obj):
    me = obj.data
    g = np.empty(len(me.vertices) * 4, np.float32)
    me.color_attributes["disco_global"].data.foreach_get("color", g)
    return g.reshape(-1, 4)[:, :3]


def _disco_cores_relight(disco, obj, lamp, model, terms=("local", "global")):
    frame = model_frame(np.array(obj.matrix_world))
    spec = light_spec(disco.disco_addon.lights_io.read_light(lamp), frame)
    return relight_full(model, [spec], terms).summed().global_vertex[0]


def test_live_relight_follows_a_moved_lamp_coarse_then_refined(disco, pebble):
    obj = import_model(pebble)
    bpy.context.view_layer.objects.active = obj
    (lamp,), _ = add_lights(disco, obj, lights()[:1])
    live, scene = disco.disco_addon.live, bpy.context.scene
    n0 = dict(live.STATS)
    scene.disco.live_relight = True  # switching it on relights once
    try:
        live.wait()
        assert live.STATS["coarse"] > n0["coarse"] and live.STATS["refined"] > n0["refined"]
        model = load_bundle(pebble)
        first = _global_attribute(obj).copy()
        lamp.location.x += 0.012
        bpy.context.view_layer.update()  # the depsgraph tells the handler
        assert live._STATE["dirty_at"] is not None
        n1 = dict(live.STATS)
        live.wait()
        assert live.STATS["coarse"] == n1["coarse"] + 1 and live.STATS["refined"] == n1["refined"] + 1
        got, want = _global_attribute(obj), _disco_cores_relight(disco, obj, lamp, model)
        np.testing.assert_allclose(got, want, rtol=1e-3, atol=1e-5 * float(want.max()))
        assert not np.allclose(got, first, rtol=1e-2)
        assert obj["disco_relight"]["live"] == "refined"
        # the relight's own writes are not edits: nothing is pending after it
        bpy.context.view_layer.update()
        assert live._STATE["dirty_at"] is None and live._STATE["job"] is None
    finally:
        scene.disco.live_relight = False


def test_an_animation_relights_every_frame_with_its_own_light(disco, pebble, tmp_path):
    obj = import_model(pebble)
    bpy.context.view_layer.objects.active = obj
    (lamp,), _ = add_lights(disco, obj, lights()[:1])
    scene = bpy.context.scene
    lamp.keyframe_insert("location", frame=1)
    lamp.location.z += 0.03
    lamp.keyframe_insert("location", frame=10)
    scene.disco.live_relight = True
    try:
        model = load_bundle(pebble)
        seen = []
        for f in (1, 10):
            scene.frame_set(f)
            got, want = _global_attribute(obj).copy(), _disco_cores_relight(disco, obj, lamp, model)
            np.testing.assert_allclose(got, want, rtol=1e-3, atol=1e-5 * float(want.max()))
            seen.append(got)
        assert not np.allclose(seen[0], seen[1], rtol=1e-2)
        # an animation render (frames 1 and 10): each frame is relit before it renders
        live = disco.disco_addon.live
        n0 = live.STATS["frames"]
        cam = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
        scene.collection.objects.link(cam)
        cam.matrix_world = Matrix.Translation(obj.matrix_world.translation + Vector((0.0, -0.12, 0.03))) @ \
            Matrix.Rotation(math.radians(80.0), 4, "X")
        scene.camera = cam
        r = scene.render
        r.engine, r.resolution_x, r.resolution_y, r.resolution_percentage = "CYCLES", 24, 24, 100
        scene.cycles.samples = 1
        r.image_settings.file_format = "OPEN_EXR"
        scene.frame_start, scene.frame_end, scene.frame_step = 1, 10, 9
        r.filepath = str(tmp_path / "frame_")
        assert bpy.ops.render.render(animation=True) == {"FINISHED"}
        assert live.STATS["frames"] >= n0 + 2
        np.testing.assert_allclose(_global_attribute(obj), _disco_cores_relight(disco, obj, lamp, model), rtol=1e-3,
                                   atol=1e-5 * float(seen[1].max()))
        import OpenEXR

        imgs = []
        for f in (1, 10):
            with OpenEXR.File(str(tmp_path / f"frame_{f:04d}.exr")) as fh:
                imgs.append(np.asarray(next(iter(fh.channels().values())).pixels, np.float64))
        assert np.abs(imgs[0] - imgs[1]).max() > 1e-3 * np.abs(imgs[0]).max()
    finally:
        scene.disco.live_relight = False


def test_a_blender_camera_goes_to_opencv_and_back_exactly(disco, pebble, tmp_path):
    from disco_core.render.image import load_camera

    obj = import_model(pebble)
    bpy.context.view_layer.objects.active = obj
    data = bpy.data.cameras.new("shot")
    data.lens, data.sensor_width, data.shift_x, data.shift_y = 42.0, 36.0, 0.05, -0.03
    cam = bpy.data.objects.new("shot", data)
    bpy.context.scene.collection.objects.link(cam)
    cam.matrix_world = Matrix.Translation((0.35, -0.25, 0.12)) @ Matrix.Rotation(0.9, 4, "Z") @ \
        Matrix.Rotation(1.2, 4, "X") @ Matrix.Rotation(0.15, 4, "Z")  # looking down at the model, rolled
    sc = bpy.context.scene
    sc.camera = cam
    sc.render.resolution_x, sc.render.resolution_y, sc.render.resolution_percentage = 96, 64, 100
    path = tmp_path / "shot.toml"
    assert bpy.ops.disco.export_camera(filepath=str(path)) == {"FINISHED"}
    cv = load_camera(path)  # what disco render reads
    assert cv.K[0, 2] != (96 - 1) / 2 and cv.K[1, 2] != (64 - 1) / 2  # the shift is the principal point
    frame = model_frame(np.array(obj.matrix_world))
    d = cam.data  # Blender keeps single precision: compare with what it holds
    want = frame.camera_from_blender(np.array(cam.matrix_world), d.lens, d.sensor_width, 96, 64,
                                     shift_x=d.shift_x, shift_y=d.shift_y)
    np.testing.assert_allclose(cv.K, want.K, rtol=1e-12)
    np.testing.assert_allclose(cv.R, want.R, atol=1e-12)
    np.testing.assert_allclose(cv.t, want.t, atol=1e-9)
    sc.render.resolution_x = 10
    assert bpy.ops.disco.import_camera(filepath=str(path)) == {"FINISHED"}
    back = sc.camera
    assert back != cam and (sc.render.resolution_x, sc.render.resolution_y) == (96, 64)
    np.testing.assert_allclose(np.array(back.matrix_world), np.array(cam.matrix_world), atol=1e-6)
    assert back.data.lens == pytest.approx(42.0, rel=1e-6)
    assert (back.data.shift_x, back.data.shift_y) == (pytest.approx(0.05, abs=1e-7), pytest.approx(-0.03, abs=1e-7))


def test_a_compact_model_relights_in_blender_as_in_disco_core(disco, pebble, tmp_path):
    from disco_core.model.bundle import write_bundle
    from disco_core.model.compact import CompactF

    comp = write_bundle(tmp_path / "pebble_compact.disco", load_bundle(pebble), "compact")
    model = load_bundle(comp)
    assert isinstance(model.F, CompactF)
    obj = import_model(comp)
    bpy.context.view_layer.objects.active = obj
    specs = lights()
    add_lights(disco, obj, specs)
    assert bpy.ops.disco.relight() == {"FINISHED"}
    want = relight_full(model, specs).summed()
    g = np.empty(len(obj.data.vertices) * 4, np.float32)
    obj.data.color_attributes["disco_global"].data.foreach_get("color", g)
    peak = float(want.global_vertex.max())
    assert peak > 0
    np.testing.assert_allclose(g.reshape(-1, 4)[:, :3], want.global_vertex[0], rtol=1e-3, atol=1e-5 * peak)
    dense = relight_full(load_bundle(pebble), specs).summed()  # and close to the dense model it was made from
    assert np.abs(want.global_vertex - dense.global_vertex).max() < 0.02 * float(dense.global_vertex.max())


def test_lights_round_trip_through_blender_objects(disco):
    frame = TurntableFrame(np.array(Matrix.Translation((0.1, 0.2, -0.05)) @ Matrix.Rotation(-0.4, 4, "X")), 1000.0)
    specs = lights() + [LightSpec("pt", "point", np.array([5.0, 6.0, 7.0]), position=np.array([10.0, 20.0, 90.0]))]
    for s in specs:
        obj = disco.disco_addon.lights_io.add_light(bpy.context, blender_light(s, frame))
        back = light_spec(disco.disco_addon.lights_io.read_light(obj), frame)
        assert back.type == s.type
        np.testing.assert_allclose(back.color, s.color, rtol=1e-6)
        if s.position is not None:
            np.testing.assert_allclose(back.position, s.position, atol=1e-4)  # matrix_world is float32
        if s.type in ("spot", "projector"):
            a = (s.target - s.position) / np.linalg.norm(s.target - s.position)
            b = (back.target - back.position) / np.linalg.norm(back.target - back.position)
            np.testing.assert_allclose(b, a, atol=1e-6)
        if s.type == "spot":
            assert back.cone_deg == pytest.approx(s.cone_deg, rel=1e-6) and back.blend == pytest.approx(s.blend)
        if s.type == "projector":
            assert back.fov_deg == pytest.approx(s.fov_deg, rel=1e-5)
            np.testing.assert_allclose(back._cache["slide"], s._cache["slide"], atol=1e-7)  # the float image
            np.testing.assert_allclose(back.up @ np.array([0, 0, 1.0]) > 0, True)
        if s.type == "directional":
            np.testing.assert_allclose(back.direction, s.direction / np.linalg.norm(s.direction), atol=1e-6)


def test_cycles_twin_and_comparison(disco, pebble, tmp_path):
    obj = import_model(pebble, moved=False)
    specs = lights()[:2]
    add_lights(disco, obj, specs)
    n = 48
    R, t = look_at(np.array([-55.0, -70.0, 30.0]), np.zeros(3))
    cam = Camera(intrinsics(n, n, 30.0), R, t, n, n)
    b = TurntableFrame.identity(1000.0).camera_to_blender(cam)
    cd = bpy.data.cameras.new("view")
    cd.lens, cd.sensor_width, cd.clip_start = b["lens_mm"], 36.0, 0.001
    co = bpy.data.objects.new("view", cd)
    bpy.context.scene.collection.objects.link(co)
    co.matrix_world = Matrix(b["matrix_world"].tolist())
    sc = bpy.context.scene
    sc.camera, sc.render.resolution_x, sc.render.resolution_y = co, n, n
    sc.render.engine, sc.render.filepath = "BLENDER_WORKBENCH", "//keep"
    bpy.context.view_layer.objects.active = obj
    assert bpy.ops.disco.relight() == {"FINISHED"}
    assert bpy.ops.disco.build_twin() == {"FINISHED"}
    twin = bpy.data.objects[f"{obj.name} twin"]
    model = load_bundle(pebble)
    p = twin_from_fit(fit_dipole(model), 1000.0)
    assert twin.data == obj.data and twin.material_slots[0].link == "OBJECT"
    bsdf = next(n for n in twin.material_slots[0].material.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
    # the walk the twin's formulas model: "Random Walk" up to Blender 5.0, "Random Walk (Legacy)" from 5.1
    assert bsdf.subsurface_method in ("RANDOM_WALK", "RANDOM_WALK_LEGACY")
    assert bsdf.inputs["Subsurface Weight"].default_value == 1.0
    if bpy.app.version >= (5, 1, 0):
        assert bsdf.subsurface_method == "RANDOM_WALK_LEGACY"
    np.testing.assert_allclose(bsdf.inputs["Subsurface Radius"].default_value, p.radius_mm, rtol=1e-5)
    np.testing.assert_allclose(bsdf.inputs["Base Color"].default_value[:3], p.base_color, rtol=1e-5)
    assert bsdf.inputs["Subsurface Scale"].default_value == pytest.approx(1e-3)
    assert bsdf.inputs["IOR"].default_value == pytest.approx(model.eta)
    before = np.array(twin.matrix_world)
    out = tmp_path / "cmp"
    assert bpy.ops.disco.compare(directory=str(out), resolution=n, samples=16) == {"FINISHED"}
    rep = json.loads((out / "compare.json").read_text())
    for f in ("relit.exr", "relit.png", "twin.exr", "twin.png", "truth.exr", "side_by_side.png"):
        assert (out / f).is_file(), f
    m = rep["metrics"]
    # the Cycles render of the node against disco_core's own image of the same relight, made here
    relit = relight_full(model, specs).summed()
    img, mask = render_model_image(model, relit, cam)
    from disco_core.render.blender_compare import read_layers

    cy = read_layers(out / "relit_layers.exr")["Combined"]
    both = mask & (cy[..., 3] >= 0.999)
    assert both.sum() > 300
    want = img[0][both] * 1000.0
    assert cy[..., :3][both].mean() / want.mean() == pytest.approx(1.0, abs=0.01)
    assert np.sqrt(np.mean((cy[..., :3][both] - want) ** 2)) < 0.03 * np.sqrt(np.mean(want**2))
    assert m["relit_vs_disco"]["rel_rmse"] < 0.03
    # against the ground truth: the measured model beats the homogeneous twin (on this tiny 64 px pebble scan
    # the model itself is at ~0.1-0.2); the twin is the fitted dipole
    assert m["relit_vs_truth"]["rel_rmse"] < min(0.25, m["twin_vs_truth"]["rel_rmse"])
    assert 0.85 < m["twin_vs_dipole"]["mean_ratio"] < 1.15
    print("compare:", {k: round(v["rel_rmse"], 3) for k, v in m.items()}, rep["info"]["seconds"])
    # the scene is as it was
    assert sc.render.engine == "BLENDER_WORKBENCH" and sc.render.filepath == "//keep"
    assert not obj.hide_render and not twin.hide_render
    np.testing.assert_allclose(np.array(twin.matrix_world), before)
    assert obj["disco_compare"]["relit_vs_twin"]["rel_rmse"] == pytest.approx(m["relit_vs_twin"]["rel_rmse"])
    # the panels show what was done
    bpy.context.view_layer.objects.active = obj
    texts = []
    for panel in (disco.disco_addon.panels_relight.DISCO_PT_relight, disco.disco_addon.panels_relight.DISCO_PT_compare):
        layout = _Layout(texts)
        panel.draw(type("P", (), {"layout": layout})(), bpy.context)
    joined = "\n".join(texts)
    assert "1 projector, 1 spot" in joined and "local+global" in joined and "Twin 'pebble twin'" in joined
    assert "relit vs truth" in joined and {"disco.relight", "disco.build_twin", "disco.compare"} <= set(layout.ops)


class _Layout:
    def __init__(self, texts):
        self.texts, self.ops, self.enabled = texts, _Layout.ops, True

    ops: list = []

    def column(self, align=False):
        return self

    row = column

    def separator(self):
        pass

    def label(self, text="", icon=""):
        self.texts.append(text)

    def prop(self, *a, **k):
        pass

    def operator(self, idname, **k):
        self.ops.append(idname)
        return type("Op", (), {})()


def test_errors_become_reports(disco, pebble):
    obj = import_model(pebble, moved=False)
    with pytest.raises(RuntimeError, match="no lights"):
        bpy.ops.disco.relight()
    area = bpy.data.objects.new("area", bpy.data.lights.new("area", "AREA"))
    area.data.spread = math.radians(90.0)  # a focused area light is not Lambertian
    bpy.context.scene.collection.objects.link(area)
    bpy.context.view_layer.objects.active = obj
    with pytest.raises(RuntimeError, match="Spread"):
        bpy.ops.disco.relight()
    with pytest.raises(RuntimeError, match="Build Cycles twin"):
        bpy.ops.disco.compare(directory="/nonexistent")
    obj.disco.bundle_path = "/nonexistent/x.disco"
    area.hide_render = True
    spot = bpy.data.objects.new("s", bpy.data.lights.new("s", "SPOT"))
    bpy.context.scene.collection.objects.link(spot)
    with pytest.raises(RuntimeError, match="model.json"):
        bpy.ops.disco.relight()


def test_the_node_is_in_the_add_menu_and_leaves_with_the_extension(disco):
    menu = bpy.types.NODE_MT_category_shader_shader
    mine = lambda: [f for f in menu._dyn_ui_initialize() if getattr(f, "__module__", "").startswith(MODULE)]  # noqa
    assert len(mine()) == 1
    mat = bpy.data.materials.new("m")
    node = material_tree(mat).nodes.new("DISCO_ShaderNodeTranslucency")
    assert [s.name for s in node.outputs] == ["Emission", "Radiance"]
    assert {s.name for s in node.inputs} == {"Strength", "IOR"}
    copy = mat.copy()
    assert translucent_group(copy) is not translucent_group(mat)
    assert bpy.ops.preferences.addon_disable(module=MODULE) == {"FINISHED"}
    assert mine() == [] and not hasattr(bpy.types, "DISCO_ShaderNodeTranslucency")
    assert bpy.ops.preferences.addon_enable(module=MODULE) == {"FINISHED"}


def translucent_group(mat):
    return next(n for n in mat.node_tree.nodes if n.bl_idname == "DISCO_ShaderNodeTranslucency").node_tree


def test_add_projector_operator(disco, tmp_path):
    from disco_core.render.blender_compare import write_png

    px8 = np.round(slide(30, 40) * 255).astype(np.uint8)
    p = write_png(tmp_path / "s.png", px8)
    bpy.context.scene.cursor.location = (0.0, -0.2, 0.1)
    assert bpy.ops.disco.add_projector(filepath=str(p), fov_deg=25.0, power=12.0) == {"FINISHED"}
    obj = bpy.context.view_layer.objects.active
    s = light_spec(disco.disco_addon.lights_io.read_light(obj), TurntableFrame.identity(1000.0))
    assert s.type == "projector" and s.fov_deg == pytest.approx(25.0, rel=1e-5)
    np.testing.assert_allclose(s.position, [0.0, -200.0, 100.0], atol=1e-4)
    np.testing.assert_allclose(s.color, 12.0 * 1000.0 / (4 * math.pi), rtol=1e-6)
    # an 8-bit sRGB PNG is linearised: the slide is the decoded picture, top row first
    px = px8 / 255.0
    lin = np.where(px <= 0.04045, px / 12.92, ((px + 0.055) / 1.055) ** 2.4)
    np.testing.assert_allclose(s._cache["slide"], lin, atol=2e-3)


class _WM:
    def __init__(self):
        self.log = []

    def progress_begin(self, a, b):
        self.log.append(("begin", a, b))

    def progress_update(self, v):
        self.log.append(("update", v))

    def progress_end(self):
        self.log.append(("end",))

    def event_timer_add(self, dt, window=None):
        return "timer"

    def event_timer_remove(self, t):
        self.log.append(("timer_removed",))

    def modal_handler_add(self, op):
        self.log.append(("modal",))


class _WS:
    def __init__(self):
        self.texts = []

    def status_text_set(self, t):
        self.texts.append(t)


class _Ctx:
    def __init__(self):
        self.window_manager, self.workspace, self.window = _WM(), _WS(), object()


class _Event:
    def __init__(self, kind):
        self.type = kind


def test_staged_operator_runs_stages_modally_with_workers_progress_and_cancel(disco):
    """The UI path of relight/compare (a window-less test cannot click): stages tick by on timer events,
    thread stages run in a worker while the UI gets PASS_THROUGH, Esc cancels, a DiscoError is a report."""
    import threading
    import time

    bg = disco.operators.background
    DiscoError = disco.disco_core.errors.DiscoError

    class Op(bg.StagedOperator):
        bl_label = "Test"

        def __init__(self, stages):
            self._mk, self.reports, self.finished = stages, [], None

        def stages(self, context):
            return self._mk(), {"n": 0}

        def finish(self, context, state):
            self.finished = state

        def report(self, kind, msg):
            self.reports.append((kind, msg))

    main = threading.current_thread()
    seen = {}

    def work(s):  # a worker stage: not on the main thread, UI events pass meanwhile
        seen["thread"] = threading.current_thread() is not main
        time.sleep(0.3)
        s["n"] += 1

    def write(s):
        seen["main"] = threading.current_thread() is main
        s["n"] += 10

    op, ctx = Op(lambda: [bg.Stage("compute", work, thread=True), bg.Stage("write", write)]), _Ctx()
    assert op.invoke(ctx, None) == {"RUNNING_MODAL"}
    assert op.modal(ctx, _Event("MOUSEMOVE")) == {"PASS_THROUGH"}
    results = []
    for _ in range(100):
        r = op.modal(ctx, _Event("TIMER"))
        results.append(r)
        if r != {"RUNNING_MODAL"}:
            break
        time.sleep(0.02)
    assert results[-1] == {"FINISHED"} and op.finished["n"] == 11 and seen == {"thread": True, "main": True}
    assert set(op.finished["seconds"]) == {"compute", "write"} and op.finished["seconds"]["compute"] >= 0.29
    assert ("end",) in ctx.window_manager.log and ctx.workspace.texts[-1] is None
    assert any(t and "compute" in t and "Esc" in t for t in ctx.workspace.texts)
    # Esc between stages
    op, ctx = Op(lambda: [bg.Stage("a", lambda s: None), bg.Stage("b", write)]), _Ctx()
    op.invoke(ctx, None)
    op.modal(ctx, _Event("TIMER"))
    assert op.modal(ctx, _Event("ESC")) == {"CANCELLED"} and op.finished is None and "cancelled" in op.reports[-1][1]
    # an error in a worker becomes a report
    def bad(s):
        raise DiscoError("no good", "here", "fix it")

    op, ctx = Op(lambda: [bg.Stage("bad", bad, thread=True)]), _Ctx()
    op.invoke(ctx, None)
    for _ in range(100):
        r = op.modal(ctx, _Event("TIMER"))
        if r != {"RUNNING_MODAL"}:
            break
        time.sleep(0.02)
    assert r == {"CANCELLED"} and op.reports[-1] == ({"ERROR"}, "here: no good — fix it")
    # and the script path runs everything at once
    op = Op(lambda: [bg.Stage("compute", work, thread=True), bg.Stage("write", write)])
    assert op.execute(_Ctx()) == {"FINISHED"} and op.finished["n"] == 11
