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
  ``radiance * 2 pi (1 - exp(-2 kappa)) / kappa`` (``4 pi radiance`` for kappa = 0).
"""
from __future__ import annotations

import numpy as np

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
    ``directions (n, 3)`` (from the surface towards the sky); module docstring for the formula."""
    if light.type != "environment":
        raise InputError(f"light {light.name!r} is a {light.type} light, not an environment",
                         fix="call environment_radiance only for type = 'environment'")
    w = as_float_array(directions, shape=(None, 3), name="directions")
    color = np.asarray(light.color, float).reshape(1, 3)
    kappa = float(light.lobe_sharpness)
    if kappa <= 0.0:
        return np.repeat(color, len(w), axis=0)
    d = np.asarray(light.lobe_direction, float)
    d = d / np.linalg.norm(d)
    return np.exp(kappa * (np.clip(w @ d, -1.0, 1.0) - 1.0))[:, None] * color


__all__ = ["smoothstep", "spot_falloff", "environment_radiance"]
