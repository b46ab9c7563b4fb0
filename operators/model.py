"""Model import: a NAME.disco bundle becomes a mesh object with its atlas UVs, per-vertex attributes and
float images; F stays in the bundle (memory-mapped when relighting), referenced by ``Object.disco.bundle_path``."""
import os

import bpy
import numpy as np

from ..disco_addon import images, mesh_io, rig_objects
from ..disco_addon.properties import plan_settings
from ..disco_core.errors import DiscoError
from ..disco_core.model.arrays import load_model_arrays

#: prefix of the per-vertex attributes an imported model carries (disco_observed, disco_confidence, ...)
ATTRIBUTE_PREFIX = "disco_"


def image_name(obj_name: str, key: str) -> str:
    """The Blender image holding texture ``key`` of model object ``obj_name``."""
    return f"{obj_name}.{key}"


class DISCO_OT_import_model(bpy.types.Operator):
    """Import a DISCO model bundle (a NAME.disco folder): mesh, atlas UVs, masks and textures"""

    bl_idname = "disco.import_model"
    bl_label = "Import DISCO model"
    bl_options = {"REGISTER", "UNDO"}

    directory: bpy.props.StringProperty(name="Bundle", subtype="DIR_PATH",
                                        description="The NAME.disco folder")
    filter_folder: bpy.props.BoolProperty(default=True, options={"HIDDEN"})

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        path = os.path.normpath(bpy.path.abspath(self.directory))
        if os.path.basename(path) == "model.json":
            path = os.path.dirname(path)
        try:
            arrays = load_model_arrays(path)
            frame = rig_objects.turntable_frame(context.scene, plan_settings(context.scene.disco))
        except DiscoError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        me = mesh_io.new_mesh(arrays.name, arrays.vertices, arrays.faces, arrays.corner_uv)
        for key, values in arrays.point_attributes.items():
            mesh_io.set_point_attribute(me, ATTRIBUTE_PREFIX + key, values)
        obj = bpy.data.objects.new(arrays.name, me)
        context.scene.collection.objects.link(obj)
        # local coordinates stay the bundle's millimetres; the placement carries unit and turntable pose
        obj.matrix_world = rig_objects.to_matrix(frame.object_from_mm(np.eye(4)))
        obj.disco.role = "MODEL"
        obj.disco.bundle_path = str(arrays.path)
        for key, rgba in arrays.images.items():
            images.float_image(image_name(obj.name, key), rgba)
        for o in context.selected_objects:
            o.select_set(False)
        obj.select_set(True)
        context.view_layer.objects.active = obj
        info = arrays.info
        self.report({"INFO"}, f"{obj.name}: {len(arrays.vertices)} vertices, F {info['F_dtype']} "
                              f"{'with' if info['has_local'] else 'without'} local term, {len(arrays.images)} textures")
        return {"FINISHED"}
