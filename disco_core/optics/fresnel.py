"""Fresnel transmittance F_t(eta, omega) of a smooth dielectric boundary (paper §3, Eq. 1).

Light entering from air at angle theta (cosine ``cos_theta`` to the normal) into a medium of
relative index ``eta``; by reciprocity the same factor applies to light leaving towards a direction
at that outside angle. Unpolarised light: mean of s and p reflectances (exact formula, not Schlick).
"""
from __future__ import annotations

import numpy as np

from ..constants import ETA_DEFAULT


def fresnel_reflectance(cos_theta, eta: float = ETA_DEFAULT) -> np.ndarray:
    """Unpolarised reflectance for light from air hitting a medium of index ``eta``. Shape of input."""
    c = np.clip(np.abs(np.asarray(cos_theta, dtype=np.float64)), 0.0, 1.0)
    s2 = 1.0 - c * c
    ct = np.sqrt(np.maximum(1.0 - s2 / (eta * eta), 0.0))  # cosine inside
    rs = (c - eta * ct) / np.maximum(c + eta * ct, 1e-300)
    rp = (eta * c - ct) / np.maximum(eta * c + ct, 1e-300)
    return np.clip(0.5 * (rs * rs + rp * rp), 0.0, 1.0)


def fresnel_transmittance(cos_theta, eta: float = ETA_DEFAULT) -> np.ndarray:
    """F_t = 1 - F_r; 0 at grazing incidence, ``1 - ((eta-1)/(eta+1))^2`` at normal incidence."""
    return 1.0 - fresnel_reflectance(cos_theta, eta)


def diffuse_fresnel_reflectance(eta: float = ETA_DEFAULT) -> float:
    """F_dr, Jensen et al. 2001 Eq. (polynomial fit of Egan and Hilgeman)."""
    return -1.440 / eta**2 + 0.710 / eta + 0.668 + 0.0636 * eta
