"""Relighting a DISCO model under the scene's lights (paper §3 Eq. 1, §3.1, §8), and the projector light.

``disco.relight`` (on the active model object, ``Object.disco.role == "MODEL"``):

1. main thread: the scene's point, spot, sun and textured-spot lights
   (:func:`disco_addon.lights_io.scene_lights`) converted to disco lights in the model's own
   millimetres (:func:`disco_core.render.blender_lights.light_spec` with
   :func:`~disco_core.render.blender_lights.model_frame` of the object: wherever it was moved), and the
   world (:func:`disco_addon.lights_io.read_world`: a colour or an HDRI, an ``environment`` light,
   :func:`~disco_core.render.blender_lights.world_light`; a world disco cannot read is reported);
2. worker thread: the bundle opened once (F memory-mapped, kept for the next relight) and
   :func:`disco_core.render.relight.relight_full`, all lights summed, with every other mesh object that
   renders casting shadows on the model (:func:`disco_addon.mesh_io.scene_occluders`);
3. main thread: the global term's radiosity as the colour attribute ``disco_global`` and the local
   term as the float image ``<object>.disco_local`` (``foreach_set``), and the material with the
   DISCO Translucency node (T_rho = the imported ``<object>.T_rho``, ``IOR = eta``, ``Strength`` =
   :func:`~disco_core.render.blender_lights.radiance_scale`). What was done is recorded in the
   object's ``disco_relight`` custom property.

``disco.add_projector``: a textured spot light (the paper's Figure 10 projector) from an image file at
the 3D cursor, with the slide's field of view and a cone that covers the slide; aim it like any
spot (local -Z).
"""
import os
import time
from pathlib import Path

import bpy
import numpy as np

from ..disco_addon import images, lights_io, mesh_io, relight_node
from ..disco_core.constants import BLENDER_PROJECTOR_CONE_MARGIN
from ..disco_core.errors import DiscoError, InputError
from ..disco_core.model.bundle import load_bundle
from ..disco_core.render.blender_lights import (light_spec, model_frame, projector_spot_size, radiance_scale,
                                                slide_mapping, world_light)
from ..disco_core.render.relight import relight_full
from .background import Stage, StagedOperator
from .model import image_name

#: the image holding the local term of model object ``NAME``: ``NAME.disco_local``
LOCAL_KEY = "disco_local"
TERMS = (("BOTH", "Local + global", "The full hierarchical model (paper §3.1)"),
         ("GLOBAL", "Global only", "F alone, with T_rho"),
         ("LOCAL", "Local only", "The local term's kernels alone"))
_TERMS = {"BOTH": ("local", "global"), "GLOBAL": ("global",), "LOCAL": ("local",)}
#: open bundles by path: (model.json mtime, Model); F stays memory-mapped (or compact), the relight caches
#: stay with it. model.json is written last by every bundle write, so its mtime names the version
_MODELS: dict = {}


def open_model(path: str):
    """The bundle at ``path`` (memory-mapped or compact F), opened once per file version."""
    p = Path(path)
    f = p / "model.json"
    if not f.is_file():
        raise InputError("the model's bundle has no model.json", str(p), "import the model again or fix its Bundle path")
    key = f.stat().st_mtime_ns
    hit = _MODELS.get(str(p))
    if hit is None or hit[0] != key:
        _MODELS[str(p)] = (key, load_bundle(p, mmap=True))
    return _MODELS[str(p)][1]


def model_object(context):
    obj = context.active_object
    if obj is None or obj.type != "MESH" or obj.disco.role != "MODEL":
        raise InputError("no DISCO model selected", "Relight", "import a model (DISCO > Model) and select it")
    if not obj.disco.bundle_path:
        raise InputError(f"{obj.name!r} has no bundle path", "Relight", "set it in DISCO > Model")
    return obj


def gather(context, obj) -> tuple[list, float]:
    """``(lights as LightSpecs in the model's mm, mm per Blender unit)`` of the scene (main thread)."""
    frame = model_frame(np.array(obj.matrix_world, np.float64))
    found = [light_spec(bl, frame) for _, bl in lights_io.scene_lights(context)]
    world = lights_io.read_world(context.scene)
    sky = world_light(world, frame) if world is not None else None
    if sky is not None:
        found.append(sky)
    if not found:
        raise InputError("the scene has no lights that render", "Relight",
                         "add a point, spot or sun light (or DISCO > Add projector), or light the world")
    return found, float(frame.mm_per_unit)


def relight_stages(context, obj, terms: str, fresnel: bool) -> tuple[list, dict]:
    """The stages of a relight of ``obj`` and their shared state (used by the compare operator too)."""
    lights, mm = gather(context, obj)
    occluders = mesh_io.scene_occluders(context, obj, model_frame(np.array(obj.matrix_world, np.float64)))
    state = {"obj_name": obj.name, "bundle": bpy.path.abspath(obj.disco.bundle_path), "lights": lights, "mm": mm,
             "occluders": occluders}

    def compute(s):
        t = time.perf_counter()
        model = open_model(s["bundle"])
        s["t_open"] = time.perf_counter() - t
        t = time.perf_counter()
        envs = [l for l in s["lights"] if l.type == "environment"]
        transfer = None
        if envs and all(l.image is None for l in envs) and getattr(model, "atlas", None) is not None:
            # a world of one colour is a uniform sky (order 0): the precomputed transfer is exact for it and, once
            # built for the model, costs milliseconds; an HDRI is integrated exactly
            from ..disco_core.render.env_transfer import EnvironmentTransfer

            transfer = EnvironmentTransfer.build(model, fresnel=fresnel, occluders=s["occluders"])
        s["relit"] = relight_full(model, s["lights"], _TERMS[terms], fresnel, env_transfer=transfer,
                                  occluders=s["occluders"]).summed()
        s["t_relight"] = time.perf_counter() - t
        s["model"] = model

    def write(s):
        apply_relit(bpy.data.objects[s["obj_name"]], s["model"], s["relit"], s["mm"])
        rec = {"lights": [l.name for l in s["lights"]], "types": [l.type for l in s["lights"]],
               "terms": list(s["relit"].terms), "fresnel": bool(fresnel), "seconds_relight": s["t_relight"],
               "occluders": [m.name for m in s["occluders"]],
               "seconds_open": s["t_open"], "radiance_scale": radiance_scale(s["mm"])}
        bpy.data.objects[s["obj_name"]]["disco_relight"] = rec

    return [Stage("relighting", compute, thread=True), Stage("writing images", write)], state


def apply_relit(obj, model, relit, mm_per_unit: float) -> None:
    """Write a summed :class:`~disco_core.render.relight.Relit` into Blender: ``disco_global``
    (per-vertex RGBA), ``<obj>.disco_local`` (float image, RGBA) and the DISCO material."""
    me = obj.data
    n = len(me.vertices)
    g = np.asarray(relit.global_vertex[0], np.float32)
    if g.shape != (n, 3):
        raise InputError(f"the relit model has {g.shape[0]} vertices, the object {n}", obj.name,
                         "import the model again (its mesh was edited)")
    rgba = np.concatenate([g, np.ones((n, 1), np.float32)], axis=1)
    attr = me.color_attributes.get(relight_node.GLOBAL_ATTRIBUTE)
    if attr is not None and (attr.data_type != "FLOAT_COLOR" or attr.domain != "POINT"):
        me.color_attributes.remove(attr)
        attr = None
    if attr is None:
        attr = me.color_attributes.new(relight_node.GLOBAL_ATTRIBUTE, "FLOAT_COLOR", "POINT")
    attr.data.foreach_set("color", rgba.ravel())
    me.update()
    local = None
    if relit.local_texels is not None:
        t = np.asarray(relit.local_texels[0], np.float32)
        local = images.float_image(image_name(obj.name, LOCAL_KEY),
                                   np.concatenate([t, np.ones(t.shape[:2] + (1,), np.float32)], axis=2))
    detail = bpy.data.images.get(image_name(obj.name, "T_rho")) if relit.T_rho is not None else None
    relight_node.ensure_material(obj, detail, local, float(model.eta), radiance_scale(mm_per_unit))


class DISCO_OT_relight(StagedOperator, bpy.types.Operator):
    """Relight the selected DISCO model under the scene's point, spot, sun and projector lights"""

    bl_idname = "disco.relight"
    bl_label = "Relight"
    bl_options = {"REGISTER"}

    terms: bpy.props.EnumProperty(name="Terms", items=TERMS, default="BOTH")
    fresnel: bpy.props.BoolProperty(name="Fresnel", default=True,
                                    description="Fresnel transmittance where light enters and leaves (Eq. 1)")

    @classmethod
    def poll(cls, context):
        o = context.active_object
        return o is not None and o.type == "MESH" and o.disco.role == "MODEL"

    def stages(self, context):
        return relight_stages(context, model_object(context), self.terms, self.fresnel)

    def finish(self, context, s):
        self.report({"INFO"}, f"{s['obj_name']}: relit under {len(s['lights'])} light(s) in "
                              f"{s['t_relight']:.2f} s ({', '.join(s['relit'].terms)})")

    @classmethod
    def unregister(cls):
        _MODELS.clear()


class DISCO_OT_add_projector(bpy.types.Operator):
    """Add a projector: a spot light showing an image (the slide) over a given field of view"""

    bl_idname = "disco.add_projector"
    bl_label = "Add projector"
    bl_options = {"REGISTER", "UNDO"}

    filepath: bpy.props.StringProperty(name="Slide", subtype="FILE_PATH")
    filter_image: bpy.props.BoolProperty(default=True, options={"HIDDEN"})
    fov_deg: bpy.props.FloatProperty(name="Field of view", default=30.0, min=1.0, max=150.0,
                                     description="Full horizontal angle the slide covers (degrees)")
    power: bpy.props.FloatProperty(name="Power (W)", default=10.0, min=0.0,
                                   description="As a spot light's power: intensity = power / (4 pi) per sr")

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        path = bpy.path.abspath(self.filepath)
        if not os.path.isfile(path):
            self.report({"ERROR"}, f"{path}: slide image not found — pick a PNG or EXR")
            return {"CANCELLED"}
        try:
            img = bpy.data.images.load(path, check_existing=True)
            w, h = img.size
            if w < 1 or h < 1:
                raise InputError("the slide image is empty or unreadable", path, "pick a PNG or EXR")
            mapping = slide_mapping(self.fov_deg, w / h)
        except (DiscoError, RuntimeError) as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        data = bpy.data.lights.new(f"Projector {Path(path).stem}", "SPOT")
        data.energy, data.shadow_soft_size, data.spot_blend = self.power, 0.0, 0.0
        data.spot_size = min(projector_spot_size(self.fov_deg, w / h) * BLENDER_PROJECTOR_CONE_MARGIN, np.pi)
        data.show_cone = True
        obj = bpy.data.objects.new(data.name, data)
        context.scene.collection.objects.link(obj)
        obj.location = context.scene.cursor.location
        lights_io.set_slide(obj, img, mapping)
        for o in context.selected_objects:
            o.select_set(False)
        obj.select_set(True)
        context.view_layer.objects.active = obj
        self.report({"INFO"}, f"{obj.name}: slide {w} x {h}, {self.fov_deg:g} deg across; aim it with its -Z axis")
        return {"FINISHED"}
