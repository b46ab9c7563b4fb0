#!/usr/bin/env python3
"""Headless smoke run of the DISCO Blender extension: the whole path a user clicks, in ``bpy`` from PyPI.

    python tools/blender_smoke.py --out smoke_out                       # builds a small model itself
    python tools/blender_smoke.py --out smoke_out --model demo_out/cow.disco --resolution 160 --samples 128

Steps (each through the extension's own operators, in a temporary Blender user folder):

1. build the extension zip (``tools/build_extension.py --no-wheels``; or ``--zip``) and install it with
   Blender's extension API, enabled;
2. without ``--model``: simulate a small capture (a 12 mm marble pebble, 642 vertices, 6 views) and
   process it with ``disco_core`` (atlas, local term, T_rho; ~30 s), its ground truth beside it;
3. mark the model's mesh as scan target, add the rig, compute coverage (fractions into the report);
4. import the model bundle;
5. add a spot light and a textured projector (a striped slide, ``disco.add_projector``) aimed at the
   model, and a camera;
6. relight (``disco.relight``), build the Cycles twin (``disco.build_twin``), render both with Cycles
   and compare (``disco.compare``: EXR + PNG renders, ``side_by_side.png``, ``compare.json``, with the
   ground truth when the model has one);
7. disable the extension (checking that nothing of it stays registered) and uninstall it.

Writes into ``--out``: the comparison files and ``smoke.json`` (coverage, timings, the comparison's
figures). Exit status 0 on success. Needs ``bpy`` (``make test`` installs ``bpy==5.0.1`` into
``.venv-bpy``: run it with ``.venv-bpy/bin/python``).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MODULE = "bl_ext.user_default.disco"
#: the smoke run's pebble: marble with a vein and a painted patch, the end-to-end tests' scene (its mesh is
#: made by build_pebble)
PEBBLE_SCENE = ROOT / "tests" / "data" / "pebble_scene.toml"


def build_pebble(work: Path, atlas_size: int = 128) -> Path:
    """Simulate and process the pebble in ``work``; returns the bundle (``work/pebble.disco``); the
    truth is in ``work/capture.truth`` (the scene file names its mesh by absolute path: the truth folder keeps
    a copy of it)."""
    import trimesh

    from disco_core.process.local_term import LocalOptions
    from disco_core.process.pipeline import ProcessOptions, process_capture
    from disco_core.simulate.rig import simulate_capture
    from disco_core.simulate.scene import load_scene

    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    mesh = work / "pebble.ply"
    trimesh.creation.icosphere(subdivisions=3, radius=12.0).export(mesh)
    text = PEBBLE_SCENE.read_text(encoding="utf-8")
    if 'path = "pebble.ply"' not in text:
        raise SystemExit(f"{PEBBLE_SCENE} no longer names its mesh path = \"pebble.ply\": update build_pebble")
    (work / "scene.toml").write_text(text.replace('path = "pebble.ply"', f'path = "{mesh.resolve().as_posix()}"', 1))
    for p in (work / "capture", work / "capture.truth", work / "pebble.disco"):
        shutil.rmtree(p, ignore_errors=True)
    simulate_capture(load_scene(work / "scene.toml"), work / "capture")
    # with the paper's detail texture (off by default), so the node's T_rho image is exercised too
    process_capture(work / "capture", work / "pebble.disco",
                    ProcessOptions(atlas_size=atlas_size, local=LocalOptions(detail_strength=0.5)))
    return work / "pebble.disco"


def slide_image(width: int = 64, height: int = 48) -> np.ndarray:
    """A striped slide ``(H, W, 3) uint8`` (top row first): vertical bars of falling width, and a
    bright square in the upper left, so orientation and sharpness show on the object."""
    u = (np.arange(width) + 0.5) / width
    bars = (np.floor(u * 5 + 1.5 * u**2 * 5) % 2 == 0).astype(float)
    img = np.repeat(np.repeat(bars[None, :, None], height, 0), 3, 2) * 0.85
    img[: height // 4, : width // 4] = [1.0, 0.9, 0.6]
    return np.round(np.clip(img, 0, 1) ** (1 / 2.2) * 255).astype(np.uint8)


def build_zip(tmp: Path) -> Path:
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "build_extension.py"), "--no-wheels", "--dist",
                        str(tmp / "dist"), "--build", str(tmp / "build")], capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"build_extension failed:\n{r.stderr}")
    return next((tmp / "dist").glob("disco-*-nowheels.zip"))


def start_blender(tmp: Path, zip_path: Path | None = None):
    """``(bpy, the extension's module)``: Blender with its user folder in ``tmp`` and the extension zip
    (built there unless given) installed and enabled — for the tools that drive the extension headless."""
    os.environ["BLENDER_USER_RESOURCES"] = str(Path(tmp) / "user")
    z = Path(zip_path) if zip_path else build_zip(Path(tmp))
    import bpy  # after BLENDER_USER_RESOURCES: nothing of the machine's Blender is touched

    bpy.ops.wm.read_factory_settings(use_empty=True)
    assert bpy.ops.extensions.package_install_files(filepath=str(z), repo="user_default",
                                                    enable_on_install=True) == {"FINISHED"}
    if MODULE not in bpy.context.preferences.addons:
        assert bpy.ops.preferences.addon_enable(module=MODULE) == {"FINISHED"}
    return bpy, sys.modules[MODULE]


def hdri_world(bpy, disco, image_path: Path, rotation_deg: float = 0.0, strength: float = 1.0):
    """A world lit by the equirectangular image at ``image_path`` behind a Mapping node's Z rotation, made the
    scene's world; returns ``(world, mapping node)``."""
    import math

    world = bpy.data.worlds.new("HDRI")
    bpy.context.scene.world = world
    nt = disco.disco_addon.compat.node_tree(world, create=True)
    for n in list(nt.nodes):
        nt.nodes.remove(n)
    out, bg = nt.nodes.new("ShaderNodeOutputWorld"), nt.nodes.new("ShaderNodeBackground")
    tex, mp, tc = nt.nodes.new("ShaderNodeTexEnvironment"), nt.nodes.new("ShaderNodeMapping"), \
        nt.nodes.new("ShaderNodeTexCoord")
    tex.image = bpy.data.images.load(str(image_path))
    mp.inputs["Rotation"].default_value = (0.0, 0.0, math.radians(rotation_deg))
    bg.inputs["Strength"].default_value = strength
    nt.links.new(tc.outputs["Generated"], mp.inputs["Vector"])
    nt.links.new(mp.outputs["Vector"], tex.inputs["Vector"])
    nt.links.new(tex.outputs["Color"], bg.inputs["Color"])
    nt.links.new(bg.outputs["Background"], out.inputs["Surface"])
    return world, mp


def _look_at_matrix(frame, position_mm, target_mm):
    """``matrix_world`` of an object at ``position_mm`` looking (local -Z) at ``target_mm``, +Y up."""
    from disco_core.geometry.frames import Camera, intrinsics, look_at

    R, t = look_at(np.asarray(position_mm, float), np.asarray(target_mm, float))
    return frame.camera_to_blender(Camera(intrinsics(64, 64, 30.0), R, t, 64, 64))["matrix_world"]


def setup_scene(bpy, disco, bundle: Path, tmp: Path, resolution: int, view=(-0.45, -0.8, 0.35)) -> dict:
    """Scan plan, import, lights and camera (steps 3-5); returns coverage and the model object's name."""
    from mathutils import Matrix

    from disco_core.geometry.blender_frames import TurntableFrame
    from disco_core.geometry.frames import Camera, intrinsics, look_at
    from disco_core.model.bundle import load_bundle
    from disco_core.render.blender_compare import write_png
    from disco_core.render.blender_lights import MW_PER_W, blender_light
    from disco_core.specs.lights import LightSpec

    scene = bpy.context.scene
    scene.unit_settings.scale_length = 1.0  # one Blender unit = 1 m
    frame = TurntableFrame.identity(1000.0)
    mesh = load_bundle(bundle).mesh
    centre = 0.5 * (mesh.vertices.min(0) + mesh.vertices.max(0))
    r = 0.5 * float(np.linalg.norm(np.ptp(mesh.vertices, axis=0)))
    # 3. the scan plan on the model's mesh as the target (what a technician plans before scanning)
    me = disco.disco_addon.mesh_io.new_mesh("scan target", mesh.vertices, mesh.faces)
    target = bpy.data.objects.new("scan target", me)
    scene.collection.objects.link(target)
    target.matrix_world = Matrix(frame.object_from_mm(np.eye(4)).tolist())
    bpy.context.view_layer.objects.active = target
    assert bpy.ops.disco.mark_target() == {"FINISHED"}
    assert bpy.ops.disco.add_rig() == {"FINISHED"}
    assert bpy.ops.disco.compute_coverage() == {"FINISHED"}
    props = scene.disco
    coverage = {"lit": props.lit_fraction, "seen": props.seen_fraction, "both": props.both_fraction,
                "frames": props.frames, "hours": props.duration_s / 3600.0, "disk_gb": props.disk_bytes / 1e9}
    target.hide_render = True
    for o in [o for o in scene.objects if o.disco.role in ("CAMERA", "TURNTABLE")]:
        o.hide_render = True
    # 4. the model
    assert bpy.ops.disco.import_model(directory=str(bundle)) == {"FINISHED"}
    model = bpy.context.view_layer.objects.active
    # 5. a spot light and a textured projector, aimed at the model; a camera
    d = lambda v: np.asarray(v, float) / np.linalg.norm(v)  # noqa: E731
    spot = LightSpec("DISCO spot", "spot", np.full(3, 4.0 * r * r), position=centre + 4.0 * r * d([-0.7, -0.35, 0.6]),
                     target=centre + [0.15 * r, 0.0, 0.0], cone_deg=14.0, blend=0.3)
    disco.disco_addon.lights_io.add_light(bpy.context, blender_light(spot, frame))
    slide = tmp / "slide.png"
    write_png(slide, slide_image())
    assert bpy.ops.disco.add_projector(filepath=str(slide), fov_deg=22.0, power=0.0) == {"FINISHED"}
    proj = bpy.context.view_layer.objects.active
    proj.data.energy = 4.0 * np.pi * 9.0 * r * r / MW_PER_W  # intensity 9 r^2 mW/sr: 0.56 mW/mm^2 at 4 r
    proj.matrix_world = Matrix(_look_at_matrix(frame, centre + 4.0 * r * d([-0.8, 0.35, 0.5]), centre).tolist())
    R, t = look_at(centre + 4.2 * r * d(view), centre)
    cam = frame.camera_to_blender(Camera(intrinsics(resolution, resolution, 32.0), R, t, resolution, resolution))
    cd = bpy.data.cameras.new("DISCO view")
    cd.lens, cd.sensor_width, cd.sensor_fit = cam["lens_mm"], 36.0, "AUTO"
    cd.clip_start, cd.clip_end = 0.1 * 4.2 * r / 1000.0, 100.0 * 4.2 * r / 1000.0
    co = bpy.data.objects.new("DISCO view", cd)
    scene.collection.objects.link(co)
    co.matrix_world = Matrix(cam["matrix_world"].tolist())
    scene.camera = co
    scene.render.resolution_x = scene.render.resolution_y = resolution
    bpy.context.view_layer.objects.active = model
    return {"coverage": coverage, "model": model.name}


def run(out: Path, model: Path | None, zip_path: Path | None, resolution: int, samples: int,
        view=(-0.45, -0.8, 0.35)) -> dict:
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="disco-smoke-"))
    times = {}
    try:
        t = time.perf_counter()
        z = Path(zip_path) if zip_path else build_zip(tmp)
        times["build_zip"] = time.perf_counter() - t
        if model is None:
            t = time.perf_counter()
            model = build_pebble(tmp / "model")
            times["build_model"] = time.perf_counter() - t
        t = time.perf_counter()
        bpy, disco = start_blender(tmp, z)
        times["install"] = time.perf_counter() - t
        info = setup_scene(bpy, disco, Path(model).resolve(), tmp, resolution, view)
        for op, kw in (("relight", {}), ("build_twin", {}),
                       ("compare", {"directory": str(out), "resolution": resolution, "samples": samples})):
            t = time.perf_counter()
            r = getattr(bpy.ops.disco, op)(**kw)
            if r != {"FINISHED"}:
                raise SystemExit(f"disco.{op} returned {r}")
            times[op] = time.perf_counter() - t
        obj = bpy.data.objects[info["model"]]
        relit = obj["disco_relight"].to_dict()
        comp = json.loads((out / "compare.json").read_text())
        classes = disco.disco_addon.CLASSES
        assert bpy.ops.preferences.addon_disable(module=MODULE) == {"FINISHED"}
        left = [c.__name__ for c in classes if c.is_registered] + [n for n in dir(bpy.types) if n.startswith("DISCO_")]
        if left or hasattr(bpy.types.Scene, "disco") or hasattr(bpy.types.Object, "disco"):
            raise SystemExit(f"still registered after disable: {left}")
        repos = bpy.context.preferences.extensions.repos
        idx = next(i for i, rp in enumerate(repos) if rp.module == "user_default")
        folder = Path(repos[idx].directory) / "disco"
        bpy.ops.wm.read_factory_settings(use_empty=True)
        assert bpy.ops.extensions.package_uninstall(repo_index=idx, pkg_id="disco") == {"FINISHED"}
        if folder.exists():
            raise SystemExit(f"uninstall left {folder}")
        report = {"model": str(model), "coverage": info["coverage"], "seconds": times,
                  "relight": {k: relit[k] for k in ("lights", "types", "terms", "seconds_relight")},
                  "metrics": comp["metrics"], "files": comp["files"], "disabled_cleanly": True, "uninstalled": True}
        (out / "smoke.json").write_text(json.dumps(report, indent=2, default=float) + "\n")
        return report
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, type=Path, help="folder for the renders, compare.json and smoke.json")
    ap.add_argument("--model", type=Path, help="a NAME.disco bundle (default: simulate and process a small pebble)")
    ap.add_argument("--zip", type=Path, help="the extension zip to install (default: build one without wheels)")
    ap.add_argument("--resolution", type=int, default=64, help="render size (pixels, square)")
    ap.add_argument("--samples", type=int, default=16, help="Cycles samples per pixel")
    ap.add_argument("--view", default="-0.45,-0.8,0.35",
                    help="direction from the model's centre to the camera, x,y,z (turntable frame)")
    a = ap.parse_args(argv)
    view = tuple(float(x) for x in a.view.split(","))
    if len(view) != 3:
        ap.error("--view needs three numbers x,y,z")
    rep = run(a.out, a.model, a.zip, a.resolution, a.samples, view)
    m = rep["metrics"]
    print(f"coverage: both {100 * rep['coverage']['both']:.1f} %; relight {rep['relight']['seconds_relight']:.2f} s; "
          + "; ".join(f"{k} rel. RMSE {v['rel_rmse']:.3f}" for k, v in m.items()))
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
