"""The "DISCO" tab of the 3D viewport's sidebar: Scan plan (with its results), Model, Relight, Compare.

Relight and Compare are in :mod:`.panels_relight` (re-exported here).
"""
import bpy

from ..operators.plan import COVERAGE_COLOR


class _DiscoPanel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "DISCO"


def _hms(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600} h {(s % 3600) // 60:02d} min" if s >= 3600 else f"{s // 60} min {s % 60:02d} s"


class DISCO_PT_scan_plan(_DiscoPanel, bpy.types.Panel):
    bl_label = "Scan plan"
    bl_idname = "DISCO_PT_scan_plan"

    def draw(self, context):
        props = context.scene.disco
        layout = self.layout
        col = layout.column(align=True)
        col.prop(props, "target")
        col.operator("disco.mark_target", icon="RESTRICT_SELECT_OFF")
        col.prop(props, "unit")
        layout.separator()
        col = layout.column(align=True)
        col.label(text="Rig")
        col.prop(props, "turntable")
        col.prop(props, "projector")
        cams = [o for o in context.scene.objects if o.disco.role == "CAMERA"]
        col.label(text=f"{len(cams)} rig camera{'s' if len(cams) != 1 else ''}", icon="CAMERA_DATA")
        row = col.row(align=True)
        row.operator("disco.add_rig", icon="ADD")
        row.operator_menu_enum("disco.assign_role", "role", text="Assign role")
        col = layout.column(align=True)
        col.prop(props, "turntable_steps")
        col.prop(props, "turntable_start_deg")
        col.prop(props, "grid_step_mm")
        row = col.row(align=True)
        row.prop(props, "frame_storage", text="")
        row.prop(props, "frame_compression", text="")
        layout.separator()
        col = layout.column(align=True)
        col.prop(props, "heatmap")
        col.operator("disco.compute_coverage", icon="SHADING_RENDERED")
        row = col.row(align=True)
        row.prop(props, "suggest_count")
        row.prop(props, "suggest_candidates")
        col.operator("disco.suggest_cameras", icon="OUTLINER_OB_CAMERA")
        col.operator("disco.export_plan", icon="EXPORT")


class DISCO_PT_scan_results(_DiscoPanel, bpy.types.Panel):
    bl_label = "Coverage and cost"
    bl_idname = "DISCO_PT_scan_results"
    bl_parent_id = "DISCO_PT_scan_plan"

    @classmethod
    def poll(cls, context):
        return context.scene.disco.has_results

    def draw(self, context):
        props = context.scene.disco
        col = self.layout.column(align=True)
        col.label(text=f"Lit: {100 * props.lit_fraction:.1f} % of the surface")
        col.label(text=f"Seen: {100 * props.seen_fraction:.1f} %")
        col.label(text=f"Lit and seen in one view: {100 * props.both_fraction:.1f} %")
        col.separator()
        col.label(text=f"{props.frames:,} frames at 15 frames/s", icon="RENDER_ANIMATION")
        col.label(text=f"Acquisition: {_hms(props.duration_s)}", icon="TIME")
        col.label(text=f"Disk: {props.disk_bytes / 1e9:.2f} GB", icon="DISK_DRIVE")
        for w in filter(None, props.warnings.split("\n")):
            col.label(text=w, icon="ERROR")
        target = props.target
        if target is not None and target.data.color_attributes.get(COVERAGE_COLOR) is not None:
            col.label(text=f"Heat map: colour attribute '{COVERAGE_COLOR}'", icon="COLOR")


class DISCO_PT_model(_DiscoPanel, bpy.types.Panel):
    bl_label = "Model"
    bl_idname = "DISCO_PT_model"

    def draw(self, context):
        layout = self.layout
        layout.operator("disco.import_model", icon="IMPORT")
        obj = context.active_object
        if obj is not None and obj.disco.role == "MODEL":
            col = layout.column(align=True)
            col.label(text=obj.name, icon="MESH_DATA")
            col.prop(obj.disco, "bundle_path", text="")
            me = obj.data
            names = [a.name for a in me.attributes if a.name.startswith("disco_")]
            col.label(text="Attributes: " + ", ".join(n[6:] for n in names))


# the Relight and Compare panels live in their own module (the relight node and the Cycles comparison)
from .panels_relight import DISCO_PT_compare, DISCO_PT_relight  # noqa: E402,F401
