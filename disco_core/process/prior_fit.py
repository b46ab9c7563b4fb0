"""Fitting the global term's physical prior to a scan's own laser spots (paper §6.2, §3.2; Jensen et
al. 2001 measured exactly such homogeneous coefficients from single spots).

Each accepted spot's samples are R_d from a *known* point of entry, through the beam, to a vertex's
hat: ``y_sr``. The prior predicts them as :func:`~.prior.spot_prior` ``P_sr(theta)``, linear in the
radial kernel ``R_theta``: on a radial grid, ``P_sr = W_sr . R_theta(grid)`` with weights built once
from the beam's sub-ray hits and the row's fan quadrature. Per channel, ``theta = (a, b)`` with
``a = ln(1 - alpha')`` and ``b = ln(diffusion length)`` is fitted by robust least squares on
``ln y - ln P`` over a distance-stratified subsample: equal numbers per log-spaced distance bin, so
the near peak and the tail count alike. Only samples well above their noise enter (``FIT_MIN_SNR``
sigmas), selected in two passes — first on the measured value, then on the first fit's prediction —
so the tail near the threshold is not biased upwards by the selection.

The fit reports its log-residual RMS (how far the object is from a homogeneous dipole: the residual
the measured model carries) and warns when a parameter sits at a bound.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.optimize import least_squares

from ..errors import ProcessingError
from ..geometry.fan_quadrature import fan_quadrature
from ..geometry.mesh import Mesh
from ..optics.dipole import dipole_rd
from .prior import BeamHits, Prior

#: samples enter the fit above this many noise sigmas
FIT_MIN_SNR = 8.0
#: distance bins (log-spaced from a tenth of the median edge to the object's size) and samples per bin
FIT_BINS, FIT_PER_BIN = 14, 400
#: parameter bounds: 1 - alpha' and the diffusion length (mm)
ONE_MINUS_ALBEDO = (1e-5, 0.9)
DIFFUSION_LENGTH_MM = (0.05, 200.0)
#: soft-L1 scale of the log residuals (20 % residuals count fully)
LOSS_SCALE = 0.2
#: radial grid: first spacing (mm), geometric growth
_GRID_H0, _GRID_Q = 0.002, 0.01


def radial_grid(rho_max: float) -> np.ndarray:
    """``(G,)`` radii from 0 to at least ``rho_max`` mm, spacing ``0.002 mm + 1 %``."""
    n = int(np.ceil(np.log1p(_GRID_Q * max(rho_max, _GRID_H0) / _GRID_H0) / np.log1p(_GRID_Q))) + 2
    return _GRID_H0 * np.expm1(np.arange(n) * np.log1p(_GRID_Q)) / _GRID_Q


def coefficients(a, b) -> tuple[np.ndarray, np.ndarray]:
    """``(sigma_s', sigma_a)`` from ``a = ln(1 - alpha')``, ``b = ln(1 / sigma_tr)``."""
    om = np.exp(np.asarray(a, float))
    s_tr = np.exp(-np.asarray(b, float))
    s_t = s_tr / np.sqrt(3.0 * om)
    return (1.0 - om) * s_t, om * s_t


@dataclass
class PriorFit:
    """The fitted prior and how well it fits: ``log_rms (3,)`` (natural-log residual RMS over the fitted
    samples), ``n_samples (3,)``, ``warnings`` (parameters at a bound), ``seconds``."""

    prior: Prior
    log_rms: np.ndarray
    n_samples: np.ndarray
    warnings: list = field(default_factory=list)
    seconds: float = 0.0

    def stats(self) -> dict:
        p = self.prior
        return {"sigma_s_prime": p.sigma_s_prime.tolist(), "sigma_a": p.sigma_a.tolist(), "eta": float(p.eta),
                "diffusion_length_mm": p.diffusion_length_mm.tolist(), "log_rms": self.log_rms.tolist(),
                "n_samples": self.n_samples.tolist(), "warnings": list(self.warnings), "seconds": float(self.seconds)}


def pair_weights(mesh: Mesh, beams: BeamHits, spot_idx, rows, grid, centre_only: bool = False) -> sp.csr_matrix:
    """``(n, G)`` weights with ``P_sr(theta) = W @ R_theta(grid)`` for pairs ``(beams[spot_idx[e]], rows[e])``
    (beam sub-rays x fan quadrature, distances interpolated linearly on ``grid``); ``centre_only``: the
    beam's centre ray alone (a cheaper prediction, for selecting samples)."""
    spot_idx = np.asarray(spot_idx, np.int64)
    rows = np.asarray(rows, np.int64)
    if centre_only:
        beams = BeamHits(beams.points[:, :1], beams.faces[:, :1], beams.bary[:, :1], np.ones((len(beams.points), 1)),
                         beams.cov)
    B = beams.points.shape[1]
    ps = np.repeat(spot_idx, B)
    pb = np.tile(np.arange(B), len(spot_idx))
    w = beams.weights[ps, pb]
    keep = w > 0
    pair = np.repeat(np.arange(len(rows)), B)[keep]
    G = len(grid)
    parts = []
    for e, d, q in fan_quadrature(mesh, beams.points[ps, pb][keep], np.repeat(rows, B)[keep],
                                  beams.faces[ps, pb][keep], beams.bary[ps, pb][keep], far_factor=np.inf):
        g = np.clip(np.searchsorted(grid, d, side="right") - 1, 0, G - 2)
        t = np.clip((d - grid[g]) / (grid[g + 1] - grid[g]), 0.0, 1.0)
        ww = q * w[keep][e]
        parts.append(sp.coo_matrix((np.r_[ww * (1 - t), ww * t], (np.r_[pair[e], pair[e]], np.r_[g, g + 1])),
                                   shape=(len(rows), G)).tocsr())
    return sum(parts[1:], parts[0]) if parts else sp.csr_matrix((len(rows), G))


def _select(d: np.ndarray, ok: np.ndarray, edge: float, rng, per_bin: int = FIT_PER_BIN) -> np.ndarray:
    """Distance-stratified indices of ``ok`` samples: at most ``per_bin`` per log-spaced bin."""
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return idx
    lo, hi = max(0.1 * edge, 1e-3), max(float(d[idx].max()), 0.2 * edge) * 1.001
    bins = np.clip(np.digitize(d[idx], np.geomspace(lo, hi, FIT_BINS)), 0, FIT_BINS)
    pick = [rng.permutation(idx[bins == b])[:per_bin] for b in range(FIT_BINS + 1)]
    return np.concatenate(pick)


def _fit_channel(W, grid, y, eta, x0=None) -> tuple[np.ndarray, float]:
    lo = np.array([np.log(ONE_MINUS_ALBEDO[0]), np.log(DIFFUSION_LENGTH_MM[0])])
    hi = np.array([np.log(ONE_MINUS_ALBEDO[1]), np.log(DIFFUSION_LENGTH_MM[1])])
    ly = np.log(y)

    def resid(x):
        ss, sa = coefficients(x[0], x[1])
        P = W @ dipole_rd(grid, ss, sa, eta)
        return np.log(np.maximum(P, 1e-300)) - ly

    if x0 is None:  # the best point of a coarse grid
        A, Bv = np.meshgrid(np.linspace(lo[0], hi[0], 12), np.linspace(lo[1], hi[1], 16), indexing="ij")
        costs = [np.sum(np.log1p((resid(np.array([a, b])) / LOSS_SCALE) ** 2)) for a, b in zip(A.ravel(), Bv.ravel())]
        x0 = np.array([A.ravel()[int(np.argmin(costs))], Bv.ravel()[int(np.argmin(costs))]])
    sol = least_squares(resid, np.clip(x0, lo + 1e-9, hi - 1e-9), bounds=(lo, hi), loss="soft_l1", f_scale=LOSS_SCALE)
    return sol.x, float(np.sqrt(np.mean(sol.fun ** 2)))


def fit_prior(mesh: Mesh, samples, spots: dict, beams: BeamHits, eta: float, seed: int = 0) -> PriorFit:
    """Fit the homogeneous prior to the spot samples (``SpotSamples``; ``spots``: the spot table, whose
    rows index ``beams``). Raises ``ProcessingError`` when a channel has too few usable samples."""
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    X = mesh.vertices
    edge = float(np.median(mesh.edge_lengths))
    grid = radial_grid(float(np.linalg.norm(np.ptp(X, axis=0))) + 4.0 * float(mesh.edge_lengths.max()) + 2.0)
    params, rms, counts, warns = np.zeros((3, 2)), np.zeros(3), np.zeros(3, np.int64), []
    for c in range(3):
        blocks = [b for b in samples.blocks if b.color == c]
        if not blocks:
            raise ProcessingError(f"no accepted laser frames in colour {'rgb'[c]}", "the capture",
                                  "check the capture's frames and the spot detection")
        # gather (spot, row, value, sigma, distance) of every sample, then subsample
        S = np.concatenate([np.repeat(b.spots, b.rows.size) for b in blocks])
        Rw = np.concatenate([np.tile(b.rows, b.spots.size) for b in blocks])
        Y = np.concatenate([b.values.ravel() for b in blocks]).astype(np.float64)
        Sg = np.concatenate([b.sigma().ravel() for b in blocks]).astype(np.float64)
        M = np.concatenate([np.ones(b.values.size, bool) if b.mask is None else b.mask.ravel() for b in blocks])
        d = np.linalg.norm(X[Rw] - spots["point"][S], axis=1)
        sel = _select(d, M & (Y > FIT_MIN_SNR * Sg), edge, rng)
        if sel.size < 20:
            raise ProcessingError(f"only {sel.size} samples above {FIT_MIN_SNR:g} sigma in colour {'rgb'[c]}",
                                  "the capture", "the frames are too noisy for the prior fit")
        W = pair_weights(mesh, beams, S[sel], Rw[sel], grid)
        x, _ = _fit_channel(W, grid, Y[sel], eta)
        # second pass: select on the prediction (independent of the noise), refit
        ss, sa = coefficients(*x)
        cand = np.flatnonzero(M & (Y > 0))
        cand = cand[_select(d[cand], np.ones(cand.size, bool), edge, rng, 4 * FIT_PER_BIN)]
        Pc = pair_weights(mesh, beams, S[cand], Rw[cand], grid, centre_only=True) @ dipole_rd(grid, ss, sa, eta)
        sel2 = cand[_select(d[cand], Pc > FIT_MIN_SNR * Sg[cand], edge, rng)]
        if sel2.size >= 20:
            W = pair_weights(mesh, beams, S[sel2], Rw[sel2], grid)
            x, r = _fit_channel(W, grid, np.maximum(Y[sel2], 1e-300), eta, x0=x)
            counts[c] = sel2.size
        else:
            r, counts[c] = _fit_channel(W, grid, Y[sel], eta, x0=x)[1], sel.size
        params[c], rms[c] = x, r
        om, ell = np.exp(x[0]), np.exp(x[1])
        for name, v, (a, b) in (("1 - albedo", om, ONE_MINUS_ALBEDO), ("diffusion length", ell, DIFFUSION_LENGTH_MM)):
            if v <= a * 1.01 or v >= b * 0.99:
                warns.append(f"prior {name} {v:.4g} at its bound [{a:g}, {b:g}] in colour {'rgb'[c]}")
    ss, sa = coefficients(params[:, 0], params[:, 1])
    return PriorFit(Prior(ss, sa, float(eta)), rms, counts, warns, time.perf_counter() - t0)


__all__ = ["PriorFit", "fit_prior", "pair_weights", "radial_grid", "coefficients", "FIT_MIN_SNR"]
