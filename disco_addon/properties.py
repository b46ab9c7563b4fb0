"""Property groups: ``Scene.disco`` (the scan plan's settings and last results) and ``Object.disco``
(the role an object plays: scan target, turntable axis, rig camera, laser projector, imported model).

Rig objects are ordinary Blender objects; their role is what makes them part of the rig, so an artist
can move, duplicate or delete them like anything else. Settings are copied into plain settings objects
(:func:`plan_settings`) before any ``disco_core`` call.
"""
from dataclasses import dataclass

import bpy

ROLES = (
    ("NONE", "None", "Not part of the DISCO rig"),
    ("TARGET", "Scan target", "The object to scan"),
    ("TURNTABLE", "Turntable axis", "Origin = turntable centre, local +Z = its axis"),
    ("CAMERA", "Rig camera", "A camera position of the rig (looks down its local -Z)"),
    ("PROJECTOR", "Laser projector", "The galvo laser projector (beam along its local -Z)"),
    ("MODEL", "DISCO model", "A model imported from a NAME.disco bundle"),
)
UNITS = (
    ("SCENE", "Scene units", "One Blender unit is the scene's Unit Scale in metres"),
    ("MM", "Millimetres", "One Blender unit is 1 mm"),
    ("CM", "Centimetres", "One Blender unit is 1 cm"),
    ("M", "Metres", "One Blender unit is 1 m"),
    ("IN", "Inches", "One Blender unit is 1 inch"),
)
HEATMAPS = (
    ("state", "Lit / seen / both", "Red: neither, orange: lit only, blue: seen only, green: both in one view"),
    ("both_count", "Views with both", "How many views light and see the point"),
    ("lit_count", "Turntable poses lit", "How many turntable poses light the point"),
    ("seen_count", "Views seen", "How many views see the point"),
)


def _live_toggled(self, context):
    from . import live

    live.toggled(self, context)


def _is_mesh(self, obj):
    return obj.type == "MESH"


class DISCO_PG_object(bpy.types.PropertyGroup):
    role: bpy.props.EnumProperty(name="DISCO role", items=ROLES, default="NONE")
    width: bpy.props.IntProperty(name="Width", description="Rig camera image width (pixels)", default=768,
                                 min=8, max=16384)
    height: bpy.props.IntProperty(name="Height", description="Rig camera image height (pixels)", default=496,
                                  min=8, max=16384)
    bundle_path: bpy.props.StringProperty(
        name="Bundle", description="The NAME.disco bundle this model came from (F stays there, memory-mapped)",
        subtype="DIR_PATH")


class DISCO_PG_scene(bpy.types.PropertyGroup):
    target: bpy.props.PointerProperty(name="Scan target", type=bpy.types.Object, poll=_is_mesh)
    turntable: bpy.props.PointerProperty(name="Turntable", type=bpy.types.Object,
                                         description="Empty: origin = turntable centre, local +Z = axis "
                                                     "(none: the world origin and +Z)")
    projector: bpy.props.PointerProperty(name="Projector", type=bpy.types.Object,
                                         description="Laser projector (beam along its local -Z)")
    unit: bpy.props.EnumProperty(name="Unit", items=UNITS, default="SCENE",
                                 description="What one Blender unit is, to convert the scene to millimetres")
    turntable_steps: bpy.props.IntProperty(name="Turntable steps", default=6, min=1, max=360,
                                           description="Turntable angles per camera position, equally spaced")
    turntable_start_deg: bpy.props.FloatProperty(name="First angle", default=0.0, min=-360.0, max=360.0)
    grid_step_mm: bpy.props.FloatProperty(name="Laser spacing (mm)", default=1.0, min=0.05, max=50.0,
                                          description="Spacing of laser spots on the object (paper: ~1 mm)")
    beam_radius_mm: bpy.props.FloatProperty(name="Beam radius (mm)", default=1.0, min=0.0, max=10.0)
    frame_storage: bpy.props.EnumProperty(name="Storage", default="float",
                                          items=(("float", "Float", "32-bit float EXR frames, exact"),
                                                 ("half", "Half", "16-bit half EXR frames")))
    frame_compression: bpy.props.EnumProperty(
        name="Compression", default="zip",
        items=tuple((c, c.upper(), f"EXR {c} compression") for c in ("none", "rle", "zips", "zip", "piz")))
    heatmap: bpy.props.EnumProperty(name="Heat map", items=HEATMAPS, default="state")
    live_relight: bpy.props.BoolProperty(
        name="Live", default=False, update=lambda self, context: _live_toggled(self, context),
        description="Relight the models by themselves when a light, the world or an occluder changes (coarse "
                    "first, then refined, in the background) and on every frame of playback and renders")
    suggest_count: bpy.props.IntProperty(name="Cameras", default=1, min=1, max=12,
                                         description="How many camera positions to suggest")
    suggest_candidates: bpy.props.IntProperty(name="Candidates", default=48, min=4, max=512,
                                              description="Positions tried on a sphere around the object")
    # last results (shown by the Scan plan panel)
    has_results: bpy.props.BoolProperty(default=False)
    lit_fraction: bpy.props.FloatProperty(name="Lit", subtype="FACTOR", min=0.0, max=1.0)
    seen_fraction: bpy.props.FloatProperty(name="Seen", subtype="FACTOR", min=0.0, max=1.0)
    both_fraction: bpy.props.FloatProperty(name="Both", subtype="FACTOR", min=0.0, max=1.0)
    frames: bpy.props.IntProperty(name="Frames")
    duration_s: bpy.props.FloatProperty(name="Time (s)")
    disk_bytes: bpy.props.FloatProperty(name="Disk (bytes)")
    warnings: bpy.props.StringProperty(name="Warnings")


@dataclass(frozen=True)
class PlanSettings:
    """The Scan plan settings, copied out of :class:`DISCO_PG_scene`."""

    unit: str
    turntable_deg: tuple
    grid_step_mm: float
    beam_radius_mm: float
    storage: str
    compression: str
    heatmap: str
    suggest_count: int
    suggest_candidates: int


def plan_settings(props: DISCO_PG_scene) -> PlanSettings:
    n = int(props.turntable_steps)
    start = float(props.turntable_start_deg)
    return PlanSettings(props.unit.lower(), tuple(start + 360.0 * i / n for i in range(n)), float(props.grid_step_mm),
                        float(props.beam_radius_mm), props.frame_storage, props.frame_compression, props.heatmap,
                        int(props.suggest_count), int(props.suggest_candidates))
