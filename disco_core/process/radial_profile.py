"""The scan's own radial profile on top of the prior in the shape (paper §6.2: the physical prior the
residual is filled against; §3.2: R_d's fall-off).

The prior is the dipole (fitted to the scan, :mod:`.prior_fit`) times the shape factor κ of
:mod:`.shape_prior`. Two parameters per colour cannot follow a profile that is no dipole, and κ is a
diffusion solve: on the Monte Carlo tuning figure (a skin, η 1.35) the scan's light stood at 0.85–0.90x
dipole × κ up to 3 mm from the spot and at 1.1–1.7x at 6–15 mm in red (0.79–0.93 in green and blue). The
residual restores that at every entry a spot measured, but the entries no camera saw — the far side of a
limb, the body's flank, the columns between spots — are filled from the residual of their neighbourhood,
and wherever the fill has little to go on it falls back on the prior: against pencil beams of the Monte
Carlo truth, the model's columns carried 0.73–0.76 of the truth's red light 2–8 mm from the point of entry.

So the prior is corrected by a factor of the distance alone, per colour, measured as the ratio of sums of
the scan's samples over their prediction (κ included) per log-spaced distance bin — the bins of the
profile fit (:func:`.prior_fit._profile_bins`: all usable samples, bins above the noise), each bin's
ratio at its light-weighted mean distance, linear in ``ln c`` against ``ln d`` between them and held
constant beyond — and clipped to ``[1 / MAX_FACTOR, MAX_FACTOR]``:

    κ'[r, k] = κ[r, k] · c(|x_r − x_k|)

Every later step takes κ' as it took κ, so a measured entry keeps its measured light (the residual is
taken against the corrected prior) and only what the fill supplies changes. It does not close the gap
above: on that figure the columns carry 0.85 / 0.90 / 0.94 of the truth's light with it and 0.86 / 0.90 /
0.95 without (with the shape bound of :mod:`.residual`); what it buys under the relit lights, a few
percent, is in docs/tuning.md.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.mesh import Mesh
from ..optics.dipole import dipole_rd
from .prior import BeamHits, Prior
from .prior_fit import _profile_bins, gather_samples, pair_weights, radial_grid

#: the correction's range: at most this factor either way
MAX_FACTOR = 2.0


@dataclass(frozen=True)
class RadialProfile:
    """Per colour: the bins' light-weighted mean distances ``distance_mm`` and their measured / predicted
    ratios ``factor`` (empty: no correction in that colour)."""

    distance_mm: tuple
    factor: tuple

    def __call__(self, d: np.ndarray, c: int) -> np.ndarray:
        """``c(d)`` for distances ``d`` (mm) in colour ``c`` (1 where that colour has no bins)."""
        x, f = np.asarray(self.distance_mm[c], float), np.asarray(self.factor[c], float)
        d = np.asarray(d, float)
        if x.size == 0:
            return np.ones(d.shape)
        lf = np.log(np.clip(f, 1.0 / MAX_FACTOR, MAX_FACTOR))
        if x.size == 1:
            return np.full(d.shape, float(np.exp(lf[0])))
        return np.exp(np.interp(np.log(np.maximum(d, 1e-6)), np.log(x), lf))

    def stats(self) -> dict:
        return {"distance_mm": [np.round(x, 3).tolist() for x in map(np.asarray, self.distance_mm)],
                "factor": [np.round(f, 4).tolist() for f in map(np.asarray, self.factor)],
                "max_factor": MAX_FACTOR}


def measure_profile(mesh: Mesh, samples, spots: dict, beams: BeamHits, prior: Prior,
                    kappa: np.ndarray | None, seed: int = 0) -> RadialProfile:
    """The scan's measured light over ``dipole x kappa`` (``kappa (N, N, 3)`` on ``mesh``, None: the dipole
    alone) per distance bin and colour (module docstring). ``spots``: the spot table whose rows index
    ``beams``."""
    X = mesh.vertices
    edge = float(np.median(mesh.edge_lengths))
    grid = radial_grid(float(np.linalg.norm(np.ptp(X, axis=0))) + 4.0 * float(mesh.edge_lengths.max()) + 2.0)
    area = mesh.vertex_areas
    faces = mesh.faces[np.asarray(spots["face"])]  # (n_spots, 3)
    bary = np.asarray(spots["bary"], np.float64)
    dist, fac = [], []
    for c in range(3):
        blocks = [b for b in samples.blocks if b.color == c]
        if not blocks:
            dist.append(()), fac.append(())
            continue
        S, Rw, Y, Sg, M, d = gather_samples(blocks, X, spots)
        pick, bin_of, _, _ = _profile_bins(d, Y, Sg, M, area[Rw], edge, np.random.default_rng((seed, 2, c)))
        if pick.size == 0:
            dist.append(()), fac.append(())
            continue
        s, r = S[pick], Rw[pick]
        P = pair_weights(mesh, beams, s, r, grid) @ dipole_rd(grid, prior.sigma_s_prime[c], prior.sigma_a[c], prior.eta)
        if kappa is not None:
            P = P * np.einsum("mj,mj->m", bary[s], kappa[r[:, None], faces[s], c].astype(np.float64))
        y = Y[pick]
        nb = int(bin_of.max()) + 1
        sy = np.bincount(bin_of, y, nb)
        ok = sy > 0
        ratio = sy / np.maximum(np.bincount(bin_of, P, nb), 1e-300)
        at = np.bincount(bin_of, y * d[pick], nb) / np.maximum(sy, 1e-300)
        dist.append(tuple(at[ok])), fac.append(tuple(ratio[ok]))
    return RadialProfile(tuple(dist), tuple(fac))


def apply_profile(kappa: np.ndarray | None, mesh: Mesh, profile: RadialProfile) -> np.ndarray:
    """``kappa'[r, k] = kappa[r, k] c(|x_r - x_k|)`` ``(N, N, 3) float32`` (in place when ``kappa`` is given;
    None: the factor alone)."""
    X = mesh.vertices
    N = len(X)
    out = np.ones((N, N, 3), np.float32) if kappa is None else kappa
    for r0 in range(0, N, 256):
        D = np.linalg.norm(X[r0:r0 + 256, None, :] - X[None, :, :], axis=2)
        for c in range(3):
            out[r0:r0 + 256, :, c] *= profile(D, c).astype(np.float32)
    return out


__all__ = ["RadialProfile", "measure_profile", "apply_profile", "MAX_FACTOR"]
