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
  ``E = irradiance * cos``;
- **projector** (a slide projector, the paper's Figure 10 "sharp shadow boundary"): a point light
  seen through a slide, ``E = I * slide(u, v) * cos / d^2`` inside its frustum, 0 outside. It is
  Blender's spot light with a texture (see below).

**Projector slide coordinates.** The projector sits at ``position`` and looks along
``axis = target - position``; ``right = axis x up`` and the slide's up is ``right x axis``
(``up`` made perpendicular to the axis; ``up`` defaults to world +Z and must not be parallel to
the axis). A point ``p`` with local coordinates ``(x, y, z)`` along
(right, slide-up, axis) lands on the slide at ``u = (x / z) / tan(fov/2)``,
``v = (y / z) / tan(fov/2)``: ``u`` runs from -1 (left) to +1 (right) over the full horizontal
field of view ``fov_deg``, ``v`` from ``-1/aspect`` (bottom) to ``+1/aspect`` (top), so slide units
are the same along both axes and the vertical field of view follows from the slide's aspect
ratio ``aspect = width / height`` (a texture's pixel size, a pattern's ``aspect`` key). Points
behind the projector or outside ``|u| <= 1, |v| <= 1/aspect`` get no light. **An image slide
is seen as it is drawn**: its first row is the top and its first column the left of the picture
as seen from behind the projector looking along its axis (the upper-left pixel lights the
upper-left corner of the frustum, ``u = -1, v = +1/aspect``), so a slide projected onto a
wall facing the projector reads correctly to someone standing at the projector. In OpenCV terms
it is a camera at ``position`` (``frames.look_at(position, target, up)``) whose image is the slide;
in Blender terms a spot light (local -Z = axis, local +Y = ``up``, local +X = right) with
``spot_size >= 2 atan(tan(fov/2) sqrt(1 + 1/aspect^2))`` (the frustum's diagonal), ``spot_blend =
0`` and the texture mapped by ``(x/z, y/z)`` of the light's local direction. Texture look-up is
bilinear between texel centres, clamped at the slide's border. Slides:

- ``texture``: a PNG (8-bit sRGB, decoded to linear; alpha ignored) or an EXR (linear RGB, read
  with :func:`disco_core.capture.exr.read_rgb`; negative texels count as 0, NaN/Inf are refused),
  loaded once and cached on the LightSpec;
- ``pattern = "edge"``: value 1 where ``u cos(angle_deg) + v sin(angle_deg) > offset``, 0 elsewhere —
  a straight shadow edge through the slide, exact (no texture resolution); ``angle_deg`` is the
  direction (counter-clockwise from +u) of the edge's normal pointing into the lit side, ``offset``
  its signed distance from the slide centre in slide units;
- ``pattern = "checker"``: ``cells`` squares across the slide's width, the upper-left one lit.

Shadows are cast by the object itself (:mod:`disco_core.geometry.raycast`); there are no other
occluders. A point, spot or projector light *inside* a closed object is rejected: Eq. 1 integrates
incident light over the outside hemisphere only, so such a light has no meaning for the model.

Light files (TOML, for ``disco render``): ``[[lights]]`` tables, or a single light's keys at top
level, with the keys of ``[[evaluate.lights]]`` in the scene file (:func:`~disco_core.simulate.scene.parse_light_table`);
a projector's ``texture`` path is relative to the light file.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..constants import EPS_LENGTH_MM
from ..dtypes import as_float_array
from ..errors import DiscoError, InputError, SchemaError
from ..geometry.frames import look_at
from ..geometry.mesh import Mesh
from ..geometry.raycast import unoccluded_along, unoccluded_towards
from ..simulate.scene import LIGHT_TYPES, SLIDE_PATTERNS, LightSpec, parse_light_table
from ..tomlio import read_toml

#: light types with a position (rejected inside a closed object)
POSITIONED_TYPES = ("point", "spot", "projector")

#: directions for the ray-parity test of a light position (irrational-ish, not along mesh axes)
_PARITY_DIRECTIONS = np.array([[0.5773, 0.5774, 0.5774], [-0.2673, 0.5345, -0.8018], [0.8729, -0.2182, -0.4364]])


def load_lights(path: str | Path) -> list[LightSpec]:
    """Read a light TOML file: ``[[lights]]`` tables or one light at top level -> ``list[LightSpec]``.

    Raises ``SchemaError``/``InputError`` naming the file on a missing file, bad TOML, unknown
    light type, missing keys or repeated names.
    """
    path = Path(path)
    where = str(path)
    raw = read_toml(path, "light file", "check the path given to --lights")
    if "lights" in raw:
        tables = raw["lights"]
        if not isinstance(tables, list) or not tables or not all(isinstance(t, dict) for t in tables):
            raise SchemaError("'lights' must be a non-empty array of tables ([[lights]])", where)
        lights = [parse_light_table(t, f"{where} [[lights]][{i}]", path.parent) for i, t in enumerate(tables)]
    elif "type" in raw:
        lights = [parse_light_table(raw, where, path.parent)]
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
    """Validate ``lights`` against ``mesh``: keys complete for the type, point/spot/projector lights
    outside a closed object, a projector's ``up`` across its axis and its slide present.

    Raises ``InputError`` naming the light. Returns the lights as a list.
    """
    lights = _as_list(lights)
    pos_lights = [l for l in lights if l.type in POSITIONED_TYPES]
    for l in lights:
        if l.type not in LIGHT_TYPES:
            raise InputError(f"light {l.name!r} has unknown type {l.type!r}", fix=f"use one of {', '.join(LIGHT_TYPES)}")
        if l.type in POSITIONED_TYPES and (l.position is None or np.shape(l.position) != (3,)):
            raise InputError(f"light {l.name!r} ({l.type}) needs a position (3,)")
        if l.type in ("spot", "projector") and (l.target is None or np.shape(l.target) != (3,)
                                                or np.linalg.norm(np.asarray(l.target) - l.position) < EPS_LENGTH_MM):
            raise InputError(f"{l.type} light {l.name!r} needs a target different from its position")
        if l.type == "directional" and (l.direction is None or np.linalg.norm(l.direction) < EPS_LENGTH_MM):
            raise InputError(f"directional light {l.name!r} needs a non-zero direction")
        if not np.all(np.isfinite(np.asarray(l.color, float))) or np.any(np.asarray(l.color, float) < 0):
            raise InputError(f"light {l.name!r} has a negative or non-finite colour {l.color}")
        if l.type == "projector":
            _check_projector(l)
    if pos_lights:
        inside = inside_mesh(mesh, np.array([l.position for l in pos_lights], float))
        if inside.any():
            bad = pos_lights[int(np.argmax(inside))]
            raise InputError(f"light {bad.name!r} at {np.round(bad.position, 3).tolist()} mm is inside the object "
                             f"{mesh.name!r}", fix="move the light outside the mesh (lights shine on the surface "
                             "from outside, Eq. 1)")
    return lights


# --------------------------------------------------------------------------------------- projector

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


def projector_frame(light: LightSpec) -> np.ndarray:
    """``(3, 3)`` rows (right, slide-up, axis) of a projector light, unit vectors in world.

    Raises ``InputError`` when ``up`` (default +Z) is parallel to the axis.
    """
    pos = np.asarray(light.position, float)
    axis = np.asarray(light.target, float) - pos
    up = np.array([0.0, 0.0, 1.0]) if light.up is None else np.asarray(light.up, float)
    na, nu = np.linalg.norm(axis), np.linalg.norm(up)
    if na < EPS_LENGTH_MM or nu < 1e-12 or np.linalg.norm(np.cross(axis / na, up / nu)) < 1e-6:
        raise InputError(f"projector light {light.name!r}: up {np.round(up, 4).tolist()} is parallel to its axis "
                         f"(target - position = {np.round(axis, 4).tolist()})",
                         fix="give an 'up' direction across the axis, e.g. [0, 1, 0] for a projector looking down")
    R, _ = look_at(pos, pos + axis, up)  # OpenCV rows: right, down, forward
    return np.stack([R[0], -R[1], R[2]])


def _srgb_decode(x: np.ndarray) -> np.ndarray:
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def load_slide(light: LightSpec) -> np.ndarray:
    """The slide image of a texture projector, ``(H, W, 3) float64`` linear, finite, >= 0; read once
    and cached on the LightSpec. Raises ``InputError`` naming the file and the light."""
    if "slide" in light._cache:
        return light._cache["slide"]
    path = Path(str(light.texture))
    if not path.is_file():
        raise InputError(f"slide texture of projector light {light.name!r} not found", str(path),
                         "check the texture path (relative to the file that names it)")
    if path.suffix.lower() == ".exr":
        from ..capture.exr import read_rgb

        try:
            img = np.asarray(read_rgb(path), np.float64)
        except DiscoError as exc:
            raise InputError(f"slide texture of projector light {light.name!r} unreadable: {exc}", str(path),
                             "write a linear RGB EXR with channels R, G, B") from exc
    else:
        from PIL import Image, UnidentifiedImageError

        try:
            with Image.open(path) as im:
                if im.mode in ("I;16", "I;16B", "I"):
                    img = np.repeat(np.asarray(im, np.float64)[..., None] / 65535.0, 3, axis=2)
                else:
                    img = np.asarray(im.convert("RGB"), np.float64) / 255.0
        except (OSError, UnidentifiedImageError, ValueError) as exc:
            raise InputError(f"slide texture of projector light {light.name!r} is not a readable PNG: {exc}",
                             str(path)) from exc
        img = _srgb_decode(np.clip(img, 0.0, 1.0))
    if img.ndim != 3 or img.shape[2] != 3 or min(img.shape[:2]) < 1:
        raise InputError(f"slide texture of projector light {light.name!r} has shape {img.shape}", str(path),
                         "use an RGB image")
    img = np.where(np.isfinite(img) & (img > 0), img, 0.0)
    light._cache["slide"] = img
    return img


def slide_aspect(light: LightSpec) -> float:
    """Width / height of a projector's slide."""
    if light.texture is not None:
        h, w = load_slide(light).shape[:2]
        return w / h
    return float(light.pattern_params.get("aspect", 1.0))


def _bilinear(img: np.ndarray, col: np.ndarray, row: np.ndarray) -> np.ndarray:
    """``img (H, W, C)`` at fractional pixel coordinates (pixel centres at integers), clamped -> ``(n, C)``."""
    H, W = img.shape[:2]
    col = np.clip(col, 0.0, W - 1.0)
    row = np.clip(row, 0.0, H - 1.0)
    c0 = np.minimum(np.floor(col).astype(np.int64), max(W - 2, 0))
    r0 = np.minimum(np.floor(row).astype(np.int64), max(H - 2, 0))
    c1, r1 = np.minimum(c0 + 1, W - 1), np.minimum(r0 + 1, H - 1)
    fc, fr = (col - c0)[:, None], (row - r0)[:, None]
    return ((1 - fr) * ((1 - fc) * img[r0, c0] + fc * img[r0, c1]) + fr * ((1 - fc) * img[r1, c0] + fc * img[r1, c1]))


def slide_uv(light: LightSpec, points) -> tuple[np.ndarray, np.ndarray]:
    """Slide coordinates of world ``points (n, 3)``: ``(uv (n, 2) float64, inside (n,) bool)`` —
    ``u`` in [-1, 1] left to right, ``v`` in [-1/aspect, 1/aspect] bottom to top (module docstring);
    ``inside``: in front of the projector and within its frustum."""
    p = as_float_array(points, shape=(None, 3), name="points")
    q = (p - np.asarray(light.position, float)) @ projector_frame(light).T  # (n, 3) right, up, axis
    front = q[:, 2] > EPS_LENGTH_MM
    z = np.where(front, q[:, 2], 1.0)
    t = np.tan(np.radians(0.5 * float(light.fov_deg)))
    uv = np.where(front[:, None], q[:, :2] / (z[:, None] * t), 0.0)
    half_v = 1.0 / slide_aspect(light)
    inside = front & (np.abs(uv[:, 0]) <= 1.0) & (np.abs(uv[:, 1]) <= half_v)
    return uv, inside


def slide_value(light: LightSpec, uv) -> np.ndarray:
    """``(n, 3)`` slide transmission at slide coordinates ``uv (n, 2)`` (no frustum test)."""
    uv = np.asarray(uv, float).reshape(-1, 2)
    u, v = uv[:, 0], uv[:, 1]
    if light.texture is not None:
        img = load_slide(light)
        H, W = img.shape[:2]
        aspect = W / H
        col = 0.5 * (u + 1.0) * W - 0.5
        row = 0.5 * (1.0 - v * aspect) * H - 0.5
        return _bilinear(img, col, row)
    pp = {**SLIDE_PATTERNS.get(str(light.pattern), {}), **light.pattern_params}
    if light.pattern == "edge":
        a = np.radians(float(pp["angle_deg"]))
        val = (u * np.cos(a) + v * np.sin(a) > float(pp["offset"])).astype(np.float64)
    elif light.pattern == "checker":
        cell = 2.0 / int(pp["cells"])
        top = 1.0 / float(pp.get("aspect", 1.0))
        val = ((np.floor((u + 1.0) / cell) + np.floor((top - v) / cell)) % 2 == 0).astype(np.float64)
    else:
        raise InputError(f"projector light {light.name!r} has no slide", fix="give a texture or a pattern")
    return np.repeat(val[:, None], 3, axis=1)


def projector_transmission(light: LightSpec, points) -> np.ndarray:
    """``(n, 3)`` the slide's value seen by world ``points (n, 3)`` (0 outside the frustum)."""
    uv, inside = slide_uv(light, points)
    out = np.zeros((len(uv), 3))
    if inside.any():
        out[inside] = slide_value(light, uv[inside])
    return out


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
            if l.type == "spot":
                fall = spot_falloff(l, -w)[:, None]
            elif l.type == "projector":
                fall = projector_transmission(l, p)
            else:
                fall = np.ones((len(p), 1))
            lit = (c > 0) & np.any(fall > 0, axis=1)
            if lit.any():
                lit[lit] = unoccluded_towards(mesh, p[lit], n[lit], l.position)
            c = np.where(lit, c, 0.0)
            E[i] = (c / dist**2)[:, None] * fall * color[None, :]
        cos[i] = c
    return E, cos


def irradiance(mesh: Mesh, points, normals, lights) -> np.ndarray:
    """``(n_lights, n, 3) float64`` irradiance (mW/mm^2) with shadows; see :func:`irradiance_and_cosine`."""
    return irradiance_and_cosine(mesh, points, normals, lights)[0]


def light_names(lights) -> list[str]:
    """Names of ``lights`` (a LightSpec or a list) in order."""
    return [l.name for l in _as_list(lights)]


__all__ = ["load_lights", "inside_mesh", "check_lights", "spot_falloff", "smoothstep", "irradiance",
           "irradiance_and_cosine", "light_names", "LightSpec", "POSITIONED_TYPES", "projector_frame", "slide_uv",
           "slide_value", "slide_aspect", "load_slide", "projector_transmission"]
