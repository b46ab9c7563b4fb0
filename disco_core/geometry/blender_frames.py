"""Blender's world <-> the turntable frame (DESIGN.md "Frames"; no ``bpy`` here, plain 4x4 matrices).

Blender objects live in Blender units (BU) in Blender's world; disco works in millimetres in the
turntable frame (world, +Z the turntable axis, :mod:`.frames`). A scene says where the turntable is
with a :class:`TurntableFrame`: the rigid placement of the turntable frame in Blender's world (an
empty's ``matrix_world``, location = the plate's centre, local +Z = the axis; any scale on it is
ignored) and how many millimetres one Blender unit is. Every conversion between the two goes through
this class:

- points and object placements: :meth:`TurntableFrame.object_to_mm` (an object's ``matrix_world`` ->
  the 4x4 map from its local coordinates to turntable mm) and its inverse
  :meth:`TurntableFrame.object_from_mm` — the one conversion of meshes (scan targets, imported
  models), tested by a round trip;
- cameras: :meth:`TurntableFrame.camera_from_blender` / :meth:`TurntableFrame.camera_to_blender`;
  Blender cameras look down their local -Z with +Y up, the axis flip is
  :func:`.frames.blender_to_opencv_rotation` (the only place that converts camera axes);
- the laser projector: a Blender object whose local -Z is the beam (as a camera or a spot light):
  :meth:`TurntableFrame.projector_from_blender` / :meth:`TurntableFrame.projector_to_blender`, with
  the same axis flip (a :class:`.frames.Projector`'s local +Z is the beam).

Intrinsics follow Blender's camera model: focal length ``lens`` (mm) over the sensor size along the
fitted axis (``AUTO``: the larger image side), square pixels, the principal point at the image centre
plus ``shift`` (in units of the larger side, +shift_y moves the image up), pixel centres at integer
coordinates as in :func:`.frames.intrinsics`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from .frames import Camera, Projector, blender_to_opencv_rotation, opencv_to_blender_rotation

#: millimetres per unit name (a Blender scene's length unit, or a scan target's own unit)
MM_PER_UNIT = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "in": 25.4}
#: a matrix whose rotation part deviates from orthonormal by more than this is sheared (rejected)
_ORTHO_TOL = 1e-5
SENSOR_FITS = ("AUTO", "HORIZONTAL", "VERTICAL")


def _mat4(m, name: str) -> np.ndarray:
    a = np.asarray(m, dtype=np.float64)
    if a.shape != (4, 4) or not np.all(np.isfinite(a)):
        raise InputError(f"{name} must be a finite 4x4 matrix, got shape {a.shape}", "blender frames")
    if not np.allclose(a[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise InputError(f"{name} is a projective matrix (last row {a[3].tolist()})", "blender frames",
                         "use an object's matrix_world (an affine placement)")
    return a


def rigid_part(matrix, name: str = "matrix") -> tuple[np.ndarray, np.ndarray]:
    """``(R (3,3), t (3,))`` float64 of an affine ``matrix (4,4)`` with its scale removed (columns
    normalised; a negative scale or shear raises :class:`InputError`)."""
    m = _mat4(matrix, name)
    A = m[:3, :3]
    s = np.linalg.norm(A, axis=0)
    if np.any(s < 1e-12):
        raise InputError(f"{name} has a zero scale", "blender frames", "give the object a non-zero scale")
    R = A / s
    if not np.allclose(R.T @ R, np.eye(3), atol=_ORTHO_TOL) or np.linalg.det(R) < 0:
        raise InputError(f"{name} is sheared or mirrored", "blender frames",
                         "apply the parent's non-uniform scale or remove the negative scale")
    return R, m[:3, 3].copy()


@dataclass(frozen=True)
class TurntableFrame:
    """The turntable frame placed in Blender's world: ``matrix (4,4)`` (Blender units; its scale is
    ignored) and ``mm_per_unit`` (millimetres per Blender unit, > 0)."""

    matrix: np.ndarray
    mm_per_unit: float = 1000.0

    def __post_init__(self):
        R, t = rigid_part(self.matrix, "the turntable's matrix")
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = R, t
        object.__setattr__(self, "matrix", m)
        if not (np.isfinite(self.mm_per_unit) and self.mm_per_unit > 0):
            raise InputError(f"mm_per_unit = {self.mm_per_unit!r} must be positive", "blender frames")

    @staticmethod
    def identity(mm_per_unit: float = 1000.0) -> "TurntableFrame":
        """The turntable at Blender's world origin, axis +Z."""
        return TurntableFrame(np.eye(4), mm_per_unit)

    @property
    def _to_mm(self) -> np.ndarray:
        """(4, 4) Blender world (BU) -> turntable frame (mm)."""
        inv = np.linalg.inv(self.matrix)
        return np.diag([self.mm_per_unit] * 3 + [1.0]) @ inv

    def object_to_mm(self, matrix_world) -> np.ndarray:
        """``(4, 4)`` float64 map from an object's local coordinates to the turntable frame in mm, given
        the object's ``matrix_world`` (scale, rotation, translation: all part of the geometry)."""
        return self._to_mm @ _mat4(matrix_world, "matrix_world")

    def object_from_mm(self, local_to_mm) -> np.ndarray:
        """Inverse of :meth:`object_to_mm`: the ``matrix_world`` of an object whose local coordinates map
        to turntable mm by ``local_to_mm (4,4)`` (identity: local coordinates *are* mm)."""
        return np.linalg.inv(self._to_mm) @ _mat4(local_to_mm, "local_to_mm")

    def points_to_mm(self, points_world) -> np.ndarray:
        """``(n, 3)`` Blender world points (BU) -> ``(n, 3)`` float64 turntable mm."""
        p = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
        M = self._to_mm
        return p @ M[:3, :3].T + M[:3, 3]

    def points_from_mm(self, points_mm) -> np.ndarray:
        """``(n, 3)`` turntable mm -> ``(n, 3)`` float64 Blender world points (BU)."""
        p = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
        M = np.linalg.inv(self._to_mm)
        return p @ M[:3, :3].T + M[:3, 3]

    def mesh_to_mm(self, local_vertices, matrix_world) -> np.ndarray:
        """``(n, 3)`` vertices in an object's local coordinates -> ``(n, 3)`` float64 turntable mm."""
        M = self.object_to_mm(matrix_world)
        v = np.asarray(local_vertices, dtype=np.float64).reshape(-1, 3)
        return v @ M[:3, :3].T + M[:3, 3]

    # ------------------------------------------------------------------------------------- devices
    def _pose_to_mm(self, matrix_world, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Rotation (device -> turntable frame) and position (mm) of a device object."""
        R_bw, t_bw = rigid_part(matrix_world, name)
        Rt = self.matrix[:3, :3]
        return Rt.T @ R_bw, self.points_to_mm(t_bw[None])[0]

    def _pose_from_mm(self, R_dev, position_mm) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = self.matrix[:3, :3] @ np.asarray(R_dev, float)
        m[:3, 3] = self.points_from_mm(np.asarray(position_mm, float)[None])[0]
        return m

    def camera_from_blender(self, matrix_world, lens_mm: float, sensor_width_mm: float, width: int, height: int,
                            sensor_height_mm: float | None = None, sensor_fit: str = "AUTO",
                            shift_x: float = 0.0, shift_y: float = 0.0) -> Camera:
        """A Blender camera object -> :class:`.frames.Camera` (OpenCV, turntable frame, mm).

        ``matrix_world``: the camera object's (scale ignored); ``lens_mm``, ``sensor_width_mm``,
        ``sensor_height_mm`` (for ``VERTICAL`` fit), ``sensor_fit``, ``shift_x/y``: the camera data's;
        ``width, height``: the image size in pixels."""
        w, h = int(width), int(height)
        if w < 1 or h < 1:
            raise InputError(f"image size {w} x {h} must be positive", "camera")
        if not (lens_mm > 0 and sensor_width_mm > 0):
            raise InputError(f"lens {lens_mm} mm / sensor {sensor_width_mm} mm must be positive", "camera")
        fit = str(sensor_fit).upper()
        if fit not in SENSOR_FITS:
            raise InputError(f"sensor fit {sensor_fit!r}", "camera", f"use one of {SENSOR_FITS}")
        if fit == "AUTO":
            fit = "HORIZONTAL" if w >= h else "VERTICAL"
            sensor = float(sensor_width_mm)
        else:
            sensor = float(sensor_width_mm if fit == "HORIZONTAL" else (sensor_height_mm or sensor_width_mm))
        f = float(lens_mm) / sensor * (w if fit == "HORIZONTAL" else h)
        big = max(w, h)
        K = np.array([[f, 0.0, (w - 1) / 2.0 - shift_x * big], [0.0, f, (h - 1) / 2.0 + shift_y * big],
                      [0.0, 0.0, 1.0]])
        R_dev, C = self._pose_to_mm(matrix_world, "the camera's matrix_world")
        R_cv = blender_to_opencv_rotation(R_dev)
        return Camera(K, R_cv, -R_cv @ C, w, h)

    def camera_to_blender(self, camera: Camera, sensor_width_mm: float = 36.0) -> dict:
        """Inverse of :meth:`camera_from_blender` for ``AUTO`` fit: ``{"matrix_world" (4,4), "lens_mm",
        "sensor_width_mm", "shift_x", "shift_y", "width", "height"}``. Raises :class:`InputError` for
        non-square pixels or a skewed ``K`` (a Blender camera cannot hold them)."""
        K = np.asarray(camera.K, float)
        if abs(K[0, 1]) > 1e-9 * K[0, 0] or abs(K[0, 0] - K[1, 1]) > 1e-6 * K[0, 0]:
            raise InputError("the camera has skew or non-square pixels", "camera_to_blender",
                             "Blender cameras have square pixels without skew")
        w, h = int(camera.width), int(camera.height)
        big = max(w, h)
        lens = K[0, 0] * float(sensor_width_mm) / big
        shift_x = ((w - 1) / 2.0 - K[0, 2]) / big
        shift_y = (K[1, 2] - (h - 1) / 2.0) / big
        m = self._pose_from_mm(opencv_to_blender_rotation(camera.R), camera.center)
        return {"matrix_world": m, "lens_mm": float(lens), "sensor_width_mm": float(sensor_width_mm),
                "shift_x": float(shift_x), "shift_y": float(shift_y), "width": w, "height": h}

    def projector_from_blender(self, matrix_world) -> Projector:
        """A projector object (beam along local -Z, +Y up on the galvo) -> :class:`.frames.Projector`
        in the turntable frame (mm)."""
        R_dev, C = self._pose_to_mm(matrix_world, "the projector's matrix_world")
        return Projector(C, blender_to_opencv_rotation(R_dev).T)

    def projector_to_blender(self, projector: Projector) -> np.ndarray:
        """Inverse of :meth:`projector_from_blender`: the ``matrix_world (4, 4)`` of the object."""
        return self._pose_from_mm(opencv_to_blender_rotation(np.asarray(projector.R, float).T), projector.position)


def mm_per_blender_unit(unit: str, scene_scale_length: float = 1.0) -> float:
    """Millimetres per Blender unit. ``unit``: ``"scene"`` (one BU = ``scene_scale_length`` metres,
    Blender's Unit Scale) or a key of :data:`MM_PER_UNIT` (one BU is that unit)."""
    u = str(unit).lower()
    if u == "scene":
        if not (np.isfinite(scene_scale_length) and scene_scale_length > 0):
            raise InputError(f"scene unit scale {scene_scale_length!r} must be positive", "units")
        return 1000.0 * float(scene_scale_length)
    if u not in MM_PER_UNIT:
        raise InputError(f"unknown unit {unit!r}", "units", f"use 'scene' or one of {sorted(MM_PER_UNIT)}")
    return MM_PER_UNIT[u]
