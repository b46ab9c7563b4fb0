"""Laser projector pose from laser hit points and the deflections that produced them (paper §4.4: "Given a
set of laser hit points on the object's surface and the corresponding deflection settings of the laser
projector, we are able to recover the position of the laser projector relative to the setup").

The galvo model is :class:`disco_core.geometry.frames.Projector`: a deflection ``(theta_x, theta_y)``
emits along ``R @ normalize([tan theta_x, tan theta_y, 1])`` from ``position``. In the projector's frame a
hit ``x`` therefore satisfies ``x / z = tan theta_x``, ``y / z = tan theta_y``: the projector is a pinhole
camera with identity intrinsics whose "image points" are the tangents of the deflections. So:

1. **Initial pose** without any guess: ``cv2.solvePnP`` (SQPnP, globally optimal for this model) on the
   hits and the tangent coordinates;
2. **Refinement**: ``scipy.optimize.least_squares`` over the 6-DoF pose minimising, for every hit, the
   distance (mm) between the hit and the ray of its deflection — the angular residual of
   :meth:`Projector.deflections_towards` times the hit's distance — with a soft-L1 loss (scale
   ``PROJ_LOSS_MM``) so that a few misdetected spots do not pull the pose, then once more without the
   hits beyond three robust standard deviations.

Hits from several turntable angles are mapped into the lab frame (``x_lab = Rz(a) x_world``, the
projector is lab-fixed) and fitted together; the capture's per-view projectors are then
``projector_lab_to_world(lab, a)``. Departure: a real galvanometer has two mirrors a few mm apart, which
the ideal single-centre model of ``frames.Projector`` ignores (its error is a fraction of a mm at the
object for a 150 mm throw; a two-mirror model would change ``frames.Projector`` for every module).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from ..constants import PROJ_LOSS_MM, PROJ_MIN_COS, PROJ_MIN_HITS
from ..errors import InputError
from ..geometry.frames import Projector, projector_lab_to_world, rot_z
from .common import CalibrationError, matrix_to_rotvec, rotvec_to_matrix


@dataclass
class ProjectorFit:
    """The projector in the lab frame (= world at turntable angle 0) and the fit's residuals."""

    projector: Projector
    rms_mm: float  # RMS distance of the hits from their rays (inliers and outliers)
    median_mm: float
    n_hits: int
    n_outliers: int  # hits left out of the final fit (beyond 3 robust sigmas)
    residuals_mm: np.ndarray = field(repr=False, default=None)

    def to_dict(self) -> dict:
        return {"projector_lab": self.projector.to_dict(), "rms_mm": float(self.rms_mm),
                "median_mm": float(self.median_mm), "n_hits": int(self.n_hits), "n_outliers": int(self.n_outliers)}


def ray_distances(projector: Projector, deflections, points) -> np.ndarray:
    """``(n,)`` distance (mm) of each point ``(n, 3)`` from the ray of its deflection ``(n, 2)`` (points
    behind the projector count as their distance to its centre)."""
    o, d = projector.rays(deflections)
    rel = np.asarray(points, float) - o
    along = np.einsum("ij,ij->i", rel, d)
    perp = rel - np.maximum(along, 0.0)[:, None] * d
    return np.linalg.norm(perp, axis=1)


def _check(deflections, points) -> tuple[np.ndarray, np.ndarray]:
    d = np.asarray(deflections, float).reshape(-1, 2)
    p = np.asarray(points, float).reshape(-1, 3)
    if len(d) != len(p):
        raise InputError(f"{len(d)} deflections for {len(p)} hit points", "fit_projector", "give one deflection per hit")
    ok = np.all(np.isfinite(d), axis=1) & np.all(np.isfinite(p), axis=1) & np.all(np.abs(d) < np.radians(80), axis=1)
    if ok.sum() < PROJ_MIN_HITS:
        raise CalibrationError(f"{int(ok.sum())} usable hit points (need {PROJ_MIN_HITS})", "fit_projector",
                               "detect more laser spots (more laser positions or views)")
    return d[ok], p[ok]


def initial_projector(deflections, points) -> Projector:
    """A projector pose from hits alone (PnP on the deflection tangents, no guess needed)."""
    import cv2

    d, p = _check(deflections, points)
    img = np.tan(d).astype(np.float64).reshape(-1, 1, 2)
    obj = p.reshape(-1, 1, 3)
    flag = getattr(cv2, "SOLVEPNP_SQPNP", cv2.SOLVEPNP_EPNP)
    ok, rvec, tvec = cv2.solvePnP(obj, img, np.eye(3), None, flags=flag)
    if not ok:
        raise CalibrationError("PnP found no projector pose", "initial_projector",
                               "the hits may be nearly collinear: use laser positions spread over the object")
    R, _ = cv2.Rodrigues(rvec)
    return Projector(-R.T @ tvec.reshape(3), R.T)


def fit_projector(deflections, points, initial: Projector | None = None, loss_mm: float = PROJ_LOSS_MM) -> ProjectorFit:
    """Least-squares projector pose from ``deflections (n, 2)`` radians and the hits ``points (n, 3)`` mm
    they produced (one frame). ``initial``: a guess (default: :func:`initial_projector`). Returns
    :class:`ProjectorFit`; raises ``CalibrationError`` with fewer than ``PROJ_MIN_HITS`` hits."""
    d, p = _check(deflections, points)
    init = initial if initial is not None else initial_projector(d, p)
    r0 = matrix_to_rotvec(init.R)
    x0 = np.concatenate([init.position, r0])
    tan = np.column_stack([np.tan(d), np.ones(len(d))])
    rays_local = tan / np.linalg.norm(tan, axis=1, keepdims=True)

    def resid(x):
        R = rotvec_to_matrix(x[3:])
        rel = p - x[:3]
        dirs = rays_local @ R.T
        along = np.einsum("ij,ij->i", rel, dirs)
        perp = rel - np.maximum(along, 0.0)[:, None] * dirs
        return perp.ravel()

    scale = max(float(np.median(np.linalg.norm(p - init.position, axis=1))), 1.0)
    keep = np.ones(len(d), bool)
    x = x0
    for _ in range(2):  # fit, drop hits beyond 3 robust sigmas (at least 3 loss scales), fit again
        sub = _Subset(resid, keep)
        sol = least_squares(sub, x, loss="soft_l1", f_scale=float(loss_mm),
                            x_scale=np.r_[np.ones(3), np.full(3, 1.0 / scale)], max_nfev=200)
        if not np.all(np.isfinite(sol.x)):
            raise CalibrationError("the projector fit diverged", "fit_projector", "check the hits and deflections")
        x = sol.x
        r = ray_distances(Projector(x[:3].copy(), rotvec_to_matrix(x[3:])), d, p)
        keep = r <= max(3.0 * 1.4826 * float(np.median(r)), 3.0 * loss_mm)
        if keep.sum() < PROJ_MIN_HITS:
            break
    proj = Projector(x[:3].copy(), rotvec_to_matrix(x[3:]))
    r = ray_distances(proj, d, p)
    return ProjectorFit(proj, float(np.sqrt(np.mean(r ** 2))), float(np.median(r)), int(len(r)),
                        int(np.sum(~keep)), r)


class _Subset:
    """The residual function restricted to the kept hits (3 residuals per hit)."""

    def __init__(self, resid, keep: np.ndarray):
        self.resid, self.mask = resid, np.repeat(keep, 3)

    def __call__(self, x):
        return self.resid(x)[self.mask]


def fit_projector_views(deflections: list, points: list, turntable_deg: list,
                        initial: Projector | None = None, loss_mm: float = PROJ_LOSS_MM) -> ProjectorFit:
    """One lab-fixed projector from the hits of several views: ``points[i] (n_i, 3)`` in the world
    (turntable) frame of a view at ``turntable_deg[i]``, ``deflections[i] (n_i, 2)``. ``initial`` is in the
    lab frame."""
    if not (len(deflections) == len(points) == len(turntable_deg)) or not points:
        raise InputError("one deflection array, hit array and turntable angle per view", "fit_projector_views")
    lab = [np.asarray(pw, float).reshape(-1, 3) @ rot_z(np.radians(a)).T for pw, a in zip(points, turntable_deg)]
    return fit_projector(np.concatenate([np.asarray(d, float).reshape(-1, 2) for d in deflections]),
                         np.concatenate(lab), initial, loss_mm)


def hits_from_capture(dataset, views=None, color: str = "g", stride: int = 3, guess: Projector | None = None,
                      min_cos: float = PROJ_MIN_COS) -> tuple[list, list, list]:
    """Laser hits measured in a capture: in every ``stride``-th frame of ``color`` of each view the spot's
    sub-pixel peak (:func:`disco_core.process.spots.detect_spots`, whole frame) is back-projected through
    the view's (calibrated) camera onto the mesh. A hit is kept where the surface faces the camera and the
    projector (``guess``, lab frame; default: the manifest's) with cosines of at least ``min_cos``: a
    spot hidden from the camera still glows on the visible side, and that peak is not the hit. Returns per
    view ``(deflections (n, 2), world points (n, 3), turntable_deg)`` lists."""
    from ..geometry.mesh import interpolated_normals

    from ..capture.dataset import CaptureDataset
    from ..geometry.raycast import first_hits
    from ..process.sampling import estimate_noise
    from ..process.spots import detect_spots

    ds = dataset if isinstance(dataset, CaptureDataset) else CaptureDataset(dataset)
    grid = ds.manifest.laser_grid
    mesh = ds.mesh
    out_d, out_p, out_a = [], [], []
    for v in (range(len(ds.views)) if views is None else views):
        view = ds.views[int(v)]
        lasers = view.lasers[:: max(1, int(stride))]
        if len(lasers) == 0:
            continue
        cam = view.camera
        o, dirs = cam.all_pixel_rays()
        bg = np.flatnonzero(~first_hits(mesh, o, dirs)[0])
        frames = ds.read_frames(view.index, color, lasers)
        floor = estimate_noise(frames, bg)
        spots = detect_spots(frames, noise_floor=floor)
        vis = np.flatnonzero(spots.visible)
        if vis.size == 0:
            continue
        ro, rd = cam.pixel_rays(spots.peak_uv[vis])
        hit, face, pts, bary = first_hits(mesh, ro, rd)
        n = interpolated_normals(mesh, np.where(hit, face, 0), bary)
        proj = view.projector if guess is None else projector_lab_to_world(guess, np.radians(view.turntable_deg))
        to_p = proj.position - pts
        to_p /= np.maximum(np.linalg.norm(to_p, axis=1, keepdims=True), 1e-12)
        keep = hit & (-np.einsum("ij,ij->i", rd, n) >= min_cos) & (np.einsum("ij,ij->i", to_p, n) >= min_cos)
        out_d.append(grid[lasers[vis[keep]]])
        out_p.append(pts[keep])
        out_a.append(float(view.turntable_deg))
    if not out_d:
        raise CalibrationError("no laser spot was found in the capture's frames", str(ds.root),
                               "check the frames (exposure) and the camera poses (disco calibrate pose)")
    return out_d, out_p, out_a


def calibrate_projector(capture, update: bool = False, color: str = "g", stride: int = 3) -> dict:
    """``disco calibrate projector``: hits from the capture (:func:`hits_from_capture`), one lab-fixed
    projector (:func:`fit_projector_views`, starting from the manifest's projector of the first view), and
    with ``update`` every view's projector replaced in the manifest (atomically)."""
    from ..capture.dataset import CaptureDataset
    from .common import update_manifest

    ds = capture if isinstance(capture, CaptureDataset) else CaptureDataset(capture)
    v0 = ds.views[0]
    init = projector_lab_to_world(v0.projector, -np.radians(v0.turntable_deg))
    d, p, a = hits_from_capture(ds, color=color, stride=stride, guess=init)
    fit = fit_projector_views(d, p, a, init)
    out = {"capture": str(ds.root), **fit.to_dict(), "views": len(a),
           "moved_mm": float(np.linalg.norm(fit.projector.position - init.position))}
    if update:
        def change(m):
            for vd in m["views"]:
                vd["projector"] = projector_lab_to_world(fit.projector, np.radians(float(vd["turntable_deg"]))).to_dict()

        update_manifest(ds.root, change, "projector pose from laser hits (disco calibrate projector)")
        out["updated"] = str(ds.root / "manifest.json")
    return out
