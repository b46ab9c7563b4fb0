"""The model renderer's light integration: irradiance with shadows and the light entering the surface
(paper §3, Eq. 1; §8).

Eq. 1 needs, at every surface point ``x_i``, the light that *enters* it,
``∫ L(x_i, w) F_t(eta, w) <N_i . w> dw``. What each light emits is defined in :mod:`disco_core.specs`
(types, keys, units, a spot's cone, a projector's slide, an environment's sky); this module
integrates it for the model (the ground truth has its own integration,
:mod:`disco_core.simulate.truth_lights`, so that a bug here cannot cancel in a comparison).

- **point, spot, projector, directional**: one direction of incidence per light and point, so the
  irradiance is a closed form (``E = I cos / d^2`` times the spot falloff or the slide's value;
  ``E = irradiance * cos`` for a directional light) and the entering light is ``E * F_t(cos)``.
- **environment**: a fixed set of :data:`~disco_core.constants.ENV_DIRECTIONS` directions
  ``w_k`` on a Fibonacci sphere, each a directional light of solid angle ``4 pi / K`` and radiance
  :func:`~disco_core.specs.emission.environment_radiance`: ``E = sum_k L(w_k) <N . w_k>_+ V_k 4 pi / K``
  and the entering light ``sum_k L(w_k) <N . w_k>_+ F_t(<N . w_k>) V_k 4 pi / K``, with ``V_k``
  the self-shadowing (a ray from the point along ``w_k`` that hits the object). Vectorised over
  points x directions, one Embree call per block of :data:`~disco_core.constants.ENV_RAY_BLOCK`
  pairs. An environment has no single incidence cosine: use :func:`entering_light` (not
  ``E * F_t(cos)``) wherever the Fresnel factor matters.

Shadows are cast by the object itself (:mod:`disco_core.geometry.raycast`); there are no other
occluders. Lights are validated first (:func:`disco_core.specs.check.check_lights`: a point, spot
or projector light inside a closed object is rejected).
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from ..constants import ENV_DIRECTIONS, ENV_RAY_BLOCK, EPS_LENGTH_MM, RAY_OFFSET_MM
from ..dtypes import as_float_array
from ..errors import InputError
from ..geometry.mesh import Mesh
from ..geometry.raycast import any_hit, unoccluded_along, unoccluded_towards
from ..optics.fresnel import fresnel_transmittance
from ..specs.check import check_lights
from ..specs.emission import environment_radiance, spot_falloff
from ..specs.lights import LightSpec
from ..specs.projector import projector_transmission


def transmittance(cos, eta: float, fresnel: bool = True) -> np.ndarray:
    """``Ft(cos, eta)`` of the input's shape, or ones when ``fresnel`` is False. Zero where cos <= 0."""
    cos = np.asarray(cos, dtype=np.float64)
    if not fresnel:
        return (cos > 0).astype(np.float64)
    return np.where(cos > 0, fresnel_transmittance(cos, eta), 0.0)


@lru_cache(maxsize=8)
def fibonacci_directions(n: int) -> np.ndarray:
    """``(n, 3) float64`` unit directions of the Fibonacci sphere (equal areas ``4 pi / n``, read-only):
    ``z_k = 1 - (2k + 1) / n``, azimuth ``k`` times the golden angle."""
    k = np.arange(int(n), dtype=np.float64)
    z = 1.0 - (2.0 * k + 1.0) / n
    r = np.sqrt(np.maximum(1.0 - z * z, 0.0))
    phi = k * np.pi * (3.0 - np.sqrt(5.0))
    d = np.column_stack([r * np.cos(phi), r * np.sin(phi), z])
    d.setflags(write=False)
    return d


def _single(mesh: Mesh, p: np.ndarray, n: np.ndarray, l: LightSpec) -> tuple[np.ndarray, np.ndarray]:
    """``(E (n, 3), cos (n,))`` of a light with one direction of incidence (point/spot/projector/directional)."""
    color = np.asarray(l.color, float)
    if l.type == "directional":
        d = np.asarray(l.direction, float)
        d = d / np.linalg.norm(d)
        c = np.clip(n @ -d, 0.0, 1.0)
        lit = c > 0
        if lit.any():
            lit[lit] = unoccluded_along(mesh, p[lit], n[lit], -d)
        c = np.where(lit, c, 0.0)
        return c[:, None] * color[None, :], c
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
    return (c / dist**2)[:, None] * fall * color[None, :], c


def _environments(mesh: Mesh, p: np.ndarray, n: np.ndarray, lights: list[LightSpec], eta: float | None,
                  fresnel: bool, n_dirs: int) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """``(E (m, n, 3), entering (m, n, 3) or None without eta, mean cosine (m, n))`` of ``m``
    environment lights (module docstring); the shadow rays are cast once for all of them. The mean
    cosine is irradiance-weighted, ``sum L c^2 V / sum L c V`` (channel mean of L; 0 where unlit)."""
    if int(n_dirs) < 1:
        raise InputError(f"env_directions = {n_dirs}", fix=f"use at least 1 direction (default {ENV_DIRECTIONS})")
    dirs = fibonacci_directions(int(n_dirs))
    L = np.stack([environment_radiance(l, dirs) for l in lights]) * (4.0 * np.pi / len(dirs))  # (m, K, 3)
    lum = L.mean(axis=2)  # (m, K)
    E = np.zeros((len(lights), len(p), 3))
    Ein = None if eta is None else np.zeros_like(E)
    num, den = np.zeros((len(lights), len(p))), np.zeros((len(lights), len(p)))
    step = max(1, int(ENV_RAY_BLOCK) // len(dirs))
    for a0 in range(0, len(p), step):  # blocks of points; all directions of a block in one Embree call
        sl = slice(a0, a0 + step)
        c = np.clip(n[sl] @ dirs.T, 0.0, 1.0)  # (b, K)
        i, k = np.nonzero(c > 0)
        if len(i):
            o = p[sl][i] + n[sl][i] * (RAY_OFFSET_MM * 10) + dirs[k] * RAY_OFFSET_MM
            blocked = any_hit(mesh, o, dirs[k])
            c[i[blocked], k[blocked]] = 0.0
        E[:, sl] = np.einsum("bk,mkc->mbc", c, L)
        num[:, sl], den[:, sl] = lum @ (c * c).T, lum @ c.T
        if Ein is not None:
            Ein[:, sl] = np.einsum("bk,mkc->mbc", c * transmittance(c, eta, fresnel), L)
    mean_cos = np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)
    return E, Ein, np.clip(mean_cos, 0.0, 1.0)


def _integrate(mesh: Mesh, points, normals, lights, eta: float | None, fresnel: bool, n_dirs: int):
    p = as_float_array(points, shape=(None, 3), name="points")
    n = as_float_array(normals, shape=(len(p), 3), name="normals")
    lights = check_lights(mesh, lights)
    E = np.zeros((len(lights), len(p), 3))
    Ein = None if eta is None else np.zeros((len(lights), len(p), 3))
    cos = np.zeros((len(lights), len(p)))
    on = [i for i, l in enumerate(lights) if np.any(np.asarray(l.color, float) > 0) and len(p)]
    env = [i for i in on if lights[i].type == "environment"]
    for i in on:  # loop over lights (few), vectorised over points
        if lights[i].type != "environment":
            E[i], cos[i] = _single(mesh, p, n, lights[i])
            if Ein is not None:
                Ein[i] = E[i] * transmittance(cos[i], eta, fresnel)[:, None]
    if env:  # all environments at once: one set of shadow rays
        E[env], e_in, cos[env] = _environments(mesh, p, n, [lights[i] for i in env], eta, fresnel, n_dirs)
        if Ein is not None:
            Ein[env] = e_in
    return E, Ein, cos


def irradiance_and_cosine(mesh: Mesh, points, normals, lights, env_directions: int = ENV_DIRECTIONS
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Irradiance and incidence cosines of each light at each surface point.

    ``points (n, 3)`` mm, ``normals (n, 3)`` unit outward, ``lights``: a LightSpec or a list.
    Returns ``(E (n_lights, n, 3) float64 mW/mm^2, cos (n_lights, n) float64 in [0, 1])``;
    ``cos`` is 0 where the point faces away from the light or is shadowed. For an environment light
    ``cos`` is the irradiance-weighted mean cosine of its directions: ``E * F_t(cos)`` is *not* its
    entering light (use :func:`entering_light`). ``env_directions``: directions of an environment.
    """
    E, _, cos = _integrate(mesh, points, normals, lights, None, True, env_directions)
    return E, cos


def irradiance_and_entering(mesh: Mesh, points, normals, lights, eta: float, fresnel: bool = True,
                            env_directions: int = ENV_DIRECTIONS) -> tuple[np.ndarray, np.ndarray]:
    """``(E, entering)``, both ``(n_lights, n, 3) float64`` mW/mm^2: the irradiance (as
    :func:`irradiance`) and the light entering the surface, ``E * F_t(cos, eta)`` for a light with one
    direction (exactly), summed over directions for an environment (module docstring). With
    ``fresnel=False`` the Fresnel factor is 1 where lit."""
    E, Ein, _ = _integrate(mesh, points, normals, lights, float(eta), fresnel, env_directions)
    return E, Ein


def entering_light(mesh: Mesh, points, normals, lights, eta: float, fresnel: bool = True,
                   env_directions: int = ENV_DIRECTIONS) -> np.ndarray:
    """``(n_lights, n, 3) float64`` mW/mm^2: the light entering the surface at each point,
    ``sum over directions of E_w F_t(eta, w)`` (see :func:`irradiance_and_entering`)."""
    return irradiance_and_entering(mesh, points, normals, lights, eta, fresnel, env_directions)[1]


def irradiance(mesh: Mesh, points, normals, lights, env_directions: int = ENV_DIRECTIONS) -> np.ndarray:
    """``(n_lights, n, 3) float64`` irradiance (mW/mm^2) with shadows; see :func:`irradiance_and_cosine`."""
    return irradiance_and_cosine(mesh, points, normals, lights, env_directions)[0]


__all__ = ["transmittance", "fibonacci_directions", "irradiance_and_cosine", "irradiance_and_entering",
           "entering_light", "irradiance"]
