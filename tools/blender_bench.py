#!/usr/bin/env python3
"""Live relighting in Blender: updates per second on a model (``make bench-blender``).

    .venv-bpy/bin/python tools/blender_bench.py --model demo_out/cow.disco [--steps 20]

Through the installed extension (its zip in a temporary Blender user folder, as ``tools/blender_smoke.py``):
import the model, switch *Live* on, then

- **a moved lamp**: ``--steps`` times, move a point light a little, let the depsgraph tell the live handler
  and run the timer until the model shows the coarse relight of that position (the global term; the
  attribute written back into Blender included): updates/s = steps / time; then the time until the
  refined relight (the full model) is shown after the last step;
- **a turned HDRI world**: the same with the world's Mapping rotation (live relights go through the
  precomputed spherical-harmonic transfer; its one-off build is timed on its own).

Prints a table; the goals are 10 updates/s for a lamp and 20/s for a turned world.
"""
from __future__ import annotations

import argparse
import math
import os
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
    ap.add_argument("--model", type=Path, required=True)
    ap.add_argument("--steps", type=int, default=20)
    a = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="disco-bbench-"))
    from blender_smoke import hdri_world, start_blender

    bpy, disco = start_blender(tmp)
    from disco_core.capture.exr import write_rgb
    from disco_core.geometry.blender_frames import TurntableFrame
    from disco_core.model.bundle import load_bundle
    from disco_core.render.blender_lights import blender_light
    from disco_core.render.environment_bench import sky_image
    from disco_core.specs.lights import LightSpec

    live = disco.disco_addon.live
    scene = bpy.context.scene
    frame = TurntableFrame.identity(1000.0)
    mesh = load_bundle(a.model.resolve(), mmap=True).mesh
    centre = 0.5 * (mesh.vertices.min(0) + mesh.vertices.max(0))
    r = 0.5 * float(np.linalg.norm(np.ptp(mesh.vertices, axis=0)))
    assert bpy.ops.disco.import_model(directory=str(a.model.resolve())) == {"FINISHED"}
    model = bpy.context.view_layer.objects.active
    lamp = LightSpec("lamp", "point", np.full(3, 4.0 * r * r), position=centre + [-3.0 * r, -2.0 * r, 1.5 * r])
    lo = disco.disco_addon.lights_io.add_light(bpy.context, blender_light(lamp, frame))
    bpy.context.view_layer.objects.active = model
    rows = []

    def drag(step):
        """Edits until each one's coarse relight is shown: (updates/s, seconds to the refined one after)."""
        t0 = time.perf_counter()
        for i in range(a.steps):
            n = live.STATS["coarse"]
            step(i)
            bpy.context.view_layer.update()
            while live.STATS["coarse"] == n:
                live.tick()
                time.sleep(0.002)
        rate = a.steps / (time.perf_counter() - t0)
        t1 = time.perf_counter()
        live.wait()
        return rate, time.perf_counter() - t1

    scene.disco.live_relight = True
    live.wait()  # the first relight: opens the bundle, builds the F copy
    rate, refine = drag(lambda i: setattr(lo, "location", (lo.location[0] + 0.002, lo.location[1], lo.location[2])))
    rows.append(("moved lamp: coarse relights shown", rate, "updates/s", "goal 10/s"))
    rows.append(("moved lamp: refined relight after the last step", refine, "s", ""))
    # a turned HDRI world (the lamp off)
    lo.hide_render = True
    write_rgb(tmp / "sky.exr", sky_image(256, 512), storage="float")
    _, mp = hdri_world(bpy, disco, tmp / "sky.exr")
    t = time.perf_counter()
    live.mark_dirty()
    live.wait()
    rows.append(("HDRI world: first relight (transfer build, coarse and refined)", time.perf_counter() - t, "s", ""))

    def turn(i):
        mp.inputs["Rotation"].default_value = (0.0, 0.0, math.radians(10.0 * (i + 1)))

    rate, refine = drag(turn)
    rows.append(("turned HDRI world: coarse relights shown", rate, "updates/s", "goal 20/s"))
    rows.append(("turned HDRI world: refined relight after the last step", refine, "s", ""))
    scene.disco.live_relight = False
    print(f"## Live relighting in Blender {bpy.app.version_string} ({a.model.name}, {mesh.n_vertices} vertices)\n")
    print("| what | value | unit | |\n|---|---|---|---|")
    for what, v, unit, goal in rows:
        print(f"| {what} | {v:.3g} | {unit} | {goal} |")
    if live.STATS["last_error"]:
        print("last error:", live.STATS["last_error"])
    assert bpy.ops.preferences.addon_disable(module=MODULE) == {"FINISHED"}
    return 0


if __name__ == "__main__":
    rc = main()
    sys.stdout.flush()
    os._exit(rc)  # bpy 4.2's exit crash (docs/blender.md) must not turn a good run into a failure
