"""Lights for relighting and the irradiance they deliver to surface points (paper §3, Eq. 1; §8).

Eq. 1 needs, at every surface point ``x_i``, the irradiance ``E(x_i) = ∫ L(x_i, w) <N_i . w> dw``
and the Fresnel transmittance ``F_t(eta, w_i)`` of the direction it came from. Our lights are
ideal emitters (one direction of incidence per light and point), so both are closed forms:

- **point** (``position``, ``intensity`` I in mW/sr per channel): ``E = I cos / d^2``;
- **spot**: a point light times the cone falloff. The falloff follows Blender/Cycles so a Blender
  spot relights like a disco spot: with ``c = cos`` of the angle to the spot axis and
  ``c0 = cos(cone_deg)`` (``cone_deg`` is the *half* angle),
  ``falloff = smoothstep((c - c0) / ((1 - c0) blend))`` — zero outside the cone, one inside its
  inner ``1 - blend`` part (in cosine), a hard edge for ``blend = 0`` (Blender: ``spot_size`` is
  the full angle ``2 cone_deg``, ``spot_blend`` is ``blend``);
- **directional** (``direction`` the light travels, ``irradiance`` mW/mm^2 on a surface facing it):
  ``E = irradiance * cos``.

Shadows are cast by the object itself (:mod:`disco_core.geometry.raycast`); there are no other
occluders. A point or spot light *inside* a closed object is rejected: Eq. 1 integrates incident
light over the outside hemisphere only, so such a light has no meaning for the model.

Light files (TOML, for ``disco render``): ``[[lights]]`` tables, or a single light's keys at top
level, with the keys of ``[[evaluate.lights]]`` in the scene file (:func:`~disco_core.simulate.scene.parse_light_table`).
"""
from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np

from ..constants import EPS_LENGTH_MM
from ..dtypes import as_float_array
from ..errors import InputError, SchemaError
from ..geometry.mesh import Mesh
from ..geometry.raycast import unoccluded_along, unoccluded_towards
from ..simulate.scene import LightSpec, parse_light_table

#: directions for the ray-parity test of a light position (irrational-ish, not along mesh axes)
_PARITY_DIRECTIONS = np.array([[0.5773, 0.5774, 0.5774], [-0.2673, 0.5345, -0.8018], [0.8729, -0.2182, -0.4364]])


def load_lights(path: str | Path) -> list[LightSpec]:
    """Read a light TOML file: ``[[lights]]`` tables or one light at top level -> ``list[LightSpec]``.

    Raises ``SchemaError``/``InputError`` naming the file on a missing file, bad TOML, unknown
    light type, missing keys or repeated names.
    """
    path = Path(path)
    where = str(path)
    if not path.is_file():
        raise InputError("light file not found", where, "check the path given to --lights")
    try:
        raw = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise SchemaError(f"not valid TOML: {exc}", where) from exc
    if "lights" in raw:
        tables = raw["lights"]
        if not isinstance(tables, list) or not tables or not all(isinstance(t, dict) for t in tables):
            raise SchemaError("'lights' must be a non-empty array of tables ([[lights]])", where)
        lights = [parse_light_table(t, f"{where} [[lights]][{i}]") for i, t in enumerate(tables)]
    elif "type" in raw:
        lights = [parse_light_table(raw, where)]
    else:
        raise SchemaError("no lights found", where, "add [[lights]] tables with name, type, ...")
    names = [l.name for l in lights]
    if len(set(names)) != len(names):
        raise SchemaError(f"light names repeat: {names}", where, "give every light its own name")
    return lights


def _as_list(lights) -> list[LightSpec]:
    if isinstance(lights, LightSpec):
        return [lights]
    lights = list(lights)
    if not all(isinstance(l, LightSpec) for l in lights):
        raise InputError("lights must be LightSpec objects", fix="load them with load_lights() or load_scene()")
    return lights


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
    """Validate ``lights`` against ``mesh``: point/spot lights must lie outside a closed object.

    Raises ``InputError`` naming the light. Returns the lights as a list.
    """
    lights = _as_list(lights)
    pos_lights = [l for l in lights if l.type in ("point", "spot")]
    for l in lights:
        if l.type not in ("point", "spot", "directional"):
            raise InputError(f"light {l.name!r} has unknown type {l.type!r}", fix="use point, spot or directional")
        if l.type in ("point", "spot") and (l.position is None or np.shape(l.position) != (3,)):
            raise InputError(f"light {l.name!r} ({l.type}) needs a position (3,)")
        if l.type == "spot" and (l.target is None or np.linalg.norm(np.asarray(l.target) - l.position) < EPS_LENGTH_MM):
            raise InputError(f"spot light {l.name!r} needs a target different from its position")
        if l.type == "directional" and (l.direction is None or np.linalg.norm(l.direction) < EPS_LENGTH_MM):
            raise InputError(f"directional light {l.name!r} needs a non-zero direction")
        if not np.all(np.isfinite(np.asarray(l.color, float))) or np.any(np.asarray(l.color, float) < 0):
            raise InputError(f"light {l.name!r} has a negative or non-finite colour {l.color}")
    if pos_lights:
        inside = inside_mesh(mesh, np.array([l.position for l in pos_lights], float))
        if inside.any():
            bad = pos_lights[int(np.argmax(inside))]
            raise InputError(f"light {bad.name!r} at {np.round(bad.position, 3).tolist()} mm is inside the object "
                             f"{mesh.name!r}", fix="move the light outside the mesh (lights shine on the surface "
                             "from outside, Eq. 1)")
    return lights


def smoothstep(t) -> np.ndarray:
    """``3t^2 - 2t^3`` of ``t`` clipped to [0, 1]."""
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def spot_falloff(light: LightSpec, directions) -> np.ndarray:
    """``(n,)`` falloff in [0, 1] of a spot light for unit ``directions (n, 3)`` from the light outwards."""
    axis = np.asarray(light.target, float) - np.asarray(light.position, float)
    axis = axis / np.linalg.norm(axis)
    c = np.asarray(directions, float) @ axis
    c0 = np.cos(np.radians(light.cone_deg))
    width = (1.0 - c0) * float(light.blend)
    if width <= 0.0:
        return (c >= c0).astype(np.float64)
    return smoothstep((c - c0) / width)


def irradiance_and_cosine(mesh: Mesh, points, normals, lights) -> tuple[np.ndarray, np.ndarray]:
    """Irradiance and incidence cosines of each light at each surface point.

    ``points (n, 3)`` mm, ``normals (n, 3)`` unit outward, ``lights``: a LightSpec or a list.
    Returns ``(E (n_lights, n, 3) float64 mW/mm^2, cos (n_lights, n) float64 in [0, 1])``;
    ``cos`` is 0 where the point faces away from the light or is shadowed.
    """
    p = as_float_array(points, shape=(None, 3), name="points")
    n = as_float_array(normals, shape=(len(p), 3), name="normals")
    lights = check_lights(mesh, lights)
    E = np.zeros((len(lights), len(p), 3))
    cos = np.zeros((len(lights), len(p)))
    for i, l in enumerate(lights):  # loop over lights (few), vectorised over points
        color = np.asarray(l.color, float)
        if not np.any(color > 0) or len(p) == 0:
            continue
        if l.type == "directional":
            d = np.asarray(l.direction, float)
            d = d / np.linalg.norm(d)
            c = np.clip(n @ -d, 0.0, 1.0)
            lit = c > 0
            if lit.any():
                lit[lit] = unoccluded_along(mesh, p[lit], n[lit], -d)
            c = np.where(lit, c, 0.0)
            E[i] = c[:, None] * color[None, :]
        else:
            to_l = np.asarray(l.position, float)[None, :] - p
            dist = np.maximum(np.linalg.norm(to_l, axis=1), EPS_LENGTH_MM)
            w = to_l / dist[:, None]
            c = np.clip(np.einsum("ij,ij->i", n, w), 0.0, 1.0)
            fall = spot_falloff(l, -w) if l.type == "spot" else np.ones(len(p))
            lit = (c > 0) & (fall > 0)
            if lit.any():
                lit[lit] = unoccluded_towards(mesh, p[lit], n[lit], l.position)
            c = np.where(lit, c, 0.0)
            E[i] = (c * fall / dist**2)[:, None] * color[None, :]
        cos[i] = c
    return E, cos


def irradiance(mesh: Mesh, points, normals, lights) -> np.ndarray:
    """``(n_lights, n, 3) float64`` irradiance (mW/mm^2) with shadows; see :func:`irradiance_and_cosine`."""
    return irradiance_and_cosine(mesh, points, normals, lights)[0]


def light_names(lights) -> list[str]:
    """Names of ``lights`` (a LightSpec or a list) in order."""
    return [l.name for l in _as_list(lights)]


__all__ = ["load_lights", "inside_mesh", "check_lights", "spot_falloff", "smoothstep", "irradiance",
           "irradiance_and_cosine", "light_names", "LightSpec"]
