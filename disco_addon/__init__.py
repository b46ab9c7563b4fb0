"""The DISCO extension's Blender side (DESIGN.md: ``disco_addon/`` UI, ``operators/`` thin translators).

Everything that computes lives in the bundled ``disco_core`` (no ``bpy`` there); this package holds the
property groups (:mod:`.properties`), the sidebar panels (:mod:`.panels`), the preferences
(:mod:`.preferences`) and the bpy adapters that move arrays in and out of Blender in bulk
(:mod:`.mesh_io`, :mod:`.images`, :mod:`.rig_objects`). :data:`CLASSES` is the one tuple of classes,
registered in order and unregistered in reverse; :func:`unregister` removes every property and menu
entry :func:`register` added (the extension's tests check that nothing is left).
"""
import bpy

from ..operators import camera_io as _camera_ops
from ..operators import compare as _compare_ops
from ..operators import model as _model_ops
from ..operators import plan as _plan_ops
from ..operators import relight as _relight_ops
from . import live, panels, preferences, properties, relight_node

CLASSES = (
    preferences.DISCO_AddonPreferences,
    properties.DISCO_PG_object,
    properties.DISCO_PG_scene,
    _plan_ops.DISCO_OT_mark_target,
    _plan_ops.DISCO_OT_add_rig,
    _plan_ops.DISCO_OT_assign_role,
    _plan_ops.DISCO_OT_compute_coverage,
    _plan_ops.DISCO_OT_suggest_cameras,
    _plan_ops.DISCO_OT_export_plan,
    _model_ops.DISCO_OT_import_model,
    _relight_ops.DISCO_OT_relight,
    _relight_ops.DISCO_OT_add_projector,
    _compare_ops.DISCO_OT_build_twin,
    _compare_ops.DISCO_OT_compare,
    _camera_ops.DISCO_OT_export_camera,
    _camera_ops.DISCO_OT_import_camera,
    relight_node.DISCO_ShaderNodeTranslucency,
    panels.DISCO_PT_scan_plan,
    panels.DISCO_PT_scan_results,
    panels.DISCO_PT_model,
    panels.DISCO_PT_relight,
    panels.DISCO_PT_compare,
)


def _menu_import(self, context):
    self.layout.operator(_model_ops.DISCO_OT_import_model.bl_idname, text="DISCO model (.disco)")


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.disco = bpy.props.PointerProperty(type=properties.DISCO_PG_scene)
    bpy.types.Object.disco = bpy.props.PointerProperty(type=properties.DISCO_PG_object)
    bpy.types.TOPBAR_MT_file_import.append(_menu_import)
    live.register()


def unregister():
    live.unregister()
    bpy.types.TOPBAR_MT_file_import.remove(_menu_import)
    del bpy.types.Object.disco
    del bpy.types.Scene.disco
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
