"""Interface and phase-function optics of the Monte Carlo truth engine (own code: nothing here comes
from ``disco_core.optics`` or ``disco_core.render``, so the truth shares no Fresnel or shading code
with the model it scores).

- :func:`fresnel_dielectric`: exact unpolarised Fresnel reflectance of a smooth dielectric interface
  for light going from index ``n1`` into ``n2`` (``eta = n2 / n1``), total internal reflection
  included (Born & Wolf, *Principles of Optics*, §1.5.2; Pharr, Jakob, Humphreys, *PBRT* 4th ed., §9.5).
- :func:`refract`, :func:`reflect`: Snell's law and the mirror direction.
- :func:`hg_sample`, :func:`hg_phase`: the Henyey-Greenstein phase function (Henyey & Greenstein 1941),
  sampled by inverting its cumulative distribution (Wang, Jacques, Zheng 1995, MCML, Eq. 3.28).
- :func:`onb`: a branchless orthonormal basis (Duff et al. 2017, "Building an orthonormal basis,
  revisited").

Shapes: directions ``(n, 3)`` unit float64, cosines ``(n,)``.
"""
from __future__ import annotations

import numpy as np

from .constants import G_ISOTROPIC_EPS

_INV_4PI = 1.0 / (4.0 * np.pi)


def fresnel_dielectric(cos_i, eta) -> np.ndarray:
    """Unpolarised reflectance ``(n,)`` for light arriving at ``|cos_i|`` to the normal from a medium of
    index ``n1`` onto one of ``n2``, ``eta = n2 / n1`` (scalar or ``(n,)``). 1 under total internal
    reflection (``eta < 1`` beyond the critical angle); 0 for ``eta == 1``.

    ``R = (r_s^2 + r_p^2) / 2`` with ``r_s = (cos_i - eta cos_t) / (cos_i + eta cos_t)``,
    ``r_p = (eta cos_i - cos_t) / (eta cos_i + cos_t)``, ``sin_t = sin_i / eta``.
    """
    c = np.clip(np.abs(np.asarray(cos_i, dtype=np.float64)), 0.0, 1.0)
    eta = np.asarray(eta, dtype=np.float64)
    s2t = (1.0 - c * c) / (eta * eta)
    tir = s2t >= 1.0
    ct = np.sqrt(np.maximum(1.0 - s2t, 0.0))
    den_s = c + eta * ct
    den_p = eta * c + ct
    ok = (den_s > 0) & (den_p > 0)
    rs = np.where(ok, (c - eta * ct) / np.where(ok, den_s, 1.0), 1.0)
    rp = np.where(ok, (eta * c - ct) / np.where(ok, den_p, 1.0), 1.0)
    r = 0.5 * (rs * rs + rp * rp)
    return np.where(eta == 1.0, 0.0, np.where(tir, 1.0, np.clip(r, 0.0, 1.0)))


def reflect(d: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Mirror ``d (n, 3)`` about the plane of unit normals ``n (n, 3)`` (either orientation)."""
    return d - 2.0 * np.einsum("ij,ij->i", d, n)[:, None] * n


def refract(d: np.ndarray, n: np.ndarray, eta) -> tuple[np.ndarray, np.ndarray]:
    """Snell refraction of unit ``d (n, 3)`` through the interface with unit normal ``n (n, 3)``
    (either orientation) into a medium ``eta = n2 / n1`` times denser. Returns ``(t (n, 3) unit,
    ok (n,) bool)``; ``ok`` is False under total internal reflection (``t`` is then the mirror
    direction)."""
    cos_d = np.einsum("ij,ij->i", d, n)
    nn = np.where((cos_d > 0)[:, None], -n, n)  # normal against d
    ci = np.abs(cos_d)
    inv = np.broadcast_to(1.0 / np.asarray(eta, dtype=np.float64), ci.shape)
    k = 1.0 - inv * inv * (1.0 - ci * ci)
    ok = k >= 0.0
    ct = np.sqrt(np.maximum(k, 0.0))
    t = inv[:, None] * d + (inv * ci - ct)[:, None] * nn
    t = np.where(ok[:, None], t, reflect(d, n))
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    return t, ok


def onb(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors ``(u, v)``, each ``(n, 3)``, completing unit ``w (n, 3)`` to a right-handed
    orthonormal basis (Duff et al. 2017)."""
    sign = np.where(w[:, 2] >= 0.0, 1.0, -1.0)
    a = -1.0 / (sign + w[:, 2])
    b = w[:, 0] * w[:, 1] * a
    u = np.column_stack([1.0 + sign * w[:, 0] * w[:, 0] * a, sign * b, -sign * w[:, 0]])
    v = np.column_stack([b, sign + w[:, 1] * w[:, 1] * a, -w[:, 1]])
    return u, v


def hg_cos(g, xi) -> np.ndarray:
    """Cosines ``(n,)`` of the scattering angle sampled from Henyey-Greenstein with anisotropy
    ``g`` (scalar or ``(n,)``) for uniform ``xi (n,)`` in [0, 1) (MCML Eq. 3.28; isotropic for
    ``|g| < G_ISOTROPIC_EPS``)."""
    xi = np.asarray(xi, dtype=np.float64)
    g = np.broadcast_to(np.asarray(g, dtype=np.float64), xi.shape)
    iso = np.abs(g) < G_ISOTROPIC_EPS
    gs = np.where(iso, 0.5, g)
    f = (1.0 - gs * gs) / (1.0 - gs + 2.0 * gs * xi)
    c = (1.0 + gs * gs - f * f) / (2.0 * gs)
    return np.clip(np.where(iso, 2.0 * xi - 1.0, c), -1.0, 1.0)


def hg_phase(g, cos_theta) -> np.ndarray:
    """Henyey-Greenstein phase function ``(n,)`` in sr^-1 (integrates to 1 over the sphere) at the
    cosines ``cos_theta`` between the incoming travel direction and the scattered one."""
    c = np.asarray(cos_theta, dtype=np.float64)
    g = np.asarray(g, dtype=np.float64)
    den = np.maximum(1.0 + g * g - 2.0 * g * c, 1e-300)
    return _INV_4PI * (1.0 - g * g) / (den * np.sqrt(den))


def hg_sample(d: np.ndarray, g, rng: np.random.Generator) -> np.ndarray:
    """New unit directions ``(n, 3)`` scattered from travel directions ``d (n, 3)`` by HG(``g``)."""
    n = len(d)
    xi = rng.random((2, n))
    c = hg_cos(g, xi[0])
    s = np.sqrt(np.maximum(1.0 - c * c, 0.0))
    phi = 2.0 * np.pi * xi[1]
    u, v = onb(d)
    out = (s * np.cos(phi))[:, None] * u + (s * np.sin(phi))[:, None] * v + c[:, None] * d
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    return out


def uniform_sphere(n: int, rng: np.random.Generator) -> np.ndarray:
    """``(n, 3)`` unit directions uniform on the sphere."""
    xi = rng.random((2, n))
    z = 1.0 - 2.0 * xi[0]
    r = np.sqrt(np.maximum(1.0 - z * z, 0.0))
    phi = 2.0 * np.pi * xi[1]
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


__all__ = ["fresnel_dielectric", "reflect", "refract", "onb", "hg_cos", "hg_phase", "hg_sample", "uniform_sphere"]
