"""The Relight and Compare panels of the "DISCO" sidebar tab (issue #5: the relight node and the Cycles
comparison). They act on the active DISCO model; what the operators did last is read from the model's
custom properties (``disco_relight``, ``disco_twin``, ``disco_compare``)."""
import bpy

from . import compat
from .lights_io import SLIDE_NODE
from .relight_node import GLOBAL_ATTRIBUTE, material_name


class _DiscoPanel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "DISCO"


def _model(context):
    o = context.active_object
    return o if o is not None and o.type == "MESH" and o.disco.role == "MODEL" else None


def _light_counts(context) -> str:
    kinds = {}
    for o in context.view_layer.objects:
        if o.type == "LIGHT" and not o.hide_render and o.data.energy > 0:
            t = o.data.type
            nt = compat.node_tree(o.data)
            if t == "SPOT" and nt is not None and nt.nodes.get(SLIDE_NODE) is not None:
                t = "PROJECTOR"
            kinds[t] = kinds.get(t, 0) + 1
    return ", ".join(f"{n} {k.lower()}" for k, n in sorted(kinds.items())) or "no lights"


class DISCO_PT_relight(_DiscoPanel, bpy.types.Panel):
    bl_label = "Relight"
    bl_idname = "DISCO_PT_relight"

    def draw(self, context):
        layout = self.layout
        obj = _model(context)
        col = layout.column(align=True)
        col.label(text=f"Lights: {_light_counts(context)}", icon="LIGHT")
        col.operator("disco.add_projector", icon="LIGHT_SPOT")
        layout.separator()
        if obj is None:
            layout.label(text="Select an imported DISCO model", icon="INFO")
            return
        col = layout.column(align=True)
        row = col.row(align=True)
        op = row.operator("disco.relight", icon="SHADING_RENDERED")
        op.terms, op.fresnel = "BOTH", True
        row.prop(context.scene.disco, "live_relight", toggle=True, icon="RECORD_ON")
        row = col.row(align=True)
        row.operator("disco.export_camera", icon="EXPORT")
        row.operator("disco.import_camera", icon="IMPORT")
        rec = obj.get("disco_relight")
        if rec is not None:
            col.label(text=f"{len(rec['lights'])} light(s), {'+'.join(rec['terms'])}, "
                           f"{rec['seconds_relight']:.2f} s", icon="CHECKMARK")
            mat = bpy.data.materials.get(material_name(obj.name))
            col.label(text=f"Material '{mat.name}'" if mat else "no material", icon="MATERIAL")
            if obj.data.color_attributes.get(GLOBAL_ATTRIBUTE) is not None:
                col.label(text=f"Global term: attribute '{GLOBAL_ATTRIBUTE}'", icon="GROUP_VCOL")


class DISCO_PT_compare(_DiscoPanel, bpy.types.Panel):
    bl_label = "Compare"
    bl_idname = "DISCO_PT_compare"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.layout
        obj = _model(context)
        if obj is None:
            layout.label(text="Select an imported DISCO model", icon="INFO")
            return
        col = layout.column(align=True)
        col.operator("disco.build_twin", icon="DUPLICATE")
        tw = obj.get("disco_twin")
        if tw is not None:
            r = [float(x) for x in tw["radius_mm"]]
            col.label(text=f"Twin '{tw['object']}'", icon="MATERIAL")
            col.label(text="Radius (mm): " + ", ".join(f"{x:.2f}" for x in r))
            col.label(text=f"IOR {float(tw['ior']):.3f}")
        layout.separator()
        row = layout.row()
        row.enabled = tw is not None and context.scene.camera is not None
        row.operator("disco.compare", icon="RENDER_STILL")
        if context.scene.camera is None:
            layout.label(text="The scene needs a camera", icon="ERROR")
        rec = obj.get("disco_compare")
        if rec is not None:
            col = layout.column(align=True)
            for key in ("relit_vs_twin", "relit_vs_truth", "twin_vs_truth"):
                if key in rec:
                    col.label(text=f"{key.replace('_', ' ')}: {float(rec[key]['rel_rmse']):.3f} rel. RMSE, "
                                   f"{float(rec[key]['psnr_db']):.1f} dB")
            col.label(text=str(rec["directory"]), icon="FILE_FOLDER")
