"""Cameras between Blender and ``disco render`` (bpy adapter; the conversion is
:meth:`disco_core.geometry.blender_frames.TurntableFrame.camera_from_blender` and its inverse).

- ``disco.export_camera``: the scene camera, at the scene's resolution, in the selected model's millimetres,
  as a camera file in OpenCV's form (``K``, ``R``, ``t``, ``width``, ``height``; what calibration stores and
  ``disco render --camera`` reads; shift, roll and sensor fit included);
- ``disco.import_camera``: a camera file (OpenCV's form or position/target/fov) as a new camera object,
  made the scene camera, with the scene's resolution set to the file's. Export then import gives the same
  camera back (to float precision); skew and non-square pixels are refused (a Blender camera has neither).
"""
from pathlib import Path

import bpy
import numpy as np
from bpy_extras.io_utils import ExportHelper, ImportHelper
from mathutils import Matrix

from ..disco_core.errors import DiscoError, InputError
from ..disco_core.fsutil import atomic_write_bytes
from ..disco_core.render.blender_lights import model_frame
from ..disco_core.tomlio import toml_value
from .relight import model_object


def _frame(context):
    return model_frame(np.array(model_object(context).matrix_world, np.float64))


def camera_file_text(camera) -> str:
    """A camera file (``[camera]`` in OpenCV's form) for :class:`disco_core.geometry.frames.Camera`."""
    w = "camera file"
    return ("# disco camera file: x_cam = R x_world + t (mm, the model's turntable frame), pixels = K x_cam\n"
            f"[camera]\nK = {toml_value(np.asarray(camera.K), w)}\nR = {toml_value(np.asarray(camera.R), w)}\n"
            f"t = {toml_value(np.asarray(camera.t), w)}\nwidth = {int(camera.width)}\nheight = {int(camera.height)}\n")


class DISCO_OT_export_camera(bpy.types.Operator, ExportHelper):
    """Write the scene camera as a disco camera file (OpenCV K, R, t in the selected model's millimetres)"""

    bl_idname = "disco.export_camera"
    bl_label = "Export camera"
    filename_ext = ".toml"
    filter_glob: bpy.props.StringProperty(default="*.toml", options={"HIDDEN"})

    def execute(self, context):
        try:
            from .compare import blender_camera

            r = context.scene.render
            w = int(round(r.resolution_x * r.resolution_percentage / 100))
            h = int(round(r.resolution_y * r.resolution_percentage / 100))
            if context.scene.camera is None:
                raise InputError("the scene has no camera", "Export camera", "add a camera and make it the scene's")
            if abs(r.pixel_aspect_x - r.pixel_aspect_y) > 1e-9:
                raise InputError("the render has non-square pixels", "Export camera", "set Pixel Aspect X = Y")
            cam = blender_camera(context.scene, _frame(context), w, h)
            atomic_write_bytes(Path(self.filepath), camera_file_text(cam).encode())
        except DiscoError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, f"wrote {self.filepath}")
        return {"FINISHED"}


class DISCO_OT_import_camera(bpy.types.Operator, ImportHelper):
    """Add a camera from a disco camera file (OpenCV K, R, t or position/target/fov) and make it the scene's"""

    bl_idname = "disco.import_camera"
    bl_label = "Import camera"
    filename_ext = ".toml"
    filter_glob: bpy.props.StringProperty(default="*.toml", options={"HIDDEN"})

    def execute(self, context):
        try:
            from ..disco_core.render.image import load_camera

            cam = load_camera(self.filepath)
            b = _frame(context).camera_to_blender(cam)
        except DiscoError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        data = bpy.data.cameras.new(Path(self.filepath).stem)
        data.lens, data.sensor_width, data.sensor_fit = b["lens_mm"], b["sensor_width_mm"], "AUTO"
        data.shift_x, data.shift_y = b["shift_x"], b["shift_y"]
        obj = bpy.data.objects.new(Path(self.filepath).stem, data)
        context.scene.collection.objects.link(obj)
        obj.matrix_world = Matrix([list(map(float, row)) for row in b["matrix_world"]])
        r = context.scene.render
        r.resolution_x, r.resolution_y, r.resolution_percentage = b["width"], b["height"], 100
        context.scene.camera = obj
        self.report({"INFO"}, f"camera {obj.name!r} from {self.filepath}")
        return {"FINISHED"}
