"""The Cycles twin and the comparison (paper §8; the homogeneous baseline of §2.1 as Cycles renders it).

``disco.build_twin``: :func:`disco_core.render.dipole_fit.fit_dipole` of the model (worker thread),
then the twin object with its Random Walk material (:mod:`disco_addon.twin`, parameters from
:func:`disco_core.render.cycles_twin.twin_from_fit`).

``disco.compare``: relight (as ``disco.relight``), then from the scene camera, under the same lights:

- a Cycles render of the relit model (the DISCO Translucency node) and one of the twin in its place
  (:mod:`disco_addon.cycles_render`; the twin's subsurface light is its diffuse passes, the combined
  image with its surface reflection is kept as ``twin_combined``);
- disco_core's own image of the relit model (:func:`disco_core.render.image.render_model_image`: what
  the node should show, a check of the node);
- where the capture's ground truth exists (:func:`~disco_core.render.blender_compare.truth_scene_path`),
  the truth (:func:`disco_core.simulate.truth_render.truth_image`) and the fitted homogeneous material
  rendered exactly (``dipole``: what the twin should show, a check of the twin);

and :func:`disco_core.render.blender_compare.write_comparison` writes EXR and PNG renders, the
side-by-side image and ``compare.json`` into the output folder. Every image is in Blender radiance
(disco's mW mm^-2 sr^-1 times :func:`~disco_core.render.blender_lights.radiance_scale`). A summary
goes into the model's ``disco_compare`` custom property.
"""
import os
import time

import bpy
import numpy as np

from ..disco_addon import cycles_render, twin
from ..disco_core.errors import DiscoError, InputError
from ..disco_core.optics.dipole import Material
from ..disco_core.render.blender_compare import coverage_mask, subsurface_part, truth_scene_path, write_comparison
from ..disco_core.render.blender_lights import model_frame, radiance_scale
from ..disco_core.render.cycles_twin import twin_from_fit
from ..disco_core.render.dipole_fit import fit_dipole
from ..disco_core.render.image import render_model_image
from ..disco_core.simulate.material_field import MaterialField
from .background import Stage, StagedOperator
from .relight import TERMS, model_object, open_model, relight_stages

#: truth renderer surface samples for the comparison (the demo's evaluation uses 20000)
TRUTH_SAMPLES = 20000


class DISCO_OT_build_twin(StagedOperator, bpy.types.Operator):
    """Fit a homogeneous dipole material to the model's F and build its Cycles Random Walk twin"""

    bl_idname = "disco.build_twin"
    bl_label = "Build Cycles twin"
    bl_options = {"REGISTER"}

    mapping: bpy.props.EnumProperty(
        name="Mapping", default="APPEARANCE",
        items=(("APPEARANCE", "Albedo and diffusion length", "Base Color = the fit's total diffuse reflectance, "
                "radius for its diffusion length (closest to the fitted dipole)"),
               ("MEDIUM", "Coefficients", "Cycles walks the fitted sigma_a and sigma_s' themselves")))

    @classmethod
    def poll(cls, context):
        o = context.active_object
        return o is not None and o.type == "MESH" and o.disco.role == "MODEL"

    def stages(self, context):
        obj = model_object(context)
        state = {"obj_name": obj.name, "bundle": bpy.path.abspath(obj.disco.bundle_path),
                 "mm": model_frame(np.array(obj.matrix_world, np.float64)).mm_per_unit}

        def fit(s):
            s["fit"] = fit_dipole(open_model(s["bundle"]))

        def build(s):
            f = s["fit"]
            p = twin_from_fit(f, s["mm"], self.mapping.lower())
            info = {"mapping": self.mapping.lower(), "eta": float(f.eta),
                    "fit_log_rmse": [float(x) for x in f.log_rmse],
                    "fit_seconds": float(f.seconds),
                    "total_reflectance_halfspace": [float(x) for x in f.total_reflectance_halfspace]}
            s["twin"] = twin.make_twin(bpy.context, bpy.data.objects[s["obj_name"]], p, info).name
            s["params"] = p

        return [Stage("fitting the homogeneous dipole", fit, thread=True), Stage("building the twin", build)], state

    def finish(self, context, s):
        p = s["params"]
        self.report({"INFO"}, f"{s['twin']}: sigma_a {np.round(p.sigma_a, 4).tolist()}, sigma_s' "
                              f"{np.round(p.sigma_s_prime, 3).tolist()} /mm, radius "
                              f"{np.round(p.radius_mm, 2).tolist()} mm, fit in {s['fit'].seconds:.1f} s")


def _size(scene, long_side: int) -> tuple[int, int]:
    """Render size with the scene's aspect and ``long_side`` pixels along the longer side."""
    w, h = scene.render.resolution_x, scene.render.resolution_y
    if w >= h:
        return int(long_side), max(1, int(round(long_side * h / w)))
    return max(1, int(round(long_side * w / h))), int(long_side)


def blender_camera(scene, frame, width: int, height: int, obj=None):
    """The scene camera as a disco camera in ``frame``'s millimetres, for a ``width x height`` image;
    raises :class:`InputError` when its clip range cuts ``obj`` (disco's cameras do not clip)."""
    cam = scene.camera
    d = cam.data
    if d.type != "PERSP":
        raise InputError(f"camera {cam.name!r} is {d.type.lower()}", "Compare", "use a perspective camera")
    if obj is not None:
        m = np.array(obj.matrix_world, np.float64)
        corners = np.array([list(c) for c in obj.bound_box], np.float64) @ m[:3, :3].T + m[:3, 3]
        dist = np.linalg.norm(corners - np.array(cam.matrix_world.translation), axis=1)
        if dist.min() < d.clip_start or dist.max() > d.clip_end:
            raise InputError(f"camera {cam.name!r} clips {obj.name!r} (clip {d.clip_start:g} - {d.clip_end:g}, the "
                             f"object at {dist.min():.4g} - {dist.max():.4g})", "Compare",
                             f"set the camera's Clip Start below {0.5 * dist.min():.3g} and Clip End above "
                             f"{2.0 * dist.max():.3g}")
    return frame.camera_from_blender(np.array(cam.matrix_world, np.float64), d.lens, d.sensor_width, width, height,
                                     d.sensor_height, d.sensor_fit, d.shift_x, d.shift_y)


class DISCO_OT_compare(StagedOperator, bpy.types.Operator):
    """Render the relit model and its Cycles twin from the scene camera and compare them (and the truth)"""

    bl_idname = "disco.compare"
    bl_label = "Compare with Cycles"
    bl_options = {"REGISTER"}

    directory: bpy.props.StringProperty(name="Output folder", subtype="DIR_PATH",
                                        description="Where the renders, side-by-side image and compare.json go")
    resolution: bpy.props.IntProperty(name="Resolution", default=96, min=8, max=2048,
                                      description="Pixels along the longer side (the scene's aspect)")
    samples: bpy.props.IntProperty(name="Samples", default=32, min=1, max=65536,
                                   description="Cycles samples per pixel")
    terms: bpy.props.EnumProperty(name="Terms", items=TERMS, default="BOTH")
    fresnel: bpy.props.BoolProperty(name="Fresnel", default=True)
    truth: bpy.props.BoolProperty(name="Ground truth", default=True,
                                  description="Also render the capture's ground truth when the bundle has one")
    modal: bpy.props.BoolProperty(default=False, options={"HIDDEN", "SKIP_SAVE"})

    @classmethod
    def poll(cls, context):
        o = context.active_object
        return o is not None and o.type == "MESH" and o.disco.role == "MODEL"

    def invoke(self, context, event):
        if not self.directory:
            base = bpy.path.abspath("//") if bpy.data.filepath else bpy.app.tempdir
            self.directory = os.path.join(base, "disco_compare")
        self.modal = True  # from the UI: the dialog's OK runs the stages modally
        return context.window_manager.invoke_props_dialog(self)

    def draw(self, context):
        col = self.layout.column()
        for p in ("directory", "resolution", "samples", "terms", "fresnel", "truth"):
            col.prop(self, p)

    def execute(self, context):
        if self.modal and context.window is not None:
            return StagedOperator.invoke(self, context, None)
        return StagedOperator.execute(self, context)

    def stages(self, context):
        obj = model_object(context)
        tw = twin.find_twin(obj)
        if tw is None:
            raise InputError(f"{obj.name!r} has no Cycles twin", "Compare", "press Build Cycles twin first")
        if context.scene.camera is None:
            raise InputError("the scene has no camera", "Compare", "add a camera and make it the scene's camera")
        out = bpy.path.abspath(self.directory) if self.directory else os.path.join(bpy.app.tempdir, "disco_compare")
        frame = model_frame(np.array(obj.matrix_world, np.float64))
        w, h = _size(context.scene, self.resolution)
        stages, state = relight_stages(context, obj, self.terms, self.fresnel)
        state.update(out=out, w=w, h=h, camera=blender_camera(context.scene, frame, w, h, obj), twin=tw.name,
                     params=twin.twin_parameters_of(obj), scale=radiance_scale(frame.mm_per_unit),
                     fresnel=bool(self.fresnel))
        state["truth_path"] = truth_scene_path(state["bundle"], open_model(state["bundle"]).meta) if self.truth \
            else None
        samples = int(self.samples)
        keep_world = any(l.type == "environment" for l in state["lights"])  # the relight used the world
        casters = {m.name for m in state["occluders"]}  # they shadow the twin as they shadowed the relight

        def render_relit(s):
            t = time.perf_counter()
            s["relit_layers"] = cycles_render.render_layers(bpy.context, os.path.join(s["out"], "relit_layers.exr"),
                                                            s["w"], s["h"], samples, {s["obj_name"]},
                                                            keep_world=keep_world, casters=casters)
            s["t_render_relit"] = time.perf_counter() - t

        def render_twin(s):
            t = time.perf_counter()
            m = bpy.data.objects[s["obj_name"]].matrix_world.copy()
            s["twin_layers"] = cycles_render.render_layers(bpy.context, os.path.join(s["out"], "twin_layers.exr"),
                                                           s["w"], s["h"], samples, {s["twin"]}, {s["twin"]: m},
                                                           keep_world=keep_world, casters=casters)
            s["t_render_twin"] = time.perf_counter() - t

        def own_image(s):
            img, mask = render_model_image(s["model"], s["relit"], s["camera"], s["fresnel"])
            s["disco"], s["disco_mask"] = np.asarray(img[0], np.float64) * s["scale"], mask

        def truth(s):
            from ..disco_core.simulate.scene import load_scene
            from ..disco_core.simulate.truth_render import truth_image

            t = time.perf_counter()
            try:
                sc = load_scene(s["truth_path"])
            except DiscoError as exc:  # a truth folder whose scene cannot be read: compare without it
                s["truth_error"] = str(exc)
                return
            img, mask = truth_image(sc.mesh, sc.material, s["lights"], s["camera"], eta=sc.material.eta,
                                    fresnel=sc.has("fresnel"), n_samples=TRUTH_SAMPLES)
            s["truth"], s["truth_mask"] = img.sum(0) * s["scale"], mask
            p = s["params"]
            field = MaterialField(base=Material(np.asarray(p["sigma_s_prime"]), np.asarray(p["sigma_a"]), p["ior"],
                                                "twin"), eta=p["ior"])
            img, mask = truth_image(s["model"].mesh, field, s["lights"], s["camera"], eta=p["ior"],
                                    fresnel=s["fresnel"], n_samples=TRUTH_SAMPLES)
            s["dipole"], s["dipole_mask"] = img.sum(0) * s["scale"], mask
            s["t_truth"] = time.perf_counter() - t

        def write(s):
            rl, tl = s["relit_layers"], s["twin_layers"]
            renders = {"relit": rl["Combined"][..., :3], "twin": subsurface_part(tl),
                       "twin_combined": tl["Combined"][..., :3], "disco": s["disco"]}
            masks = [rl["Combined"][..., 3], tl["Combined"][..., 3], s["disco_mask"]]
            if "truth" in s:
                renders.update(truth=s["truth"], dipole=s["dipole"])
                masks += [s["truth_mask"], s["dipole_mask"]]
            info = {"model": s["obj_name"], "bundle": s["bundle"], "twin": s["twin"], "twin_parameters": s["params"],
                    "lights": [{"name": l.name, "type": l.type} for l in s["lights"]], "width": s["w"],
                    "height": s["h"], "samples": samples, "terms": list(s["relit"].terms), "fresnel": s["fresnel"],
                    "radiance_scale": s["scale"], "truth_scene": str(s["truth_path"]) if s["truth_path"] else None,
                    "truth_error": s.get("truth_error"),
                    "seconds": {"relight": s["t_relight"], "render_relit": s["t_render_relit"],
                                "render_twin": s["t_render_twin"], "truth": s.get("t_truth", 0.0)}}
            s["report"] = write_comparison(s["out"], renders, coverage_mask(masks),
                                           f"Blender radiance = disco mW mm^-2 sr^-1 x {s['scale']:g}", info)

        stages += [Stage("rendering the relit model", render_relit), Stage("rendering the Cycles twin", render_twin),
                   Stage("disco_core's image", own_image, thread=True)]
        if state["truth_path"] is not None:
            stages.append(Stage("ground truth", truth, thread=True))
        stages.append(Stage("writing the comparison", write, thread=True))
        return stages, state

    def finish(self, context, s):
        m = s["report"]["metrics"]
        summary = {k: {"rel_rmse": v["rel_rmse"], "psnr_db": v["psnr_db"], "mean_ratio": v["mean_ratio"]}
                   for k, v in m.items()}
        bpy.data.objects[s["obj_name"]]["disco_compare"] = {"directory": s["out"], **summary}
        rt = m.get("relit_vs_twin", {})
        self.report({"INFO"}, f"wrote {s['out']}: relit vs twin rel. RMSE {rt.get('rel_rmse', 0):.3f}, "
                              f"PSNR {rt.get('psnr_db', 0):.1f} dB"
                    + (f"; vs truth: relit {m['relit_vs_truth']['rel_rmse']:.3f}, twin "
                       f"{m['twin_vs_truth']['rel_rmse']:.3f}" if "relit_vs_truth" in m else ""))
