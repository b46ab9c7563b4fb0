"""Scan plan operators: mark the target, add or tag rig objects, compute coverage, suggest cameras,
export the plan for ``disco acquire``."""
import bpy
import numpy as np
from bpy_extras.io_utils import ExportHelper

from ..disco_addon import mesh_io, preferences, rig_objects
from ..disco_addon.properties import ROLES, plan_settings
from ..disco_core.errors import DiscoError
from ..disco_core.plan.coverage import coverage_colors
from ..disco_core.plan.estimate import grid_centre, plan_scan, write_scan_plan
from ..disco_core.plan.suggest import default_rig, suggest_cameras

#: the attributes Compute coverage writes on the target (per vertex)
COVERAGE_COLOR = "disco_coverage"
COUNT_ATTRIBUTES = {"disco_lit_poses": "lit_count", "disco_seen_views": "seen_count",
                    "disco_both_views": "both_count"}


def _fail(op, exc: DiscoError):
    op.report({"ERROR"}, str(exc))
    return {"CANCELLED"}


class DISCO_OT_mark_target(bpy.types.Operator):
    """Use the active mesh as the object to scan (its unit and pose relative to the turntable)"""

    bl_idname = "disco.mark_target"
    bl_label = "Mark target"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return context.active_object is not None and context.active_object.type == "MESH"

    def execute(self, context):
        scene, obj = context.scene, context.active_object
        settings = plan_settings(scene.disco)
        try:
            mesh = mesh_io.target_mesh_mm(obj, rig_objects.turntable_frame(scene, settings))
        except DiscoError as exc:
            return _fail(self, exc)
        old = scene.disco.target
        if old is not None and old != obj and old.disco.role == "TARGET":
            old.disco.role = "NONE"
        scene.disco.target = obj
        obj.disco.role = "TARGET"
        ext = np.round(mesh.extents, 1)
        self.report({"INFO"}, f"{obj.name}: {mesh.n_vertices} vertices, {ext[0]} x {ext[1]} x {ext[2]} mm")
        return {"FINISHED"}


class DISCO_OT_add_rig(bpy.types.Operator):
    """Add what the rig lacks: the turntable axis, the laser projector and two cameras around the target"""

    bl_idname = "disco.add_rig"
    bl_label = "Add rig"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return context.scene.disco.target is not None

    def execute(self, context):
        scene = context.scene
        settings = plan_settings(scene.disco)
        prefs = preferences.get(context)
        w, h = (prefs.camera_width, prefs.camera_height) if prefs is not None else (768, 496)
        try:
            frame = rig_objects.turntable_frame(scene, settings)
            mesh = mesh_io.target_mesh_mm(scene.disco.target, frame)
            rig = default_rig(mesh, w, h, len(settings.turntable_deg), settings.grid_step_mm)
        except DiscoError as exc:
            return _fail(self, exc)
        added = []
        radius_bu = float(np.linalg.norm(mesh.extents)) / 2.0 / frame.mm_per_unit
        if scene.disco.turntable is None:
            scene.disco.turntable = rig_objects.add_turntable(scene, frame.matrix, radius_bu)
            added.append("turntable")
        if scene.disco.projector is None:
            c, r = grid_centre(mesh)  # the cone shows the bounding sphere the laser grid covers
            half = float(np.degrees(np.arcsin(min(0.99, r / np.linalg.norm(rig.projector.position - c)))))
            scene.disco.projector = rig_objects.add_projector(scene, rig.projector, frame, half)
            added.append("projector")
        if not rig_objects.rig_cameras(scene):
            for i, cam in enumerate(rig.cameras):
                rig_objects.add_camera(scene, cam, frame, f"DISCO camera {i + 1}")
            added.append(f"{len(rig.cameras)} cameras")
        self.report({"INFO"}, "added " + (", ".join(added) if added else "nothing: the rig is complete"))
        return {"FINISHED"}


class DISCO_OT_assign_role(bpy.types.Operator):
    """Make the selected objects rig cameras, the projector or the turntable axis (or take the role away)"""

    bl_idname = "disco.assign_role"
    bl_label = "Assign rig role"
    bl_options = {"REGISTER", "UNDO"}

    role: bpy.props.EnumProperty(name="Role", items=tuple(r for r in ROLES if r[0] in
                                                            ("NONE", "CAMERA", "PROJECTOR", "TURNTABLE")))

    @classmethod
    def poll(cls, context):
        return bool(context.selected_objects)

    def execute(self, context):
        scene, props = context.scene, context.scene.disco
        objs = list(context.selected_objects)
        if self.role == "CAMERA" and any(o.type != "CAMERA" for o in objs):
            self.report({"ERROR"}, "only camera objects can be rig cameras")
            return {"CANCELLED"}
        if self.role in ("PROJECTOR", "TURNTABLE") and len(objs) != 1:
            self.report({"ERROR"}, f"select exactly one object for the {self.role.lower()}")
            return {"CANCELLED"}
        for o in objs:
            if self.role == "NONE":
                if props.projector == o:
                    props.projector = None
                if props.turntable == o:
                    props.turntable = None
            o.disco.role = self.role
        if self.role == "PROJECTOR":
            props.projector = objs[0]
        elif self.role == "TURNTABLE":
            props.turntable = objs[0]
        return {"FINISHED"}


def _shade_attribute_colours(context):
    """Show colour attributes in the Solid shading of the current screen's 3D views (if there is one)."""
    screen = getattr(context, "screen", None)
    for area in (screen.areas if screen is not None else ()):
        if area.type == "VIEW_3D":
            area.spaces.active.shading.color_type = "VERTEX"


class DISCO_OT_compute_coverage(bpy.types.Operator):
    """Compute which surface the laser lights, the cameras see, and both in one view; frames, time, disk"""

    bl_idname = "disco.compute_coverage"
    bl_label = "Compute coverage"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return context.scene.disco.target is not None

    def execute(self, context):
        scene, props = context.scene, context.scene.disco
        settings = plan_settings(props)
        try:
            target, mesh, rig = rig_objects.read_scan_setup(scene, settings)
            report = plan_scan(mesh, rig, name=target.name)
        except DiscoError as exc:
            return _fail(self, exc)
        cov, est = report.coverage, report.estimate
        me = target.data
        mesh_io.set_color_attribute(me, COVERAGE_COLOR, coverage_colors(cov, settings.heatmap))
        for name, what in COUNT_ATTRIBUTES.items():
            mesh_io.set_point_attribute(me, name, getattr(cov, what), "INT")
        props.lit_fraction, props.seen_fraction = cov.lit_fraction, cov.seen_fraction
        props.both_fraction, props.frames = cov.both_fraction, est.frames
        props.duration_s, props.disk_bytes = est.duration_s, est.disk_bytes
        props.warnings = "\n".join(est.warnings)
        props.has_results = True
        _shade_attribute_colours(context)
        for w in est.warnings:
            self.report({"WARNING"}, w)
        self.report({"INFO"}, f"both {100 * cov.both_fraction:.1f} % of the surface, {est.frames} frames, "
                              f"{est.duration_s / 3600:.2f} h, {est.disk_bytes / 1e9:.2f} GB")
        return {"FINISHED"}


class DISCO_OT_suggest_cameras(bpy.types.Operator):
    """Add rig cameras where they most raise the surface that is lit and seen in the same view"""

    bl_idname = "disco.suggest_cameras"
    bl_label = "Suggest cameras"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return context.scene.disco.target is not None

    def execute(self, context):
        scene = context.scene
        settings = plan_settings(scene.disco)
        try:
            _, mesh, rig = rig_objects.read_scan_setup(scene, settings)
            sug = suggest_cameras(mesh, rig, settings.suggest_count, n_candidates=settings.suggest_candidates)
        except DiscoError as exc:
            return _fail(self, exc)
        if not sug.cameras:
            self.report({"INFO"}, "no candidate position adds coverage")
            return {"FINISHED"}
        frame = rig_objects.turntable_frame(scene, settings)
        start = len(rig_objects.rig_cameras(scene))
        for i, cam in enumerate(sug.cameras):
            rig_objects.add_camera(scene, cam, frame, f"DISCO camera {start + i + 1} (suggested)")
        self.report({"INFO"}, f"added {len(sug.cameras)} cameras: both {100 * sug.both_before:.1f} % -> "
                              f"{100 * sug.both_after:.1f} %")
        return {"FINISHED"}


class DISCO_OT_export_plan(bpy.types.Operator, ExportHelper):
    """Write the scan plan (TOML, with the target mesh beside it) for `disco acquire`"""

    bl_idname = "disco.export_plan"
    bl_label = "Export scan plan"
    filename_ext = ".toml"
    filter_glob: bpy.props.StringProperty(default="*.toml", options={"HIDDEN"})

    @classmethod
    def poll(cls, context):
        return context.scene.disco.target is not None

    def execute(self, context):
        scene = context.scene
        settings = plan_settings(scene.disco)
        try:
            target, mesh, rig = rig_objects.read_scan_setup(scene, settings)
            path, report = write_scan_plan(bpy.path.abspath(self.filepath), mesh, rig, name=target.name)
        except DiscoError as exc:
            return _fail(self, exc)
        self.report({"INFO"}, f"wrote {path} ({report.estimate.frames} frames)")
        return {"FINISHED"}
