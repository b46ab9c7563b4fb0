"""Where to put the next camera: greedy placement that raises the "both" coverage (paper §4).

The paper's camera "is manually placed at different locations relative to the projection system in
order to minimize occlusions and to record the object from all sides" (§4). Here candidates sit on a
sphere around the object (Fibonacci points between two elevations, all looking at the object's
centre, with the intrinsics of the rig's first camera), each is evaluated at every turntable angle of
the rig, and the candidate whose views add the most surface area that is lit and seen in the same
view (:mod:`.coverage`) is taken, then the next one given the first, up to ``n`` (greedy set cover:
within ``1 - 1/e`` of the best choice of ``n`` candidates; Nemhauser et al. 1978).

Cost: one visibility pass per candidate and turntable angle (``candidates x angles`` ray batches of
one ray per vertex), the projector's passes are shared.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..constants import (GRAZING_LIMIT_DEG, PAPER_CAMERA_FOV_X_DEG, PAPER_CAMERA_SIZE, PLAN_CANDIDATE_DISTANCE_RADII,
                         PLAN_CANDIDATE_ELEVATION_DEG, PLAN_CANDIDATES)
from ..errors import InputError
from ..geometry.frames import Camera, intrinsics, lab_to_world, look_at, projector_lab_to_world, projector_looking_at
from ..geometry.mesh import Mesh
from .coverage import ScanRig, compute_coverage, lit_by, seen_by
from .estimate import grid_centre


@dataclass(frozen=True)
class Suggestion:
    """``cameras``: the chosen lab-frame cameras, best first; ``gains``: the "both" area fraction each
    adds; ``both_before`` / ``both_after``: the rig's "both" fraction without / with them."""

    cameras: tuple
    gains: tuple
    both_before: float
    both_after: float


def candidate_positions(centre, distance: float, count: int = PLAN_CANDIDATES,
                        elevation_deg=PLAN_CANDIDATE_ELEVATION_DEG) -> np.ndarray:
    """``(count, 3)`` float64 Fibonacci points at ``distance`` mm from ``centre`` with elevations in
    ``elevation_deg = (lo, hi)`` degrees (uniform in area on that zone of the sphere)."""
    lo, hi = (float(a) for a in elevation_deg)
    if not (-90.0 <= lo < hi <= 90.0) or count < 1 or not distance > 0:
        raise InputError(f"candidates: {count} at {distance} mm between {lo} and {hi} deg", "suggest_cameras",
                         "give count >= 1, distance > 0 and -90 <= lo < hi <= 90")
    i = np.arange(count) + 0.5
    z = np.sin(np.radians(lo)) + (np.sin(np.radians(hi)) - np.sin(np.radians(lo))) * i / count
    phi = i * np.pi * (3.0 - np.sqrt(5.0))  # golden angle
    r = np.sqrt(np.maximum(1.0 - z * z, 0.0))
    return np.asarray(centre, float) + distance * np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


#: a starting rig (the demo's layout in units of the bounding radius): cameras at (azimuth, elevation)
#: degrees and distance in radii, the projector likewise
_DEFAULT_CAMERAS = ((-20.0, 12.0, 5.5), (40.0, 40.0, 5.5))
_DEFAULT_PROJECTOR = (10.0, 40.0, 5.0)


def _spherical(c, az_deg, el_deg, dist):
    a, e = np.radians(az_deg), np.radians(el_deg)
    return np.asarray(c, float) + dist * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])


def default_rig(mesh: Mesh, width: int = PAPER_CAMERA_SIZE[0], height: int = PAPER_CAMERA_SIZE[1],
                turntable_steps: int = 6, grid_step_mm: float = 1.0) -> ScanRig:
    """A starting rig around ``mesh``: two cameras and the projector above the turntable plane in the
    demo scene's layout, scaled to the object's bounding radius, each camera's field of view fitted to
    the object with 15 % margin, ``turntable_steps`` equal turntable angles from 0."""
    if turntable_steps < 1:
        raise InputError(f"turntable_steps = {turntable_steps}", "default_rig", "use at least one angle")
    c, r = grid_centre(mesh)
    cams = []
    for az, el, k in _DEFAULT_CAMERAS:
        half = 1.15 * np.arcsin(1.0 / k)  # the bounding sphere's half angle, with margin
        f = 0.5 * min(width, height) / np.tan(half)
        fov_x = float(np.degrees(2.0 * np.arctan(0.5 * width / f)))
        cams.append(Camera(intrinsics(width, height, fov_x), *look_at(_spherical(c, az, el, k * r), c), width, height))
    az, el, k = _DEFAULT_PROJECTOR
    proj = projector_looking_at(_spherical(c, az, el, k * r), c)
    return ScanRig(tuple(cams), tuple(360.0 * i / turntable_steps for i in range(turntable_steps)), proj,
                   float(grid_step_mm), c)


def _template(mesh: Mesh, rig: ScanRig) -> tuple[np.ndarray, int, int, float]:
    """Intrinsics, size and camera distance for candidates: the rig's first camera, or the paper's."""
    c, r = grid_centre(mesh)
    if rig.cameras:
        cam = rig.cameras[0]
        dist = float(np.median([np.linalg.norm(k.center - c) for k in rig.cameras]))
        return cam.K, cam.width, cam.height, dist
    w, h = PAPER_CAMERA_SIZE
    return intrinsics(w, h, PAPER_CAMERA_FOV_X_DEG), w, h, PLAN_CANDIDATE_DISTANCE_RADII * r


def suggest_cameras(mesh: Mesh, rig: ScanRig, n: int = 1, candidates=None,
                    grazing_deg: float = GRAZING_LIMIT_DEG, n_candidates: int = PLAN_CANDIDATES) -> Suggestion:
    """Up to ``n`` camera positions that most raise the "both" coverage of ``rig`` on ``mesh``.

    ``candidates``: ``(m, 3)`` lab-frame positions (mm) to choose from, or ``None`` for
    ``n_candidates`` :func:`candidate_positions` around the object at the rig's median camera
    distance. Each candidate looks at the bounding sphere's centre (up = +Z) with the rig's first
    camera's intrinsics (the paper's 768x496 camera when the rig has none). Stops early when no candidate adds area. Returns
    a :class:`Suggestion` (lab-frame cameras, best first)."""
    if n < 1:
        raise InputError(f"n = {n} cameras to suggest", "suggest_cameras", "ask for at least one")
    c, _ = grid_centre(mesh)
    K, w, h, dist = _template(mesh, rig)
    if candidates is None:
        pos = candidate_positions(c, dist, int(n_candidates))
    else:
        pos = np.asarray(candidates, float).reshape(-1, 3)
    if not np.all(np.isfinite(pos)) or len(pos) == 0:
        raise InputError("candidate positions must be a non-empty finite (m, 3) array", "suggest_cameras")
    cams = []
    for p in pos:
        if np.linalg.norm(p - c) < 1e-6:
            raise InputError(f"candidate {p.tolist()} sits at the object's centre", "suggest_cameras")
        cams.append(Camera(K, *look_at(p, c), w, h))
    cov = compute_coverage(mesh, rig, grazing_deg) if rig.cameras else None
    A = np.asarray(mesh.vertex_areas, float)
    total = float(A.sum())
    covered = cov.both if cov is not None else np.zeros(mesh.n_vertices, bool)
    angles = np.radians(np.asarray(rig.turntable_deg, float))
    lit = [lit_by(mesh, projector_lab_to_world(rig.projector, a), grazing_deg) for a in angles]
    both = np.zeros((len(cams), mesh.n_vertices), bool)
    for i, cam in enumerate(cams):
        for a, la in zip(angles, lit):
            R, t = lab_to_world(cam.R, cam.t, a)
            both[i] |= la & seen_by(mesh, Camera(cam.K, R, t, w, h), grazing_deg)
    before = float(A[covered].sum()) / total
    chosen, gains = [], []
    for _ in range(int(n)):
        gain = (both & ~covered) @ A
        j = int(np.argmax(gain))
        if gain[j] <= 0.0:
            break
        chosen.append(cams[j])
        gains.append(float(gain[j]) / total)
        covered = covered | both[j]
        both[j] = False
    return Suggestion(tuple(chosen), tuple(gains), before, float(A[covered].sum()) / total)
