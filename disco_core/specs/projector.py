"""What a slide projector emits (paper §8, Figure 10: "a slide projector was used to produce a sharp
shadow boundary"): a point light seen through a slide, ``I * slide(u, v)`` inside its frustum, 0
outside. It is Blender's spot light with a texture.

**Slide coordinates.** The projector sits at ``position`` and looks along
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
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..constants import EPS_LENGTH_MM
from ..dtypes import as_float_array
from ..errors import DiscoError, InputError
from ..geometry.frames import look_at
from .lights import SLIDE_PATTERNS, LightSpec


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


__all__ = ["projector_frame", "load_slide", "slide_aspect", "slide_uv", "slide_value", "projector_transmission"]
