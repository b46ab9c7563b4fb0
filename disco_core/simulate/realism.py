"""The realism stage of the virtual rig: an exact simulated capture becomes what a lab would hand to
``disco process`` (DESIGN.md "Ground truth and honesty"; paper §4.3 the scanned mesh, §4.4 calibration).

Without it a virtual-rig capture hands processing the truth's own mesh, the exact intrinsics and
poses, the exact projector and the exact eta: an inverse crime. With a scene's ``[realism]`` table
(:mod:`.realism_config`) :func:`apply_realism` changes, in this order and each switched on alone:

1. ``scan_mesh``: ``mesh.ply`` becomes a scan of the truth's surface with its own tessellation and
   scanner noise (:mod:`.scan_mesh`);
2. ``intrinsics = "charuco"``: K of every view comes from :func:`disco_core.calibrate.intrinsics.calibrate_intrinsics`
   on synthetic ChArUco photographs rendered with the true K (:mod:`disco_core.calibrate.synthetic`:
   lens blur, vignette, noise, 8 bits). A virtual camera smaller than ``min_width_px`` stands for a
   binned sensor: the boards are photographed unbinned (``s`` x the pixels, K scaled) and the
   estimate is mapped back to the binned pixel grid (``f / s``, ``(c + 1/2) / s - 1/2``);
3. ``poses = "silhouette"``: the cameras start from a technician's guess, ``pose_start_mm`` /
   ``pose_start_deg`` off (one seeded rigid error per camera position: the camera stands still while
   the turntable turns), and :func:`disco_core.calibrate.silhouette.calibrate_pose` registers the
   *scan* mesh to the capture's lit images (all views of a camera position together);
4. ``projector = "calibrated"``: the projector starts ``projector_start_mm`` / ``_deg`` off and
   :func:`disco_core.calibrate.projector.calibrate_projector` fits it to the spots detected in the
   frames, back-projected through the calibrated cameras onto the scan mesh;
5. ``eta_error``: the manifest's eta is the truth's x (1 + eta_error) (a value from a table).

Every change goes through :func:`disco_core.calibrate.common.update_manifest` (validated, atomic, and
listed in the manifest's ``calibration`` entries); the frames are not touched. The truth folder gets
``truth_mesh.ply`` (the truth's mesh), ``exact_manifest.json`` (the simulator's manifest: true K,
poses, projector, eta) and, in ``truth.json`` under ``realism``, the configuration, what was
estimated and its errors against the truth, the spot coverage (:mod:`disco_core.plan.spot_coverage`)
and the seconds per step. Processing never opens the truth folder.

If a step fails (a registration that does not converge, too few board corners), the capture is put
back as simulated (exact manifest and mesh) and the error is raised: a capture is either realistic
as asked or visibly not.
"""
from __future__ import annotations

import io
import math
import shutil
import time
from pathlib import Path

import numpy as np

from ..errors import DiscoError, InputError
from ..fsutil import atomic_write_bytes, atomic_write_json, read_json
from ..geometry.frames import Camera, Projector, projector_lab_to_world
from ..geometry.mesh import Mesh, load_mesh
from .realism_config import CharucoSpec, RealismSpec
from .realism_record import headline, pose_errors, projector_errors, summary_lines

#: file names in the truth folder
TRUTH_MESH = "truth_mesh.ply"
EXACT_MANIFEST = "exact_manifest.json"
#: sub-seeds of the stage's random streams (independent of the frames' noise)
_STREAM = {"mesh": 1, "intrinsics": 2, "poses": 3, "projector": 4, "distances": 5}


def _rng(spec: RealismSpec, what: str) -> np.random.Generator:
    return np.random.default_rng([int(spec.seed) & 0xFFFFFFFF, 0x5EA1, _STREAM[what]])


def _mesh_bytes(mesh: Mesh) -> bytes:
    buf = io.BytesIO()
    mesh.trimesh.export(buf, file_type="ply")
    return buf.getvalue()


# ------------------------------------------------------------------------------------------ steps

def charuco_intrinsics(K_true, width: int, height: int, spec: CharucoSpec,
                       rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    """K ``(3, 3)`` of a ``width`` x ``height`` pinhole camera estimated from ``spec.images`` synthetic
    ChArUco photographs rendered with ``K_true`` (no distortion), and a record of the fit (RMS,
    distortion found, images used / rejected, the binning factor)."""
    from ..calibrate.intrinsics import BoardSpec, calibrate_intrinsics
    from ..calibrate.synthetic import board_poses, board_texture, render_board

    K_true = np.asarray(K_true, float)
    s = max(1, int(math.ceil(spec.min_width_px / float(width))))
    Kb = K_true.copy()
    Kb[0, 0], Kb[1, 1] = K_true[0, 0] * s, K_true[1, 1] * s
    Kb[0, 2], Kb[1, 2] = (K_true[0, 2] + 0.5) * s - 0.5, (K_true[1, 2] + 0.5) * s - 0.5
    size = (int(width) * s, int(height) * s)
    board = BoardSpec.parse(spec.board)
    tex = board_texture(board)
    imgs = [render_board(board, Kb, np.zeros(5), r, t, size, rng, noise=spec.noise, texture=tex, supersample=2)
            for r, t in board_poses(board, Kb, size, spec.images, rng)]
    intr = calibrate_intrinsics(imgs, board, pinhole=not spec.distortion)
    Ke = np.asarray(intr.K, float).copy()
    K = np.array([[Ke[0, 0] / s, Ke[0, 1] / s, (Ke[0, 2] + 0.5) / s - 0.5],
                  [0.0, Ke[1, 1] / s, (Ke[1, 2] + 0.5) / s - 0.5], [0.0, 0.0, 1.0]])
    return K, {"binning": s, "photo_size": list(size), "rms_px": float(intr.rms_px), "dist": intr.dist.tolist(),
               "images_used": len(intr.per_image_rms), "rejected": dict(intr.rejected), "board": board.to_dict(),
               "noise_grey_levels": float(spec.noise),
               "model": "opencv k1 k2 p1 p2" if spec.distortion else "pinhole"}


def _perturb_projector(p: Projector, mm: float, deg: float, rng: np.random.Generator) -> Projector:
    from ..calibrate.bench_calibration import perturbation

    Rw, tw = perturbation(rng, mm, deg)
    return Projector(p.position + tw, Rw @ p.R)


def _start_poses(manifest: dict, mesh: Mesh, mm: float, deg: float, rng: np.random.Generator) -> dict:
    """The technician's start: per camera position one rigid error (``mm``, ``deg``) about the object's
    centre (of the capture's mesh: all a technician has), the same for all its views."""
    from ..calibrate.bench_calibration import perturbation, perturbed

    centre = 0.5 * (mesh.vertices.min(0) + mesh.vertices.max(0))
    out, err = {}, {}
    for i, vd in enumerate(manifest["views"]):
        ci = int(vd["camera_index"])
        cam = Camera.from_dict(vd["camera"])
        if ci not in err:
            Rw, tw = perturbation(rng, mm, deg)
            err[ci] = (Rw, tw, cam.R @ centre + cam.t)
        Rw, tw, cc = err[ci]
        out[i] = perturbed(cam, Rw, tw, cc)
    return out


def _lab_projector(manifest: dict) -> Projector:
    v0 = manifest["views"][0]
    return projector_lab_to_world(Projector.from_dict(v0["projector"]), -np.radians(float(v0["turntable_deg"])))


# ------------------------------------------------------------------------------------------ driver

def apply_realism(scene, spec: RealismSpec, capture, truth, log=None) -> dict:
    """Turn the exact capture at ``capture`` (simulated from ``scene``; truth folder ``truth``) into a
    realistic one per ``spec`` (see the module docstring). Starts from the exact state every time
    (a second call redoes the stage from the truth folder's ``exact_manifest.json``). Returns the
    record also written to ``truth/truth.json`` under ``realism``; ``record["summary"]`` is a list of
    lines for the user."""
    from ..calibrate.common import jsonable, update_manifest

    capture, truth = Path(capture), Path(truth)
    say = log or (lambda s: None)
    if (truth / EXACT_MANIFEST).is_file():  # a second run: back to the simulator's capture first
        _restore(capture, truth)
    exact = read_json(capture / "manifest.json")
    atomic_write_json(truth / EXACT_MANIFEST, exact)
    atomic_write_bytes(truth / TRUTH_MESH, (capture / exact["mesh"]).read_bytes())  # the simulator's file
    rec: dict = {"config": spec.to_dict(), "truth_mesh": TRUTH_MESH, "exact_manifest": EXACT_MANIFEST, "seconds": {}}
    clock = [time.perf_counter()]

    def lap(k):
        now = time.perf_counter()
        rec["seconds"][k] = round(now - clock[0], 3)
        clock[0] = now

    try:
        _steps(scene, spec, capture, truth, exact, rec, lap, say, update_manifest)
    except DiscoError as exc:
        _restore(capture, truth)
        raise type(exc)(f"realism stage failed: {exc.what}", exc.where,
                         (exc.fix + "; " if exc.fix else "") + "the capture was left exact, as simulated") from exc
    except BaseException:
        _restore(capture, truth)
        raise
    rec["seconds"]["total"] = round(sum(rec["seconds"].values()), 3)
    rec["summary"] = summary_lines(rec)
    info = read_json(truth / "truth.json") if (truth / "truth.json").is_file() else {}
    info["realism"] = jsonable(rec)
    atomic_write_json(truth / "truth.json", info)
    return rec


def _steps(scene, spec: RealismSpec, capture: Path, truth: Path, exact: dict, rec: dict, lap, say, update_manifest):
    from ..capture.dataset import CaptureDataset
    from ..plan.spot_coverage import spot_coverage
    from .scan_mesh import mesh_summary, scan_mesh, surface_distances

    true_cams = [Camera.from_dict(v["camera"]) for v in exact["views"]]
    cam_idx = [int(v["camera_index"]) for v in exact["views"]]
    true_proj = _lab_projector(exact)
    grid = np.load(capture / exact["laser_grid"], allow_pickle=False)
    mesh = scene.mesh
    rec["mesh"] = {"truth": mesh_summary(mesh)}
    if spec.scan_mesh is not None:
        say("realism: scanning the mesh ...")
        scan, info = scan_mesh(mesh, spec.scan_mesh, _rng(spec, "mesh"))
        atomic_write_bytes(capture / exact["mesh"], _mesh_bytes(scan))
        back = load_mesh(capture / exact["mesh"], unit="mm")  # what processing will read
        if back.n_vertices != scan.n_vertices or back.n_faces != scan.n_faces:
            raise InputError(f"the scan reads back with {back.n_vertices} vertices, written {scan.n_vertices}",
                             str(capture / exact["mesh"]), "report this: the scan mesh must survive its file")
        rec["mesh"].update(scan={**info, **mesh_summary(back), "noise_mm": spec.scan_mesh.noise_mm,
                                 "noise_correlation_mm": spec.scan_mesh.noise_correlation_mm},
                           distance=surface_distances(back, mesh, _rng(spec, "distances")))
        update_manifest(capture, lambda m: None, f"mesh: a scan of the object ({info['method']} remesh, "
                        f"{back.n_vertices} vertices, noise {spec.scan_mesh.noise_mm:g} mm; realism stage)")
        lap("scan_mesh")
    else:
        rec["mesh"]["scan"] = None
    cmesh = CaptureDataset(capture).mesh

    if spec.intrinsics == "charuco":
        say("realism: calibrating the intrinsics on synthetic ChArUco photographs ...")
        K0 = true_cams[0].K
        if any(not np.allclose(c.K, K0) or (c.width, c.height) != (true_cams[0].width, true_cams[0].height)
               for c in true_cams):
            raise InputError("the views' cameras differ in K or size", str(capture), "one camera per rig is calibrated")
        K, info = charuco_intrinsics(K0, true_cams[0].width, true_cams[0].height, spec.charuco,
                                     _rng(spec, "intrinsics"))

        def set_k(m):
            for vd in m["views"]:
                vd["camera"]["K"] = K.tolist()

        update_manifest(capture, set_k, f"camera intrinsics from {info['images_used']} synthetic ChArUco photographs "
                        "(realism stage; disco calibrate intrinsics)")
        rec["intrinsics"] = {"true_K": K0.tolist(), "estimated_K": K.tolist(), **info,
                             "focal_error_pct": [float(100 * (K[i, i] / K0[i, i] - 1)) for i in (0, 1)],
                             "principal_point_error_px": [float(K[i, 2] - K0[i, 2]) for i in (0, 1)]}
        lap("intrinsics")

    if spec.poses == "silhouette":
        from ..calibrate.silhouette import calibrate_pose

        say("realism: registering the scan mesh to the lit images ...")
        cur = read_json(capture / "manifest.json")
        start = _start_poses(cur, cmesh, spec.pose_start_mm, spec.pose_start_deg, _rng(spec, "poses"))

        def set_start(m):
            for i, c in start.items():
                m["views"][i]["camera"] = c.to_dict()

        update_manifest(capture, set_start, f"camera poses: a technician's start, {spec.pose_start_mm:g} mm / "
                        f"{spec.pose_start_deg:g} deg off per camera position (realism stage)")
        res = calibrate_pose(capture, update=True)
        reg = [Camera.from_dict(v["camera"]) for v in read_json(capture / "manifest.json")["views"]]
        rec["poses"] = {"start": pose_errors([start[i] for i in range(len(start))], true_cams, mesh, cam_idx),
                        "registered": pose_errors(reg, true_cams, mesh, cam_idx),
                        "iou": [x for g in res["groups"] for x in g["iou"]], "mode": res["mode"]}
        lap("poses")

    if spec.projector == "calibrated":
        from ..calibrate.projector import calibrate_projector

        say("realism: calibrating the projector on the detected spots ...")
        start = _perturb_projector(true_proj, spec.projector_start_mm, spec.projector_start_deg,
                                   _rng(spec, "projector"))

        def set_proj(m):
            for vd in m["views"]:
                vd["projector"] = projector_lab_to_world(start, np.radians(float(vd["turntable_deg"]))).to_dict()

        update_manifest(capture, set_proj, f"projector pose: a start {spec.projector_start_mm:g} mm / "
                        f"{spec.projector_start_deg:g} deg off (realism stage)")
        res = calibrate_projector(capture, update=True)
        est = _lab_projector(read_json(capture / "manifest.json"))
        rec["projector"] = {"true_lab": true_proj.to_dict(), "estimated_lab": est.to_dict(),
                            "start": projector_errors(start, true_proj, truth, exact, grid),
                            **projector_errors(est, true_proj, truth, exact, grid),
                            "fit_rms_mm": res["rms_mm"], "hits": res["n_hits"], "outliers": res["n_outliers"]}
        lap("projector")

    if spec.eta_error != 0.0:
        eta = float(exact["eta"]) * (1.0 + spec.eta_error)
        update_manifest(capture, lambda m: m.__setitem__("eta", eta),
                        f"eta from a table value, {100 * spec.eta_error:+g} % off (realism stage)")
        rec["eta"] = {"true": float(exact["eta"]), "manifest": eta, "relative_error": float(spec.eta_error)}
    else:
        rec["eta"] = {"true": float(exact["eta"]), "manifest": float(exact["eta"]), "relative_error": 0.0}

    rec["spot_coverage"] = spot_coverage(capture)
    lap("coverage")


def _restore(capture: Path, truth: Path) -> None:
    """Put the simulator's manifest and mesh back (from the truth folder)."""
    exact = truth / EXACT_MANIFEST
    if not exact.is_file():
        return
    m = read_json(exact)
    atomic_write_json(capture / "manifest.json", m)
    if (truth / TRUTH_MESH).is_file():
        atomic_write_bytes(capture / m["mesh"], (truth / TRUTH_MESH).read_bytes())


def simulate_realistic(scene, spec: RealismSpec, out, truth_out=None, progress=None, max_views=None,
                       resume: bool = False) -> dict:
    """:func:`disco_core.simulate.rig.simulate_capture` without the stage, then :func:`apply_realism`.
    Returns the simulator's statistics plus ``realism`` (:func:`~.realism_record.headline` of the
    record in the truth folder) and ``realism_summary`` (lines to print)."""
    from .rig import simulate_capture

    from .montecarlo.checkpoint import partial_dir

    stats = simulate_capture(scene, out, truth_out, progress=progress, max_views=max_views, realism=False,
                             resume=resume, keep_parts=True)
    rec = apply_realism(scene, spec, out, stats["truth"])
    shutil.rmtree(partial_dir(out), ignore_errors=True)  # the Monte Carlo parts (if any): the capture is complete
    stats["realism"] = headline(rec)
    stats["realism_summary"] = rec["summary"]
    return stats
