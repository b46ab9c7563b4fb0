"""``disco bench calibration`` / ``make bench-calibration``: every calibration step against a known answer
(the limits of docs/calibration.md; paper §4.4), printed as one table with PASS/FAIL per line.

- **intrinsics**: ChArUco board photographs rendered with known ``K`` and distortion
  (:mod:`.synthetic`: blur, vignette, noise, 8 bits) -> reprojection RMS (limit 0.3 px), focal length and
  principal point errors;
- **object pose**: the demo cow's lit images (virtual rig, both camera positions, six turntable angles
  each) from a pose perturbed by 3 mm and 3 deg -> position / rotation error (limits 0.5 mm, 0.2 deg), per
  camera position (the default) and, for comparison, per view (the paper's);
- **projector**: hits of the demo rig's laser grid on the cow at three turntable angles from the true
  projector plus 0.3 mm noise, and the hits measured in a simulated capture's frames (detected spots
  back-projected) -> position error (limit 1 mm);
- **drift**: a small scene (a marble pebble) captured with 10 % laser drift and its reference-tile
  revisits, and without drift -> colour error of every frame's effective power, and of F itself
  (per light-in vertex, against the drift-free capture's F), before and after correction (limit 1 %).
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from .common import rotvec_to_matrix

LIMITS = {"rms_px": 0.3, "pose_mm": 0.5, "pose_deg": 0.2, "projector_mm": 1.0, "colour_pct": 1.0}

#: the drift bench's scene (a 24 mm marble pebble, 2 cameras x 3 turntable angles, 10 % drift, 300 s period)
DRIFT_SCENE = """schema_version = 1
name = "pebble-drift"
seed = 11
effects = ["fresnel", "beam_footprint", "read_noise", "shot_noise", "dynamic_range"{drift}]
[mesh]
path = "pebble.ply"
unit = "mm"
[material]
base = "marble"
[[material.veins]]
material = "skin2"
direction = [1.0, 0.2, 0.1]
period_mm = 14.0
width_mm = 3.0
strength = 0.8
[rig]
turntable_deg = [0.0, 120.0, 240.0]
frame_storage = "float"
frame_compression = "zip"
[rig.camera]
width = 80
height = 64
fov_x_deg = 22.0
[[rig.cameras]]
position = [100.0, -30.0, 25.0]
target = [0.0, 0.0, 0.0]
[[rig.cameras]]
position = [50.0, 70.0, 70.0]
target = [0.0, 0.0, 0.0]
[rig.projector]
position = [110.0, 15.0, 40.0]
target = [0.0, 0.0, 0.0]
grid_step_mm = 2.0
beam_radius_mm = 1.0
[rig.camera_model]
full_scale = 2.0
[rig.drift]
amplitude = {amplitude}
period_s = {period}
reference_every = {every}
"""


def drift_scene(folder: Path, drift: bool, amplitude: float = 0.1, period_s: float = 300.0, every: int = 40) -> Path:
    """Write the drift bench's scene (and its pebble mesh) into ``folder``; returns the scene path."""
    import trimesh

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    if not (folder / "pebble.ply").is_file():
        trimesh.creation.icosphere(subdivisions=3, radius=12.0).export(folder / "pebble.ply")
    p = folder / ("scene_drift.toml" if drift else "scene_nodrift.toml")
    p.write_text(DRIFT_SCENE.format(drift=', "laser_drift"' if drift else "", amplitude=amplitude, period=period_s,
                                    every=every))
    return p


def perturbation(rng: np.random.Generator, mm: float = 3.0, deg: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """A random rigid camera-frame error ``(R (3, 3), t (3,))`` of exactly ``deg`` degrees and ``mm`` mm."""
    ax = rng.normal(size=3)
    ax /= np.linalg.norm(ax)
    d = rng.normal(size=3)
    return rotvec_to_matrix(ax * np.radians(deg)), d * (mm / np.linalg.norm(d))


def perturbed(cam, Rw, tw, centre_cam):
    """``cam`` moved by the camera-frame error ``(Rw, tw)`` about ``centre_cam``."""
    from ..geometry.frames import Camera

    return Camera(cam.K, Rw @ cam.R, Rw @ (cam.t - centre_cam) + centre_cam + tw, cam.width, cam.height)


def lit_views(scene, views) -> list:
    """``(camera, lit image, true hit mask)`` of the given ``rig.view_poses`` indices (virtual rig)."""
    from ..simulate.lit_image import render_lit
    from ..simulate.rig import _pixels, view_poses

    poses = view_poses(scene)
    out = []
    for v in views:
        cam = poses[v][3]
        pix = _pixels(scene, cam)
        lit = render_lit(scene.mesh, scene.material, cam, pix.hit, pix.points, pix.normals,
                         scene.camera_model.value_at_full_scale)
        out.append((cam, lit, pix.hit.reshape(cam.height, cam.width)))
    return out


def bench_intrinsics(n_images: int = 15, seed: int = 5, figure: Path | None = None) -> dict:
    from .intrinsics import BoardSpec, calibrate_intrinsics, detect_board
    from .synthetic import board_poses, board_texture, render_board

    spec = BoardSpec(9, 6, 20.0, 15.0)
    K = np.array([[820.0, 0.0, 327.3], [0.0, 818.0, 236.1], [0.0, 0.0, 1.0]])
    dist = np.array([-0.12, 0.06, 0.0005, -0.0003, 0.0])
    size = (640, 480)
    rng = np.random.default_rng(seed)
    tex = board_texture(spec)
    imgs = [render_board(spec, K, dist, r, t, size, rng, texture=tex, supersample=3) for r, t in board_poses(spec, K, size, n_images, rng)]
    intr = calibrate_intrinsics(imgs, spec)
    if figure is not None:
        from .figures import corners_figure

        corners_figure(imgs[0], detect_board(imgs[0], spec, "image_000"), intr, figure)
    return {"rms_px": intr.rms_px, "focal_err_pct": float(100 * np.max(np.abs(np.diag(intr.K)[:2] / np.diag(K)[:2] - 1))),
            "pp_err_px": float(np.max(np.abs(intr.K[:2, 2] - K[:2, 2]))), "images": len(intr.per_image_rms),
            "rejected": len(intr.rejected)}


def bench_pose(seed: int = 1, figure: Path | None = None) -> dict:
    from ..simulate.rig import view_poses
    from ..simulate.scene import default_scene_path, load_scene
    from .silhouette import pose_error, register_views, render_coverage, segment_silhouette

    scene = load_scene(default_scene_path())
    mesh = scene.mesh
    poses = view_poses(scene)
    rng = np.random.default_rng(seed)
    centre = 0.5 * (mesh.vertices.min(0) + mesh.vertices.max(0))
    joint, single = [], []
    for ci in sorted({p[0] for p in poses}):
        idx = [i for i, p in enumerate(poses) if p[0] == ci]
        data = lit_views(scene, idx)
        Rw, tw = perturbation(rng)
        c0 = data[0][0]
        cc = c0.R @ centre + c0.t
        start = [perturbed(cam, Rw, tw, cc) for cam, _, _ in data]
        masks = [segment_silhouette(lit) for _, lit, _ in data]
        r = register_views(mesh, start, masks, idx)
        joint += [pose_error(a, cam, mesh) for a, (cam, _, _) in zip(r.cameras, data)]
        r1 = register_views(mesh, start[:1], masks[:1], idx[:1])
        single.append(pose_error(r1.cameras[0], data[0][0], mesh))
        if figure is not None and ci == 0:
            from .figures import silhouette_figure

            silhouette_figure(data[0][1], masks[0], render_coverage(mesh, start[0]), render_coverage(mesh, r.cameras[0]),
                              figure, f"demo cow, view {idx[0]}: start 3 mm / 3 deg off")
    j, s = np.array(joint), np.array(single)
    return {"joint_mm": float(j[:, 0].max()), "joint_deg": float(j[:, 1].max()),
            "single_mm": float(s[:, 0].max()), "single_deg": float(s[:, 1].max()), "views": len(joint)}


def bench_projector(seed: int = 0, capture: Path | None = None, capture_scene: Path | None = None) -> dict:
    from ..geometry.frames import projector_lab_to_world
    from ..geometry.raycast import first_hits
    from ..simulate.rig import lab_projector, laser_grid
    from ..simulate.scene import default_scene_path, load_scene
    from .projector import fit_projector_views, hits_from_capture

    scene = load_scene(default_scene_path())
    lab, grid = lab_projector(scene), laser_grid(scene)
    rng = np.random.default_rng(seed)
    D, P, A = [], [], []
    for a in (0.0, 120.0, 240.0):
        pw = projector_lab_to_world(lab, np.radians(a))
        o, d = pw.rays(grid)
        hit, _, pts, _ = first_hits(scene.mesh, o, d)
        D.append(grid[hit])
        P.append(pts[hit] + rng.normal(0.0, 0.3, pts[hit].shape))
        A.append(a)
    fit = fit_projector_views(D, P, A)
    out = {"synthetic_mm": float(np.linalg.norm(fit.projector.position - lab.position)), "hits": fit.n_hits}
    if capture is not None:
        from ..capture.dataset import CaptureDataset

        ds = CaptureDataset(capture)
        truth = load_scene(capture_scene)
        v0 = ds.views[0]
        init = projector_lab_to_world(v0.projector, -np.radians(v0.turntable_deg))
        moved = init.__class__(init.position + np.array([4.0, -3.0, 2.0]), init.R)  # start 5.4 mm off
        d, p, a = hits_from_capture(ds, stride=1, guess=moved)
        fc = fit_projector_views(d, p, a, moved)
        out.update(capture_mm=float(np.linalg.norm(fc.projector.position - lab_projector(truth).position)),
                   capture_hits=fc.n_hits, capture_rms_mm=fc.rms_mm)
    return out


def _f_colour_error(F0, F) -> float:
    """Median over light-in vertices (with >= 20 well-observed entries) of the colour error of F's columns
    against the drift-free F0: |median_r log((F_c / F_g) / (F0_c / F0_g))|, max over c in r, b, percent."""
    ok = F0.observed & F.observed & (F0.F.min(axis=2) > 0) & (F.F.min(axis=2) > 0)
    cols = np.flatnonzero(ok.sum(axis=0) >= 20)
    errs = []
    for c in (0, 2):
        a = np.log(np.where(ok, F.F[..., c], 1.0) / np.where(ok, F.F[..., 1], 1.0))
        b = np.log(np.where(ok, F0.F[..., c], 1.0) / np.where(ok, F0.F[..., 1], 1.0))
        d = np.where(ok, a - b, np.nan)[:, cols]
        errs.append(np.abs(np.nanmedian(d, axis=0)))
    return float(100 * np.median(np.max(errs, axis=0)))


def bench_drift(work: Path, figure: Path | None = None) -> dict:
    import shutil

    from ..process.resample import resample_capture
    from ..simulate.rig import simulate_capture
    from ..simulate.scene import load_scene
    from .drift import (calibrate_drift, colour_errors, estimate_drift, reference_signals, truth_drift)

    work = Path(work)
    caps = {}
    for name, drift in (("drift", True), ("nodrift", False)):
        cap = work / f"cap_{name}"
        for p in (cap, Path(str(cap) + ".truth")):
            shutil.rmtree(p, ignore_errors=True)
        simulate_capture(load_scene(drift_scene(work, drift)), cap)
        caps[name] = cap
    corrected = work / "cap_corrected"
    shutil.rmtree(corrected, ignore_errors=True)
    shutil.copytree(caps["drift"], corrected)
    res = calibrate_drift(corrected, update=True)
    truth = truth_drift(Path(str(caps["drift"]) + ".truth"))
    est = estimate_drift(reference_signals(corrected))
    before = colour_errors(caps["drift"], truth)
    after = colour_errors(corrected, truth, est, res["white_balance"]["white_balance"])
    F0, Fd, Fc = (resample_capture(c) for c in (caps["nodrift"], caps["drift"], corrected))
    if figure is not None:
        from .figures import drift_figure

        drift_figure(est, truth, figure)
    return {"frame_before_pct": before["rms_pct"], "frame_before_max_pct": before["max_pct"],
            "frame_after_pct": after["rms_pct"], "frame_after_max_pct": after["max_pct"],
            "F_before_pct": _f_colour_error(F0, Fd), "F_after_pct": _f_colour_error(F0, Fc),
            "brightness_after_pct": after["brightness_rms_pct"], "capture": str(caps["drift"])}


def run_bench_calibration(out: Path, figures: Path | None = None, log=None) -> dict:
    """Run every part; returns ``{"rows": [...], "results": {...}, "seconds": {...}}``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    fig = Path(figures) if figures is not None else out
    secs, res = {}, {}
    for name, fn in (("intrinsics", lambda: bench_intrinsics(figure=fig / "calib_corners.png")),
                     ("drift", lambda: bench_drift(out / "drift", figure=fig / "calib_drift.png")),
                     ("projector", lambda: bench_projector(capture=Path(res["drift"]["capture"]),
                                                           capture_scene=out / "drift" / "scene_drift.toml")),
                     ("pose", lambda: bench_pose(figure=fig / "calib_silhouette.png"))):
        t0 = time.perf_counter()
        if log:
            log(f"calibration bench: {name} ...")
        res[name] = fn()
        secs[name] = round(time.perf_counter() - t0, 1)
    return {"rows": table_rows(res), "results": res, "seconds": secs}


def table_rows(res: dict) -> list[dict]:
    """One row per checked quantity: what, value, limit, PASS / FAIL (or info)."""
    rows = []

    def row(what, value, limit=None, unit=""):
        status = "info" if limit is None else ("PASS" if value <= limit else "FAIL")
        rows.append({"check": what, "value": f"{value:.3g} {unit}".strip(),
                     "limit": "" if limit is None else f"<= {limit:g} {unit}".strip(), "result": status})

    i, p, q, d = res["intrinsics"], res["pose"], res["projector"], res["drift"]
    row(f"intrinsics: reprojection RMS ({i['images']} synthetic boards)", i["rms_px"], LIMITS["rms_px"], "px")
    row("intrinsics: focal length error", i["focal_err_pct"], None, "%")
    row("intrinsics: principal point error", i["pp_err_px"], None, "px")
    row(f"object pose: position, per camera position ({p['views']} views, worst)", p["joint_mm"], LIMITS["pose_mm"], "mm")
    row("object pose: rotation, per camera position (worst)", p["joint_deg"], LIMITS["pose_deg"], "deg")
    row("object pose: position, one view alone (paper)", p["single_mm"], None, "mm")
    row("object pose: rotation, one view alone (paper)", p["single_deg"], None, "deg")
    row(f"projector: position from {q['hits']} hits (0.3 mm noise)", q["synthetic_mm"], LIMITS["projector_mm"], "mm")
    if "capture_mm" in q:
        row(f"projector: position from {q['capture_hits']} spots detected in a capture", q["capture_mm"],
            LIMITS["projector_mm"], "mm")
    row("drift 10 %: colour error per frame, uncorrected (RMS)", d["frame_before_pct"], None, "%")
    row("drift 10 %: colour error per frame, corrected (RMS)", d["frame_after_pct"], LIMITS["colour_pct"], "%")
    row("drift 10 %: colour error per frame, corrected (max)", d["frame_after_max_pct"], LIMITS["colour_pct"], "%")
    row("drift 10 %: colour error of F, uncorrected (median column)", d["F_before_pct"], None, "%")
    row("drift 10 %: colour error of F, corrected (median column)", d["F_after_pct"], LIMITS["colour_pct"], "%")
    return rows

