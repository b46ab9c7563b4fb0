"""Ground-truth, spatially varying diffuse reflectance R_d(x_i, x_o) (paper §1, §2.1, §3).

Built from the dipole of Jensen et al. 2001 (:mod:`disco_core.optics.dipole`) and made heterogeneous
the ways the paper's objects were (§9):

- **veins**: smooth bands of a second material; the dipole coefficients at a point are a blend
  ``(1 - v(x)) base + v(x) vein`` with ``v`` a smooth band function of position;
- **painted patches** (the duck's beak): a per-channel boundary transmission ``tau(x) <= 1`` applied
  where light enters and where it leaves;
- **cracks** (the horse's neck): a planar disk; transport whose straight path crosses it is scaled
  by the crack's transmission.

For a pair, the dipole is evaluated with the *mean* of the two points' coefficients, so
``R_d(x_i, x_o) = tau(x_i) tau(x_o) crack(x_i, x_o) dipole(|x_i - x_o|; (p(x_i) + p(x_o)) / 2)``
is symmetric (reciprocity) and positive. It is continuous in both points: each pixel of a frame is
evaluated at its own surface point.

Shapes: points ``(n, 3) float64`` mm; results ``(..., 3)`` mm^-2 for the channels R, G, B.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..constants import ETA_DEFAULT
from ..optics.dipole import Material, dipole_rd, dipole_rd_disk


@dataclass(frozen=True)
class Veins:
    """Bands of ``material`` where ``|sin(2 pi (d.x + warp) / period)|`` is small (width ``width_mm``)."""

    material: Material
    direction: np.ndarray  # (3,) unit
    period_mm: float = 18.0
    width_mm: float = 2.5
    warp_mm: float = 4.0
    warp_direction: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    warp_period_mm: float = 25.0
    strength: float = 1.0

    def weight(self, x: np.ndarray) -> np.ndarray:
        """(n,) vein weight in [0, strength], smooth in x."""
        s = x @ self.direction + self.warp_mm * np.sin(2 * np.pi * (x @ self.warp_direction) / self.warp_period_mm)
        # distance (mm) to the nearest band centre, bands every period_mm
        ph = np.mod(s, self.period_mm)
        dist = np.minimum(ph, self.period_mm - ph)
        return self.strength * np.exp(-0.5 * (dist / (0.5 * self.width_mm)) ** 2)


@dataclass(frozen=True)
class Patch:
    """A painted, nearly opaque patch: a ball of ``radius_mm`` with a soft edge of ``edge_mm``."""

    center: np.ndarray  # (3,)
    radius_mm: float
    transmission: np.ndarray  # (3,) in (0, 1]
    edge_mm: float = 1.0

    def tau(self, x: np.ndarray) -> np.ndarray:
        """(n, 3) boundary transmission (1 outside the patch)."""
        d = np.linalg.norm(x - self.center, axis=1)
        t = np.clip((self.radius_mm - d) / max(self.edge_mm, 1e-6) + 0.5, 0.0, 1.0)
        inside = t * t * (3 - 2 * t)  # smoothstep
        return 1.0 - inside[:, None] * (1.0 - self.transmission[None, :])


@dataclass(frozen=True)
class Crack:
    """A planar disk through ``point`` with ``normal``; paths crossing it keep ``transmission``."""

    point: np.ndarray
    normal: np.ndarray  # unit
    radius_mm: float
    transmission: float = 0.03

    def factor(self, xi: np.ndarray, xo: np.ndarray) -> np.ndarray:
        """``xi (a, 3)``, ``xo (b, 3)`` -> ``(a, b)`` transmission of the straight path."""
        si = (xi - self.point) @ self.normal  # (a,)
        so = (xo - self.point) @ self.normal  # (b,)
        cross = (si[:, None] * so[None, :]) < 0
        if not cross.any():
            return np.ones(cross.shape)
        den = si[:, None] - so[None, :]
        tpar = np.where(cross, si[:, None] / np.where(cross, den, 1.0), 0.0)
        # crossing point p = xi + t (xo - xi); its distance to the disk centre
        p = xi[:, None, :] + tpar[..., None] * (xo[None, :, :] - xi[:, None, :])
        inside = np.linalg.norm(p - self.point, axis=-1) < self.radius_mm
        return np.where(cross & inside, self.transmission, 1.0)


@dataclass
class PointParams:
    """Per-point coefficients: ``sigma_s_prime, sigma_a, tau`` each ``(n, 3)``."""

    sigma_s_prime: np.ndarray
    sigma_a: np.ndarray
    tau: np.ndarray

    def take(self, idx) -> "PointParams":
        return PointParams(self.sigma_s_prime[idx], self.sigma_a[idx], self.tau[idx])


@dataclass(frozen=True)
class MaterialField:
    """The ground truth R_d of a scene; see the module docstring."""

    base: Material
    veins: tuple[Veins, ...] = ()
    patches: tuple[Patch, ...] = ()
    cracks: tuple[Crack, ...] = ()
    eta: float = ETA_DEFAULT

    def params(self, x) -> PointParams:
        """Coefficients at surface points ``x (n, 3)``."""
        x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
        ss = np.broadcast_to(self.base.sigma_s_prime, (len(x), 3)).copy()
        sa = np.broadcast_to(self.base.sigma_a, (len(x), 3)).copy()
        for v in self.veins:
            w = v.weight(x)[:, None]
            ss = (1 - w) * ss + w * v.material.sigma_s_prime
            sa = (1 - w) * sa + w * v.material.sigma_a
        tau = np.ones((len(x), 3))
        for p in self.patches:
            tau *= p.tau(x)
        return PointParams(ss, sa, tau)

    def crack_factor(self, xi, xo) -> np.ndarray:
        """``(a, b)`` product of the cracks' transmissions."""
        f = np.ones((len(xi), len(xo)))
        for c in self.cracks:
            f *= c.factor(np.asarray(xi, float), np.asarray(xo, float))
        return f

    def rd_cross(self, xi, xo, pi: PointParams | None = None, po: PointParams | None = None) -> np.ndarray:
        """R_d for all pairs: ``xi (a, 3)``, ``xo (b, 3)`` -> ``(a, b, 3)`` mm^-2.

        Pass precomputed ``pi``/``po`` (from :meth:`params`) to skip recomputing per-point terms.
        """
        xi = np.asarray(xi, dtype=np.float64).reshape(-1, 3)
        xo = np.asarray(xo, dtype=np.float64).reshape(-1, 3)
        pi = self.params(xi) if pi is None else pi
        po = self.params(xo) if po is None else po
        r2 = np.einsum("ij,ij->i", xi, xi)[:, None] + np.einsum("ij,ij->i", xo, xo)[None, :] - 2.0 * xi @ xo.T
        r2 = np.maximum(r2, 0.0)[..., None]
        ss = 0.5 * (pi.sigma_s_prime[:, None, :] + po.sigma_s_prime[None, :, :])
        sa = 0.5 * (pi.sigma_a[:, None, :] + po.sigma_a[None, :, :])
        rd = dipole_rd(np.sqrt(r2), ss, sa, self.eta)
        rd *= pi.tau[:, None, :] * po.tau[None, :, :]
        if self.cracks:
            rd *= self.crack_factor(xi, xo)[..., None]
        return rd

    def rd_pairs(self, xi, xo) -> np.ndarray:
        """R_d for matching pairs ``xi[k], xo[k]`` -> ``(n, 3)``."""
        xi = np.asarray(xi, dtype=np.float64).reshape(-1, 3)
        xo = np.asarray(xo, dtype=np.float64).reshape(-1, 3)
        pi, po = self.params(xi), self.params(xo)
        r2 = np.sum((xi - xo) ** 2, axis=1)[:, None]
        ss = 0.5 * (pi.sigma_s_prime + po.sigma_s_prime)
        sa = 0.5 * (pi.sigma_a + po.sigma_a)
        rd = dipole_rd(np.sqrt(r2), ss, sa, self.eta)
        rd *= pi.tau * po.tau
        for c in self.cracks:
            si = (xi - c.point) @ c.normal
            so = (xo - c.point) @ c.normal
            cross = si * so < 0
            t = np.where(cross, si / np.where(cross, si - so, 1.0), 0.0)
            p = xi + t[:, None] * (xo - xi)
            rd *= np.where(cross & (np.linalg.norm(p - c.point, axis=1) < c.radius_mm), c.transmission, 1.0)[:, None]
        return rd

    def near_disk(self, xo, radius_mm: float, po: PointParams | None = None) -> np.ndarray:
        """``(n, 3)``: ``∫_{|x - x_o| < radius} R_d(x, x_o) dA`` for a locally flat, locally homogeneous
        neighbourhood (closed form; the near field of truth relighting under smooth light)."""
        po = self.params(xo) if po is None else po
        return dipole_rd_disk(radius_mm, po.sigma_s_prime, po.sigma_a, self.eta) * po.tau**2
