"""A Cycles random-walk twin of the fitted homogeneous material (paper §2.1 and §8: a homogeneous
BSSRDF as the baseline a measured heterogeneous model is compared with; Jensen et al. 2001).

:func:`disco_core.render.dipole_fit.fit_dipole` fits ``sigma_a``, ``sigma_s'`` (mm^-1, per channel)
and takes ``eta`` from the model. The Blender extension builds a twin of the object whose Principled
BSDF uses Cycles' *Random Walk* subsurface scattering with these coefficients. What Cycles does with
the Principled inputs (Blender 4.0 - 5.0, ``intern/cycles/kernel/closure/bssrdf.h`` and
``integrator/subsurface_random_walk.h``; the anisotropy is 0, so ``sigma_s`` is ``sigma_s'``):

- ``bssrdf_setup_radius``: the mean free path is ``d = Radius * Scale / (4 pi)`` per channel, and
  ``sigma_t = 1 / d``;
- ``subsurface_random_walk_remap``: the single-scattering albedo is ``alpha = f(Base Color)``, the
  fit of Chiang, Kutz and Burley 2016 (:func:`rw_single_scattering_albedo`) that makes a random walk
  in a half-space return ``Base Color`` as its total albedo;
- the walk itself is exact volumetric transport with an isotropic phase function; the boundary is
  a rough dielectric of index ``IOR``.

**Two mappings** (:func:`twin_parameters`; ``alpha' = sigma_s' / (sigma_a + sigma_s')``,
``ell_d = 1 / sigma_tr`` the fit's diffusion length per channel, :attr:`DipoleFit.diffusion_length_mm`):

- ``"appearance"`` (default) keeps what the fit measured — the total diffuse reflectance and the
  fall-off: ``Base Color = R_total`` of the fitted dipole (:func:`disco_core.optics.dipole.dipole_total_reflectance`,
  Fresnel boundary included), and ``Radius = 4 pi * ell_d * sqrt(3 (1 - f(Base Color)))`` mm, so that
  the medium Cycles walks has the fitted diffusion length (its ``sigma_tr = sigma_t sqrt(3 (1 - alpha))
  = 1 / ell_d``) while Chiang's fit makes the walk return the fitted albedo;
- ``"medium"`` gives Cycles the fitted coefficients themselves: ``Base Color = f^-1(alpha')``,
  ``Radius = 4 pi / (sigma_a + sigma_s')`` mm. Cycles' walk has no internal reflection at the
  boundary (a path leaves where it first meets the surface), so this medium returns more light than
  the dipole with its Fresnel boundary predicts.

Measured on the smoke run's pebble (64 x 64 pixels, 64 samples, a spot and a projector): the twin
against the exact rendering of the fitted dipole (the truth renderer with the fit's homogeneous
field) is 0.125 relative RMSE and 1.04 mean ratio with ``"appearance"``, 0.249 and 1.18 with
``"medium"``; so the default is ``"appearance"`` (on the demo cow, 192 x 192 pixels, 128 samples:
0.109 and 1.02). Either way ``Subsurface Scale`` converts
millimetres to Blender units (``1 / k``) and ``IOR = eta``.

Departures: Cycles clamps ``IOR`` to [1.01, 3.8] and a single-scattering albedo below 0.2 (neither
happens for the translucent materials DISCO measures); ``f`` reaches Cycles' clamp ``alpha = 0.999999`` at Base
Color ~0.918, so a medium with less absorption than that cannot be told apart (it gets the smallest
Base Color with the clamped albedo).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..optics.dipole import dipole_total_reflectance

#: the ways to map a fitted material onto the Principled inputs (module docstring)
MAPPINGS = ("appearance", "medium")
#: Cycles' clamp of the single-scattering albedo and of the IOR (bssrdf_setup)
CYCLES_ALPHA_MAX = 0.999999
CYCLES_IOR_RANGE = (1.01, 3.8)
# subsurface_random_walk_remap at anisotropy g = 0 (the polynomials in g reduce to their constants)
_RW_A = 1.8260523782
_RW_B = 4.98511194385 + 0.127355959438
_RW_C = 1.09686102424
_RW_D = 0.496310210422
_RW_E = 4.23190299701 + 0.00310603949088
_RW_F = 2.40602999408


def rw_single_scattering_albedo(base_color) -> np.ndarray:
    """Cycles' single-scattering albedo ``alpha`` for a Base Color ``A`` in [0, 1] (any shape, float64;
    Chiang et al. 2016 at g = 0, clamped to [0, 0.999999] as Cycles does)."""
    A = np.clip(np.asarray(base_color, np.float64), 0.0, 1.0)
    blend = A ** 0.25
    alpha = (1.0 - blend) * _RW_A * np.arctan(_RW_B * A) ** _RW_C + blend * _RW_D * np.arctan(_RW_E * A) ** _RW_F
    return np.clip(alpha, 0.0, CYCLES_ALPHA_MAX)


def rw_base_color(alpha) -> np.ndarray:
    """Inverse of :func:`rw_single_scattering_albedo`: the Base Color in [0, 1] giving single-scattering
    albedo ``alpha`` (any shape; bisection to 1e-12, the function is increasing)."""
    target = np.clip(np.asarray(alpha, np.float64), 0.0, CYCLES_ALPHA_MAX)
    lo, hi = np.zeros(target.shape), np.ones(target.shape)
    for _ in range(45):  # vectorised bisection over all channels at once
        mid = 0.5 * (lo + hi)
        below = rw_single_scattering_albedo(mid) < target
        lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
    return 0.5 * (lo + hi)


@dataclass(frozen=True)
class TwinParameters:
    """Principled BSDF inputs of the twin (module docstring). Arrays ``(3,)`` R, G, B.

    ``base_color``; ``radius_mm`` (Subsurface Radius, in mm); ``scale`` (Subsurface Scale: Blender
    units per mm); ``ior``; and, for the record, the fit's ``sigma_a``, ``sigma_s_prime`` (mm^-1),
    ``diffusion_length_mm`` and ``mean_free_path_mm = 1 / (sigma_a + sigma_s')``."""

    base_color: np.ndarray
    radius_mm: np.ndarray
    scale: float
    ior: float
    sigma_a: np.ndarray
    sigma_s_prime: np.ndarray
    diffusion_length_mm: np.ndarray
    mean_free_path_mm: np.ndarray

    def as_dict(self) -> dict:
        """Plain floats and lists (for JSON and Blender custom properties)."""
        out = {}
        for k, v in self.__dict__.items():
            out[k] = [float(x) for x in np.ravel(v)] if np.ndim(v) else float(v)
        return out


def twin_parameters(sigma_a, sigma_s_prime, eta: float, mm_per_unit: float,
                    mapping: str = "appearance") -> TwinParameters:
    """The twin's Principled inputs for a homogeneous material (``sigma_a``, ``sigma_s_prime`` ``(3,)``
    mm^-1, ``eta``) in a scene of ``mm_per_unit`` millimetres per Blender unit; ``mapping``:
    ``"appearance"`` or ``"medium"`` (module docstring). Raises :class:`InputError` for non-positive
    or non-finite coefficients or an unknown mapping."""
    sa = np.asarray(sigma_a, np.float64).reshape(3)
    ss = np.asarray(sigma_s_prime, np.float64).reshape(3)
    if not (np.all(np.isfinite(sa)) and np.all(np.isfinite(ss)) and np.all(sa > 0) and np.all(ss > 0)):
        raise InputError(f"material sigma_a {sa.tolist()}, sigma_s' {ss.tolist()} (mm^-1)", "cycles twin",
                         "fit the material first: coefficients must be finite and positive")
    k = float(mm_per_unit)
    if not (np.isfinite(k) and k > 0):
        raise InputError(f"mm_per_unit = {mm_per_unit!r} must be positive", "cycles twin")
    if mapping not in MAPPINGS:
        raise InputError(f"unknown twin mapping {mapping!r}", "cycles twin", f"use one of {MAPPINGS}")
    st = sa + ss
    alpha = ss / st
    ell_d = 1.0 / np.sqrt(3.0 * sa * st)
    ior = float(np.clip(float(eta), *CYCLES_IOR_RANGE))
    if mapping == "appearance":
        A = np.clip(np.asarray(dipole_total_reflectance(ss, sa, float(eta)), np.float64), 0.0, 1.0)
        a_c = rw_single_scattering_albedo(A)
        radius = 4.0 * np.pi * ell_d * np.sqrt(3.0 * (1.0 - a_c))
        return TwinParameters(A, radius, 1.0 / k, ior, sa, ss, ell_d, 1.0 / st)
    return TwinParameters(rw_base_color(alpha), 4.0 * np.pi / st, 1.0 / k, ior, sa, ss, ell_d, 1.0 / st)


def twin_from_fit(fit, mm_per_unit: float, mapping: str = "appearance") -> TwinParameters:
    """:func:`twin_parameters` of a :class:`~disco_core.render.dipole_fit.DipoleFit`."""
    return twin_parameters(fit.sigma_a, fit.sigma_s_prime, fit.eta, mm_per_unit, mapping)


def cycles_medium(params: TwinParameters) -> tuple[np.ndarray, np.ndarray]:
    """The medium Cycles walks for these inputs: ``(sigma_t, single-scattering albedo)`` in mm^-1 and
    [0, 1] (the forward model of the module docstring, for checking a mapping)."""
    d = np.asarray(params.radius_mm, np.float64) / (4.0 * np.pi)
    return 1.0 / d, rw_single_scattering_albedo(params.base_color)


__all__ = ["MAPPINGS", "TwinParameters", "twin_parameters", "twin_from_fit", "cycles_medium",
           "rw_single_scattering_albedo",
           "rw_base_color", "CYCLES_ALPHA_MAX", "CYCLES_IOR_RANGE"]
