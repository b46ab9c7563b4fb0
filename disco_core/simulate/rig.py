"""The virtual DISCO rig: a scene in, a capture dataset (and a separate truth folder) out (paper §3.2, §4).

Acquisition follows the paper's Figure 3: for each camera position, for each turntable angle (one
*view*): one fully lit image, then for each laser colour r, g, b, for each laser position of the grid
that hits the object, one HDR frame. Frame values follow the project's radiometry convention::

    value = value_per_radiance * L,   L(x_o) = Ft_o / pi * sum_s R_d(x_s, x_o) Ft_i(s) P_c(t) w_s

with ``x_o`` each pixel's *own* surface point (one ray per pixel centre), ``x_s`` the beam's sub-ray
hits, plus the listed effects of :mod:`disco_core.simulate.effects` (glints, one interreflection bounce,
camera noise and quantisation, laser drift). Occlusion of laser and camera by the object holds always.

Departures from the real rig, and why:

- The laser grid is a regular angular grid (as the galvanometer's, §4.1) whose step is
  ``grid_step_mm / |target - projector|``; it covers the object's bounding sphere centred on the
  turntable axis (so one lab-fixed grid serves every turntable angle).
- Everything that depends only on the turntable angle (laser hits, sub-rays, entry Fresnel, entry
  coefficients, interreflection exitance) is computed once per angle and shared by all cameras.
- Timestamps are 15 frames/s (§4) with pauses for the laser warm-up at each colour change, turntable
  moves and camera moves (``constants.SIM_*``); the lit image takes one frame time.
- The object is the smooth surface the mesh approximates: Fresnel factors, cosines and the specular
  lobe use the interpolated vertex normal at each hit (``geometry.mesh.interpolated_normals``), as the
  ground truth of :mod:`~disco_core.simulate.truth_render` and processing do.
- The truth (hit points, faces, drift curves) goes to a sibling folder that processing never opens.
- With ``laser_drift`` the scan also revisits a lab-fixed grey reference tile (placed automatically or by
  ``[rig.reference]``) every ``[rig.drift] reference_every`` laser frames per colour, in the order of
  ``disco_core.rig.plan`` (a reference opens each colour, follows every N frames, and closes it); these
  reference frames take frame slots (later laser frames are later) and draw their noise from their own
  stream, so the laser frames' noise is unchanged (``disco_core.calibrate.drift``).
"""
from __future__ import annotations

import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .. import __version__
from ..capture.dataset import CaptureWriter, View
from ..constants import (ACQUISITION_FPS, CHANNELS, RAY_OFFSET_MM, SIM_CAMERA_MOVE_S, SIM_LASER_WARMUP_S,
                         SIM_TURNTABLE_MOVE_S)
from ..errors import InputError
from ..fsutil import atomic_save_npy, atomic_write_json
from ..geometry.frames import (Camera, Projector, intrinsics, lab_to_world, look_at, projector_lab_to_world,
                               projector_looking_at)
from ..geometry.mesh import interpolated_normals
from ..geometry.raycast import first_hits
from . import effects as fx
from .lit_image import rd_weighted_sum, render_lit
from .material_field import PointParams
from .scene import Scene

ACQUISITION_ORDER = "camera > turntable > color > laser"
FRAME_PATTERN = "frames/v{view:03d}/{color}_{laser:05d}.exr"
#: laser frames per batch of noise/quantisation/writing
_BATCH = 128
#: a view's response for all three channels is kept in memory up to this size (bytes), else the
#: response is evaluated per colour and batch (about twice the time, bounded memory)
_RESPONSE_BYTES = 512 << 20


# ------------------------------------------------------------------------------------------- geometry

def lab_projector(scene: Scene) -> Projector:
    """The projector in the lab frame (= world frame at turntable angle 0)."""
    return projector_looking_at(scene.projector_position, scene.projector_target)


def laser_grid(scene: Scene) -> np.ndarray:
    """``(L, 2) float64`` deflections (theta_x, theta_y) in radians, raster order (theta_y outer).

    Step ``grid_step_mm / |target - projector|``; the grid covers, with one step of margin, the bounding
    sphere of the object centred on the turntable axis (a lab-fixed grid valid at every angle).
    """
    v = scene.mesh.vertices
    c = np.array([0.0, 0.0, 0.5 * (v[:, 2].min() + v[:, 2].max())])
    r = float(np.linalg.norm(v - c, axis=1).max())
    proj = lab_projector(scene)
    d = float(np.linalg.norm(c - proj.position))
    if d <= r:
        raise InputError(f"the projector at {proj.position.tolist()} lies inside the object's bounding sphere "
                         f"(radius {r:.1f} mm)", str(scene.path), "move [rig.projector] position further away")
    step = scene.grid_step_mm / float(np.linalg.norm(scene.projector_target - proj.position))
    c_defl = proj.deflections_towards(c[None])[0]
    n = int(np.ceil(np.arcsin(r / d) / step)) + 1
    off = step * np.arange(-n, n + 1)
    ty, tx = np.meshgrid(c_defl[1] + off, c_defl[0] + off, indexing="ij")
    return np.column_stack([tx.ravel(), ty.ravel()])


def view_poses(scene: Scene) -> list[tuple[int, int, float, Camera, Projector]]:
    """``(camera index, turntable index, angle in degrees, camera, projector)`` per view in acquisition
    order (camera outer, turntable inner), poses in the world (turntable) frame."""
    out = []
    proj_lab = lab_projector(scene)
    for ci, cs in enumerate(scene.cameras):
        K = intrinsics(cs.width, cs.height, cs.fov_x_deg)
        R_lab, t_lab = look_at(cs.position, cs.target)
        for ai, deg in enumerate(scene.turntable_deg):
            a = np.radians(deg)
            R, t = lab_to_world(R_lab, t_lab, a)
            out.append((ci, ai, float(deg), Camera(K, R, t, cs.width, cs.height), projector_lab_to_world(proj_lab, a)))
    return out


@dataclass
class _LaserHits:
    """Everything that depends on the turntable angle only (shared by all cameras)."""

    lasers: np.ndarray  # (k,) grid indices whose central ray hits, sorted
    points: np.ndarray  # (k, 3) central hit points
    faces: np.ndarray  # (k,)
    sub_points: np.ndarray  # (k, S, 3)
    sub_normals: np.ndarray  # (k, S, 3) smooth (interpolated vertex) normals, for the specular lobe
    sub_dirs: np.ndarray  # (k, S, 3)
    sub_power: np.ndarray  # (k, S) beam weight (0 for a miss)
    sub_entry: np.ndarray  # (k, S) beam weight * Ft_i
    params: PointParams  # of sub_points.reshape(-1, 3)
    ir_flux: np.ndarray | None = None  # (k, N, 3) interreflection flux per mW entering the samples


def _laser_hits(scene: Scene, proj: Projector, grid: np.ndarray) -> _LaserHits:
    mesh = scene.mesh
    o, d = proj.rays(grid)
    hit, face, pt, bary = first_hits(mesh, o, d)
    lasers = np.flatnonzero(hit).astype(np.int64)
    d_c, p_c = d[lasers], pt[lasers]
    dist = np.linalg.norm(p_c - proj.position, axis=1)
    sub, w = fx.beam_subrays(d_c, dist, scene.beam_radius_mm) if scene.has("beam_footprint") else fx.central_ray(d_c)
    k, S = sub.shape[:2]
    if S == 1:
        s_hit, s_face, s_pt, s_bary = np.ones(k, bool), face[lasers], p_c, bary[lasers]
    else:
        s_hit, s_face, s_pt, s_bary = first_hits(mesh, np.broadcast_to(proj.position, (k * S, 3)),
                                                 sub.reshape(-1, 3))
    s_face = np.where(s_hit, s_face, 0)
    smooth = interpolated_normals(mesh, s_face, s_bary)
    cos_i = np.clip(-np.einsum("ij,ij->i", sub.reshape(-1, 3), smooth), 0.0, 1.0)
    power = np.where(s_hit, np.broadcast_to(w, (k, S)).reshape(-1), 0.0)
    entry = power * fx.transmittance(cos_i, scene.material.eta) if scene.has("fresnel") else power.copy()
    s_pt = np.where(s_hit[:, None], s_pt, np.repeat(p_c, S, axis=0))  # a missed sub-ray carries no power
    return _LaserHits(lasers, p_c, face[lasers], s_pt.reshape(k, S, 3), smooth.reshape(k, S, 3), sub,
                      power.reshape(k, S), entry.reshape(k, S), scene.material.params(s_pt))


@dataclass
class _Pixels:
    hit: np.ndarray  # (H*W,) bool
    idx: np.ndarray  # (m,) row-major pixel indices that see the object
    points: np.ndarray  # (m, 3)
    normals: np.ndarray  # (m, 3)
    exit: np.ndarray  # (m,) Ft_o
    params: PointParams


def _pixels(scene: Scene, cam: Camera) -> _Pixels:
    o, d = cam.all_pixel_rays()
    hit, face, pt, bary = first_hits(scene.mesh, o, d)
    idx = np.flatnonzero(hit)
    n = interpolated_normals(scene.mesh, face[idx], bary[idx])
    cos_o = np.clip(-np.einsum("ij,ij->i", d[idx], n), 0.0, 1.0)
    exit_ = fx.transmittance(cos_o, scene.material.eta) if scene.has("fresnel") else np.ones(cos_o.shape)
    return _Pixels(hit, idx, pt[idx], n, exit_, scene.material.params(pt[idx]))


# ------------------------------------------------------------------------------------------- schedule

def _schedule(poses, n_lasers: list[int], every: int = 0) -> tuple[list[np.ndarray], float, list[np.ndarray]]:
    """Timestamps: ``((3, k) laser frame times per view, end time, (3, m) reference frame times per view)``
    in seconds; the lit image of a view takes one frame time before its first colour. ``every > 0``:
    drift reference revisits (:func:`.effects.reference_slots`) take frame slots within each colour."""
    dt = 1.0 / ACQUISITION_FPS
    t = 0.0
    frame_t, ref_t = [], []
    prev_cam = None
    for (ci, _, _, _, _), k in zip(poses, n_lasers):
        if prev_cam is not None:
            t += SIM_CAMERA_MOVE_S if ci != prev_cam else SIM_TURNTABLE_MOVE_S
        prev_cam = ci
        t += dt
        slots, rslots = fx.reference_slots(k, every) if every > 0 and k > 0 else (np.arange(k), np.zeros(0, np.int64))
        ft, rt = np.empty((3, k)), np.empty((3, len(rslots)))
        for c in range(3):
            t += SIM_LASER_WARMUP_S
            ft[c] = t + dt * slots
            rt[c] = t + dt * rslots
            t += dt * (k + len(rslots))
        frame_t.append(ft)
        ref_t.append(rt)
    return frame_t, t, ref_t


# ------------------------------------------------------------------------------------------- driver

def _check_out(out: Path, truth_out: Path) -> None:
    o, t = out.resolve(), truth_out.resolve()
    if t == o or o in t.parents or t in o.parents:
        raise InputError(f"the truth folder {truth_out} must not be inside the capture folder {out} (or the "
                         "reverse)", str(out), "use a sibling folder such as CAPTURE.truth")
    for p in (out, truth_out):
        if p.exists() and (not p.is_dir() or any(p.iterdir())):
            raise InputError("output folder exists and is not empty", str(p), "choose a new folder or delete it")


class _Clock:
    """Seconds per stage of the simulation (returned in the statistics)."""

    def __init__(self):
        self.secs = {"geometry": 0.0, "response": 0.0, "effects": 0.0, "camera": 0.0, "write": 0.0}
        self._t = time.perf_counter()

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.secs[stage] += now - self._t
        self._t = now


def simulate_capture(scene: Scene, out: Path, truth_out: Path | None = None,
                     progress: Callable[[int, int], None] | None = None, max_views: int | None = None,
                     realism: bool = True, resume: bool = False, keep_parts: bool = False) -> dict:
    """Run the virtual rig on ``scene`` and write a capture dataset to ``out`` (a new or empty folder).

    ``truth_out`` (default ``OUT.truth``, a sibling) receives the ground truth: a copy of the scene file,
    ``truth.json`` (effects, drift curves, camera model, seed) and per view ``laser_hits_vNNN.npy``
    ``(k, 3) float64`` central-ray hit points and ``laser_faces_vNNN.npy`` ``(k,) int64``.
    ``progress(done, total)`` counts laser frames; ``max_views`` keeps only the first views in
    acquisition order. Returns statistics: frames written, lasers per view, seconds per stage, the number
    of random numbers drawn for noise (0 when no noise effect is listed).

    A scene whose ``[realism]`` table turns something on then goes through the realism stage
    (:mod:`disco_core.simulate.realism`: scan mesh, calibrated intrinsics / poses / projector, eta off);
    ``realism=False`` skips it.

    A Monte Carlo scene keeps each finished part of its truth in ``OUT.mc-partial/`` until the capture is
    complete (:mod:`.montecarlo.checkpoint`); ``resume=True`` reuses them after an interruption (``out``
    and ``truth_out`` are written again), with the same result as an uninterrupted run; ``keep_parts``
    leaves them for a caller with more to do (the realism stage).
    """
    if realism:  # the realism stage (docs/simulation.md); a scene without it is simulated as before
        from .realism_config import scene_realism

        spec = scene_realism(scene)
        if spec is not None:
            from .realism import simulate_realistic

            return simulate_realistic(scene, spec, out, truth_out, progress, max_views, resume)
    out = Path(out)
    truth_out = Path(str(out) + ".truth") if truth_out is None else Path(truth_out)
    part_dir = None
    if scene.truth == "montecarlo":
        from .montecarlo.checkpoint import prepare

        part_dir = prepare(out, truth_out, resume)
    _check_out(out, truth_out)
    clock = _Clock()
    grid = laser_grid(scene)
    poses = view_poses(scene)
    if max_views is not None:
        poses = poses[:max(0, int(max_views))]
    angles = sorted({ai for _, ai, _, _, _ in poses})
    hits = {ai: _laser_hits(scene, next(p for _, a, _, _, p in poses if a == ai), grid) for ai in angles}
    clock.lap("geometry")
    mc = None
    if scene.truth == "montecarlo":  # the independent truth: volumetric Monte Carlo (docs/montecarlo.md)
        from .montecarlo.capture import MonteCarloCapture
        from .montecarlo.checkpoint import PartStore, fingerprint

        parts = PartStore(part_dir, fingerprint(scene, max_views))
        mc = MonteCarloCapture(scene, poses, hits, parts=parts)
    ir = None
    if scene.has("interreflection") and mc is None:  # Monte Carlo light re-enters by itself
        ir = fx.Interreflection.build(scene)
        for h in hits.values():
            h.ir_flux = ir.entering_flux(scene.material, h.sub_points, h.sub_entry, h.params)
        clock.lap("effects")
    n_lasers = [len(hits[ai].lasers) for _, ai, _, _, _ in poses]
    drift = [fx.DriftCurve(c, scene.drift_amplitude, scene.drift_period_s, float(ph))
             for c, ph in zip(CHANNELS, fx.drift_phases(scene.seed))] if scene.has("laser_drift") else None
    tile, every = _reference_tile(scene, poses) if drift is not None else (None, 0)  # drift monitoring
    frame_t, t_end, ref_t = _schedule(poses, n_lasers, every)

    writer = CaptureWriter(out, scene.frame_storage, scene.frame_compression)
    truth_out.mkdir(parents=True, exist_ok=True)
    views = [View(i, ci, deg, cam, proj, hits[ai].lasers, f"lit/v{i:03d}.exr")
             for i, (ci, ai, deg, cam, proj) in enumerate(poses)]
    writer.write_static(scene.mesh, grid)
    writer.write_manifest(_manifest(scene, views, tile, every))
    _write_truth_static(scene, truth_out, drift, t_end, tile)
    clock.lap("write")

    rng = np.random.default_rng(scene.seed)
    total = int(sum(3 * k for k in n_lasers))
    done, draws = 0, 0
    if progress is not None:
        progress(0, total)
    try:
        for vi, (_, ai, _, cam, _) in enumerate(poses):
            h = hits[ai]
            pix = _pixels(scene, cam)
            clock.lap("geometry")
            if mc is not None:
                writer.write_lit(vi, mc.lit_image(vi, cam, pix.hit, scene.camera_model.value_at_full_scale))
            else:
                writer.write_lit(vi, render_lit(scene.mesh, scene.material, cam, pix.hit, pix.points, pix.normals,
                                                scene.camera_model.value_at_full_scale))
            atomic_save_npy(truth_out / f"laser_hits_v{vi:03d}.npy", h.points)
            atomic_save_npy(truth_out / f"laser_faces_v{vi:03d}.npy", h.faces.astype(np.int64))
            clock.lap("write")
            power = np.outer(scene.laser_power_mw, np.ones(len(h.lasers)))
            if drift is not None:
                power *= np.stack([d(t) for d, t in zip(drift, frame_t[vi])])
            refs = _ReferenceFrames(scene, tile, every, cam, poses[vi], ref_t[vi], drift,
                                    len(h.lasers)) if tile is not None else None
            mc_resp = mc.response(vi) if mc is not None else None
            clock.lap("response")
            for c, b0, frames, nd in _view_frames(scene, cam, h, pix, ir, power, rng, clock, mc_resp):
                draws += nd
                for j, f in enumerate(frames):
                    if refs is not None:
                        refs.write_due(writer, vi, c, b0 + j)
                    writer.write_frame(vi, CHANNELS[c], int(h.lasers[b0 + j]), f, float(frame_t[vi][c][b0 + j]))
                if refs is not None and b0 + len(frames) == len(h.lasers):
                    refs.write_due(writer, vi, c, len(h.lasers))
                done += len(frames)
                clock.lap("write")
                if progress is not None:
                    progress(done, total)
            writer.sync()
    finally:
        writer.close()
    extra = {}
    if mc is not None:
        from .montecarlo.truth_folder import write_eval_truth

        info = mc.info()
        if scene.montecarlo.eval_images and scene.eval_lights:
            t1 = time.perf_counter()
            index = write_eval_truth(scene, truth_out, parts=parts)
            info["eval_images"] = {k: {"truth_noise": v["truth_noise"], "seconds": v["seconds"]}
                                   for k, v in index["lights"].items()}
            info["seconds_eval_images"] = round(time.perf_counter() - t1, 3)
        info["parts_resumed"] = parts.loaded
        atomic_write_json(truth_out / "montecarlo.json", info)
        if not keep_parts:
            parts.remove()
        extra = {"montecarlo": {k: info[k] for k in ("photons", "seconds_frames", "seconds_lit", "frame_noise")
                                if k in info}}
        extra["montecarlo"]["frame_noise"] = {"pixel_rel_se_rms_median": info["frame_noise"]["pixel_rel_se_rms_median"]}
    return {**extra, "truth_engine": scene.truth, "frames": done, "views": len(poses), "lit_images": len(poses), "grid_size": int(len(grid)),
            "lasers_per_view": n_lasers, "acquisition_s": round(t_end, 3), "noise_draws": int(draws),
            "effects": list(scene.effects), "seconds": {k: round(v, 3) for k, v in clock.secs.items()},
            "truth": str(truth_out)}


def _view_frames(scene: Scene, cam: Camera, h: _LaserHits, pix: _Pixels, ir, power: np.ndarray,
                 rng: np.random.Generator, clock: _Clock, mc_resp: np.ndarray | None = None):
    """Yield ``(colour index, first laser of the batch, frames (b, H, W) float32, noise draws)`` for one
    view in acquisition order (colour, then laser). ``power (3, k)`` mW per colour and frame.
    ``mc_resp (k, 3, H*W)``: the Monte Carlo truth's radiance per mW (instead of the diffusion truth's)."""
    model = scene.camera_model
    k, S = h.sub_entry.shape
    exit_pi = (pix.exit / np.pi).astype(np.float32)
    glints = None
    if scene.has("specular"):
        glints = fx.specular_glints(scene.mesh, cam, h.sub_points, h.sub_normals, h.sub_dirs, h.sub_power,
                                    scene.material.eta)
    clock.lap("effects")
    # one pass over all pairs for the three channels when it fits, else per colour and batch
    whole = kernels = None
    if mc_resp is None and k * len(pix.idx) * 3 * 4 <= _RESPONSE_BYTES:
        whole = rd_weighted_sum(scene.material, h.sub_points, h.sub_entry, h.params, pix.points, pix.params)
        clock.lap("response")
    if ir is not None and len(ir.points) * len(pix.idx) * 3 * 4 <= _RESPONSE_BYTES:
        kernels = ir.pixel_kernel(scene.material, pix.points, pix.params)
        clock.lap("effects")
    for c in range(3):
        kernel = None
        if kernels is not None:
            kernel = np.ascontiguousarray(kernels[:, :, c])
        elif ir is not None:
            kernel = ir.pixel_kernel(scene.material, pix.points, pix.params, (c,))[:, :, 0]
            clock.lap("effects")
        for b0 in range(0, k, _BATCH):
            b1 = min(k, b0 + _BATCH)
            if mc_resp is not None:
                resp = None
            elif whole is not None:
                resp = whole[b0:b1, :, c].copy()
            else:
                resp = rd_weighted_sum(scene.material, h.sub_points[b0:b1], h.sub_entry[b0:b1],
                                       h.params.take(np.arange(b0 * S, b1 * S)), pix.points, pix.params,
                                       channels=(c,))[:, :, 0]
                clock.lap("response")
            if mc_resp is not None:
                L = mc_resp[b0:b1, c].astype(np.float64)
            else:
                if kernel is not None:
                    resp += np.ascontiguousarray(h.ir_flux[b0:b1, :, c]) @ kernel
                    clock.lap("effects")
                resp *= exit_pi[None, :]
                L = np.zeros((b1 - b0, cam.height * cam.width))
                L[:, pix.idx] = resp
            if glints is not None:
                sel = (glints[0] >= b0) & (glints[0] < b1)
                np.add.at(L, (glints[0][sel] - b0, glints[1][sel]), glints[2][sel])
            L *= power[c, b0:b1, None]
            L, nd = fx.apply_camera(L, model, scene.effects, rng)
            frames = (L * model.value_per_radiance).astype(np.float32).reshape(-1, cam.height, cam.width)
            if scene.frame_storage == "half":  # only reachable without dynamic_range: keep it storable
                np.minimum(frames, np.float32(65504.0), out=frames)
            clock.lap("camera")
            yield c, b0, frames, nd


def _manifest(scene: Scene, views: list[View], tile=None, every: int = 0) -> dict:
    m = {
        "units": "mm", "mesh": "mesh.ply", "laser_grid": "laser_grid.npy",
        "lasers": [{"name": c, "wavelength_nm": float(w), "power_mw": float(p)}
                   for c, w, p in zip(CHANNELS, scene.laser_wavelength_nm, scene.laser_power_mw)],
        "views": [v.to_dict() for v in views], "eta": float(scene.material.eta),
        "value_per_radiance": float(scene.camera_model.value_per_radiance), "white_balance": [1.0, 1.0, 1.0],
        "frame_storage": {"dtype": scene.frame_storage, "compression": scene.frame_compression},
        "beam_radius_mm": float(scene.beam_radius_mm), "acquisition_order": ACQUISITION_ORDER,
        "frame_pattern": FRAME_PATTERN, "turntable_axis": [0.0, 0.0, 1.0], "effects": list(scene.effects),
        "provenance": {"scene": scene.name, "simulator": "disco_core.simulate.rig", "disco_version": __version__},
    }
    if tile is not None:  # drift monitoring frames (docs/formats.md, "Reference frames")
        m["reference"] = {"every": int(every), "target": "tile", "pattern": REF_PATTERN,
                          "deflection": [float(x) for x in tile.deflection],
                          "journal": 'entries {"event": "ref", "view", "channel", "n", "laser": -1, "t_s", "file", "crc32"}'}
    return m


def _write_truth_static(scene: Scene, truth: Path, drift, t_end: float, tile=None) -> None:
    if scene.path.is_file():
        shutil.copyfile(scene.path, truth / scene.path.name)
    m = scene.camera_model
    info = {
        "scene": scene.name, "scene_file": scene.path.name, "seed": int(scene.seed), "effects": list(scene.effects),
        "eta": float(scene.material.eta), "laser_power_mw": [float(p) for p in scene.laser_power_mw],
        "camera_model": {"full_scale": m.full_scale, "dynamic_range_db": m.dynamic_range_db,
                         "read_noise": m.read_noise, "photons_at_full_scale": m.photons_at_full_scale,
                         "value_at_full_scale": m.value_at_full_scale, "floor": m.floor,
                         "value_per_radiance": m.value_per_radiance},
        "acquisition_s": t_end, "ray_offset_mm": RAY_OFFSET_MM, "truth": scene.truth,
    }
    if scene.truth == "montecarlo":
        info["montecarlo"] = {"settings": scene.montecarlo.to_dict(), "details": "montecarlo.json"}
    if drift is not None:
        ts = np.linspace(0.0, t_end, int(min(4000, max(2, np.ceil(t_end) + 1))))
        info["drift"] = {"formula": "P(t) = P * (1 + amplitude * sin(2 pi t / period_s + phase))",
                         "t_s": np.round(ts, 4).tolist(),
                         "lasers": [{"name": d.name, "amplitude": d.amplitude, "period_s": d.period_s,
                                     "phase": d.phase, "factor": np.round(d(ts), 8).tolist()} for d in drift]}
    if tile is not None:
        info["reference_tile"] = tile.to_dict()
    atomic_write_json(truth / "truth.json", info)


# ------------------------------------------------------------------------------------------- drift reference

REF_PATTERN = "frames/v{view:03d}/ref_{color}_{n:04d}.exr"
#: reference revisits every this many laser frames when the scene does not say ([rig.drift] reference_every)
_REFERENCE_EVERY = 40


def _reference_tile(scene: Scene, poses) -> tuple[fx.ReferenceTile, int]:
    """The drift reference tile and the revisit interval of a ``laser_drift`` scene ([rig.reference],
    [rig.drift] reference_every; read from the raw TOML, both optional)."""
    rig = scene.raw.get("rig", {}) if isinstance(scene.raw, dict) else {}
    spec = rig.get("reference") if isinstance(rig.get("reference"), dict) else None
    every = rig.get("drift", {}).get("reference_every", _REFERENCE_EVERY) if isinstance(rig.get("drift"), dict) \
        else _REFERENCE_EVERY
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise InputError(f"rig.drift.reference_every = {every!r}", str(scene.path), "give a whole number of frames >= 1")
    tile = fx.place_reference_tile(scene.mesh, poses, lab_projector(scene), scene.beam_radius_mm,
                                   scene.camera_model.full_scale, float(np.max(scene.laser_power_mw)), spec)
    return tile, int(every)


class _ReferenceFrames:
    """Writes one view's reference frames in acquisition order (before laser frame ``j`` when due)."""

    def __init__(self, scene: Scene, tile, every: int, cam: Camera, pose, times: np.ndarray, drift, k: int):
        self.scene, self.every, self.times, self.drift, self.k = scene, every, times, drift, int(k)
        self.base = fx.reference_radiance(tile, scene.mesh, cam, pose[4], np.radians(pose[2]), scene.beam_radius_mm)
        self.shape = (cam.height, cam.width)
        self.rng = np.random.default_rng([int(scene.seed) & 0xFFFFFFFF, 0x2EF, int(pose[0]), int(pose[1])])
        self.next = [0, 0, 0]

    def write_due(self, writer, view: int, c: int, j: int) -> None:
        """Write the colour's references due before laser frame ``j`` (``j = k``: the closing one)."""
        m = self.times.shape[1]
        n = self.next[c]
        while n < m and ((n < m - 1 and n * self.every <= j) or (n == m - 1 and j >= self.k)):
            t = float(self.times[c, n])
            L = self.base * self.scene.laser_power_mw[c] * float(self.drift[c](np.array([t]))[0])
            L, _ = fx.apply_camera(L[None, :].copy(), self.scene.camera_model, self.scene.effects, self.rng)
            img = (L * self.scene.camera_model.value_per_radiance).astype(np.float32).reshape(self.shape)
            if self.scene.frame_storage == "half":
                np.minimum(img, np.float32(65504.0), out=img)
            writer.write_ref(view, CHANNELS[c], n, -1, img, t)
            n += 1
        self.next[c] = n
