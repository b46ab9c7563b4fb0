"""Blender lights <-> disco lights (paper §8: relighting under new illumination; DESIGN.md "Frames").

The Blender extension relights a model under the lights of a Blender scene and renders a Cycles twin
under the *same* lights, so a Blender light must mean in disco exactly what it means to Cycles. This
module is the one place that converts them (no ``bpy`` here: the extension reads a light object into
a plain :class:`BlenderLight` and back). Checked against Cycles renders of a diffuse plane (the
extension's tests): a point light of power ``P`` watts gives the irradiance ``P / (4 pi d^2)``, a sun
of strength ``S`` gives ``S cos``, a spot's cone is :func:`disco_core.specs.emission.spot_falloff`, and a
textured spot built by :func:`slide_mapping` projects its image as disco's projector does.

**Axes.** A Blender light shines along its local -Z; local +Y is its up and +X its right (seen from
behind the light). Through :meth:`TurntableFrame.object_to_mm` (the one conversion of placements),
``matrix_world`` gives the position (mm), the axis (local -Z) and up (local +Y) in the turntable
frame. Spots and projectors must not be scaled non-uniformly (Cycles would stretch the cone into an
ellipse, which disco has not got).

**Types.**

- ``POINT`` -> disco ``point``; ``SPOT`` -> ``spot`` with ``cone_deg = spot_size / 2`` (Blender's
  ``spot_size`` is the full angle) and ``blend = spot_blend`` (the same smoothstep in cosine);
- ``SUN`` -> ``directional``, ``direction`` = local -Z (the way the light travels);
- a *textured spot* (a spot whose image, the slide, is mapped by its light-local direction
  ``(x, y, z)`` as ``s = kx * x / (-z) + 1/2``, ``t = ky * y / (-z) + 1/2``; Blender's image
  coordinates, t = 0 the bottom row) -> ``projector``. disco's slide coordinates are
  ``u = (x / -z) / tan(fov/2)``, ``v = (y / -z) / tan(fov/2)`` with ``u`` in [-1, 1] over the full
  horizontal field of view and ``v`` in [-1/aspect, 1/aspect] (:mod:`disco_core.specs.projector`), so
  ``kx = 1 / (2 tan(fov/2))`` and ``ky = aspect * kx`` (:func:`slide_mapping`); the image is disco's
  slide turned upside down (Blender stores the bottom row first, disco's slide the top row first).
  The spot's cone must cover the slide's frustum (``spot_size >=`` :func:`projector_spot_size`) and
  ``spot_blend`` must be 0, or Cycles would dim or cut the picture where disco does not.
  Area lights are refused (disco has none).
- the **world** -> ``environment`` (:class:`BlenderWorld`, :func:`world_light`): a Background colour
  (uniform sky), or an Environment Texture (equirectangular image, Cycles' mapping as
  :mod:`disco_core.specs.environment_map` defines it) optionally behind a Mapping node that turns it about
  Z, times the Background's strength. The extension reports what else a world holds (a Sky Texture, other
  nodes) instead of ignoring it. :func:`blender_light` still refuses to write an environment back
  (export a world by hand: its image and rotation are the light file's keys).

**Units.** Cycles knows no units: a point light of ``P`` "watts" gives ``P / (4 pi d^2)`` per
Blender unit squared. disco works in mW and mm (:mod:`disco_core.specs.lights`). We take a Blender
watt as a watt: intensity ``I = 1000 P / (4 pi)`` mW/sr per channel (times the light's colour and
``2^exposure``); a sun's strength ``S`` is ``S * 1000 / k^2`` mW/mm^2, ``k`` the millimetres per
Blender unit (for a metre scene exactly W/m^2 -> mW/mm^2). Then disco's radiance in mW mm^-2 sr^-1
times :func:`radiance_scale` ``= k^2 / 1000`` is what Cycles shows for the same scene, whatever the
unit; a world's radiance ``L`` (colour x strength x image) is ``L * 1000 / k^2`` mW mm^-2 sr^-1, as a
sun's; the translucency node multiplies by it, so the relit object and the Cycles twin are rendered in
the same numbers.

Soft lights: a point or spot light's *Radius* (``shadow_soft_size``, times the object's scale) is
disco's ``radius_mm``, a sun's *Angle* its ``angle_deg``, and an ``AREA`` light (Square, Rectangle, Disk,
Ellipse; *Spread* 180 deg only) disco's ``area`` light with intensity ``1000 P / pi`` mW/sr along its
normal (local -Z; local +Y up; sizes times the object's scale). A textured spot must have radius 0.
The light's temperature colour is the caller's business (it is part of ``color``).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..constants import BLENDER_PROJECTOR_CONE_MARGIN, BLENDER_UNIFORM_SCALE_TOL
from ..errors import InputError
from ..geometry.blender_frames import TurntableFrame
from ..specs.lights import LightSpec
from ..specs.projector import load_slide, projector_frame, slide_aspect, slide_value

#: Blender light types this module converts
BLENDER_TYPES = ("POINT", "SPOT", "SUN", "AREA")
#: disco's watts -> milliwatts
MW_PER_W = 1000.0
#: placeholder ``texture`` of a projector LightSpec whose slide came from a Blender image (in ``_cache``)
BLENDER_SLIDE_PREFIX = "blender-image:"
#: placeholder ``image`` of an environment LightSpec whose sky came from a Blender world (in ``_cache``)
BLENDER_WORLD_PREFIX = "blender-world:"


@dataclass(eq=False)
class BlenderLight:
    """A Blender light object as plain data.

    ``kind``: ``POINT``, ``SPOT`` or ``SUN``; ``matrix_world (4, 4)`` (Blender units); ``color (3,)``
    linear RGB; ``energy``: watts (point, spot) or W/m^2 per Blender unit squared (sun), exposure
    included; ``spot_size`` (radians, full angle), ``spot_blend``; ``slide``: a textured spot's image,
    ``(H, W, 3) float`` linear, **Blender's row order** (row 0 = bottom), or None; ``slide_mapping``:
    its ``(kx, ky)`` (module docstring)."""

    name: str
    kind: str
    matrix_world: np.ndarray
    color: np.ndarray = field(default_factory=lambda: np.ones(3))
    energy: float = 1.0
    spot_size: float = float(np.radians(45.0))
    spot_blend: float = 0.15
    slide: np.ndarray | None = None
    slide_mapping: tuple[float, float] | None = None
    radius: float = 0.0  # point/spot: shadow_soft_size (Blender units)
    angle: float = 0.0  # sun: angular diameter (radians)
    shape: str = "SQUARE"  # area: SQUARE, RECTANGLE, DISK, ELLIPSE
    size: float = 0.0  # area: size (Blender units, before the object's scale)
    size_y: float = 0.0
    spread: float = float(np.pi)  # area: spread (radians); disco's area lights are Lambertian (pi)


@dataclass(eq=False)
class BlenderWorld:
    """A Blender world as plain data (the extension reads it, :func:`world_light` converts it).

    ``color (3,)`` linear RGB and ``strength`` of its Background node; ``image``: the Environment
    Texture's pixels, ``(H, W, 3) float`` linear, **Blender's row order** (row 0 = bottom), or None for a
    plain colour (the image replaces the colour); ``rotation_z_deg``: the Mapping node's Z rotation
    (0 without one)."""

    name: str
    color: np.ndarray = field(default_factory=lambda: np.zeros(3))
    strength: float = 1.0
    image: np.ndarray | None = None
    rotation_z_deg: float = 0.0


def world_light(world: BlenderWorld, frame: TurntableFrame) -> LightSpec | None:
    """The ``environment`` light of a Blender world in ``frame`` (module docstring), or None for a black
    world. Raises :class:`InputError` for a non-finite or negative colour, strength or image, or a turntable
    frame that is not upright (an environment turns about +Z only)."""
    c = np.asarray(world.color, np.float64).reshape(3) * float(world.strength)
    if not (np.all(np.isfinite(c)) and np.all(c >= 0) and np.isfinite(world.rotation_z_deg)):
        raise InputError(f"world {world.name!r}: colour x strength {c.tolist()} or rotation is not a finite "
                         "value >= 0", "blender world", "set the Background's colour and strength to values >= 0")
    R = frame.matrix[:3, :3]  # turntable axes in Blender's world
    if abs(R[2, 2] - 1.0) > 1e-9:
        raise InputError("the turntable frame is tilted: an environment turns about +Z only", "blender world",
                         "keep the model's frame upright (rotate it about Z only)")
    frame_deg = float(np.degrees(np.arctan2(R[1, 0], R[0, 0])))  # disco direction w is Blender's Rz(frame) w
    k = float(frame.mm_per_unit)
    scale = MW_PER_W / (k * k)
    if world.image is None:
        if not np.any(c > 0):
            return None
        return LightSpec(world.name, "environment", c * scale)
    img = np.asarray(world.image, np.float64)
    if img.ndim != 3 or img.shape[2] != 3 or min(img.shape[:2]) < 2:
        raise InputError(f"world {world.name!r}: its image has shape {img.shape}", "blender world",
                         "use an RGB equirectangular image")
    bad = ~np.isfinite(img) | (img < 0)
    if bad.any():
        raise InputError(f"world {world.name!r}: its image has {int(bad.any(axis=2).sum())} negative, NaN or Inf "
                         "pixels", "blender world", "fix or clamp them in the image")
    tint = np.full(3, float(world.strength)) * scale
    # L_blender(d) = img(Rz(rot) d) and d = Rz(frame) w for a disco direction w
    spec = LightSpec(world.name, "environment", tint, image=BLENDER_WORLD_PREFIX + world.name,
                     rotation_deg=float(world.rotation_z_deg) + frame_deg)
    spec._cache["env_image"] = np.ascontiguousarray(img[::-1], np.float32)  # disco's images: top row first
    return spec


def radiance_scale(mm_per_unit: float) -> float:
    """Blender radiance per disco radiance (mW mm^-2 sr^-1) for a scene of ``mm_per_unit`` mm per
    Blender unit: ``k^2 / 1000`` (module docstring)."""
    k = float(mm_per_unit)
    if not (np.isfinite(k) and k > 0):
        raise InputError(f"mm_per_unit = {mm_per_unit!r} must be positive", "blender lights")
    return k * k / MW_PER_W


def slide_mapping(fov_deg: float, aspect: float) -> tuple[float, float]:
    """``(kx, ky)`` of a textured spot showing a slide of ``aspect = width / height`` over the full
    horizontal field of view ``fov_deg`` (module docstring)."""
    if not (0.0 < float(fov_deg) < 180.0) or not (float(aspect) > 0):
        raise InputError(f"projector fov {fov_deg} deg / aspect {aspect}", "blender lights",
                         "use 0 < fov < 180 degrees and a positive aspect ratio")
    kx = 0.5 / np.tan(np.radians(0.5 * float(fov_deg)))
    return float(kx), float(kx * float(aspect))


def fov_from_mapping(mapping, aspect: float, name: str = "light") -> float:
    """The horizontal field of view (degrees) of a textured spot's ``(kx, ky)``; raises
    :class:`InputError` when ``ky / kx`` is not the slide's aspect (a stretched slide: disco's slide
    units are the same along both axes)."""
    kx, ky = (float(x) for x in mapping)
    if not (kx > 0 and ky > 0):
        raise InputError(f"textured spot {name!r} has a slide mapping ({kx:.4g}, {ky:.4g})", "blender lights",
                         "rebuild it with DISCO > Relight > Add projector")
    if abs(ky / kx - float(aspect)) > 1e-3 * float(aspect):
        raise InputError(f"textured spot {name!r} stretches its slide: ky / kx = {ky / kx:.4g}, the image's "
                         f"aspect is {float(aspect):.4g}", "blender lights",
                         "rebuild it with DISCO > Relight > Add projector")
    return float(np.degrees(2.0 * np.arctan(0.5 / kx)))


def projector_spot_size(fov_deg: float, aspect: float) -> float:
    """The smallest Blender ``spot_size`` (radians, full angle) whose cone covers a slide's frustum:
    twice the angle of its corner, ``atan(tan(fov/2) sqrt(1 + 1/aspect^2))``."""
    t = np.tan(np.radians(0.5 * float(fov_deg)))
    return float(2.0 * np.arctan(t * np.sqrt(1.0 + 1.0 / float(aspect) ** 2)))


def _pose(bl: BlenderLight, frame: TurntableFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position (mm), unit axis (local -Z) and unit up (local +Y) in the turntable frame."""
    M = frame.object_to_mm(bl.matrix_world)
    A = M[:3, :3]
    s = np.linalg.norm(A, axis=0)
    if np.any(s < 1e-12) or not np.all(np.isfinite(M)):
        raise InputError(f"light {bl.name!r} has a zero or invalid scale", "blender lights", "give it scale 1")
    if bl.kind == "SPOT" and np.ptp(s) > BLENDER_UNIFORM_SCALE_TOL * s.max():
        raise InputError(f"spot light {bl.name!r} is scaled non-uniformly ({np.round(s / s.max(), 4).tolist()})",
                         "blender lights", "apply or reset its scale (Cycles would make the cone elliptic)")
    R = A / s
    return M[:3, 3].copy(), -R[:, 2], R[:, 1]


def _colour(bl: BlenderLight) -> np.ndarray:
    c = np.asarray(bl.color, np.float64).reshape(3) * float(bl.energy)
    if not np.all(np.isfinite(c)) or np.any(c < 0):
        raise InputError(f"light {bl.name!r} has colour x power {c.tolist()}", "blender lights",
                         "use a non-negative colour and power")
    return c


def light_spec(bl: BlenderLight, frame: TurntableFrame) -> LightSpec:
    """The disco light of a Blender light (module docstring), in ``frame``'s millimetres.

    Raises :class:`InputError` for an unsupported type, a non-uniformly scaled spot, or a textured spot
    whose cone cuts its slide, whose blend is not 0 or whose slide is stretched."""
    if bl.kind not in BLENDER_TYPES:
        raise InputError(f"light {bl.name!r} is a {str(bl.kind).lower()} light", "blender lights",
                         "disco relights with point, spot (plain or textured), sun and area lights")
    pos, axis, up = _pose(bl, frame)
    c = _colour(bl)
    k = float(frame.mm_per_unit)
    if bl.kind == "SUN":
        return LightSpec(bl.name, "directional", c * MW_PER_W / (k * k), direction=axis,
                         angle_deg=float(np.degrees(max(float(bl.angle), 0.0))))
    if bl.kind == "AREA":
        return _area_spec(bl, frame, pos, axis, up, c)
    intensity = c * MW_PER_W / (4.0 * np.pi)
    radius = max(float(bl.radius), 0.0) * _scale(bl, frame)
    if bl.kind == "POINT":
        return LightSpec(bl.name, "point", intensity, position=pos, radius_mm=radius)
    target = pos + axis * k  # one Blender unit along the axis
    if bl.slide is None:
        return LightSpec(bl.name, "spot", intensity, position=pos, target=target, radius_mm=radius,
                         cone_deg=float(np.degrees(0.5 * float(bl.spot_size))), blend=float(bl.spot_blend))
    if radius > 0:
        raise InputError(f"textured spot {bl.name!r} has Radius {bl.radius:g}", "blender lights",
                         "set its Radius to 0 (a projector is a point light behind its slide)")
    slide = np.asarray(bl.slide, np.float64)
    if slide.ndim != 3 or slide.shape[2] != 3 or min(slide.shape[:2]) < 1:
        raise InputError(f"slide of textured spot {bl.name!r} has shape {slide.shape}", "blender lights",
                         "use an RGB image")
    H, W = slide.shape[:2]
    if bl.slide_mapping is None:
        raise InputError(f"textured spot {bl.name!r} has no slide mapping", "blender lights",
                         "rebuild it with DISCO > Relight > Add projector")
    fov = fov_from_mapping(bl.slide_mapping, W / H, bl.name)
    need = projector_spot_size(fov, W / H)
    if float(bl.spot_size) < need * (1.0 - 1e-4):
        raise InputError(f"textured spot {bl.name!r}: its cone ({np.degrees(bl.spot_size):.2f} deg) cuts the "
                         f"slide's frustum ({np.degrees(need):.2f} deg)", "blender lights",
                         f"set Spot Size to at least {np.degrees(need) * BLENDER_PROJECTOR_CONE_MARGIN:.2f} deg")
    if float(bl.spot_blend) > 0.0:
        raise InputError(f"textured spot {bl.name!r} has Blend {bl.spot_blend:g}", "blender lights",
                         "set its Blend to 0 (the slide alone shapes a projector's light)")
    spec = LightSpec(bl.name, "projector", intensity, position=pos, target=target, up=up, fov_deg=fov,
                     texture=BLENDER_SLIDE_PREFIX + bl.name)
    spec._cache["slide"] = np.where(np.isfinite(slide) & (slide > 0), slide, 0.0)[::-1].copy()
    return spec


def _basis(axis: np.ndarray, up: np.ndarray | None) -> np.ndarray:
    """``(3, 3)`` columns (right, up, -axis): a light's local axes in the turntable frame."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    u = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, float)
    if np.linalg.norm(np.cross(a, u / max(np.linalg.norm(u), 1e-300))) < 1e-6:
        u = np.array([0.0, 1.0, 0.0])
    right = np.cross(a, u)
    right /= np.linalg.norm(right)
    return np.stack([right, np.cross(right, a), -a], axis=1)


def _scale(bl: BlenderLight, frame: TurntableFrame) -> float:
    """Millimetres per Blender unit of the light's own (uniform) scale: its radius is scaled with it."""
    A = frame.object_to_mm(bl.matrix_world)[:3, :3]
    return float(np.linalg.norm(A, axis=0).mean())


def _area_spec(bl: BlenderLight, frame: TurntableFrame, pos, axis, up, c) -> LightSpec:
    """An area light (module docstring): Cycles' area light of power ``P`` is a Lambertian emitter of
    radiance ``P / (pi A)``, i.e. intensity ``P / pi`` along its normal; its size scales with the object."""
    if abs(float(bl.spread) - np.pi) > 1e-4:
        raise InputError(f"area light {bl.name!r} has Spread {np.degrees(bl.spread):.1f} deg", "blender lights",
                         "set Spread to 180 deg (disco's area lights are Lambertian)")
    A = frame.object_to_mm(bl.matrix_world)[:3, :3]
    sx, sy = np.linalg.norm(A, axis=0)[:2]
    shape = str(bl.shape).upper()
    if shape not in ("SQUARE", "RECTANGLE", "DISK", "ELLIPSE"):
        raise InputError(f"area light {bl.name!r} has shape {bl.shape!r}", "blender lights",
                         "use Square, Rectangle, Disk or Ellipse")
    size_y = float(bl.size_y) if shape in ("RECTANGLE", "ELLIPSE") else float(bl.size)
    if not (float(bl.size) > 0 and size_y > 0):
        raise InputError(f"area light {bl.name!r} has size {bl.size:g} x {size_y:g}", "blender lights",
                         "give it a size > 0")
    return LightSpec(bl.name, "area", c * MW_PER_W / np.pi, position=pos, direction=axis, up=up,
                     shape="disk" if shape in ("DISK", "ELLIPSE") else "rectangle",
                     size_mm=float(bl.size) * float(sx), size_y_mm=size_y * float(sy))


def _split(c: np.ndarray) -> tuple[np.ndarray, float]:
    """``(colour with max 1, scale)`` of a non-negative RGB value."""
    m = float(np.max(c))
    return (c / m, m) if m > 0 else (np.ones(3), 0.0)


def blender_light(spec: LightSpec, frame: TurntableFrame) -> BlenderLight:
    """Inverse of :func:`light_spec`: the Blender light showing ``spec`` (a projector's slide in
    Blender's row order, its cone :data:`BLENDER_PROJECTOR_CONE_MARGIN` times the frustum's)."""
    if spec.type == "environment":
        raise InputError(f"light {spec.name!r} is an environment light: its Blender counterpart is the world, "
                         "which disco does not export yet", "blender lights",
                         "set the Blender world by hand, or relight with point, spot, sun or projector lights")
    k = float(frame.mm_per_unit)
    c = np.asarray(spec.color, float)
    if spec.type == "directional":
        colour, s = _split(c)
        R = _basis(spec.direction, None)
        return BlenderLight(spec.name, "SUN", _placement(frame, R, np.zeros(3)), colour, s * k * k / MW_PER_W,
                            angle=float(np.radians(spec.angle_deg)))
    colour, s = _split(c)
    pos = np.asarray(spec.position, float)
    if spec.type == "area":
        shape = {"rectangle": "RECTANGLE", "disk": "ELLIPSE"}[spec.shape]
        return BlenderLight(spec.name, "AREA", _placement(frame, _basis(spec.direction, spec.up), pos), colour,
                            s * np.pi / MW_PER_W, shape=shape, size=float(spec.size_mm) / k,
                            size_y=float(spec.size_y_mm) / k)
    energy = s * 4.0 * np.pi / MW_PER_W
    radius = float(spec.radius_mm) / k if spec.type in ("point", "spot") else 0.0
    if spec.type == "point":
        return BlenderLight(spec.name, "POINT", _placement(frame, np.eye(3), pos), colour, energy, radius=radius)
    axis = np.asarray(spec.target, float) - pos
    if spec.type == "spot":
        return BlenderLight(spec.name, "SPOT", _placement(frame, _basis(axis, None), pos), colour, energy,
                            float(np.radians(2.0 * spec.cone_deg)), float(spec.blend), radius=radius)
    if spec.type != "projector":
        raise InputError(f"light {spec.name!r} has type {spec.type!r}", "blender lights")
    rows = projector_frame(spec)  # right, slide-up, axis
    R = np.stack([rows[0], rows[1], -rows[2]], axis=1)
    aspect = slide_aspect(spec)
    if spec.texture is not None:
        slide = load_slide(spec)
    else:  # a procedural slide as a picture: 256 texels across
        W = 256
        H = max(1, int(round(W / aspect)))
        u = (np.arange(W) + 0.5) / W * 2.0 - 1.0
        v = (1.0 - (np.arange(H) + 0.5) / H * 2.0) / aspect
        uu, vv = np.meshgrid(u, v)
        slide = slide_value(spec, np.stack([uu.ravel(), vv.ravel()], 1)).reshape(H, W, 3)
        aspect = W / H
    size = projector_spot_size(spec.fov_deg, aspect) * BLENDER_PROJECTOR_CONE_MARGIN
    return BlenderLight(spec.name, "SPOT", _placement(frame, R, pos), colour, energy, float(min(size, np.pi)), 0.0,
                        np.asarray(slide, np.float64)[::-1].copy(), slide_mapping(spec.fov_deg, aspect))


def _placement(frame: TurntableFrame, R: np.ndarray, pos_mm: np.ndarray) -> np.ndarray:
    """``matrix_world`` (unit scale) of an object with local axes ``R`` (columns, turntable frame) at
    ``pos_mm``."""
    k = float(frame.mm_per_unit)
    local_to_mm = np.eye(4)
    local_to_mm[:3, :3] = np.asarray(R, float) * k  # one Blender unit along each local axis
    local_to_mm[:3, 3] = pos_mm
    return frame.object_from_mm(local_to_mm)


def model_frame(matrix_world) -> TurntableFrame:
    """The frame of an imported model object: its local coordinates are the bundle's millimetres, so
    the frame is the object's placement with ``mm_per_unit`` = 1 / its (uniform) scale. Lights and
    cameras converted with it land in the model's own coordinates wherever the object was moved.
    Raises :class:`InputError` for a non-uniform scale."""
    m = np.asarray(matrix_world, np.float64)
    s = np.linalg.norm(m[:3, :3], axis=0)
    if np.any(s < 1e-12) or np.ptp(s) > BLENDER_UNIFORM_SCALE_TOL * s.max():
        raise InputError(f"the model object is scaled non-uniformly ({np.round(s, 6).tolist()})", "blender lights",
                         "give it a uniform scale (the import sets one from the unit)")
    return TurntableFrame(m, float(1.0 / s.mean()))


__all__ = ["BlenderLight", "BLENDER_TYPES", "light_spec", "blender_light", "radiance_scale", "slide_mapping",
           "fov_from_mapping", "projector_spot_size", "model_frame", "MW_PER_W", "BLENDER_SLIDE_PREFIX",
           "BlenderWorld", "world_light", "BLENDER_WORLD_PREFIX"]
