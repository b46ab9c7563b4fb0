"""What each light emits, per colour channel, for the Monte Carlo engine (paper §8: the lights a model
is relit with). The definitions are the neutral ones of :mod:`disco_core.specs` (a spot's cone, a
slide projector's slide, an environment's lobe), shared with the renderer as *specifications*; how the
light is integrated (sampled, connected through the boundary) is this package's own code.

- ``point``: intensity ``I`` (mW/sr per channel) in every direction;
- ``spot``: ``I`` times :func:`disco_core.specs.spot_falloff` (Blender's smoothstep cone);
- ``projector``: ``I`` times the slide's value seen along the direction
  (:func:`disco_core.specs.projector_transmission`), 0 outside the frustum;
- ``directional``: irradiance ``E`` (mW/mm^2 per channel) on a surface facing it;
- ``environment``: radiance arriving *from* direction ``w``,
  ``L(w) = radiance * exp(kappa (w . d - 1))`` (:func:`disco_core.specs.environment_radiance`).

Shapes: directions ``(n, 3)`` unit; results ``(n,)`` for one channel.
"""
from __future__ import annotations

import numpy as np

from ...errors import InputError
from ...specs import environment_radiance as _env_rgb
from ...specs import projector_transmission, spot_falloff
from ...specs.lights import POSITIONED_TYPES

POSITIONED = POSITIONED_TYPES


def color(light, channel: int) -> float:
    """The light's intensity, irradiance or radiance in ``channel``."""
    return float(np.asarray(light.color, float).reshape(-1)[channel])


def intensity(light, dirs: np.ndarray, channel: int) -> np.ndarray:
    """``(n,)`` radiant intensity (mW/sr) of a point, spot or projector light along unit ``dirs (n, 3)``
    pointing away from it."""
    I = color(light, channel)
    if light.type == "point":
        return np.full(len(dirs), I)
    if light.type == "spot":
        return I * spot_falloff(light, dirs)
    if light.type == "projector":
        if len(dirs) == 0:
            return np.zeros(0)
        return I * projector_transmission(light, np.asarray(light.position, float) + dirs)[:, channel]
    raise InputError(f"light {light.name!r} of type {light.type!r} has no position", fix="use point/spot/projector")


def environment_radiance(light, w: np.ndarray, channel: int) -> np.ndarray:
    """``(n,)`` radiance (mW mm^-2 sr^-1) of an environment light arriving from unit directions ``w``."""
    if len(w) == 0:
        return np.zeros(0)
    return _env_rgb(light, w)[:, channel]


__all__ = ["POSITIONED", "color", "intensity", "environment_radiance"]
