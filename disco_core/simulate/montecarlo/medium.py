"""The participating medium inside the object, one laser colour at a time (paper §3: the BSSRDF S of
Eq. 1 without the diffusion assumption that turns it into R_d).

Each of the three lasers is monochromatic, so each colour channel is a separate transport with its
own scalar coefficients: :class:`Medium` holds one channel of the scene's
:class:`~disco_core.simulate.material_field.MaterialField`:

- ``sigma_s(x) = sigma_s'(x) / (1 - g)`` and ``sigma_a(x)`` (mm^-1), with the field's heterogeneity:
  veins blend the base and vein materials by ``Veins.weight(x)`` in 3D, exactly as
  ``MaterialField.params`` does for the diffusion truth (``(1 - w) base + w vein`` for sigma_s' and
  sigma_a, vein after vein), one Henyey-Greenstein ``g`` for the whole material;
- the **majorant** ``sigma_bar = max sigma_t`` over the base and vein materials (the blends are convex
  combinations, so it bounds sigma_t everywhere) drives delta tracking and ratio tracking;
- **painted patches**: a thin coating at the boundary, ``tau(y)`` of the channel (``Patch.tau``) per
  crossing of the surface inside the patch (entering and leaving, like the diffusion truth's
  ``tau(x_i) tau(x_o)``);
- **cracks**: thin planar disks inside the volume; a flight or connection segment that crosses a disk
  keeps ``transmission`` of its weight. The crack *absorbs* (a thin dark film; it reflects nothing),
  independent of the crossing angle — the same factor the diffusion truth applies to a straight path.

:meth:`Medium.transmittance` is ratio tracking (Novák, Selle, Jarosz 2014, "Residual ratio tracking for
estimating attenuation in participating media", §3): an unbiased estimate of
``exp(-∫ sigma_t)`` along segments, exact ``exp(-sigma_t L)`` when the medium is homogeneous.

Shapes: points ``(n, 3) float64`` mm; coefficients ``(n,) float64`` mm^-1.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ...errors import InputError
from ..material_field import Crack, MaterialField, Patch, Veins
from .constants import G_DEFAULT, G_MAX


@dataclass(frozen=True)
class Medium:
    """One channel of the material: scalar base coefficients (mm^-1, *not* reduced), veins with their
    own scalar coefficients, one HG ``g``, the relative index ``eta`` of the boundary, patches and
    cracks (see the module docstring)."""

    sigma_s: float
    sigma_a: float
    g: float = G_DEFAULT
    eta: float = 1.0
    channel: int = 0
    veins: tuple[tuple[Veins, float, float], ...] = ()  # (veins, sigma_s, sigma_a)
    patches: tuple[Patch, ...] = ()
    cracks: tuple[Crack, ...] = ()
    _maj: float = field(default=0.0, init=False, repr=False, compare=False)

    def __post_init__(self):
        if not (abs(self.g) <= G_MAX):
            raise InputError(f"HG anisotropy g = {self.g} outside [-{G_MAX}, {G_MAX}]", "[material] g",
                             "use 0 (isotropic) to 0.9 (forward) for tissue-like media")
        for name, v in (("sigma_s", self.sigma_s), ("sigma_a", self.sigma_a)):
            if not (np.isfinite(v) and v >= 0):
                raise InputError(f"{name} = {v} mm^-1 of channel {self.channel}", "[material]", "give >= 0")
        if self.sigma_s + self.sigma_a <= 0:
            raise InputError(f"channel {self.channel} has sigma_t = 0", "[material]", "give a scattering medium")
        st = [self.sigma_s + self.sigma_a] + [s + a for _, s, a in self.veins]
        object.__setattr__(self, "_maj", float(max(st)))

    # ------------------------------------------------------------------ construction
    @staticmethod
    def from_field(material: MaterialField, channel: int, g: float = G_DEFAULT, eta: float | None = None) -> "Medium":
        """Channel ``channel`` (0, 1, 2 = r, g, b) of a scene's material field; ``eta`` defaults to the
        field's (pass 1 for an index-matched boundary)."""
        c = int(channel)
        k = 1.0 / (1.0 - float(g))
        veins = tuple((v, float(v.material.sigma_s_prime[c]) * k, float(v.material.sigma_a[c]))
                      for v in material.veins)
        return Medium(float(material.base.sigma_s_prime[c]) * k, float(material.base.sigma_a[c]), float(g),
                      float(material.eta if eta is None else eta), c, veins, tuple(material.patches),
                      tuple(material.cracks))

    # ------------------------------------------------------------------ properties
    @property
    def homogeneous(self) -> bool:
        """No veins: sigma_s, sigma_a constant (delta tracking has no null collisions)."""
        return not self.veins

    @property
    def majorant(self) -> float:
        """``sigma_bar`` (mm^-1): an upper bound of sigma_t everywhere."""
        return self._maj

    @property
    def sigma_t_min(self) -> float:
        """A lower bound of sigma_t everywhere (mm^-1; connection roulette)."""
        return float(min([self.sigma_s + self.sigma_a] + [s + a for _, s, a in self.veins]))

    @property
    def albedo_max(self) -> float:
        vals = [self.sigma_s / (self.sigma_s + self.sigma_a)] + [s / (s + a) for _, s, a in self.veins]
        return float(max(vals))

    def coefficients(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(sigma_s (n,), sigma_a (n,))`` in mm^-1 at points ``x (n, 3)``."""
        n = len(x)
        ss = np.full(n, self.sigma_s)
        sa = np.full(n, self.sigma_a)
        for v, vs, va in self.veins:
            w = v.weight(x)
            ss = (1.0 - w) * ss + w * vs
            sa = (1.0 - w) * sa + w * va
        return ss, sa

    # ------------------------------------------------------------------ boundary and cracks
    def boundary_tau(self, y: np.ndarray) -> np.ndarray | None:
        """``(n,)`` transmission of the painted coating at boundary points ``y (n, 3)`` for one
        crossing, or None when the scene has no patches."""
        if not self.patches:
            return None
        t = np.ones(len(y))
        for p in self.patches:
            t *= p.tau(y)[:, self.channel]
        return t

    def crack_factor(self, p0: np.ndarray, p1: np.ndarray) -> np.ndarray | None:
        """``(n,)`` product of the transmissions of the crack disks that the segments ``p0 -> p1`` cross,
        or None when the scene has no cracks."""
        if not self.cracks:
            return None
        f = np.ones(len(p0))
        for c in self.cracks:
            s0 = (p0 - c.point) @ c.normal
            s1 = (p1 - c.point) @ c.normal
            cross = s0 * s1 < 0.0
            if not cross.any():
                continue
            i = np.flatnonzero(cross)
            t = s0[i] / (s0[i] - s1[i])
            q = p0[i] + t[:, None] * (p1[i] - p0[i])
            inside = np.linalg.norm(q - c.point, axis=1) < c.radius_mm
            f[i[inside]] *= c.transmission
        return f

    # ------------------------------------------------------------------ transmittance
    def transmittance(self, p0: np.ndarray, p1: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """``(n,)`` unbiased estimate of the transmittance along the segments ``p0 -> p1`` (both
        ``(n, 3)`` inside the medium): ``exp(-sigma_t L)`` when homogeneous, ratio tracking otherwise;
        crack disks crossed multiply by their transmission."""
        d = p1 - p0
        L = np.linalg.norm(d, axis=1)
        if self.homogeneous:
            T = np.exp(-(self.sigma_s + self.sigma_a) * L)
        else:
            T = np.ones(len(L))
            u = d / np.maximum(L, 1e-300)[:, None]
            t = np.zeros(len(L))
            live = np.flatnonzero(L > 0)
            mu = self.majorant
            while live.size:
                t[live] += rng.exponential(1.0 / mu, live.size)
                go = t[live] < L[live]
                live = live[go]
                if not live.size:
                    break
                x = p0[live] + t[live, None] * u[live]
                ss, sa = self.coefficients(x)
                T[live] *= 1.0 - (ss + sa) / mu
                live = live[T[live] > 0.0]
        cf = self.crack_factor(p0, p1)
        return T if cf is None else T * cf


__all__ = ["Medium"]
