"""What a planned scan costs: laser grid, frames, acquisition time, disk use (paper §4, Figure 3).

The acquisition order is the paper's (Figure 3): for each camera position, for each turntable angle,
one fully lit image, then for each laser colour, for each laser position of the grid that hits the
object, one frame; "the whole acquisition runs at 15 fps ... additional breaks occur when the laser
color is changed (due to the warmup curve of the lasers) or when the turntable is rotated" (§4).

:func:`plan_scan` — the one call behind the Blender extension's "Compute coverage" — returns a
:class:`ScanReport`: the :class:`~.coverage.Coverage`, the :class:`disco_core.rig.plan.ScanPlan` that
``disco acquire`` runs (written with :meth:`ScanPlan.write`, see :func:`export_plan`) and a
:class:`ScanEstimate`. The time is the plan's own nominal schedule (:meth:`ScanPlan.duration_s`, 15
frames/s, ``SIM_*`` pauses — the virtual rig's clock), so the estimate, the virtual rig and the real
runner agree by construction.

- The laser grid is the virtual rig's (:func:`disco_core.simulate.rig.laser_grid`): a regular angular
  grid of step ``grid_step_mm / |target - projector|`` covering the object's bounding sphere centred
  on the turntable axis, so one lab-fixed grid serves every turntable angle; a grid position is
  captured in a pose when its central ray hits the object there.
- Disk use: per frame, the measured bytes per pixel of the chosen EXR storage
  (``constants.PLAN_FRAME_BYTES_PER_PIXEL``, from the demo rig's `disco bench exr`) times the camera's
  pixels, plus one RGB lit image per view. Compression depends on the content, so this is an
  estimate (the demo's 160x128 noise-dominated frames), not a bound.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..constants import (ETA_DEFAULT, GALVO_LIMIT_DEG, PLAN_FRAME_BYTES_PER_PIXEL, PLAN_LIT_BYTES_PER_PIXEL)
from ..errors import InputError
from ..geometry.frames import Projector, projector_lab_to_world
from ..geometry.mesh import Mesh
from ..geometry.raycast import first_hits
from .coverage import Coverage, ScanRig, compute_coverage


@dataclass(frozen=True)
class ScanEstimate:
    """Frames, time and disk of a plan. ``lasers_per_pose``: grid positions that hit the object in each
    turntable pose; ``frames``: laser frames (views x colours x hits); ``duration_s``: nominal seconds;
    ``disk_bytes``: estimated bytes of frames and lit images; ``grid_half_angle_deg``: the largest
    deflection the grid asks of the galvo; ``warnings``: what a technician should fix first."""

    views: int
    laser_positions: int
    lasers_per_pose: tuple
    frames: int
    lit_images: int
    duration_s: float
    disk_bytes: float
    grid_half_angle_deg: float
    warnings: tuple = ()

    def to_dict(self) -> dict:
        return {"views": self.views, "laser_positions": self.laser_positions,
                "lasers_per_pose": list(self.lasers_per_pose), "frames": self.frames,
                "lit_images": self.lit_images, "duration_s": self.duration_s, "disk_bytes": self.disk_bytes,
                "grid_half_angle_deg": self.grid_half_angle_deg, "warnings": list(self.warnings)}


@dataclass
class ScanReport:
    """Everything :func:`plan_scan` computes."""

    coverage: Coverage
    plan: object  # disco_core.rig.plan.ScanPlan
    estimate: ScanEstimate
    info: dict = field(default_factory=dict)

    def summary(self) -> dict:
        """Plain numbers for a report or a UI: coverage fractions and the estimate."""
        return {"coverage": self.coverage.summary(), "estimate": self.estimate.to_dict()}


def grid_centre(mesh: Mesh) -> tuple[np.ndarray, float]:
    """``(centre (3,), radius)`` of the object's bounding sphere centred on the turntable axis (mm)."""
    v = mesh.vertices
    c = np.array([0.0, 0.0, 0.5 * (v[:, 2].min() + v[:, 2].max())])
    return c, float(np.linalg.norm(v - c, axis=1).max())


def laser_grid_spec(mesh: Mesh, projector: Projector, grid_step_mm: float,
                    target=None) -> tuple[np.ndarray, dict]:
    """The virtual rig's laser grid for a lab-frame ``projector``: ``(grid (L, 2) float64 radians,
    spec)`` with ``spec = {"center_rad", "step_rad", "n"}`` (a plan's ``[grid]`` table). ``target``:
    the point where spots are ``grid_step_mm`` apart (default: the bounding sphere's centre). Same
    arithmetic as :func:`disco_core.simulate.rig.laser_grid` (the tests hold them equal bit for bit)."""
    c, r = grid_centre(mesh)
    pos = np.asarray(projector.position, float)
    d = float(np.linalg.norm(c - pos))
    if d <= r:
        raise InputError(f"the projector at {np.round(pos, 1).tolist()} mm lies inside the object's bounding "
                         f"sphere (radius {r:.1f} mm)", "scan plan", "move the laser projector further away")
    tgt = c if target is None else np.asarray(target, float)
    dist = float(np.linalg.norm(tgt - pos))
    if dist < 1e-9:
        raise InputError("the projector's target coincides with its position", "scan plan")
    step = float(grid_step_mm) / dist
    c_defl = projector.deflections_towards(c[None])[0]
    n = int(np.ceil(np.arcsin(r / d) / step)) + 1
    off = step * np.arange(-n, n + 1)
    ty, tx = np.meshgrid(c_defl[1] + off, c_defl[0] + off, indexing="ij")
    spec = {"center_rad": c_defl, "step_rad": step, "n": [2 * n + 1, 2 * n + 1]}
    return np.column_stack([tx.ravel(), ty.ravel()]), spec


def lasers_hitting(mesh: Mesh, projector: Projector, grid: np.ndarray, turntable_deg) -> list[np.ndarray]:
    """Per turntable angle (degrees), ``(k,) int64`` grid indices whose central ray hits the object."""
    out = []
    for deg in turntable_deg:
        p = projector_lab_to_world(projector, np.radians(float(deg)))
        out.append(np.flatnonzero(first_hits(mesh, *p.rays(grid))[0]).astype(np.int64))
    return out


def frame_bytes(width: int, height: int, storage: str, compression: str) -> float:
    """Estimated bytes of one laser frame of ``width x height`` pixels (see the module docstring)."""
    key = (str(storage), str(compression))
    if key not in PLAN_FRAME_BYTES_PER_PIXEL:
        raise InputError(f"frame storage {key}", "scan plan", f"use one of {sorted(PLAN_FRAME_BYTES_PER_PIXEL)}")
    return float(PLAN_FRAME_BYTES_PER_PIXEL[key]) * int(width) * int(height)


def build_plan(mesh: Mesh, rig: ScanRig, name: str = "scan", eta: float = ETA_DEFAULT):
    """The :class:`disco_core.rig.plan.ScanPlan` of ``rig`` on ``mesh``: views camera-major, each with
    the grid positions that hit the object in its pose. The mesh travels with the plan (written beside
    it by :meth:`ScanPlan.write`)."""
    from ..rig.plan import Pacing, PlanView, ScanPlan

    if not rig.cameras:
        raise InputError("the rig has no camera", "scan plan", "add a camera to the rig")
    grid, spec = laser_grid_spec(mesh, rig.projector, rig.grid_step_mm, rig.projector_target)
    hits = lasers_hitting(mesh, rig.projector, grid, rig.turntable_deg)
    views = [PlanView(ci * len(hits) + ai, ci, float(deg), hits[ai])
             for ci in range(len(rig.cameras)) for ai, deg in enumerate(rig.turntable_deg)]
    return ScanPlan(name=str(name), mesh_path=None, mesh_obj=mesh, eta=float(eta), cameras=list(rig.cameras),
                    projector=rig.projector, grid=grid, views=views, beam_radius_mm=float(rig.beam_radius_mm),
                    pacing=Pacing(), storage=rig.storage, compression=rig.compression, grid_spec=spec)


def estimate_plan(plan, rig: ScanRig, coverage: Coverage | None = None) -> ScanEstimate:
    """Frames, nominal time (:meth:`ScanPlan.duration_s`), disk use and warnings of ``plan``."""
    n_col = len(plan.colors)
    per_pose = tuple(int(len(v.lasers)) for v in plan.views[:len(rig.turntable_deg)])
    frames = int(sum(len(v.lasers) * n_col for v in plan.views))
    disk = 0.0
    for v in plan.views:
        cam = plan.cameras[v.camera_index]
        disk += len(v.lasers) * n_col * frame_bytes(cam.width, cam.height, plan.storage, plan.compression)
        disk += PLAN_LIT_BYTES_PER_PIXEL * cam.width * cam.height
    half = float(np.degrees(np.abs(plan.grid).max())) if len(plan.grid) else 0.0
    warn = []
    if half > GALVO_LIMIT_DEG:
        warn.append(f"the laser grid needs deflections up to {half:.1f} deg, beyond the galvo's "
                    f"{GALVO_LIMIT_DEG:.0f} deg: move the projector further away")
    for deg, k in zip(rig.turntable_deg, per_pose):
        if k == 0:
            warn.append(f"at turntable angle {deg:g} deg no laser position hits the object: aim the projector at it")
    if coverage is not None:
        for ci, f in enumerate(coverage.per_camera_both()):
            if f == 0.0:
                warn.append(f"{rig.name_of(ci)} never sees a lit point: it adds frames but no data")
    return ScanEstimate(len(plan.views), int(len(plan.grid)), per_pose, frames, len(plan.views),
                        float(plan.duration_s()), float(disk), half, tuple(warn))


def plan_scan(mesh: Mesh, rig: ScanRig, name: str = "scan", eta: float = ETA_DEFAULT,
              grazing_deg: float | None = None) -> ScanReport:
    """Coverage, the runnable plan and its estimate for ``rig`` on ``mesh`` (mm, turntable frame)."""
    cov = compute_coverage(mesh, rig) if grazing_deg is None else compute_coverage(mesh, rig, grazing_deg)
    plan = build_plan(mesh, rig, name, eta)
    return ScanReport(cov, plan, estimate_plan(plan, rig, cov))


def export_plan(path: str | Path, report: ScanReport) -> Path:
    """Write the plan for ``disco acquire`` (:meth:`disco_core.rig.plan.ScanPlan.write`: the TOML and
    the mesh beside it as ``STEM_mesh.ply``); returns the TOML's path."""
    path = Path(path)
    if path.suffix.lower() != ".toml":
        raise InputError(f"plan file {path.name!r} is not a .toml file", str(path), "name it e.g. plan.toml")
    path.parent.mkdir(parents=True, exist_ok=True)
    return report.plan.write(path)


def write_scan_plan(path: str | Path, mesh: Mesh, rig: ScanRig, name: str = "scan",
                    eta: float = ETA_DEFAULT) -> tuple[Path, ScanReport]:
    """:func:`plan_scan` then :func:`export_plan`: ``(path of the TOML, the report)``."""
    report = plan_scan(mesh, rig, name, eta)
    return export_plan(path, report), report
