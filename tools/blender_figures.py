#!/usr/bin/env python3
"""The pictures of docs/blender.md: a measured model relit in Blender next to its Cycles twin, at 960 x 540.

    .venv-bpy/bin/python tools/blender_figures.py --model demo_out/cow.disco --out blender_figures [--docs docs]

Through the extension's own operators (installed from its zip into a temporary Blender user folder, as
``tools/blender_smoke.py`` does): import the model, build its Cycles twin, then three scenes, each
relit (``disco.relight``) and compared (``disco.compare``: the relit model and the twin rendered by
Cycles from the same camera, ``side_by_side.png``):

1. ``hdri``: an HDRI world (a sky with a small sun, ``disco_core.render.environment_bench.sky_image``)
   behind a Mapping node's Z rotation, no lamps;
2. ``occluder``: a soft spot light (Radius 4 mm) with a box between it and the model;
3. ``moving``: a point light keyframed across the model; frames 1 and 24 with live relighting on (each
   frame relights with its own light).

``--docs``: copy the side-by-side pictures to ``DOCS/figures/blender_<scene>.png``.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))
MODULE = "bl_ext.user_default.disco"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", type=Path, required=True, help="a model bundle (e.g. demo_out/cow.disco)")
    ap.add_argument("--out", type=Path, default=Path("blender_figures"))
    ap.add_argument("--docs", type=Path, default=None)
    ap.add_argument("--samples", type=int, default=24, help="Cycles samples per pixel")
    ap.add_argument("--width", type=int, default=960)
    ap.add_argument("--height", type=int, default=540)
    a = ap.parse_args(argv)
    out = a.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="disco-figures-"))
    from blender_smoke import _look_at_matrix, hdri_world, start_blender

    bpy, disco = start_blender(tmp)
    from mathutils import Matrix

    from disco_core.capture.exr import write_rgb
    from disco_core.geometry.blender_frames import TurntableFrame
    from disco_core.geometry.frames import Camera, intrinsics, look_at
    from disco_core.model.bundle import load_bundle
    from disco_core.render.blender_lights import blender_light
    from disco_core.render.environment_bench import sky_image
    from disco_core.specs.lights import LightSpec

    scene = bpy.context.scene
    scene.unit_settings.scale_length = 1.0
    frame = TurntableFrame.identity(1000.0)
    mesh = load_bundle(a.model.resolve(), mmap=True).mesh
    centre = 0.5 * (mesh.vertices.min(0) + mesh.vertices.max(0))
    r = 0.5 * float(np.linalg.norm(np.ptp(mesh.vertices, axis=0)))
    assert bpy.ops.disco.import_model(directory=str(a.model.resolve())) == {"FINISHED"}
    model = bpy.context.view_layer.objects.active
    d = lambda v: np.asarray(v, float) / np.linalg.norm(v)  # noqa: E731
    R, t = look_at(centre + 6.5 * r * d([-0.55, -0.8, 0.3]), centre)
    cam = frame.camera_to_blender(Camera(intrinsics(a.width, a.height, 30.0), R, t, a.width, a.height))
    cd = bpy.data.cameras.new("view")
    cd.lens, cd.sensor_width, cd.sensor_fit = cam["lens_mm"], 36.0, "AUTO"
    cd.clip_start, cd.clip_end = 0.01 * r / 1000.0, 100.0 * r / 1000.0
    co = bpy.data.objects.new("view", cd)
    scene.collection.objects.link(co)
    co.matrix_world = Matrix(cam["matrix_world"].tolist())
    scene.camera = co
    scene.render.resolution_x, scene.render.resolution_y = a.width, a.height
    bpy.context.view_layer.objects.active = model
    t0 = time.perf_counter()
    assert bpy.ops.disco.build_twin() == {"FINISHED"}
    times = {"twin": time.perf_counter() - t0}

    def compare(name):
        bpy.context.view_layer.objects.active = model
        t = time.perf_counter()
        assert bpy.ops.disco.relight() == {"FINISHED"}
        assert bpy.ops.disco.compare(directory=str(out / name), resolution=max(a.width, a.height),
                                     samples=a.samples, truth=False) == {"FINISHED"}
        times[name] = time.perf_counter() - t
        return json.loads((out / name / "compare.json").read_text())

    results = {}
    # 1. the HDRI world
    img = sky_image(256, 512, sun=(-0.6, -0.5, 0.6), sun_deg=3.0, sun_value=60.0)
    write_rgb(tmp / "sky.exr", img, storage="float")
    hdri_world(bpy, disco, tmp / "sky.exr", rotation_deg=40.0, strength=0.5)
    results["hdri"] = compare("hdri")
    # 2. a soft spot light and an occluder (the world black again)
    scene.world = None
    spot = LightSpec("key", "spot", np.full(3, 5.0 * r * r), position=centre + 4.0 * r * d([-0.7, -0.45, 0.6]),
                     target=centre, cone_deg=20.0, blend=0.2, radius_mm=4.0)
    key = disco.disco_addon.lights_io.add_light(bpy.context, blender_light(spot, frame))
    mid = frame.points_from_mm((centre + 0.45 * (spot.position - centre))[None])[0]
    bpy.ops.mesh.primitive_cube_add(size=1.0, location=[float(x) for x in mid])
    box = bpy.context.active_object
    box.name = "occluder"
    box.scale = (0.35 * r / 1000.0, 0.35 * r / 1000.0, 0.35 * r / 1000.0)
    box.rotation_euler = (0.4, 0.2, 0.7)
    results["occluder"] = compare("occluder")
    # 3. a moving light, two frames with live relighting
    bpy.data.objects.remove(box)
    bpy.data.objects.remove(key)
    lamp = LightSpec("lamp", "point", np.full(3, 4.0 * r * r), position=centre + 3.5 * r * d([-0.9, -0.3, 0.4]))
    lo = disco.disco_addon.lights_io.add_light(bpy.context, blender_light(lamp, frame))
    lo.keyframe_insert("location", frame=1)
    lo.matrix_world = Matrix(_look_at_matrix(frame, centre + 3.5 * r * d([0.5, -0.8, 0.5]), centre).tolist())
    lo.keyframe_insert("location", frame=24)
    scene.disco.live_relight = True
    for f in (1, 24):
        scene.frame_set(f)
        results[f"moving_{f}"] = compare(f"moving_{f}")
    scene.disco.live_relight = False
    assert bpy.ops.preferences.addon_disable(module=MODULE) == {"FINISHED"}
    summary = {k: {m: round(v["rel_rmse"], 4) for m, v in res["metrics"].items()} for k, res in results.items()}
    (out / "figures.json").write_text(json.dumps({"metrics": summary, "seconds": times}, indent=1))
    print(json.dumps({"metrics": summary, "seconds": {k: round(v, 1) for k, v in times.items()}}, indent=1))
    if a.docs is not None:
        (a.docs / "figures").mkdir(parents=True, exist_ok=True)
        for k in results:
            shutil.copy(out / k / "side_by_side.png", a.docs / "figures" / f"blender_{k}.png")
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
