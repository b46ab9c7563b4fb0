"""What each light emits, for the Monte Carlo engine (paper §8: the lights a model is relit with).

The engine's own reading of a light spec (duck-typed: the fields of the scene's ``LightSpec``), so the
truth shares no light code with ``disco_core/render``. Definitions, in the units of the light files
(docs/scene.md):

- ``point``: intensity ``I`` (mW/sr per channel) in every direction;
- ``spot``: ``I`` times the cone falloff ``smoothstep((c - c0) / ((1 - c0) blend))`` (``c`` the cosine
  to the axis, ``c0 = cos cone_deg``; a hard edge for ``blend = 0``) — Blender's spot;
- ``projector``: ``I`` times the slide's value at ``(u, v) = (x/z, y/z) / tan(fov/2)`` in its frame
  (right = axis x up, slide-up, axis), 0 outside the frustum; slides ``edge``, ``checker`` (exact) or
  ``texture`` (PNG sRGB or linear EXR, bilinear between texel centres, clamped);
- ``directional``: irradiance ``E`` (mW/mm^2 per channel) on a surface facing it, travelling along
  ``direction``;
- ``environment``: radiance ``L(w) = radiance * exp(kappa (w . d - 1))`` arriving *from* direction ``w``
  (``d = lobe_direction`` towards the bright sky, ``kappa = lobe_sharpness``; uniform without a lobe),
  mW mm^-2 sr^-1 per channel.

Shapes: directions ``(n, 3)`` unit; results ``(n,)`` for one channel.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ...errors import InputError
from ...geometry.frames import look_at

POSITIONED = ("point", "spot", "projector")


def _vec(light, key):
    v = getattr(light, key, None)
    return None if v is None else np.asarray(v, float)


def color(light, channel: int) -> float:
    """The light's intensity, irradiance or radiance in ``channel``."""
    for key in ("radiance", "color"):
        v = getattr(light, key, None)
        if v is not None:
            return float(np.asarray(v, float).reshape(-1)[channel])
    raise InputError(f"light {getattr(light, 'name', '?')!r} has no colour", fix="give intensity/irradiance/radiance")


def _smoothstep(t):
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def spot_falloff(light, dirs: np.ndarray) -> np.ndarray:
    axis = _vec(light, "target") - _vec(light, "position")
    axis /= np.linalg.norm(axis)
    c = dirs @ axis
    c0 = np.cos(np.radians(float(light.cone_deg)))
    width = (1.0 - c0) * float(light.blend)
    if width <= 0.0:
        return (c >= c0).astype(np.float64)
    return _smoothstep((c - c0) / width)


def _projector_rows(light) -> np.ndarray:
    pos = _vec(light, "position")
    axis = _vec(light, "target") - pos
    up = np.array([0.0, 0.0, 1.0]) if getattr(light, "up", None) is None else _vec(light, "up")
    R, _ = look_at(pos, pos + axis, up)
    return np.stack([R[0], -R[1], R[2]])


def _slide_image(light) -> np.ndarray:
    cache = getattr(light, "_cache", None)
    if cache is not None and "mc_slide" in cache:
        return cache["mc_slide"]
    path = Path(str(light.texture))
    if not path.is_file():
        raise InputError(f"slide texture of light {light.name!r} not found", str(path))
    if path.suffix.lower() == ".exr":
        from ...capture.exr import read_rgb

        img = np.asarray(read_rgb(path), np.float64)
    else:
        from PIL import Image

        with Image.open(path) as im:
            img = np.asarray(im.convert("RGB"), np.float64) / 255.0
        img = np.where(img <= 0.04045, img / 12.92, ((img + 0.055) / 1.055) ** 2.4)
    img = np.where(np.isfinite(img) & (img > 0), img, 0.0)
    if cache is not None:
        cache["mc_slide"] = img
    return img


def slide_value(light, dirs: np.ndarray, channel: int) -> np.ndarray:
    """``(n,)`` the projector's slide value seen along unit ``dirs (n, 3)`` from its position."""
    q = dirs @ _projector_rows(light).T
    front = q[:, 2] > 1e-12
    z = np.where(front, q[:, 2], 1.0)
    tn = np.tan(np.radians(0.5 * float(light.fov_deg)))
    u, v = q[:, 0] / (z * tn), q[:, 1] / (z * tn)
    if getattr(light, "texture", None):
        img = _slide_image(light)
        H, W = img.shape[:2]
        aspect = W / H
        inside = front & (np.abs(u) <= 1.0) & (np.abs(v) <= 1.0 / aspect)
        col = np.clip(0.5 * (u + 1.0) * W - 0.5, 0.0, W - 1.0)
        row = np.clip(0.5 * (1.0 - v * aspect) * H - 0.5, 0.0, H - 1.0)
        c0 = np.minimum(np.floor(col).astype(np.int64), max(W - 2, 0))
        r0 = np.minimum(np.floor(row).astype(np.int64), max(H - 2, 0))
        c1, r1 = np.minimum(c0 + 1, W - 1), np.minimum(r0 + 1, H - 1)
        fc, fr = col - c0, row - r0
        ch = img[..., channel]
        val = (1 - fr) * ((1 - fc) * ch[r0, c0] + fc * ch[r0, c1]) + fr * ((1 - fc) * ch[r1, c0] + fc * ch[r1, c1])
        return np.where(inside, val, 0.0)
    pp = dict(getattr(light, "pattern_params", {}) or {})
    aspect = float(pp.get("aspect", 1.0))
    inside = front & (np.abs(u) <= 1.0) & (np.abs(v) <= 1.0 / aspect)
    if light.pattern == "edge":
        a = np.radians(float(pp.get("angle_deg", 0.0)))
        val = (u * np.cos(a) + v * np.sin(a) > float(pp.get("offset", 0.0))).astype(np.float64)
    elif light.pattern == "checker":
        cell = 2.0 / int(pp.get("cells", 8))
        val = ((np.floor((u + 1.0) / cell) + np.floor((1.0 / aspect - v) / cell)) % 2 == 0).astype(np.float64)
    else:
        raise InputError(f"projector light {light.name!r} has no slide", fix="give a texture or a pattern")
    return np.where(inside, val, 0.0)


def intensity(light, dirs: np.ndarray, channel: int) -> np.ndarray:
    """``(n,)`` radiant intensity (mW/sr) of a point, spot or projector light along unit ``dirs (n, 3)``
    pointing away from it."""
    I = color(light, channel)
    if light.type == "point":
        return np.full(len(dirs), I)
    if light.type == "spot":
        return I * spot_falloff(light, dirs)
    if light.type == "projector":
        return I * slide_value(light, dirs, channel)
    raise InputError(f"light {light.name!r} of type {light.type!r} has no position", fix="use point/spot/projector")


def environment_radiance(light, w: np.ndarray, channel: int) -> np.ndarray:
    """``(n,)`` radiance (mW mm^-2 sr^-1) arriving from unit directions ``w (n, 3)``."""
    L = color(light, channel)
    d = getattr(light, "lobe_direction", None)
    k = float(getattr(light, "lobe_sharpness", 0.0) or 0.0)
    if d is None or k <= 0.0:
        return np.full(len(w), L)
    d = np.asarray(d, float) / np.linalg.norm(d)
    return L * np.exp(k * (w @ d - 1.0))


__all__ = ["POSITIONED", "color", "spot_falloff", "slide_value", "intensity", "environment_radiance"]
