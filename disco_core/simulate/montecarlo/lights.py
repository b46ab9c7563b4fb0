"""Light tracing from the lights (forward): ray samplers for :class:`~.sources.RaySource` (paper §8:
relighting under point, spot, slide-projector, directional and environment light).

Each sampler draws ``n`` rays aimed at the object's bounding sphere and weights them so that the sum
of the weights of all ``n_total`` rays is an unbiased estimate of the light's power towards the object:

- positioned lights (point, spot, projector): directions uniform in the cone from the light around the
  bounding sphere, ``w = I(dir) / pdf / n_total``;
- directional: origins uniform on the disk of the sphere's radius across the beam,
  ``w = E pi R^2 / n_total``;
- environment: directions from a mixture of the lobe's von Mises-Fisher density and the uniform sphere
  (defensive), origins on the disk across each direction, ``w = L(w) pi R^2 / pdf(w) / n_total``.

``occluders`` (objects with an ``intersect`` like :class:`~.boundary.MeshBoundary`) block light before
it reaches the object and scatter nothing: a ray whose occluder hit is nearer than its object hit
carries no power. Shadows of the object itself need nothing: light tracing has them for free.
"""
from __future__ import annotations

import numpy as np

from .emission import POSITIONED, color, environment_radiance, intensity
from .optics import onb, uniform_sphere

#: fraction of environment directions drawn from the lobe (the rest uniform: defensive sampling)
ENV_LOBE_FRACTION = 0.8


def bounding_sphere(boundary) -> tuple[np.ndarray, float]:
    v = boundary.vertices
    c = 0.5 * (v.min(0) + v.max(0))
    return c, float(np.linalg.norm(v - c, axis=1).max()) * 1.001 + 1e-3


def _cone(axis: np.ndarray, cos_max: float, n: int, rng) -> np.ndarray:
    xi = rng.random((2, n))
    c = 1.0 - xi[0] * (1.0 - cos_max)
    s = np.sqrt(np.maximum(1.0 - c * c, 0.0))
    phi = 2.0 * np.pi * xi[1]
    a = np.broadcast_to(axis, (n, 3))
    u, v = onb(a)
    return (s * np.cos(phi))[:, None] * u + (s * np.sin(phi))[:, None] * v + c[:, None] * a


def vmf_sample(d: np.ndarray, kappa: float, n: int, rng) -> np.ndarray:
    """``(n, 3)`` unit directions with density ``kappa / (2 pi (1 - e^{-2 kappa})) exp(kappa (w.d - 1))``."""
    xi = rng.random((2, n))
    c = 1.0 + np.log(xi[0] + (1.0 - xi[0]) * np.exp(-2.0 * kappa)) / kappa
    c = np.clip(c, -1.0, 1.0)
    s = np.sqrt(np.maximum(1.0 - c * c, 0.0))
    phi = 2.0 * np.pi * xi[1]
    a = np.broadcast_to(d, (n, 3))
    u, v = onb(a)
    return (s * np.cos(phi))[:, None] * u + (s * np.sin(phi))[:, None] * v + c[:, None] * a


def vmf_pdf(d: np.ndarray, kappa: float, w: np.ndarray) -> np.ndarray:
    return kappa / (2.0 * np.pi * (-np.expm1(-2.0 * kappa))) * np.exp(kappa * (w @ d - 1.0))


def _blocked(occluders, o, d, t_obj) -> np.ndarray:
    blocked = np.zeros(len(o), bool)
    for occ in occluders:
        h = occ.intersect(o, d)
        blocked |= h.hit & (h.t < t_obj)
    return blocked


def light_sampler(light, channel: int, boundary, n_total: int, occluders=(), src: int = 0):
    """A sampler ``(n, rng) -> (origins, directions, weights mW, src)`` of ``light``'s rays towards the
    object in ``channel`` (see the module docstring)."""
    C, R = bounding_sphere(boundary)
    n_total = int(n_total)

    def finish(o, d, w):
        if occluders:
            t_obj = boundary.intersect(o, d).t
            w = np.where(_blocked(occluders, o, d, t_obj), 0.0, w)
        return o, d, w, np.full(len(o), src, np.int64)

    if light.type in POSITIONED:
        P = np.asarray(light.position, float)
        dist = float(np.linalg.norm(C - P))
        axis = (C - P) / dist
        cos_max = np.sqrt(max(0.0, 1.0 - (R / dist) ** 2)) if dist > R else -1.0
        solid = 2.0 * np.pi * (1.0 - cos_max)

        def sample(n, rng):
            d = _cone(axis, cos_max, n, rng)
            w = intensity(light, d, channel) * solid / n_total
            return finish(np.broadcast_to(P, (n, 3)).copy(), d, w)

        return sample
    if light.type == "directional":
        ell = np.asarray(light.direction, float)
        ell = ell / np.linalg.norm(ell)
        E = color(light, channel)
        u, v = onb(ell[None])

        def sample(n, rng):
            r = R * np.sqrt(rng.random(n))
            phi = 2.0 * np.pi * rng.random(n)
            o = C - (R + 1.0) * ell + (r * np.cos(phi))[:, None] * u + (r * np.sin(phi))[:, None] * v
            return finish(o, np.broadcast_to(ell, (n, 3)).copy(), np.full(n, E * np.pi * R * R / n_total))

        return sample
    if light.type == "environment":
        lobe = getattr(light, "lobe_direction", None)
        kappa = float(getattr(light, "lobe_sharpness", 0.0) or 0.0)
        d0 = None if lobe is None or kappa <= 0 else np.asarray(lobe, float) / np.linalg.norm(lobe)

        def sample(n, rng):
            if d0 is None:
                w_dir = uniform_sphere(n, rng)
                pdf = np.full(n, 1.0 / (4.0 * np.pi))
            else:
                pick = rng.random(n) < ENV_LOBE_FRACTION
                w_dir = np.where(pick[:, None], vmf_sample(d0, kappa, n, rng), uniform_sphere(n, rng))
                pdf = ENV_LOBE_FRACTION * vmf_pdf(d0, kappa, w_dir) + (1 - ENV_LOBE_FRACTION) / (4.0 * np.pi)
            u, v = onb(w_dir)
            r = R * np.sqrt(rng.random(n))
            phi = 2.0 * np.pi * rng.random(n)
            o = C + (R + 1.0) * w_dir + (r * np.cos(phi))[:, None] * u + (r * np.sin(phi))[:, None] * v
            w = environment_radiance(light, w_dir, channel) * np.pi * R * R / pdf / n_total
            return finish(o, -w_dir, w)

        return sample
    raise ValueError(f"light type {light.type!r}")


__all__ = ["light_sampler", "bounding_sphere", "vmf_sample", "vmf_pdf", "ENV_LOBE_FRACTION"]
