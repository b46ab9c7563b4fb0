"""Validation runs of the walk on analytic geometry (the same walk code as on meshes; only the
boundary is the analytic :class:`~.boundary.SlabBoundary`).

:func:`slab_tallies` shoots a pencil beam at normal incidence into a slab (or half-space) and tallies
the diffuse reflectance ``R_d`` (weight leaving through the top), the total transmittance ``T_t``
(through the bottom, unscattered light included) and the absorbed fraction, each with its standard
error from independent batches (photon ``k`` belongs to batch ``k mod n_batches``). Published values
these reproduce (tests/core/test_montecarlo_validation.py):

- index-matched slab, mu_a = 10, mu_s = 90 cm^-1, g = 0.75, d = 0.02 cm: ``R_d = 0.09739``,
  ``T_t = 0.66096`` (Prahl 1988, Table 4.x; Wang, Jacques, Zheng 1995, MCML, Table 2);
- index-matched half-space, g = 0, albedo 0.9: ``R_d = 0.41495`` (van de Hulst 1980; Giovanelli 1955;
  MCML Table 1).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .boundary import SlabBoundary
from .medium import Medium
from .sources import RaySource
from .walk import Hooks, walk


class _FaceTally(Hooks):
    def __init__(self, n_src: int, n_faces: int):
        self.acc = np.zeros((n_faces, n_src))

    def escape(self, src, y, d_out, w, face, rng):
        np.add.at(self.acc, (face, src), w)


@dataclass
class Estimate:
    """A Monte Carlo estimate: ``mean`` and its standard error ``se`` from ``n`` batches."""

    mean: float
    se: float
    n: int

    @staticmethod
    def from_batches(x: np.ndarray) -> "Estimate":
        x = np.asarray(x, float)
        return Estimate(float(x.mean()), float(x.std(ddof=1) / np.sqrt(len(x))), len(x))

    def __repr__(self) -> str:
        return f"{self.mean:.5f} ± {self.se:.5f}"


def slab_tallies(sigma_s: float, sigma_a: float, g: float, thickness_mm: float = np.inf, eta: float = 1.0,
                 n_photons: int = 1_000_000, seed: int = 0, n_batches: int = 20, kernel: str | None = None) -> dict:
    """``{"R_d", "T_t", "A"}`` :class:`Estimate` s and the walk's statistics for a unit-power pencil beam at
    normal incidence on a slab of ``thickness_mm`` (inf: half-space) with coefficients in mm^-1.
    With ``eta != 1`` the specular reflection of the entry is not part of R_d (it never enters)."""
    b = SlabBoundary(thickness_mm)
    med = Medium(sigma_s, sigma_a, g, eta)
    sampler_state = {"k": 0}

    def sample(n, rng):
        k0 = sampler_state["k"]
        sampler_state["k"] += n
        src = (np.arange(k0, k0 + n) % n_batches).astype(np.int64)
        o = np.broadcast_to([0.0, 0.0, 1.0], (n, 3)).copy()
        d = np.broadcast_to([0.0, 0.0, -1.0], (n, 3)).copy()
        return o, d, np.ones(n), src

    tally = _FaceTally(n_batches, 2)
    rng = np.random.default_rng(seed)
    stats = walk(RaySource(sample, n_photons, b, med), med, b, rng, tally, n_batches, kernel=kernel)
    per = np.bincount(np.arange(n_photons) % n_batches, minlength=n_batches).astype(float)
    return {"R_d": Estimate.from_batches(tally.acc[0] / per), "T_t": Estimate.from_batches(tally.acc[1] / per),
            "A": Estimate.from_batches(stats.absorbed / per), "stats": stats}


__all__ = ["Estimate", "slab_tallies"]
