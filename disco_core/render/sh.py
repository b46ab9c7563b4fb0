"""Real spherical harmonics: the basis of the precomputed environment transfer
(:mod:`disco_core.render.env_transfer`; a departure from the paper, which relights under point lights).

Orthonormal real harmonics ``Y_j``, ``j = l (l + 1) + m`` for ``0 <= l <= order``, ``-l <= m <= l``:
``Y_l0 = K_l0 P_l(cos theta)``, ``Y_lm = sqrt 2 K_lm P_l^m(cos theta) cos(m phi)`` for ``m > 0`` and
``sqrt 2 K_l|m| P_l^|m|(cos theta) sin(|m| phi)`` for ``m < 0`` (theta from +Z, phi from +X towards +Y;
no Condon-Shortley phase). ``integral Y_i Y_j dw = delta_ij``, so for band-limited functions
``integral f g dw = sum_j f_j g_j`` — relighting under a new sky costs one dot product per point.
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError

#: the highest order :func:`sh_basis` evaluates ((order + 1)^2 coefficients)
MAX_SH_ORDER = 24


def n_coefficients(order: int) -> int:
    """``(order + 1)^2``: the number of real harmonics up to ``order``."""
    return (int(order) + 1) ** 2


def sh_basis(directions, order: int) -> np.ndarray:
    """``(n, (order + 1)^2) float64``: every real harmonic up to ``order`` at unit ``directions (n, 3)``
    (module docstring for the order of the columns). Vectorised over directions; the associated Legendre
    functions by the standard stable recurrence in ``l``."""
    order = int(order)
    if not 0 <= order <= MAX_SH_ORDER:
        raise InputError(f"spherical-harmonic order {order}", fix=f"use 0..{MAX_SH_ORDER}")
    w = np.asarray(directions, np.float64).reshape(-1, 3)
    x = np.clip(w[:, 2], -1.0, 1.0)
    s = np.sqrt(np.maximum(1.0 - x * x, 0.0))
    phi = np.arctan2(w[:, 1], w[:, 0])
    Y = np.zeros((len(w), n_coefficients(order)))
    from math import factorial, pi, sqrt

    pmm = np.ones_like(x)
    for m in range(order + 1):
        if m > 0:
            pmm = pmm * (-(2 * m - 1)) * s  # P_m^m (with the phase, removed below)
        plm_prev, plm = None, pmm
        for l in range(m, order + 1):
            if l == m + 1:
                plm_prev, plm = plm, x * (2 * m + 1) * pmm
            elif l > m + 1:
                plm_prev, plm = plm, ((2 * l - 1) * x * plm - (l + m - 1) * plm_prev) / (l - m)
            K = sqrt((2 * l + 1) / (4 * pi) * factorial(l - m) / factorial(l + m))
            p = plm * (-1) ** m  # no Condon-Shortley phase
            if m == 0:
                Y[:, l * (l + 1)] = K * p
            else:
                Y[:, l * (l + 1) + m] = sqrt(2.0) * K * p * np.cos(m * phi)
                Y[:, l * (l + 1) - m] = sqrt(2.0) * K * p * np.sin(m * phi)
    return Y


def rotate_z(coeffs, angle_deg: float) -> np.ndarray:
    """Coefficients of ``f`` rotated by ``angle_deg`` about +Z, ``f'(w) = f(Rz(angle)^T w)``:
    ``coeffs (..., (order + 1)^2, ...)`` with the harmonics on axis 0 -> the same shape. Exact (each
    (m, -m) pair turns by ``m * angle``)."""
    c = np.asarray(coeffs, np.float64)
    J = c.shape[0]
    order = int(round(np.sqrt(J))) - 1
    if n_coefficients(order) != J:
        raise InputError(f"{J} coefficients is not (order + 1)^2", fix="pass a full set of harmonics")
    out = c.copy()
    a = np.radians(float(angle_deg))
    for l in range(1, order + 1):
        for m in range(1, l + 1):
            cp, cn = c[l * (l + 1) + m], c[l * (l + 1) - m]
            cm, sm = np.cos(m * a), np.sin(m * a)
            out[l * (l + 1) + m] = cp * cm - cn * sm
            out[l * (l + 1) - m] = cn * cm + cp * sm
    return out


__all__ = ["sh_basis", "rotate_z", "n_coefficients", "MAX_SH_ORDER"]
