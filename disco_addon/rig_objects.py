"""Rig objects <-> :class:`disco_core.plan.coverage.ScanRig` (bpy adapter; conversions in disco_core).

The rig is made of ordinary objects carrying a role (``Object.disco.role``): the turntable axis (an
arrow empty: origin = plate centre, +Z = axis), rig cameras (camera objects; image size in
``Object.disco.width/height``) and the laser projector (a spot light that never renders, so its cone
shows the beam in the viewport; any object whose local -Z is the beam works). Every pose goes through
:class:`disco_core.geometry.blender_frames.TurntableFrame` — nothing here converts axes or units.
"""
import bpy
import numpy as np
from mathutils import Matrix

from ..disco_core.errors import InputError
from ..disco_core.geometry.blender_frames import TurntableFrame, mm_per_blender_unit
from ..disco_core.geometry.frames import Camera
from ..disco_core.plan.coverage import ScanRig
from .mesh_io import target_mesh_mm
from .properties import PlanSettings

#: sensor width (mm) of the Blender cameras this extension creates (Blender's default)
SENSOR_WIDTH_MM = 36.0


def _matrix(obj) -> np.ndarray:
    """An object's ``matrix_world`` as a (4, 4) float64 array (rows = mathutils rows)."""
    return np.array(obj.matrix_world, dtype=np.float64)


def to_matrix(m) -> Matrix:
    """A (4, 4) array (row-major) as a mathutils ``Matrix``."""
    return Matrix(np.asarray(m, dtype=np.float64).tolist())


def turntable_frame(scene, settings: PlanSettings) -> TurntableFrame:
    """The scene's turntable frame: the ``Scene.disco.turntable`` object's placement (or the world
    origin) and the millimetres per Blender unit of ``settings.unit``."""
    mm = mm_per_blender_unit(settings.unit, float(scene.unit_settings.scale_length))
    tt = scene.disco.turntable
    return TurntableFrame(_matrix(tt) if tt is not None else np.eye(4), mm)


def rig_cameras(scene) -> list:
    """Objects with the rig camera role, sorted by name."""
    return sorted((o for o in scene.objects if o.disco.role == "CAMERA"), key=lambda o: o.name)


def camera_of(obj, frame: TurntableFrame) -> Camera:
    """A rig camera object as a disco camera (turntable frame, mm; at turntable angle 0 = the lab)."""
    if obj.type != "CAMERA":
        raise InputError(f"object {obj.name!r} has the camera role but is a {obj.type.lower()}", obj.name,
                         "give the role to camera objects only")
    d = obj.data
    if d.type != "PERSP":
        raise InputError(f"camera {obj.name!r} is {d.type.lower()}", obj.name, "use a perspective camera")
    return frame.camera_from_blender(_matrix(obj), d.lens, d.sensor_width, obj.disco.width, obj.disco.height,
                                     d.sensor_height, d.sensor_fit, d.shift_x, d.shift_y)


def read_scan_setup(scene, settings: PlanSettings):
    """``(target object, Mesh in mm, ScanRig)`` from the scene's marked objects."""
    props = scene.disco
    target = props.target
    if target is None:
        raise InputError("no scan target", "Scan plan", "select the object to scan and press Mark target")
    if props.projector is None:
        raise InputError("the rig has no laser projector", "Scan plan", "press Add rig, or pick a projector")
    frame = turntable_frame(scene, settings)
    mesh = target_mesh_mm(target, frame)
    cams = rig_cameras(scene)
    rig = ScanRig(tuple(camera_of(o, frame) for o in cams), settings.turntable_deg,
                  frame.projector_from_blender(_matrix(props.projector)), settings.grid_step_mm, None,
                  settings.storage, settings.compression, tuple(o.name for o in cams), settings.beam_radius_mm)
    return target, mesh, rig


def _link(scene, obj):
    scene.collection.objects.link(obj)
    return obj


def add_camera(scene, camera: Camera, frame: TurntableFrame, name: str):
    """A camera object with the rig camera role showing ``camera`` (turntable frame at angle 0)."""
    b = frame.camera_to_blender(camera, SENSOR_WIDTH_MM)
    data = bpy.data.cameras.new(name)
    data.lens, data.sensor_width, data.sensor_fit = b["lens_mm"], SENSOR_WIDTH_MM, "AUTO"
    data.shift_x, data.shift_y = b["shift_x"], b["shift_y"]
    obj = _link(scene, bpy.data.objects.new(name, data))
    obj.matrix_world = to_matrix(b["matrix_world"])
    obj.disco.role, obj.disco.width, obj.disco.height = "CAMERA", b["width"], b["height"]
    return obj


def add_projector(scene, projector, frame: TurntableFrame, half_angle_deg: float, name: str = "DISCO projector"):
    """The laser projector as a spot light that never renders (``hide_render``, no energy): its cone
    of ``half_angle_deg`` shows the laser grid's extent."""
    data = bpy.data.lights.new(name, "SPOT")
    data.energy = 0.0
    data.spot_size = float(np.radians(2.0 * min(max(half_angle_deg, 1.0), 80.0)))
    data.show_cone = True
    obj = _link(scene, bpy.data.objects.new(name, data))
    obj.matrix_world = to_matrix(frame.projector_to_blender(projector))
    obj.hide_render = True
    obj.disco.role = "PROJECTOR"
    return obj


def add_turntable(scene, frame_matrix: np.ndarray, size: float, name: str = "DISCO turntable"):
    """An arrow empty (local +Z = the turntable axis) at ``frame_matrix (4, 4)`` (Blender world)."""
    obj = _link(scene, bpy.data.objects.new(name, None))
    obj.empty_display_type = "SINGLE_ARROW"
    obj.empty_display_size = float(size)
    obj.matrix_world = to_matrix(frame_matrix)
    obj.disco.role = "TURNTABLE"
    return obj
