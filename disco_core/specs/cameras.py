"""Camera specifications: a posed pinhole camera from a TOML table (``[evaluate.camera]`` of a scene,
``[camera]`` of a camera file for ``disco render``; ``docs/scene.md``, ``docs/rendering.md``).

All lengths are millimetres in the world (turntable) frame. Two forms:

- ``position``, ``target``, ``width``, ``height``, ``fov_x_deg``: the camera looks from ``position`` at
  ``target`` with +Z up (:func:`disco_core.geometry.frames.look_at`), square pixels, centred principal point;
- ``K``, ``R``, ``t``, ``width``, ``height`` (a camera file only): OpenCV's pinhole, as the capture format
  and ``disco calibrate`` store it — ``x_cam = R x_world + t``, pixels ``K x_cam`` (x right, y down, z
  forward; ``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]``, fx != fy, an off-centre principal point and roll
  allowed) — :func:`opencv_camera`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import schema
from ..errors import SchemaError
from .reader import TableReader

#: the keys of an OpenCV camera (the capture format's ``camera`` table)
OPENCV_CAMERA_KEYS = ("K", "R", "t", "width", "height")


@dataclass(frozen=True)
class CameraSpec:
    position: np.ndarray  # (3,) lab mm
    target: np.ndarray  # (3,)
    width: int
    height: int
    fov_x_deg: float


def camera_spec(r: TableReader, template: CameraSpec | None = None, posed: bool = True) -> CameraSpec:
    """A camera table; ``posed`` cameras need a ``position`` (the ``[rig.camera]`` template has none);
    keys missing from the table come from ``template``."""
    w = int(r.num("width", template.width if template else ..., lo=8, hi=16384, integer=True))
    h = int(r.num("height", template.height if template else ..., lo=8, hi=16384, integer=True))
    fov = r.num("fov_x_deg", template.fov_x_deg if template else ..., lo=1, hi=170)
    pos = r.vec("position") if posed else np.zeros(3)
    tgt = r.vec("target") if "target" in r.d else np.zeros(3)
    if posed and np.linalg.norm(pos - tgt) < 1e-9:
        raise SchemaError(f"{r.prefix}position and target coincide", r.where, "the camera must look somewhere")
    return CameraSpec(pos, tgt, w, h, fov)


def parse_camera_table(d: dict, where: str, prefix: str = "camera.") -> CameraSpec:
    """A posed camera from a TOML table (the ``[camera]`` of a camera file for ``disco render``):
    ``position``, ``target`` (mm, world frame), ``width``, ``height`` (pixels, 8..16384) and
    ``fov_x_deg`` (1..170), all required (a scene's ``[evaluate.camera]`` may leave out ``target``).
    Raises ``SchemaError`` naming ``where`` and the key (``prefix`` + key)."""
    if not isinstance(d, dict):
        raise SchemaError(f"{prefix.rstrip('.') or 'camera'} must be a table", where,
                          "give position, target, width, height, fov_x_deg")
    r = TableReader(d, where, prefix)
    for k in ("position", "target"):
        if k not in d:
            raise SchemaError(f"missing key {prefix + k!r}", where, "a camera needs a position and a target (mm)")
    cam = camera_spec(r)
    r.refuse_unread("a camera")
    return cam


def check_intrinsics(K: np.ndarray, where: str) -> np.ndarray:
    """``K (3, 3)`` if it is an intrinsic matrix ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` with fx, fy > 0;
    otherwise ``SchemaError`` naming ``where``."""
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0.0, 0.0, 1.0]) and K[1, 0] == 0 and K[2, 0] == 0):
        raise SchemaError(f"K = {K.tolist()} is not an intrinsic matrix", where,
                          "give [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0 (pixels)")
    return K


def opencv_camera(d: dict, where: str, min_side: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, int]:
    """An OpenCV camera table (module docstring) -> ``(K (3, 3), R (3, 3) rotation, t (3,) mm, width, height)``,
    every key checked (types, shapes, finiteness, a proper rotation, unknown keys refused)."""
    schema.known_keys(d, OPENCV_CAMERA_KEYS, where)
    w = schema.number(d, "width", where, min_side, schema.MAX_IMAGE_SIDE, integer=True)
    h = schema.number(d, "height", where, min_side, schema.MAX_IMAGE_SIDE, integer=True)
    K = check_intrinsics(schema.array(d, "K", where, (3, 3)), where)
    return K, schema.rotation(d, "R", where), schema.array(d, "t", where, (3,)), int(w), int(h)


__all__ = ["CameraSpec", "camera_spec", "parse_camera_table", "opencv_camera", "check_intrinsics",
           "OPENCV_CAMERA_KEYS"]
