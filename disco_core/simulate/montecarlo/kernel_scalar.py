"""The compiled walk's scalar pieces (:mod:`.kernel`): per-photon random streams and the optics of one
direction — the numba twins of :mod:`.optics`, term for term.

- :func:`seed_stream`, :func:`rand`, :func:`rand_exp`: SplitMix64 streams (Steele, Lea, Flood 2014), one
  per photon, seeded by a hash of the walk's seed and the photon's index (a run is independent of the
  thread count);
- :func:`fresnel`, :func:`refract`: the smooth dielectric boundary (Fresnel's unpolarised reflectance,
  Snell's law, total internal reflection);
- :func:`hg_phase`, :func:`hg_sample`: the Henyey-Greenstein phase function and its sampling.
"""
from __future__ import annotations

import math

import numpy as np

from .constants import G_ISOTROPIC_EPS
from ...numba_support import njit

_INV_4PI = 1.0 / (4.0 * math.pi)
_TWO_PI = 2.0 * math.pi


# ---------------------------------------------------------------------------------------------- random numbers
@njit(cache=True)
def _mix(z):
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


@njit(cache=True)
def seed_stream(seed, index):
    """The first state of photon ``index``'s stream under walk seed ``seed`` (both uint64)."""
    return _mix(seed ^ _mix(index + np.uint64(0x9E3779B97F4A7C15)))


@njit(cache=True)
def rand(st):
    """Uniform in [0, 1) from the SplitMix64 stream ``st`` ((1,) uint64, advanced)."""
    st[0] += np.uint64(0x9E3779B97F4A7C15)
    return float(_mix(st[0]) >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@njit(cache=True)
def rand_exp(st, mean):
    return -math.log(1.0 - rand(st)) * mean


# ---------------------------------------------------------------------------------------------- optics (scalar)
@njit(cache=True)
def fresnel(cos_i, eta):
    """:func:`~.optics.fresnel_dielectric` for one cosine."""
    if eta == 1.0:
        return 0.0
    c = min(abs(cos_i), 1.0)
    s2t = (1.0 - c * c) / (eta * eta)
    if s2t >= 1.0:
        return 1.0
    ct = math.sqrt(max(1.0 - s2t, 0.0))
    ds = c + eta * ct
    dp = eta * c + ct
    if ds <= 0.0 or dp <= 0.0:
        return 1.0
    rs = (c - eta * ct) / ds
    rp = (eta * c - ct) / dp
    return min(max(0.5 * (rs * rs + rp * rp), 0.0), 1.0)


@njit(cache=True)
def refract(dx, dy, dz, nx, ny, nz, eta):
    """:func:`~.optics.refract` for one direction: ``(tx, ty, tz, ok)`` (the mirror direction under total
    internal reflection)."""
    cd = dx * nx + dy * ny + dz * nz
    ci = abs(cd)
    inv = 1.0 / eta
    k = 1.0 - inv * inv * (1.0 - ci * ci)
    if k < 0.0:
        return dx - 2.0 * cd * nx, dy - 2.0 * cd * ny, dz - 2.0 * cd * nz, False
    if cd > 0.0:  # the normal against d
        nx, ny, nz = -nx, -ny, -nz
    a = inv * ci - math.sqrt(k)
    tx, ty, tz = inv * dx + a * nx, inv * dy + a * ny, inv * dz + a * nz
    L = math.sqrt(tx * tx + ty * ty + tz * tz)
    return tx / L, ty / L, tz / L, True


@njit(cache=True)
def hg_phase(g, c):
    """:func:`~.optics.hg_phase` for one cosine (sr^-1)."""
    den = max(1.0 + g * g - 2.0 * g * c, 1e-300)
    return _INV_4PI * (1.0 - g * g) / (den * math.sqrt(den))


@njit(cache=True)
def hg_sample(dx, dy, dz, g, st):
    """:func:`~.optics.hg_sample` for one direction."""
    xi0 = rand(st)
    xi1 = rand(st)
    if abs(g) < G_ISOTROPIC_EPS:
        c = 2.0 * xi0 - 1.0
    else:
        f = (1.0 - g * g) / (1.0 - g + 2.0 * g * xi0)
        c = (1.0 + g * g - f * f) / (2.0 * g)
    c = min(max(c, -1.0), 1.0)
    s = math.sqrt(max(1.0 - c * c, 0.0))
    phi = _TWO_PI * xi1
    sign = 1.0 if dz >= 0.0 else -1.0
    a = -1.0 / (sign + dz)
    b = dx * dy * a
    ux, uy, uz = 1.0 + sign * dx * dx * a, sign * b, -sign * dx
    vx, vy, vz = b, sign + dy * dy * a, -dy
    cp, sp = s * math.cos(phi), s * math.sin(phi)
    ox, oy, oz = cp * ux + sp * vx + c * dx, cp * uy + sp * vy + c * dy, cp * uz + sp * vz + c * dz
    L = math.sqrt(ox * ox + oy * oy + oz * oz)
    return ox / L, oy / L, oz / L


__all__ = ["seed_stream", "rand", "rand_exp", "fresnel", "refract", "hg_phase", "hg_sample"]
