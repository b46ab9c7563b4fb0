"""The dipole diffusion approximation of Jensen et al. 2001 (their Eq. 4 with the Fresnel
boundary term A), and the measured coefficients of their Figure 5 table.

Units: lengths mm, coefficients mm^-1, R_d in mm^-2. The total diffuse reflectance
``R_total = a'/2 (e^{-s_tr z_r} + e^{-s_tr z_v})`` and its radial partial integral are in closed form
(used for the near field of ground-truth relighting).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..constants import ETA_DEFAULT
from ..errors import InputError
from .fresnel import diffuse_fresnel_reflectance

# Jensen, Marschner, Levoy, Hanrahan: "A Practical Model for Subsurface Light Transport",
# SIGGRAPH 2001, Figure 5: sigma_s' and sigma_a in mm^-1 for (R, G, B); eta = 1.3 for all.
JENSEN_2001 = {
    "apple":     {"sigma_s_prime": (2.29, 2.39, 1.97), "sigma_a": (0.0030, 0.0034, 0.046)},
    "chicken1":  {"sigma_s_prime": (0.15, 0.21, 0.38), "sigma_a": (0.015, 0.077, 0.19)},
    "chicken2":  {"sigma_s_prime": (0.19, 0.25, 0.32), "sigma_a": (0.018, 0.088, 0.20)},
    "cream":     {"sigma_s_prime": (7.38, 5.47, 3.15), "sigma_a": (0.0002, 0.0028, 0.0163)},
    "ketchup":   {"sigma_s_prime": (0.18, 0.07, 0.03), "sigma_a": (0.061, 0.97, 1.45)},
    "marble":    {"sigma_s_prime": (2.19, 2.62, 3.00), "sigma_a": (0.0021, 0.0041, 0.0071)},
    "potato":    {"sigma_s_prime": (0.68, 0.70, 0.55), "sigma_a": (0.0024, 0.0090, 0.12)},
    "skimmilk":  {"sigma_s_prime": (0.70, 1.22, 1.90), "sigma_a": (0.0014, 0.0025, 0.0142)},
    "skin1":     {"sigma_s_prime": (0.74, 0.88, 1.01), "sigma_a": (0.032, 0.17, 0.48)},
    "skin2":     {"sigma_s_prime": (1.09, 1.59, 1.79), "sigma_a": (0.013, 0.070, 0.145)},
    "wholemilk": {"sigma_s_prime": (2.55, 3.21, 3.77), "sigma_a": (0.0011, 0.0024, 0.014)},
}


@dataclass(frozen=True)
class Material:
    """Homogeneous scattering material, per channel (R, G, B), mm^-1."""

    sigma_s_prime: np.ndarray  # (3,)
    sigma_a: np.ndarray  # (3,)
    eta: float = ETA_DEFAULT
    name: str = "custom"

    @staticmethod
    def named(name: str, eta: float = ETA_DEFAULT) -> "Material":
        key = name.lower()
        if key not in JENSEN_2001:
            raise InputError(f"unknown material {name!r}", fix=f"use one of {sorted(JENSEN_2001)} or give coefficients")
        m = JENSEN_2001[key]
        return Material(np.array(m["sigma_s_prime"], float), np.array(m["sigma_a"], float), eta, key)


def boundary_a(eta: float = ETA_DEFAULT) -> float:
    """The boundary term ``A = (1 + F_dr) / (1 - F_dr)`` of Jensen et al. 2001 (extrapolation distance 2AD)."""
    fdr = diffuse_fresnel_reflectance(eta)
    return (1.0 + fdr) / (1.0 - fdr)


def dipole_constants(sigma_s_prime, sigma_a, eta: float = ETA_DEFAULT):
    """Return ``(alpha', sigma_tr, z_r, z_v)`` broadcast over the inputs (mm^-1, mm)."""
    ss = np.asarray(sigma_s_prime, dtype=np.float64)
    sa = np.asarray(sigma_a, dtype=np.float64)
    st = ss + sa
    alpha = ss / st
    s_tr = np.sqrt(3.0 * sa * st)
    A = boundary_a(eta)
    z_r = 1.0 / st
    z_v = z_r * (1.0 + 4.0 * A / 3.0)
    return alpha, s_tr, z_r, z_v


def dipole_rd(r, sigma_s_prime, sigma_a, eta: float = ETA_DEFAULT) -> np.ndarray:
    """R_d(r) in mm^-2 for distance ``r`` (mm); all arguments broadcast together."""
    alpha, s_tr, z_r, z_v = dipole_constants(sigma_s_prime, sigma_a, eta)
    r2 = np.square(np.asarray(r, dtype=np.float64))
    d_r = np.sqrt(r2 + z_r * z_r)
    d_v = np.sqrt(r2 + z_v * z_v)
    t_r = z_r * (1.0 + s_tr * d_r) * np.exp(-s_tr * d_r) / (d_r ** 3)
    t_v = z_v * (1.0 + s_tr * d_v) * np.exp(-s_tr * d_v) / (d_v ** 3)
    return alpha / (4.0 * np.pi) * (t_r + t_v)


def dipole_rd_disk(radius, sigma_s_prime, sigma_a, eta: float = ETA_DEFAULT) -> np.ndarray:
    """Closed-form ``∫_0^radius R_d(r) 2 pi r dr`` (dimensionless): the fraction of incident flux
    that leaves within ``radius`` of the point of incidence. ``radius -> inf`` gives R_total."""
    alpha, s_tr, z_r, z_v = dipole_constants(sigma_s_prime, sigma_a, eta)
    R2 = np.square(np.asarray(radius, dtype=np.float64))
    out = 0.0
    for z in (z_r, z_v):
        D = np.sqrt(R2 + z * z)
        out = out + z * (np.exp(-s_tr * z) / z - np.exp(-s_tr * D) / D)
    return 0.5 * alpha * out


def dipole_total_reflectance(sigma_s_prime, sigma_a, eta: float = ETA_DEFAULT) -> np.ndarray:
    """R_total = ∫ R_d dA over the plane."""
    alpha, s_tr, z_r, z_v = dipole_constants(sigma_s_prime, sigma_a, eta)
    return 0.5 * alpha * (np.exp(-s_tr * z_r) + np.exp(-s_tr * z_v))
