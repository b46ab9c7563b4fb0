"""The scan's own radial profile on top of the prior in the shape (paper §6.2: the physical prior the
residual is filled against; §3.2: R_d's fall-off).

The prior is the dipole (fitted to the scan, :mod:`.prior_fit`) times the shape factor κ of
:mod:`.shape_prior`. Two parameters per colour cannot follow a profile that is no dipole, and κ is a
diffusion solve: on the Monte Carlo tuning figure (a skin, η 1.35) the scan's light stood at 0.85–0.90x
dipole × κ up to 3 mm from the spot and at 1.1–1.7x at 6–15 mm in red (0.79–0.93 in green and blue). The
residual restores that at every entry a spot measured, but the entries no camera saw — the far side of a
limb, the body's flank, the columns between spots — are filled from the residual of their neighbourhood,
and wherever the fill has little to go on it falls back on the prior.

So the prior is corrected by a factor c of the distance alone, per colour, measured on the scan's samples
in the log-spaced distance bins of the profile fit (:func:`.prior_fit._profile_bins`: all usable samples,
bins above the noise), one node per bin at its light-weighted mean distance
(:class:`.prior.RadialProfile`: ``ln c`` linear in ``ln d`` between nodes — a monotone cubic inside the
kernel — held beyond, clipped to ``[1 / MAX_FACTOR, MAX_FACTOR]``). Two ways, :data:`MODES`:

- ``"vertex"`` (default): each bin's ratio of sums itself, as a factor of the vertex pair's distance
  outside the averages, ``κ'[r, k] = κ[r, k] c(|x_r − x_k|)``.
- ``"hat"``: c is a factor of the *kernel*, ``R(d) -> R(d) c(d)`` inside every hat average
  (:attr:`.prior.Prior.profile`), and its nodes are solved so that the hat-averaged predictions match the
  samples' sums in every bin (least squares on the bins' log ratios, a weak penalty on the second
  differences of ``ln c``). A sample is a hat average — over the transport mesh's hats, about a spot
  spacing wide — and near the spot the light there comes mostly from the hat's near edge: on the Monte
  Carlo tuning figure (hats 2.4 mm) pencil beams of the truth stood at 1.0–1.1x the dipole within 1.4 mm
  and 1.15–1.65x at 1.4–12 mm, while the bins' ratios stayed within 0.85–1.23 (red, to 12 mm) — the rise was averaged
  into the near field. Solving for c inside the averages undoes that — and finds the samples' own pointwise
  ratio at 1.05 at 0.5 mm, 0.71–0.82 at 0.7–1.7 mm and 1.15–1.24 at 4–9 mm in red there: a spot is no
  pencil beam. Relit, it was not better on that figure (docs/tuning.md), so it is an option.

Either way every later step takes the corrected prior as it took the prior, so a measured entry keeps its
measured light (the residual is taken against the corrected prior) and only what the fill supplies
changes. What each buys under the relit lights is in docs/tuning.md.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..geometry.mesh import Mesh
from ..optics.dipole import dipole_rd
from .prior import PROFILE_MAX_FACTOR, BeamHits, Prior, RadialProfile
from .prior_fit import _profile_bins, gather_samples, pair_weights, radial_grid

#: the correction's range: at most this factor either way
MAX_FACTOR = PROFILE_MAX_FACTOR
#: the ways of applying it (module docstring)
MODES = ("hat", "vertex", "off")
#: the deconvolution's penalty on the second differences of ln c (per node, against the bins' unit-weight
#: log ratios): weak, it only steadies nodes the bins hardly see
SMOOTHING = 0.05


def measure_profile(mesh: Mesh, samples, spots: dict, beams: BeamHits, prior: Prior,
                    kappa: np.ndarray | None, seed: int = 0, mode: str = "vertex") -> RadialProfile:
    """The scan's measured light over ``dipole x kappa`` (``kappa (N, N, 3)`` on ``mesh``, None: the dipole
    alone) per distance bin and colour (module docstring); ``mode`` ``"hat"``: the kernel's factor solved
    inside the hat averages (for :attr:`.prior.Prior.profile`), ``"vertex"``: the bins' ratios of sums.
    ``spots``: the spot table whose rows index ``beams``."""
    from scipy.optimize import least_squares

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
        W = pair_weights(mesh, beams, s, r, grid)
        R = dipole_rd(grid, prior.sigma_s_prime[c], prior.sigma_a[c], prior.eta)
        k = 1.0 if kappa is None else np.einsum("mj,mj->m", bary[s], kappa[r[:, None], faces[s], c].astype(np.float64))
        y = Y[pick]
        nb = int(bin_of.max()) + 1
        sy = np.bincount(bin_of, y, nb)
        ok = sy > 0
        ratio = sy / np.maximum(np.bincount(bin_of, (W @ R) * k, nb), 1e-300)
        at = (np.bincount(bin_of, y * d[pick], nb) / np.maximum(sy, 1e-300))[ok]
        ratio = ratio[ok]
        if mode == "hat" and at.size >= 2:
            Bsum = sp.csr_matrix((np.ones(len(bin_of)), (bin_of, np.arange(len(bin_of)))), shape=(nb, len(bin_of)))[ok]
            ly = np.log(sy[ok])
            lim = np.log(MAX_FACTOR)

            def resid(u, at=at, W=W, R=R, k=k, Bsum=Bsum, ly=ly):
                cg = RadialProfile((tuple(at),), (tuple(np.exp(u)),), smooth=True)(grid, 0)
                pred = Bsum @ ((W @ (R * cg)) * k)
                return np.r_[np.log(np.maximum(pred, 1e-300)) - ly, SMOOTHING * np.diff(u, 2)]

            u0 = np.clip(np.log(ratio), -lim + 1e-6, lim - 1e-6)
            ratio = np.exp(least_squares(resid, u0, bounds=(-lim, lim), x_scale=0.1).x)
        dist.append(tuple(at)), fac.append(tuple(ratio))
    return RadialProfile(tuple(dist), tuple(fac), smooth=mode == "hat")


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


__all__ = ["RadialProfile", "measure_profile", "apply_profile", "MAX_FACTOR", "MODES"]
