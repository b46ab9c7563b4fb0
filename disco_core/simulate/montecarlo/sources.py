"""Photon sources: rays from outside that enter the object (paper §3.2, §4.1: the laser beam; §8 the
lights of relighting). Every source is a *ray sampler* ``(n, rng) -> (origins, directions, weights mW,
source index)`` run through :func:`~.walk.enter` (Fresnel transmission at the real surface point and
facet normal of each ray, the coating's tau); :class:`RaySource` hands the photons to the walk in
batches, so a source of millions of photons never lives in memory at once.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from .walk import Photons, WalkStats, enter


class RaySource:
    """``n_total`` photons from ``sampler(n, rng)`` entering ``boundary`` (``stochastic``: Fresnel by
    choice, the reflected part traced on: interreflection; else weighted by the transmittance)."""

    def __init__(self, sampler: Callable, n_total: int, boundary, medium, stochastic: bool = False,
                 stats: WalkStats | None = None):
        self.sampler, self.left = sampler, int(n_total)
        self.boundary, self.medium, self.stochastic, self.stats = boundary, medium, bool(stochastic), stats

    def emit(self, n: int, rng: np.random.Generator) -> Photons | None:
        out = []
        while self.left > 0 and sum(len(p) for p in out) < max(1, n // 2):
            k = min(int(n), self.left)
            self.left -= k
            o, d, w, src = self.sampler(k, rng)
            out.append(enter(self.boundary, self.medium, o, d, w, src, rng, self.stochastic, self.stats))
        return Photons.cat(out) if out else None


def pencil_beam(origin, direction, power_mw: float = 1.0, src: int = 0) -> Callable:
    """A sampler of ``n`` identical rays (an infinitely thin collimated beam), ``power_mw / n`` each
    when the total is known by the caller (``weights`` are ``power_mw`` per photon: divide later)."""
    o = np.asarray(origin, float)
    d = np.asarray(direction, float) / np.linalg.norm(direction)

    def sample(n, rng):
        return (np.broadcast_to(o, (n, 3)).copy(), np.broadcast_to(d, (n, 3)).copy(), np.full(n, power_mw),
                np.full(n, src, np.int64))

    return sample


__all__ = ["RaySource", "pencil_beam"]
