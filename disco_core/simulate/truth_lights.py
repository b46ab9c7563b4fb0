"""The ground truth's own light integration (paper §3 Eq. 1): irradiance with shadows and the light
entering the surface, ``∫ L(x, w) F_t(eta, w) <N . w> dw``, for every light type of
:mod:`disco_core.specs`.

The diffusion truth (:mod:`.truth_render`, :mod:`.truth_near`) shares what a light *emits* with the
model's renderer (the definitions in :mod:`disco_core.specs`) but not how it is integrated: this
module is written apart from :mod:`disco_core.render.lights` and imports nothing of
``disco_core.render`` (DESIGN.md "Ground truth and honesty"), so a shadow, cosine or Fresnel bug in
either shows up as a disagreement (``tests/core/test_truth_lights.py`` compares the two for every
light type on the demo cow and on a sphere).

- **Shadows.** A ray starts at the point lifted :data:`~disco_core.constants.TRUTH_SHADOW_OFFSET_MM`
  along its normal and goes towards the light. For a positioned light (point, spot, projector) it
  is blocked when the object's first hit (:func:`~disco_core.geometry.raycast.first_hits`) lies
  closer than the light; for a light at infinity (directional, environment) whenever it hits the
  object (:func:`~disco_core.geometry.raycast.any_hit`).
- **One direction** (point, spot, projector, directional): ``E = I s(x) <N . w>_+ / d^2`` with the
  spot falloff or slide value ``s`` (``E = irradiance <N . w>_+`` for a directional light); the
  entering light is ``E F_t(<N . w>)``.
- **Environment.** Each point integrates over the hemisphere of its own normal, in its tangent
  frame, with a product rule of :data:`~disco_core.constants.TRUTH_ENV_GRID` (rings x angles)
  directions: rings at the Gauss-Legendre nodes of ``cos theta`` on [0, 1] with the weights of the
  cosine-weighted measure ``2 cos theta d(cos theta)``, angles uniform and turned by the golden
  ratio from ring to ring. So ``E = pi sum_k w_k L(w_k) V_k`` and the entering light
  ``pi sum_k w_k L(w_k) F_t(cos theta_k) V_k`` (``sum w_k = 1``): exact for an unshadowed uniform
  sky's irradiance (the furnace test), its entering light to ~1e-6 (the Fresnel factor is smooth
  in ``cos theta``) — and a different quadrature from the renderer's global Fibonacci set on purpose.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from ..constants import EPS_LENGTH_MM, TRUTH_ENV_GRID, TRUTH_SHADOW_OFFSET_MM
from ..errors import InputError
from ..geometry.mesh import Mesh
from ..geometry.raycast import any_hit, first_hits
from ..optics.fresnel import fresnel_transmittance
from ..specs.check import check_lights
from ..specs.emission import environment_radiance, spot_falloff
from ..specs.projector import projector_transmission

#: points x directions per Embree call of the environment integration
_ENV_BLOCK = 1_000_000


def ft(cos, eta: float, fresnel: bool) -> np.ndarray:
    """Fresnel transmittance of incidence cosines (0 where ``cos <= 0``); 1 where lit if not ``fresnel``."""
    cos = np.asarray(cos, float)
    if not fresnel:
        return (cos > 0).astype(float)
    return np.where(cos > 0, fresnel_transmittance(cos, eta), 0.0)


def tangent_basis(normals) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents ``(n, 3)`` each, orthogonal to the unit ``normals (n, 3)`` and to each other."""
    n = np.asarray(normals, float)
    a = np.where((np.abs(n[:, 2]) < 0.9)[:, None], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0])
    t1 = np.cross(n, a)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    return t1, np.cross(n, t1)


@lru_cache(maxsize=8)
def hemisphere_grid(n_rings: int, n_angles: int) -> tuple[np.ndarray, np.ndarray]:
    """The environment quadrature of a hemisphere in a local frame (z = the normal), read-only:
    ``(directions (K, 3) unit, weights (K,) summing to 1)`` with ``K = n_rings * n_angles`` such that
    ``∫_H f(w) cos(theta) dw ≈ pi * sum_k weights_k f(w_k)``; module docstring."""
    if n_rings < 1 or n_angles < 1:
        raise InputError(f"environment grid {n_rings} x {n_angles}", fix="use at least 1 ring and 1 angle")
    g, gw = np.polynomial.legendre.leggauss(int(n_rings))
    c = 0.5 * (g + 1.0)  # cos(theta) of each ring, Gauss-Legendre on [0, 1]
    ring_w = c * gw  # the measure 2 c dc (half of gw on [0, 1], times 2 c)
    phase = np.mod(np.arange(n_rings) * 0.6180339887498949, 1.0)
    phi = 2.0 * np.pi * (np.arange(n_angles)[None, :] + phase[:, None]) / n_angles  # (n_r, n_a)
    s = np.sqrt(1.0 - c * c)[:, None]
    d = np.stack([s * np.cos(phi), s * np.sin(phi), np.broadcast_to(c[:, None], phi.shape)], axis=2).reshape(-1, 3)
    w = np.repeat(ring_w / ring_w.sum() / n_angles, n_angles)
    d.setflags(write=False)
    w.setflags(write=False)
    return d, w


def _one_direction(mesh: Mesh, p: np.ndarray, n: np.ndarray, light) -> tuple[np.ndarray, np.ndarray]:
    """``(E (n, 3), cos (n,))`` of a point, spot, projector or directional light, shadowed."""
    color = np.asarray(light.color, float)
    lift = p + n * TRUTH_SHADOW_OFFSET_MM
    if light.type == "directional":
        towards = -np.asarray(light.direction, float) / np.linalg.norm(light.direction)
        cos = np.maximum(n @ towards, 0.0)
        lit = np.flatnonzero(cos > 0)
        cos[lit[any_hit(mesh, lift[lit], np.broadcast_to(towards, (len(lit), 3)))]] = 0.0
        return np.outer(cos, color), cos
    pos = np.asarray(light.position, float)
    v = pos - p
    d2 = np.maximum(np.einsum("ij,ij->i", v, v), EPS_LENGTH_MM ** 2)
    w = v / np.sqrt(d2)[:, None]
    cos = np.minimum(np.maximum(np.einsum("ij,ij->i", n, w), 0.0), 1.0)
    if light.type == "spot":
        s = np.repeat(spot_falloff(light, -w)[:, None], 3, axis=1)
    elif light.type == "projector":
        s = projector_transmission(light, p)
    else:
        s = np.ones((len(p), 3))
    lit = np.flatnonzero((cos > 0) & (s.max(axis=1) > 0))
    if len(lit):
        to = pos - lift[lit]
        reach = np.linalg.norm(to, axis=1)
        hit, _, hp, _ = first_hits(mesh, lift[lit], to / np.maximum(reach, EPS_LENGTH_MM)[:, None])
        blocked = hit & (np.linalg.norm(hp - lift[lit], axis=1) < reach)
        cos[lit[blocked]] = 0.0
    return s * (cos / d2)[:, None] * color[None, :], cos


def _environments(mesh: Mesh, p: np.ndarray, n: np.ndarray, lights: list, eta: float, fresnel: bool,
                  grid: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """``(E (m, n, 3), entering (m, n, 3))`` of ``m`` environment lights (module docstring); each
    point's shadow rays are cast once for all of them."""
    local, weight = hemisphere_grid(int(grid[0]), int(grid[1]))  # (K, 3), (K,)
    K = len(local)
    w_e = np.pi * weight  # (K,) cosine-weighted solid angle of each direction
    w_in = w_e * ft(local[:, 2], eta, fresnel)  # ... times its Fresnel factor
    E = np.zeros((len(lights), len(p), 3))
    e_in = np.zeros_like(E)
    step = max(1, _ENV_BLOCK // K)
    for a0 in range(0, len(p), step):  # blocks of points, vectorised over points x directions
        pb, nb = p[a0:a0 + step], n[a0:a0 + step]
        t1, t2 = tangent_basis(nb)
        dirs = (local[None, :, 0:1] * t1[:, None, :] + local[None, :, 1:2] * t2[:, None, :]
                + local[None, :, 2:3] * nb[:, None, :]).reshape(-1, 3)
        lift = np.repeat(pb + nb * TRUTH_SHADOW_OFFSET_MM, K, axis=0)
        seen = (~any_hit(mesh, lift, dirs)).reshape(len(pb), K)
        for j, light in enumerate(lights):  # few lights; the radiance of each direction
            L = environment_radiance(light, dirs).reshape(len(pb), K, 3) * seen[:, :, None]
            E[j, a0:a0 + step] = np.einsum("bkc,k->bc", L, w_e)
            e_in[j, a0:a0 + step] = np.einsum("bkc,k->bc", L, w_in)
    return E, e_in


def truth_irradiance_and_entering(mesh: Mesh, points, normals, lights, eta: float, fresnel: bool = True,
                                  env_grid: tuple[int, int] = TRUTH_ENV_GRID) -> tuple[np.ndarray, np.ndarray]:
    """``(E, entering)``, each ``(n_lights, n, 3) float64`` mW/mm^2, at surface ``points (n, 3)`` with
    unit ``normals (n, 3)``: the irradiance and the light entering the surface (Fresnel factor of
    ``eta``; 1 where lit with ``fresnel=False``), self-shadowed. ``env_grid``: (rings, angles) of an
    environment's hemisphere. Raises ``InputError`` for a bad light (e.g. one inside the object)."""
    p = np.asarray(points, float).reshape(-1, 3)
    n = np.asarray(normals, float).reshape(-1, 3)
    if n.shape != p.shape:
        raise InputError(f"normals have shape {n.shape}, points {p.shape}", fix="give one normal per point")
    lights = check_lights(mesh, lights)
    E = np.zeros((len(lights), len(p), 3))
    e_in = np.zeros_like(E)
    on = [i for i, light in enumerate(lights) if len(p) and np.any(np.asarray(light.color, float) > 0)]
    for i in (i for i in on if lights[i].type != "environment"):  # few lights, vectorised over points
        E[i], cos = _one_direction(mesh, p, n, lights[i])
        e_in[i] = E[i] * ft(cos, float(eta), fresnel)[:, None]
    env = [i for i in on if lights[i].type == "environment"]
    if env:  # shadow rays shared by all environments
        E[env], e_in[env] = _environments(mesh, p, n, [lights[i] for i in env], float(eta), fresnel, env_grid)
    return E, e_in


def truth_entering(mesh: Mesh, points, normals, lights, eta: float, fresnel: bool = True,
                   env_grid: tuple[int, int] = TRUTH_ENV_GRID) -> np.ndarray:
    """``(n_lights, n, 3)`` the light entering the surface; see :func:`truth_irradiance_and_entering`."""
    return truth_irradiance_and_entering(mesh, points, normals, lights, eta, fresnel, env_grid)[1]


def truth_irradiance(mesh: Mesh, points, normals, lights, env_grid: tuple[int, int] = TRUTH_ENV_GRID) -> np.ndarray:
    """``(n_lights, n, 3)`` irradiance (mW/mm^2) with shadows; see :func:`truth_irradiance_and_entering`."""
    return truth_irradiance_and_entering(mesh, points, normals, lights, 1.0, False, env_grid)[0]


__all__ = ["ft", "tangent_basis", "hemisphere_grid", "truth_irradiance_and_entering", "truth_entering",
           "truth_irradiance"]
