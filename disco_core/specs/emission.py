"""What a light emits per direction (paper §3 Eq. 1: the incident radiance ``L(x_i, w_i)``): a spot
light's cone and an environment's sky. Definitions only; integrating them over a surface, with
shadows, belongs to each renderer.

- :func:`spot_falloff` follows Blender/Cycles, so a Blender spot relights like a disco spot: with
  ``c = cos`` of the angle to the spot axis and ``c0 = cos(cone_deg)`` (``cone_deg`` is the *half*
  angle), ``falloff = smoothstep((c - c0) / ((1 - c0) blend))`` — zero outside the cone, one inside
  its inner ``1 - blend`` part (in cosine), a hard edge for ``blend = 0``.
- :func:`environment_radiance`: ``L(w) = radiance * exp(kappa (w . d - 1))`` for unit directions
  ``w`` from the surface towards the sky, ``d`` the lobe direction and ``kappa`` the lobe
  sharpness (0: uniform). The lobe is a von Mises-Fisher shape: its peak is ``radiance`` (at
  ``w = d``), it falls to ``radiance * exp(-2 kappa)`` opposite, and for large kappa it is about
  ``1 / sqrt(kappa)`` radians wide; its integral over the sphere is
  ``radiance * 2 pi (1 - exp(-2 kappa)) / kappa`` (``4 pi radiance`` for kappa = 0). An image sky
  (``image``) is ``strength * radiance * img(Rz w)`` (:mod:`.environment_map`);
  :func:`environment_cells` gives either as one directional light per cell of a direction set.
- :func:`beam_profile`: a collimated Gaussian beam's power per unit cross-section area (mm^-2, per mW),
  ``G(r) = 2 / (pi w^2) exp(-2 r^2 / w^2) / (1 - exp(-2 T^2))`` for ``r <= T w`` and 0 beyond, ``w`` the
  1/e^2 radius, ``r`` the distance to the axis and ``T`` = :data:`~disco_core.constants.BEAM_TRUNCATION_RADII`
  (3: the cut tail holds e^-18 of the power; the factor keeps the integral exactly 1). A surface tilted by
  theta against the beam receives ``P G(r) cos(theta)``. ``w = 0`` is an infinitely thin ray: its
  irradiance is a delta, ``G`` is 0 everywhere (renderers integrate it over the cross-section instead).
"""
from __future__ import annotations

import numpy as np

from ..constants import BEAM_TRUNCATION_RADII
from ..dtypes import as_float_array
from ..errors import InputError
from .lights import LightSpec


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


def environment_radiance(light: LightSpec, directions) -> np.ndarray:
    """``(n, 3) float64`` radiance (mW mm^-2 sr^-1) of an environment light arriving from unit
    ``directions (n, 3)`` (from the surface towards the sky); module docstring for the formula, and
    :mod:`.environment_map` for an image sky (bilinear lookup)."""
    if light.type != "environment":
        raise InputError(f"light {light.name!r} is a {light.type} light, not an environment",
                         fix="call environment_radiance only for type = 'environment'")
    w = as_float_array(directions, shape=(None, 3), name="directions")
    color = np.asarray(light.color, float).reshape(1, 3)
    if light.image is not None:
        from .environment_map import image_radiance

        return image_radiance(environment_image(light), w, light.rotation_deg) * (color * float(light.strength))
    kappa = float(light.lobe_sharpness)
    if kappa <= 0.0:
        return np.repeat(color, len(w), axis=0)
    d = np.asarray(light.lobe_direction, float)
    d = d / np.linalg.norm(d)
    return np.exp(kappa * (np.clip(w @ d, -1.0, 1.0) - 1.0))[:, None] * color


def environment_image(light: LightSpec) -> np.ndarray:
    """The ``(H, W, 3) float32`` image of an image environment, read once and cached on the LightSpec."""
    if "env_image" not in light._cache:
        from .environment_map import load_environment_image

        light._cache["env_image"] = load_environment_image(light.image, light.name)
    return light._cache["env_image"]


def environment_cells(light: LightSpec, directions) -> tuple[np.ndarray, np.ndarray]:
    """An environment as directional lights, one per Voronoi cell of unit ``directions (K, 3)`` (an
    equal-area set): ``(power (K, 3) float64 mW/mm^2, direction (K, 3) float64 unit)``, the radiance
    integrated over each cell and where it comes from. A lobe sky: ``L(w_k) 4 pi / K`` at ``w_k``; an
    image sky: every pixel's radiance times its solid angle summed into its cell, at the cell's
    brightness-weighted mean direction (:func:`~.environment_map.cell_integrals`; the total is exact)."""
    dirs = as_float_array(directions, shape=(None, 3), name="directions")
    if light.image is None:
        return environment_radiance(light, dirs) * (4.0 * np.pi / len(dirs)), dirs
    key = ("env_cells", hash(np.ascontiguousarray(dirs).tobytes()), float(light.rotation_deg))
    if key not in light._cache:
        from .environment_map import cell_integrals

        power, cen = cell_integrals(environment_image(light), dirs, light.rotation_deg)
        light._cache[key] = (power, cen)
    power, cen = light._cache[key]
    return power * (np.asarray(light.color, float).reshape(1, 3) * float(light.strength)), cen


def beam_axis(light: LightSpec) -> tuple[np.ndarray, np.ndarray]:
    """``(origin (3,), unit direction (3,))`` of a beam light."""
    if light.type != "beam":
        raise InputError(f"light {light.name!r} is a {light.type} light, not a beam",
                         fix="call beam_axis only for type = 'beam'")
    d = np.asarray(light.direction, float)
    return np.asarray(light.position, float), d / np.linalg.norm(d)


def beam_profile(light: LightSpec, r2) -> np.ndarray:
    """``(n,) float64`` mm^-2: the beam's normalised cross-section profile ``G`` at squared distances
    ``r2 (n,)`` (mm^2) from its axis (module docstring); 0 beyond the cut and for a zero radius."""
    r2 = np.asarray(r2, float)
    w = float(light.radius_mm)
    if w <= 0.0:
        return np.zeros(r2.shape)
    t2 = BEAM_TRUNCATION_RADII ** 2
    norm = 2.0 / (np.pi * w * w) / -np.expm1(-2.0 * t2)
    x = r2 / (w * w)
    return np.where(x <= t2, norm * np.exp(-2.0 * np.minimum(x, t2)), 0.0)


__all__ = ["smoothstep", "spot_falloff", "environment_radiance", "environment_image", "environment_cells",
           "beam_axis", "beam_profile"]
