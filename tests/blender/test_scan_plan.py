"""The Scan plan panel's path through the installed extension: mark the target, tag rig objects, compute
coverage, suggest cameras, export the plan — against disco_core computed directly.

The scene is the demo rig built by hand in Blender with Blender's conventions written out here (metres,
a turntable empty placed off the origin, cameras looking down local -Z with +Y up, the sensor-width
focal length), so the extension's unit, pose and axis conversions are checked against an independent
construction, not against themselves."""
from __future__ import annotations

import numpy as np
import pytest
import tomllib
from mathutils import Matrix

import bpy

from disco_core.geometry.frames import Camera, Projector, rot_z
from disco_core.geometry.mesh import make_mesh
from disco_core.plan.coverage import ScanRig, compute_coverage, coverage_colors
from disco_core.plan.estimate import plan_scan
from disco_core.plan.suggest import default_rig, suggest_cameras
from disco_core.rig.plan import load_plan
from disco_core.simulate.scene import default_scene_path, load_scene

FLIP = np.diag([1.0, -1.0, -1.0])  # OpenCV camera axes <-> Blender camera axes
TT = np.eye(4)
TT[:3, :3], TT[:3, 3] = rot_z(0.6), [0.2, -0.1, 0.05]  # the turntable, 20 cm off the world origin, turned
SENSOR = 36.0


@pytest.fixture(scope="module")
def demo():
    scene = load_scene(default_scene_path())
    return scene.mesh, ScanRig.from_scene(scene)


def _world(R_tt, c_mm):
    """A Blender matrix_world for a rotation (device -> turntable frame) and a position in mm."""
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = R_tt, np.asarray(c_mm) / 1000.0
    return TT @ m


def _select(objs, active=None):
    for o in bpy.context.scene.objects:
        o.select_set(o in objs)
    bpy.context.view_layer.objects.active = active or objs[0]


def _build(mesh, rig, with_rig=True):
    scn = bpy.context.scene
    scn.unit_settings.scale_length = 1.0  # one Blender unit = 1 m
    me = bpy.data.meshes.new("cow")
    me.from_pydata(mesh.vertices.tolist(), [], mesh.faces.tolist())  # local coordinates in mm ...
    target = bpy.data.objects.new("cow", me)
    scn.collection.objects.link(target)
    target.matrix_world = Matrix((TT @ np.diag([1e-3, 1e-3, 1e-3, 1.0])).tolist())  # ... scaled to metres
    tt = bpy.data.objects.new("turntable", None)
    scn.collection.objects.link(tt)
    tt.matrix_world = Matrix(TT.tolist())
    tt.empty_display_size = 0.07  # a scaled empty: its scale must not matter
    _select([tt])
    assert bpy.ops.disco.assign_role(role="TURNTABLE") == {"FINISHED"}
    _select([target])
    assert bpy.ops.disco.mark_target() == {"FINISHED"}
    if not with_rig:
        return target
    cams = []
    for i, c in enumerate(rig.cameras):
        data = bpy.data.cameras.new(f"cam{i}")
        data.sensor_width, data.sensor_fit = SENSOR, "AUTO"
        data.lens = c.K[0, 0] * SENSOR / c.width  # focal length in pixels = lens / sensor * width
        o = bpy.data.objects.new(f"cam{i}", data)
        scn.collection.objects.link(o)
        o.matrix_world = Matrix(_world(c.R.T @ FLIP, c.center).tolist())
        o.disco.width, o.disco.height = c.width, c.height
        cams.append(o)
    _select(cams)
    assert bpy.ops.disco.assign_role(role="CAMERA") == {"FINISHED"}
    proj = bpy.data.objects.new("laser", None)
    scn.collection.objects.link(proj)
    proj.matrix_world = Matrix(_world(rig.projector.R @ FLIP, rig.projector.position).tolist())
    _select([proj])
    assert bpy.ops.disco.assign_role(role="PROJECTOR") == {"FINISHED"}
    props = scn.disco
    props.turntable_steps, props.turntable_start_deg = len(rig.turntable_deg), rig.turntable_deg[0]
    props.grid_step_mm, props.frame_storage, props.frame_compression = rig.grid_step_mm, rig.storage, rig.compression
    return target


def _read_back(disco):
    """The mesh and rig the extension reads from the scene, as plain disco_core objects."""
    addon = disco.disco_addon
    settings = addon.properties.plan_settings(bpy.context.scene.disco)
    _, m, r = addon.rig_objects.read_scan_setup(bpy.context.scene, settings)
    mesh = make_mesh(m.vertices, m.faces)
    cams = tuple(Camera(c.K, c.R, c.t, c.width, c.height) for c in r.cameras)
    rig = ScanRig(cams, r.turntable_deg, Projector(r.projector.position, r.projector.R), r.grid_step_mm, None,
                  r.storage, r.compression, r.camera_names)
    return mesh, rig


def _attr(me, name, width=1, dtype=np.float32, key="value"):
    a = me.attributes[name]
    out = np.empty(len(a.data) * width, dtype)
    a.data.foreach_get(key, out)
    return out.reshape(-1, width) if width > 1 else out


def test_coverage_in_blender_is_disco_cores(disco, demo):
    mesh, rig = demo
    target = _build(mesh, rig)
    assert bpy.ops.disco.compute_coverage() == {"FINISHED"}
    # what the extension read: the demo rig (units, turntable pose and camera axes converted right)
    m2, r2 = _read_back(disco)
    assert np.allclose(m2.vertices, mesh.vertices, atol=1e-4)
    for a, b in zip(r2.cameras, rig.cameras):
        assert np.allclose(a.K, b.K, rtol=1e-6) and np.allclose(a.R, b.R, atol=1e-6)
        assert np.allclose(a.center, b.center, atol=1e-3)
    assert np.allclose(r2.projector.position, rig.projector.position, atol=1e-3)
    assert np.allclose(r2.projector.R, rig.projector.R, atol=1e-6)
    assert r2.turntable_deg == rig.turntable_deg
    # the numbers are disco_core's for those inputs, and the attributes hold them
    direct = compute_coverage(m2, r2)
    props = bpy.context.scene.disco
    assert props.has_results
    assert props.lit_fraction == pytest.approx(direct.lit_fraction, rel=1e-6)
    assert props.seen_fraction == pytest.approx(direct.seen_fraction, rel=1e-6)
    assert props.both_fraction == pytest.approx(direct.both_fraction, rel=1e-6)
    me = target.data
    col = _attr(me, "disco_coverage", 4, key="color")
    assert np.array_equal(col, coverage_colors(direct, "state"))
    assert me.color_attributes.active_color.name == "disco_coverage"
    for name, what in (("disco_lit_poses", "lit_count"), ("disco_seen_views", "seen_count"),
                       ("disco_both_views", "both_count")):
        assert np.array_equal(_attr(me, name, dtype=np.int32), getattr(direct, what)), name
    est = plan_scan(m2, r2).estimate
    assert props.frames == est.frames and props.duration_s == pytest.approx(est.duration_s, rel=1e-6)
    assert props.disk_bytes == pytest.approx(est.disk_bytes, rel=1e-6)
    # and the same as the demo rig straight from the scene file (float32 storage changes nothing visible)
    truth = compute_coverage(mesh, rig)
    assert props.both_fraction == pytest.approx(truth.both_fraction, abs=2e-3)
    # a Blender projector has no target point: spots are grid_step_mm apart at the object's centre
    ref = plan_scan(mesh, ScanRig(rig.cameras, rig.turntable_deg, rig.projector, rig.grid_step_mm, None,
                                  rig.storage, rig.compression)).estimate
    assert abs(est.frames - ref.frames) <= 2e-3 * ref.frames


def test_heat_map_modes(disco, demo):
    mesh, rig = demo
    target = _build(mesh, rig)
    bpy.context.scene.disco.heatmap = "both_count"
    assert bpy.ops.disco.compute_coverage() == {"FINISHED"}
    m2, r2 = _read_back(disco)
    col = _attr(target.data, "disco_coverage", 4, key="color")
    assert np.array_equal(col, coverage_colors(compute_coverage(m2, r2), "both_count"))


def test_suggested_camera_is_disco_cores_and_export_loads(disco, demo, tmp_path):
    mesh, rig = demo
    _build(mesh, rig)
    m2, r2 = _read_back(disco)
    direct = suggest_cameras(m2, r2, 1, n_candidates=24)
    props = bpy.context.scene.disco
    props.suggest_count, props.suggest_candidates = 1, 24
    assert bpy.ops.disco.suggest_cameras() == {"FINISHED"}
    new = [o for o in bpy.context.scene.objects if o.disco.role == "CAMERA" and "suggested" in o.name]
    assert len(new) == 1 and new[0].type == "CAMERA"
    m3, r3 = _read_back(disco)
    assert len(r3.cameras) == 3
    added = r3.cameras[[o.name for o in sorted((o for o in bpy.context.scene.objects if o.disco.role == "CAMERA"),
                                                key=lambda o: o.name)].index(new[0].name)]
    assert np.allclose(added.center, direct.cameras[0].center, atol=1e-3)
    assert np.allclose(added.K, direct.cameras[0].K, rtol=1e-5)
    assert compute_coverage(m3, r3).both_fraction == pytest.approx(direct.both_after, abs=1e-3)
    path = tmp_path / "cow_plan.toml"
    assert bpy.ops.disco.export_plan(filepath=str(path)) == {"FINISHED"}
    plan = load_plan(path)
    assert plan.estimate()["frames"] == plan_scan(m3, r3).estimate.frames
    assert len(plan.cameras) == 3 and (tmp_path / "cow_plan_mesh.ply").is_file()
    assert tomllib.loads(path.read_text())["format"] == "disco-plan"


def test_add_rig_builds_the_default_rig(disco, demo):
    mesh, _ = demo
    bpy.context.scene.unit_settings.scale_length = 1.0
    me = bpy.data.meshes.new("cow")
    me.from_pydata((mesh.vertices / 1000.0).tolist(), [], mesh.faces.tolist())  # modelled in metres
    obj = bpy.data.objects.new("cow", me)
    bpy.context.scene.collection.objects.link(obj)
    _select([obj])
    assert bpy.ops.disco.mark_target() == {"FINISHED"}
    assert bpy.ops.disco.add_rig() == {"FINISHED"}
    roles = sorted(o.disco.role for o in bpy.context.scene.objects)
    assert roles == ["CAMERA", "CAMERA", "PROJECTOR", "TARGET", "TURNTABLE"]
    proj = bpy.context.scene.disco.projector
    assert proj.type == "LIGHT" and proj.hide_render and proj.data.energy == 0.0
    m2, r2 = _read_back(disco)
    ref = default_rig(m2, 768, 496, 6)
    for a, b in zip(r2.cameras, ref.cameras):
        assert np.allclose(a.center, b.center, atol=1e-3) and np.allclose(a.R, b.R, atol=1e-5)
        assert np.allclose(a.K, b.K, rtol=1e-5) and (a.width, a.height) == (768, 496)
    assert np.allclose(r2.projector.position, ref.projector.position, atol=1e-3)
    assert bpy.ops.disco.compute_coverage() == {"FINISHED"}
    assert bpy.context.scene.disco.both_fraction > 0.5
    assert bpy.ops.disco.add_rig() == {"FINISHED"}  # a complete rig: nothing more is added
    assert len(bpy.context.scene.objects) == 5


def test_disco_errors_become_reports(disco, demo):
    mesh, rig = demo
    _build(mesh, rig)
    bpy.context.scene.disco.projector = None
    with pytest.raises(RuntimeError, match="no laser projector"):
        bpy.ops.disco.compute_coverage()
    me = bpy.data.meshes.new("broken")
    me.from_pydata([(0, 0, 0), (1, 0, 0), (0, 1, 0), (5, 5, 5)], [], [(0, 1, 2)])  # a loose vertex
    obj = bpy.data.objects.new("broken", me)
    bpy.context.scene.collection.objects.link(obj)
    _select([obj])
    with pytest.raises(RuntimeError, match="not used by any face"):
        bpy.ops.disco.mark_target()
    assert bpy.context.scene.disco.target.name == "cow"  # unchanged
