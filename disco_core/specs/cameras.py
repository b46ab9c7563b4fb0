"""Camera specifications: a posed pinhole camera from a TOML table (``[evaluate.camera]`` of a scene,
``[camera]`` of a camera file for ``disco render``; ``docs/scene.md``, ``docs/rendering.md``).

All lengths are millimetres in the world (turntable) frame; the camera looks from ``position`` at
``target`` with +Z up (:func:`disco_core.geometry.frames.look_at`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import SchemaError
from .reader import TableReader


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


__all__ = ["CameraSpec", "camera_spec", "parse_camera_table"]
