"""Small Cycles renders for the comparison, with the scene's own settings put back afterwards (bpy adapter).

:func:`render_layers` renders the scene camera's view with only the given objects visible (lights stay
as they are) into a multilayer EXR and returns its passes (:func:`disco_core.render.blender_compare.read_layers`).
The settings: Cycles on the CPU, a fixed sample count and seed, no denoising, no adaptive sampling and
no clamping (the numbers are compared), a 0.01-pixel filter (every sample at the pixel centre, as
disco's one ray per pixel), a black world unless the relight used the scene's world, transparent film
(alpha = coverage), the Standard view transform, and the diffuse and glossy passes (the twin's
subsurface light is the diffuse part in Cycles 4+). Every value changed is restored in reverse order,
also when the render fails.
"""
from contextlib import contextmanager
from pathlib import Path

import bpy

from ..disco_core.errors import InputError
from ..disco_core.render.blender_compare import read_layers
from . import compat

#: object types that render geometry (hidden unless asked for)
GEOMETRY_TYPES = {"MESH", "CURVE", "CURVES", "SURFACE", "META", "FONT", "VOLUME", "POINTCLOUD", "GREASEPENCIL"}
PASSES = ("use_pass_combined", "use_pass_diffuse_direct", "use_pass_diffuse_indirect", "use_pass_diffuse_color",
          "use_pass_glossy_direct", "use_pass_glossy_indirect", "use_pass_glossy_color")


@contextmanager
def temporary(scene, view_layer, width: int, height: int, samples: int, show: set, moves: dict | None = None,
              filepath: str = "", keep_world: bool = False, casters=()):
    """Settings for :func:`render_layers` while the block runs (module docstring); ``show``: names of the
    objects to render; ``moves``: object name -> ``matrix_world`` to place it at meanwhile; ``filepath``:
    where the render is written; ``keep_world``: render with the scene's world (when the relight used it)
    instead of a black one; ``casters``: names of objects that render as shadow casters only (invisible to
    the camera: the occluders the relight saw)."""
    saved, fmt = [], []

    def put(owner, attr, value):
        if hasattr(owner, attr):
            old = getattr(owner, attr)
            saved.append((owner, attr, old.copy() if hasattr(old, "copy") else old))  # mathutils values are live
            setattr(owner, attr, value)

    world = bpy.data.worlds.new("DISCO black")
    world.color = (0.0, 0.0, 0.0)
    nt = compat.node_tree(world)
    bg = nt.nodes.get("Background") if nt is not None else None
    if bg is not None:
        bg.inputs["Strength"].default_value = 0.0
    try:
        r, c, im, vs = scene.render, scene.cycles, scene.render.image_settings, scene.view_settings
        put(r, "engine", "CYCLES")
        for attr, v in (("device", "CPU"), ("samples", int(samples)), ("use_denoising", False),
                        ("use_adaptive_sampling", False), ("filter_width", 0.01), ("sample_clamp_direct", 0.0),
                        ("sample_clamp_indirect", 0.0), ("seed", 0), ("use_animated_seed", False)):
            put(c, attr, v)
        for attr, v in (("resolution_x", int(width)), ("resolution_y", int(height)), ("resolution_percentage", 100),
                        ("pixel_aspect_x", 1.0), ("pixel_aspect_y", 1.0), ("film_transparent", True),
                        ("use_border", False), ("use_file_extension", False), ("use_compositing", False),
                        ("use_sequencer", False), ("filepath", str(filepath))):
            put(r, attr, v)
        # the file type: media type before format, when set and when put back (Blender 5 checks the pair)
        fmt = [(a, getattr(im, a)) for a in ("media_type", "file_format", "color_depth", "exr_codec") if hasattr(im, a)]
        for a, v in (("media_type", "MULTI_LAYER_IMAGE"), ("file_format", "OPEN_EXR_MULTILAYER"), ("color_depth", "32"),
                     ("exr_codec", "ZIP")):
            if hasattr(im, a):
                setattr(im, a, v)
        for attr, v in (("view_transform", "Standard"), ("look", "None"), ("exposure", 0.0), ("gamma", 1.0)):
            put(vs, attr, v)
        if not keep_world:
            put(scene, "world", world)
        for p in PASSES:
            put(view_layer, p, True)
        for o in scene.objects:
            if o.type in GEOMETRY_TYPES:
                put(o, "hide_render", o.name not in show and o.name not in casters)
                if o.name in casters:
                    put(o, "visible_camera", False)
        for name, m in (moves or {}).items():
            put(scene.objects[name], "matrix_world", m)
        yield
    finally:
        for owner, attr, value in reversed(saved):
            setattr(owner, attr, value)
        for a, v in fmt:
            setattr(scene.render.image_settings, a, v)
        bpy.data.worlds.remove(world)


def render_layers(context, path, width: int, height: int, samples: int, show: set, moves: dict | None = None,
                  keep_world: bool = False, casters=()) -> dict:
    """Render the scene camera's view of the objects named in ``show`` into the multilayer EXR ``path``;
    returns its passes (name -> ``(H, W, C) float32``, row 0 = top). ``keep_world``, ``casters``: see
    :func:`temporary`."""
    scene = context.scene
    if scene.camera is None:
        raise InputError("the scene has no camera", "Compare", "add a camera and make it the scene's camera")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with temporary(scene, context.view_layer, width, height, samples, show, moves, str(path), keep_world, casters):
        bpy.ops.render.render(write_still=True)
    return read_layers(path)
