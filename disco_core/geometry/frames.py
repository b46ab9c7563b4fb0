"""Every coordinate convention lives here (DESIGN.md, "Frames").

- **World** = the turntable frame, millimetres, +Z is the turntable axis. The object never moves in
  it; a turntable rotation by angle ``a`` is expressed by moving the lab-fixed devices (cameras,
  laser projector) by ``Rz(-a)`` into this frame (:func:`lab_to_world`).
- **Cameras** use the OpenCV convention: ``x_cam = R @ x_world + t``; +X right, +Y down, +Z forward;
  pixel ``(u, v)`` = column, row, with pixel centres at integer coordinates.
- **Blender** cameras look down their local -Z with +Y up; :func:`blender_to_opencv_rotation` and
  its inverse are the one place that converts.
- **Laser projector**: a point at ``position`` with a rotation ``R`` (projector -> world); a deflection
  ``(theta_x, theta_y)`` in radians emits along ``R @ normalize([tan theta_x, tan theta_y, 1])``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError

# OpenCV camera axes expressed in Blender camera axes: flip Y and Z.
_CV_FROM_BLENDER = np.diag([1.0, -1.0, -1.0])


def rot_z(angle_rad: float) -> np.ndarray:
    """(3, 3) rotation about +Z by ``angle_rad`` (right-handed)."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV pose ``(R, t)`` (world -> camera) for a camera at ``eye`` looking at ``target``."""
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    z = target - eye
    nz = np.linalg.norm(z)
    if nz < 1e-12:
        raise InputError("look_at: eye and target coincide")
    z /= nz
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking along up: pick any perpendicular
        x = np.cross(z, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world
    return R, -R @ eye


@dataclass(frozen=True)
class Camera:
    """A pinhole camera, OpenCV convention. ``K (3,3)``, ``R (3,3)`` and ``t (3,)`` world -> camera."""

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in world mm."""
        return -self.R.T @ self.t

    def project(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Project ``(n, 3)`` world points -> ``(uv (n, 2) float64, depth (n,) float64)`` (depth along +Z)."""
        p = np.asarray(points, dtype=np.float64) @ self.R.T + self.t
        depth = p[:, 2]
        z = np.where(np.abs(depth) < 1e-12, 1e-12, depth)
        uvw = p @ self.K.T
        return uvw[:, :2] / z[:, None], depth

    def pixel_rays(self, uv) -> tuple[np.ndarray, np.ndarray]:
        """Rays through pixel coordinates ``uv (n, 2)`` -> ``(origins (n,3), unit directions (n,3))``."""
        uv = np.asarray(uv, dtype=np.float64)
        h = np.column_stack([uv, np.ones(len(uv))])
        d_cam = h @ np.linalg.inv(self.K).T
        d = d_cam @ self.R  # R^T applied row-wise
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return np.broadcast_to(self.center, d.shape).copy(), d

    def all_pixel_rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Rays through every pixel centre, row-major ``(height*width, 3)``."""
        vv, uu = np.mgrid[0:self.height, 0:self.width]
        return self.pixel_rays(np.column_stack([uu.ravel(), vv.ravel()]).astype(np.float64))

    def to_dict(self) -> dict:
        return {"K": self.K.tolist(), "R": self.R.tolist(), "t": self.t.tolist(),
                "width": int(self.width), "height": int(self.height)}

    @staticmethod
    def from_dict(d: dict) -> "Camera":
        return Camera(np.asarray(d["K"], float), np.asarray(d["R"], float), np.asarray(d["t"], float),
                      int(d["width"]), int(d["height"]))


def intrinsics(width: int, height: int, fov_x_deg: float) -> np.ndarray:
    """(3, 3) K for square pixels, principal point at the image centre, horizontal field of view."""
    f = 0.5 * width / np.tan(0.5 * np.radians(fov_x_deg))
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Projector:
    """Galvanometer laser projector: ``position (3,)`` and rotation ``R (3,3)`` (projector -> world)."""

    position: np.ndarray
    R: np.ndarray

    def rays(self, deflections) -> tuple[np.ndarray, np.ndarray]:
        """Deflections ``(n, 2)`` radians -> ``(origins (n,3), unit directions (n,3))`` in world."""
        d = np.asarray(deflections, dtype=np.float64).reshape(-1, 2)
        local = np.column_stack([np.tan(d[:, 0]), np.tan(d[:, 1]), np.ones(len(d))])
        local /= np.linalg.norm(local, axis=1, keepdims=True)
        w = local @ self.R.T
        return np.broadcast_to(self.position, w.shape).copy(), w

    def deflections_towards(self, points) -> np.ndarray:
        """Inverse of :meth:`rays`: deflections ``(n, 2)`` that aim at world ``points (n, 3)``."""
        local = (np.asarray(points, dtype=np.float64) - self.position) @ self.R
        return np.column_stack([np.arctan2(local[:, 0], local[:, 2]), np.arctan2(local[:, 1], local[:, 2])])

    def to_dict(self) -> dict:
        return {"position": self.position.tolist(), "R": self.R.tolist()}

    @staticmethod
    def from_dict(d: dict) -> "Projector":
        return Projector(np.asarray(d["position"], float), np.asarray(d["R"], float))


def projector_looking_at(position, target, up=(0.0, 0.0, 1.0)) -> Projector:
    """Projector at ``position`` whose undeflected beam (local +Z) points at ``target``."""
    R_cv, _ = look_at(position, target, up)
    return Projector(np.asarray(position, float), R_cv.T)


def lab_to_world(R_lab: np.ndarray, t_lab: np.ndarray, turntable_angle_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """A lab-fixed camera pose ``(R, t)`` (lab -> camera) expressed in the turntable frame.

    The turntable turned by ``a`` maps object points ``x_lab = Rz(a) x_world``; so
    ``x_cam = R Rz(a) x_world + t``.
    """
    return R_lab @ rot_z(turntable_angle_rad), np.asarray(t_lab, float).copy()


def projector_lab_to_world(p: Projector, turntable_angle_rad: float) -> Projector:
    """A lab-fixed projector expressed in the turntable frame (inverse turntable rotation)."""
    Rinv = rot_z(-turntable_angle_rad)
    return Projector(Rinv @ p.position, Rinv @ p.R)


def blender_to_opencv_rotation(R_world_from_blender_cam: np.ndarray) -> np.ndarray:
    """Blender camera orientation (camera -> world, looks down -Z) -> OpenCV ``R`` (world -> camera)."""
    return (np.asarray(R_world_from_blender_cam, float) @ _CV_FROM_BLENDER).T


def opencv_to_blender_rotation(R_cv: np.ndarray) -> np.ndarray:
    """Inverse of :func:`blender_to_opencv_rotation`."""
    return np.asarray(R_cv, float).T @ _CV_FROM_BLENDER
