"""Coverage of a planned scan: lit, seen, and both in the same view, per vertex (paper §3.2, §4, §5).

The paper's rig lights the object with a laser projector while it turns on a turntable, and records
it from a few camera positions; a *view* is a camera position at a turntable angle (§4, Figure 3).
Pixels "seen under grazing angles" are rejected (§5), and F's entry ``F[r, k]`` is measured only where
vertex ``k`` was lit and vertex ``r`` seen **in the same view** (§6.1). Per vertex of the mesh (the
domain of F) and per turntable pose ``a`` / view ``(c, a)``:

- **lit** in pose ``a``: the projector (lab-fixed, moved by ``Rz(-a)`` into the turntable frame) sees
  the vertex unoccluded, at an incidence with ``cos >= cos(GRAZING_LIMIT_DEG)`` (80 degrees);
- **seen** in view ``(c, a)``: the vertex projects inside camera ``c``'s image, in front of it,
  unoccluded, at a view angle with ``cos >= cos(GRAZING_LIMIT_DEG)``;
- **both** in view ``(c, a)``: lit in pose ``a`` and seen in ``(c, a)`` — a vertex that is never
  "both" gives no measured diagonal of F and no near-field samples.

:class:`Coverage` keeps the per-pose / per-view masks, the per-vertex counts, and area fractions
weighted by the hat-function areas ``A_k`` (:attr:`disco_core.geometry.mesh.Mesh.vertex_areas`, which
sum to the surface area); :meth:`Coverage.face_values` averages a vertex quantity over each
triangle's corners. :func:`coverage_colors` turns it into RGBA heat-map colours.

Departures, stated: the test is made at vertices with the smooth vertex normal (processing uses
interpolated normals); "lit" asks whether the laser *can* reach the point — the grid's finite spacing
and the beam footprint are the estimate's business (:mod:`.estimate`); the camera's specular
rejection (§5) depends on the material and is not part of "seen".
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..constants import GRAZING_LIMIT_DEG, PLAN_FRAME_BYTES_PER_PIXEL, VISIBILITY_TOL_MM
from ..errors import InputError
from ..geometry.frames import Camera, Projector, lab_to_world, projector_lab_to_world, projector_looking_at
from ..geometry.mesh import Mesh
from ..geometry.raycast import visible_from


@dataclass(frozen=True)
class ScanRig:
    """A rig to plan, in the lab frame (= the turntable frame at turntable angle 0), millimetres.

    ``cameras``: OpenCV :class:`~disco_core.geometry.frames.Camera` poses; ``turntable_deg``: the
    angles of every camera position; ``projector``: the galvo's pose (beam = local +Z);
    ``grid_step_mm``: laser spot spacing on the object at ``projector_target`` (None: at the object's
    centre); ``storage``/``compression``: the frames' EXR storage; ``camera_names``: labels (optional);
    ``beam_radius_mm``: the laser beam's radius (carried into the plan).
    """

    cameras: tuple
    turntable_deg: tuple
    projector: Projector
    grid_step_mm: float = 1.0
    projector_target: np.ndarray | None = None
    storage: str = "float"
    compression: str = "zip"
    camera_names: tuple = ()
    beam_radius_mm: float = 1.0

    def __post_init__(self):
        object.__setattr__(self, "cameras", tuple(self.cameras))
        object.__setattr__(self, "turntable_deg", tuple(float(a) for a in self.turntable_deg))
        object.__setattr__(self, "camera_names", tuple(str(n) for n in self.camera_names))
        if not self.turntable_deg or not np.all(np.isfinite(self.turntable_deg)):
            raise InputError(f"turntable angles {list(self.turntable_deg)} must be a non-empty list of finite "
                             "degrees", "scan rig", "give at least one turntable angle")
        if not all(isinstance(c, Camera) for c in self.cameras):
            raise InputError("cameras must be disco_core.geometry.frames.Camera objects", "scan rig")
        if not (np.isfinite(self.grid_step_mm) and self.grid_step_mm > 0):
            raise InputError(f"grid_step_mm = {self.grid_step_mm!r} must be positive", "scan rig",
                             "the paper's rig spaces laser spots ~1 mm apart")
        if (self.storage, self.compression) not in PLAN_FRAME_BYTES_PER_PIXEL:
            raise InputError(f"frame storage {self.storage!r}/{self.compression!r}", "scan rig",
                             "use half or float, and none, rle, zips, zip or piz")
        if self.camera_names and len(self.camera_names) != len(self.cameras):
            raise InputError(f"{len(self.camera_names)} camera names for {len(self.cameras)} cameras", "scan rig")

    @property
    def n_views(self) -> int:
        return len(self.cameras) * len(self.turntable_deg)

    def name_of(self, i: int) -> str:
        """Camera ``i``'s label (``camera i`` when none was given)."""
        return self.camera_names[i] if self.camera_names else f"camera {i}"

    @staticmethod
    def from_scene(scene) -> "ScanRig":
        """The rig of a :class:`disco_core.simulate.scene.Scene` (its cameras, angles, projector, grid)."""
        from ..geometry.frames import intrinsics, look_at

        cams = tuple(Camera(intrinsics(c.width, c.height, c.fov_x_deg), *look_at(c.position, c.target), c.width,
                            c.height) for c in scene.cameras)
        return ScanRig(cams, tuple(scene.turntable_deg),
                       projector_looking_at(scene.projector_position, scene.projector_target),
                       float(scene.grid_step_mm), np.asarray(scene.projector_target, float), scene.frame_storage,
                       scene.frame_compression, (), float(scene.beam_radius_mm))


@dataclass(frozen=True)
class Coverage:
    """Per-vertex coverage of a rig. Masks: ``lit_pose (P, n) bool`` per turntable pose,
    ``seen_view (V, n) bool`` and ``both_view (V, n) bool`` per view (camera-major: view
    ``c * P + a``); ``areas (n,) float64`` mm^2 (hat-function areas)."""

    lit_pose: np.ndarray
    seen_view: np.ndarray
    both_view: np.ndarray
    areas: np.ndarray
    n_cameras: int
    n_poses: int
    info: dict = field(default_factory=dict)

    @property
    def lit_count(self) -> np.ndarray:
        """(n,) int32 turntable poses in which each vertex is lit."""
        return self.lit_pose.sum(0, dtype=np.int32)

    @property
    def seen_count(self) -> np.ndarray:
        """(n,) int32 views in which each vertex is seen."""
        return self.seen_view.sum(0, dtype=np.int32)

    @property
    def both_count(self) -> np.ndarray:
        """(n,) int32 views in which each vertex is lit and seen."""
        return self.both_view.sum(0, dtype=np.int32)

    @property
    def lit(self) -> np.ndarray:
        return self.lit_pose.any(0)

    @property
    def seen(self) -> np.ndarray:
        return self.seen_view.any(0)

    @property
    def both(self) -> np.ndarray:
        return self.both_view.any(0)

    def area_fraction(self, mask) -> float:
        """Fraction of the surface area (hat-function weighted) where ``mask (n,)`` holds."""
        total = float(self.areas.sum())
        return float(self.areas[np.asarray(mask, bool)].sum()) / total if total > 0 else 0.0

    @property
    def lit_fraction(self) -> float:
        return self.area_fraction(self.lit)

    @property
    def seen_fraction(self) -> float:
        return self.area_fraction(self.seen)

    @property
    def both_fraction(self) -> float:
        return self.area_fraction(self.both)

    def per_camera_both(self) -> np.ndarray:
        """(C,) float64 area fraction that each camera position covers "both" (over its poses)."""
        if self.n_cameras == 0:
            return np.zeros(0)
        b = self.both_view.reshape(self.n_cameras, self.n_poses, -1).any(1)
        return np.array([self.area_fraction(m) for m in b])

    def face_values(self, mesh: Mesh, values) -> np.ndarray:
        """(m,) float64 mean of a per-vertex quantity ``values (n,)`` over each face's three corners."""
        v = np.asarray(values, dtype=np.float64)
        if v.shape != (mesh.n_vertices,):
            raise InputError(f"values have shape {v.shape}, expected ({mesh.n_vertices},)", "face_values")
        return v[np.asarray(mesh.faces)].mean(1)

    def summary(self) -> dict:
        """Plain numbers: area fractions (lit, seen, both, never lit, lit but never seen in the same view,
        per camera), vertex counts and the view counts."""
        lit, seen, both = self.lit, self.seen, self.both
        return {"lit_fraction": self.lit_fraction, "seen_fraction": self.seen_fraction,
                "both_fraction": self.both_fraction, "never_lit_fraction": self.area_fraction(~lit),
                "lit_not_both_fraction": self.area_fraction(lit & ~both),
                "per_camera_both_fraction": self.per_camera_both().tolist(),
                "vertices": int(len(self.areas)), "vertices_both": int(both.sum()),
                "poses": self.n_poses, "cameras": self.n_cameras, "views": self.n_cameras * self.n_poses}


def _cos_min(grazing_deg: float) -> float:
    if not 0.0 < grazing_deg <= 90.0:
        raise InputError(f"grazing limit {grazing_deg} deg must be in (0, 90]", "coverage")
    return float(np.cos(np.radians(grazing_deg)))


def lit_by(mesh: Mesh, projector: Projector, grazing_deg: float = GRAZING_LIMIT_DEG) -> np.ndarray:
    """``(n,) bool``: vertices the ``projector`` (turntable frame) reaches unoccluded at an incidence
    angle below ``grazing_deg`` (smooth vertex normals)."""
    return _reached(mesh, np.asarray(projector.position, float), _cos_min(grazing_deg))


def seen_by(mesh: Mesh, camera: Camera, grazing_deg: float = GRAZING_LIMIT_DEG) -> np.ndarray:
    """``(n,) bool``: vertices ``camera`` (turntable frame) sees inside its image, unoccluded, at a view
    angle below ``grazing_deg``."""
    v = mesh.vertices
    uv, depth = camera.project(v)
    inside = (depth > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] <= camera.width - 0.5) \
        & (uv[:, 1] >= -0.5) & (uv[:, 1] <= camera.height - 0.5)
    out = np.zeros(mesh.n_vertices, bool)
    if inside.any():
        idx = np.flatnonzero(inside)
        out[idx] = _reached(mesh, camera.center, _cos_min(grazing_deg), idx)
    return out


def _reached(mesh: Mesh, eye: np.ndarray, cos_min: float, idx: np.ndarray | None = None) -> np.ndarray:
    """Vertices (all, or ``idx``) facing ``eye`` with cos >= ``cos_min`` and unoccluded from it."""
    sel = np.arange(mesh.n_vertices) if idx is None else idx
    p, n = mesh.vertices[sel], mesh.vertex_normals[sel]
    d = eye - p
    dist = np.linalg.norm(d, axis=1)
    cos = np.einsum("ij,ij->i", n, d) / np.maximum(dist, 1e-12)
    ok = (cos >= cos_min) & (dist > 1e-9)
    res = np.zeros(len(sel), bool)
    if ok.any():
        res[ok] = visible_from(mesh, p[ok], eye, tol_mm=VISIBILITY_TOL_MM)
    return res


def compute_coverage(mesh: Mesh, rig: ScanRig, grazing_deg: float = GRAZING_LIMIT_DEG) -> Coverage:
    """Coverage of ``rig`` on ``mesh`` (mm, turntable frame): one projector visibility pass per turntable
    pose and one camera pass per view (Embree ray casting, one ray per vertex and device)."""
    angles = np.radians(np.asarray(rig.turntable_deg, float))
    n = mesh.n_vertices
    lit = np.stack([lit_by(mesh, projector_lab_to_world(rig.projector, a), grazing_deg) for a in angles])
    seen = np.zeros((len(rig.cameras) * len(angles), n), bool)
    for ci, cam in enumerate(rig.cameras):
        for ai, a in enumerate(angles):
            R, t = lab_to_world(cam.R, cam.t, a)
            seen[ci * len(angles) + ai] = seen_by(mesh, Camera(cam.K, R, t, cam.width, cam.height), grazing_deg)
    both = seen & np.tile(lit, (len(rig.cameras), 1))
    return Coverage(lit, seen, both, np.asarray(mesh.vertex_areas, np.float64), len(rig.cameras), len(angles),
                    {"grazing_deg": float(grazing_deg)})


# ----------------------------------------------------------------------------------------- colours

#: heat-map modes of :func:`coverage_colors`
COLOR_MODES = ("state", "both_count", "lit_count", "seen_count")
#: ``state`` colours (linear RGB), colour-blind safe (Okabe-Ito): never lit nor seen, lit only,
#: seen only, both in one view
STATE_COLORS = np.array([[0.45, 0.05, 0.05], [0.90, 0.37, 0.00], [0.00, 0.45, 0.70], [0.00, 0.62, 0.45]],
                        np.float32)
#: a five-stop ramp (viridis' stops, linear RGB) for the count modes: 0 views -> first, max -> last
RAMP = np.array([[0.267, 0.005, 0.329], [0.229, 0.322, 0.546], [0.128, 0.567, 0.551], [0.369, 0.789, 0.383],
                 [0.993, 0.906, 0.144]], np.float32)


def coverage_state(cov: Coverage) -> np.ndarray:
    """(n,) int8: 0 never lit nor seen, 1 lit but never seen in a view that lights it, 2 seen but never
    lit, 3 both in some view."""
    s = np.zeros(len(cov.areas), np.int8)
    s[cov.seen] = 2
    s[cov.lit] = 1
    s[cov.both] = 3
    return s


def coverage_colors(cov: Coverage, mode: str = "state") -> np.ndarray:
    """``(n, 4) float32`` linear RGBA per vertex for a heat map.

    ``state``: :data:`STATE_COLORS` by :func:`coverage_state` (lit and seen, but never in the same
    view, shows as "lit"); ``both_count`` / ``lit_count`` / ``seen_count``: the count normalised by
    its possible maximum (views, or poses for ``lit_count``) through :data:`RAMP`, piecewise linear."""
    if mode not in COLOR_MODES:
        raise InputError(f"unknown heat-map mode {mode!r}", "coverage_colors", f"use one of {COLOR_MODES}")
    if mode == "state":
        rgb = STATE_COLORS[coverage_state(cov).astype(np.int64)]
    else:
        count = getattr(cov, mode).astype(np.float64)
        top = cov.n_poses if mode == "lit_count" else cov.n_poses * cov.n_cameras
        x = np.clip(count / max(top, 1), 0.0, 1.0) * (len(RAMP) - 1)
        i = np.minimum(np.floor(x).astype(np.int64), len(RAMP) - 2)
        f = (x - i)[:, None]
        rgb = (RAMP[i] * (1.0 - f) + RAMP[i + 1] * f).astype(np.float32)
    return np.column_stack([rgb, np.ones(len(rgb), np.float32)]).astype(np.float32)
