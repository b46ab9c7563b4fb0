"""Validation of lights against the object they light (paper §3 Eq. 1).

Eq. 1 integrates incident light over the *outside* of the surface, so a point, spot or projector
light inside a closed object has no meaning for the model and is refused (ray parity); every
light's keys must be complete and finite for its type.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..constants import EPS_LENGTH_MM
from ..dtypes import as_float_array
from ..errors import InputError
from ..geometry.mesh import Mesh
from .lights import LIGHT_TYPES, POSITIONED_TYPES, SLIDE_PATTERNS, LightSpec, as_light_list
from .projector import projector_frame

#: directions for the ray-parity test of a light position (irrational-ish, not along mesh axes)
_PARITY_DIRECTIONS = np.array([[0.5773, 0.5774, 0.5774], [-0.2673, 0.5345, -0.8018], [0.8729, -0.2182, -0.4364]])


def inside_mesh(mesh: Mesh, points) -> np.ndarray:
    """``(n,) bool``: is each point inside the closed mesh (ray parity, majority of three rays)?

    Meaningless for an open mesh: returns all False when the mesh is not watertight.
    """
    p = as_float_array(points, shape=(None, 3), name="points")
    if len(p) == 0 or not mesh.trimesh.is_watertight:
        return np.zeros(len(p), bool)
    d = _PARITY_DIRECTIONS / np.linalg.norm(_PARITY_DIRECTIONS, axis=1, keepdims=True)
    o = np.repeat(p, len(d), axis=0)
    dirs = np.tile(d, (len(p), 1))
    _, ray_idx = mesh.trimesh.ray.intersects_id(o, dirs, multiple_hits=True, return_locations=False)[:2]
    counts = np.bincount(np.asarray(ray_idx, np.int64), minlength=len(o)).reshape(len(p), len(d))
    return (counts % 2 == 1).sum(axis=1) >= 2


def check_lights(mesh: Mesh, lights) -> list[LightSpec]:
    """Validate ``lights`` against ``mesh``: keys complete for the type, point/spot/projector lights
    outside a closed object, a projector's ``up`` across its axis and its slide present, an
    environment's lobe well defined.

    Raises ``InputError`` naming the light. Returns the lights as a list.
    """
    lights = as_light_list(lights)
    pos_lights = [l for l in lights if l.type in POSITIONED_TYPES]
    for l in lights:
        if l.type not in LIGHT_TYPES:
            raise InputError(f"light {l.name!r} has unknown type {l.type!r}",
                             fix=f"use one of {', '.join(LIGHT_TYPES)}")
        if l.type in POSITIONED_TYPES and (l.position is None or np.shape(l.position) != (3,)):
            raise InputError(f"light {l.name!r} ({l.type}) needs a position (3,)")
        if l.type in ("spot", "projector") and (l.target is None or np.shape(l.target) != (3,)
                                                or np.linalg.norm(np.asarray(l.target) - l.position) < EPS_LENGTH_MM):
            raise InputError(f"{l.type} light {l.name!r} needs a target different from its position")
        if l.type in ("directional", "beam") and (l.direction is None or np.shape(l.direction) != (3,)
                                                  or not np.all(np.isfinite(np.asarray(l.direction, float)))
                                                  or np.linalg.norm(l.direction) < EPS_LENGTH_MM):
            raise InputError(f"{l.type} light {l.name!r} needs a non-zero direction")
        if l.type == "beam" and not (np.isfinite(float(l.radius_mm)) and float(l.radius_mm) >= 0.0):
            raise InputError(f"beam light {l.name!r} has radius_mm = {l.radius_mm}", fix="use a 1/e^2 radius >= 0 mm")
        if not np.all(np.isfinite(np.asarray(l.color, float))) or np.any(np.asarray(l.color, float) < 0):
            raise InputError(f"light {l.name!r} has a negative or non-finite colour {l.color}")
        if l.type == "projector":
            _check_projector(l)
        if l.type == "environment":
            _check_environment(l)
    if pos_lights:
        inside = inside_mesh(mesh, np.array([l.position for l in pos_lights], float))
        if inside.any():
            bad = pos_lights[int(np.argmax(inside))]
            raise InputError(f"light {bad.name!r} at {np.round(bad.position, 3).tolist()} mm is inside the object "
                             f"{mesh.name!r}", fix="move the light outside the mesh (lights shine on the surface "
                             "from outside, Eq. 1)")
    return lights


def _check_environment(l: LightSpec) -> None:
    if l.image is not None:  # read it now: a bad image is named before any work
        from .emission import environment_image

        environment_image(l)
        if not (np.isfinite(l.strength) and l.strength >= 0.0):
            raise InputError(f"environment light {l.name!r} has strength = {l.strength}", fix="use strength >= 0")
        return
    k = float(l.lobe_sharpness)
    if not (np.isfinite(k) and k >= 0.0):
        raise InputError(f"environment light {l.name!r} has lobe_sharpness = {l.lobe_sharpness}",
                         fix="use lobe_sharpness >= 0 (0: a uniform sky)")
    if k > 0.0:
        d = None if l.lobe_direction is None else np.asarray(l.lobe_direction, float)
        if d is None or d.shape != (3,) or not np.all(np.isfinite(d)) or np.linalg.norm(d) < 1e-12:
            raise InputError(f"environment light {l.name!r} has lobe_sharpness = {k:g} but no lobe_direction",
                             fix="give lobe_direction (a unit vector towards the bright sky) or lobe_sharpness = 0")


def _check_projector(l: LightSpec) -> None:
    if not (0.0 < float(l.fov_deg) < 180.0):
        raise InputError(f"projector light {l.name!r} has fov_deg = {l.fov_deg}", fix="use 0 < fov_deg < 180 (full "
                         "horizontal angle)")
    projector_frame(l)  # raises on an up parallel to the axis
    if (l.texture is None) == (l.pattern is None):
        raise InputError(f"projector light {l.name!r} needs exactly one slide: texture or pattern",
                         fix=f"give texture = 'slide.png' (PNG or EXR) or pattern = one of {sorted(SLIDE_PATTERNS)}")
    if l.pattern is not None and l.pattern not in SLIDE_PATTERNS:
        raise InputError(f"projector light {l.name!r} has unknown pattern {l.pattern!r}",
                         fix=f"use one of {sorted(SLIDE_PATTERNS)}")
    if l.texture is not None and "slide" not in l._cache and not Path(l.texture).is_file():
        raise InputError(f"slide texture of projector light {l.name!r} not found", str(l.texture),
                         "check the texture path (relative to the file that names it)")


__all__ = ["inside_mesh", "check_lights"]
