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

That per-sample fit (``objective="log"``) weights every distance alike, and where the object is not a
dipole it buys the near peak with the tail: on the Monte Carlo tuning figure (a skin with veins, η 1.35)
it fitted a red diffusion length of 3.4 mm, and the measured light stood at 0.73x its prediction within
0.5 mm but at 1.5x at 5 mm and 2.1x at 14 mm — the light that crosses a body or a limb, which no spot
measures, came out several times too dark. The default (``objective="energy"``) fits the scan's *radial
profile* instead: per log-spaced distance bin the ratio of sums ``Σ y / Σ P(θ)`` over all usable samples
(noise averages out in the sums, so the tail enters without selecting on the noise), bins where the sum
is at least :data:`PROFILE_MIN_SNR` times the sum of the samples' noise sigmas, least squares on the
log ratio weighted by each bin's share of the measured light (``Σ y · A_r``; a floor of
:data:`PROFILE_MIN_WEIGHT` keeps the peak in) — the error a relit image sees under a broad light. The
per-sample fit is its starting point; the residual (:mod:`.residual`) restores the near field, which is
measured, either way.

The fit reports its log-residual RMS over the selected samples (how far the object is from a homogeneous
dipole: the residual the measured model carries), the profile's weighted log RMS, and warns when a
parameter sits at a bound.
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
#: objectives of the fit (module docstring)
OBJECTIVES = ("energy", "log")
#: the profile fit: a bin's sum at least this many times its samples' summed noise sigmas (the camera clips
#: at zero, so a sample's rectified noise biases a sum by under half its sigma: < 2.5 % here), at most this
#: many samples per bin predicted, and a bin's weight at least this share of the light
PROFILE_MIN_SNR, PROFILE_PER_BIN, PROFILE_MIN_WEIGHT = 20.0, 800, 0.02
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
    objective: str = "log"
    profile: list = field(default_factory=list)  # per colour: the bins' range (mm), measured / fitted, weight

    def stats(self) -> dict:
        p = self.prior
        return {"sigma_s_prime": p.sigma_s_prime.tolist(), "sigma_a": p.sigma_a.tolist(), "eta": float(p.eta),
                "diffusion_length_mm": p.diffusion_length_mm.tolist(), "log_rms": self.log_rms.tolist(),
                "n_samples": self.n_samples.tolist(), "warnings": list(self.warnings), "seconds": float(self.seconds),
                "objective": self.objective, "profile": self.profile}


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
    bins = np.clip(np.digitize(d[idx], _bin_edges(d[idx], edge)), 0, FIT_BINS)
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


def _bin_edges(d: np.ndarray, edge: float) -> np.ndarray:
    """The log-spaced distance bins of the fit (mm), as :func:`_select` uses them."""
    lo, hi = max(0.1 * edge, 1e-3), max(float(d.max()) if d.size else 0.0, 0.2 * edge) * 1.001
    return np.geomspace(lo, hi, FIT_BINS)


def _profile_bins(d, Y, Sg, M, area, edge: float, rng):
    """The radial profile's usable bins: ``(pick, bin_of_pick, weight (b,), ranges (b, 2))`` — per bin at
    most :data:`PROFILE_PER_BIN` random samples, the bin's share of the measured light as its weight."""
    idx = np.flatnonzero(M)
    edges = _bin_edges(d[idx], edge)
    b = np.clip(np.digitize(d[idx], edges), 0, FIT_BINS)
    total = float(np.sum(Y[idx] * area[idx]))
    picks, of, wts, ranges = [], [], [], []
    for k in range(FIT_BINS + 1):
        i = idx[b == k]
        if i.size < 20 or not (Y[i].sum() >= PROFILE_MIN_SNR * Sg[i].sum() > 0):
            continue
        pk = rng.permutation(i)[:PROFILE_PER_BIN]
        picks.append(pk)
        of.append(np.full(pk.size, len(wts)))
        wts.append(float(np.sum(Y[i] * area[i])) / max(total, 1e-300))
        ranges.append((0.0 if k == 0 else float(edges[k - 1]), float(edges[min(k, FIT_BINS - 1)])))
    if not picks:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 2))
    w = np.maximum(np.asarray(wts), PROFILE_MIN_WEIGHT)
    return np.concatenate(picks), np.concatenate(of), w / w.sum(), np.asarray(ranges)


def _fit_profile(W, grid, y, bin_of, weight, eta, x0, fit: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """``theta`` minimising ``sum_b weight_b (ln sum_b P(theta) - ln sum_b y)^2`` from ``x0`` (``fit=False``:
    ``x0`` itself), and the bins' measured / fitted ratios."""
    lo = np.array([np.log(ONE_MINUS_ALBEDO[0]), np.log(DIFFUSION_LENGTH_MM[0])])
    hi = np.array([np.log(ONE_MINUS_ALBEDO[1]), np.log(DIFFUSION_LENGTH_MM[1])])
    nb = len(weight)
    Bsum = sp.csr_matrix((np.ones(len(bin_of)), (bin_of, np.arange(len(bin_of)))), shape=(nb, len(bin_of)))
    ly = np.log(np.maximum(Bsum @ y, 1e-300))
    sw = np.sqrt(weight)

    def resid(x):
        ss, sa = coefficients(x[0], x[1])
        return sw * (np.log(np.maximum(Bsum @ (W @ dipole_rd(grid, ss, sa, eta)), 1e-300)) - ly)

    if not fit:
        x = np.asarray(x0, float)
        return x, np.exp(-resid(x) / np.maximum(sw, 1e-12))
    A, Bv = np.meshgrid(np.linspace(lo[0], hi[0], 12), np.linspace(lo[1], hi[1], 16), indexing="ij")
    starts = [np.asarray(x0, float)] + [np.array([a, b]) for a, b in zip(A.ravel(), Bv.ravel())]
    x0 = starts[int(np.argmin([np.sum(resid(x) ** 2) for x in starts]))]
    sol = least_squares(resid, np.clip(x0, lo + 1e-9, hi - 1e-9), bounds=(lo, hi))
    return sol.x, np.exp(-sol.fun / np.maximum(sw, 1e-12))


def gather_samples(blocks, X: np.ndarray, spots: dict):
    """Every sample of ``blocks`` (one colour's :class:`.spot_samples.SampleBlock`): ``(spot, row, value,
    sigma, usable mask, distance from the spot's point to the row's vertex in mm)``, each ``(n,)``."""
    S = np.concatenate([np.repeat(b.spots, b.rows.size) for b in blocks])
    Rw = np.concatenate([np.tile(b.rows, b.spots.size) for b in blocks])
    Y = np.concatenate([b.values.ravel() for b in blocks]).astype(np.float64)
    Sg = np.concatenate([b.sigma().ravel() for b in blocks]).astype(np.float64)
    M = np.concatenate([np.ones(b.values.size, bool) if b.mask is None else b.mask.ravel() for b in blocks])
    return S, Rw, Y, Sg, M, np.linalg.norm(X[Rw] - spots["point"][S], axis=1)


def fit_prior(mesh: Mesh, samples, spots: dict, beams: BeamHits, eta: float, seed: int = 0,
              objective: str = "energy") -> PriorFit:
    """Fit the homogeneous prior to the spot samples (``SpotSamples``; ``spots``: the spot table, whose
    rows index ``beams``) by ``objective`` (one of :data:`OBJECTIVES`, module docstring). Raises
    ``ProcessingError`` when a channel has too few usable samples."""
    if objective not in OBJECTIVES:
        raise ProcessingError(f"prior fit objective {objective!r}", "the process options", f"use one of {OBJECTIVES}")
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    X = mesh.vertices
    edge = float(np.median(mesh.edge_lengths))
    grid = radial_grid(float(np.linalg.norm(np.ptp(X, axis=0))) + 4.0 * float(mesh.edge_lengths.max()) + 2.0)
    params, rms, counts, warns, profile = np.zeros((3, 2)), np.zeros(3), np.zeros(3, np.int64), [], []
    area = mesh.vertex_areas
    for c in range(3):
        blocks = [b for b in samples.blocks if b.color == c]
        if not blocks:
            raise ProcessingError(f"no accepted laser frames in colour {'rgb'[c]}", "the capture",
                                  "check the capture's frames and the spot detection")
        S, Rw, Y, Sg, M, d = gather_samples(blocks, X, spots)  # every sample, then subsample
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
            sel2 = sel
            r, counts[c] = _fit_channel(W, grid, Y[sel], eta, x0=x)[1], sel.size
        # the radial profile: fitted (energy) or only reported (log), so both fits show how they hold the light
        pick, bin_of, wb, ranges = _profile_bins(d, Y, Sg, M, area[Rw], edge, np.random.default_rng((seed, 1, c)))
        if len(wb) >= 3:
            Wp = pair_weights(mesh, beams, S[pick], Rw[pick], grid)
            x, ratio = _fit_profile(Wp, grid, Y[pick], bin_of, wb, eta, x, fit=objective == "energy")
            if objective == "energy":
                ss, sa = coefficients(*x)
                lp = np.log(np.maximum(W @ dipole_rd(grid, ss, sa, eta), 1e-300))
                r = float(np.sqrt(np.mean((lp - np.log(np.maximum(Y[sel2], 1e-300))) ** 2)))
            profile.append({"channel": "rgb"[c], "bins_mm": ranges.round(3).tolist(),
                            "measured_over_fit": ratio.round(4).tolist(), "weight": wb.round(4).tolist(),
                            "log_rms": float(np.sqrt(np.sum(wb * np.log(ratio) ** 2)))})
        elif objective == "energy":
            warns.append(f"prior: only {len(wb)} distance bins above the noise in colour {'rgb'[c]}; "
                         "the per-sample fit is kept")
        params[c], rms[c] = x, r
        om, ell = np.exp(x[0]), np.exp(x[1])
        for name, v, (a, b) in (("1 - albedo", om, ONE_MINUS_ALBEDO), ("diffusion length", ell, DIFFUSION_LENGTH_MM)):
            if v <= a * 1.01 or v >= b * 0.99:
                warns.append(f"prior {name} {v:.4g} at its bound [{a:g}, {b:g}] in colour {'rgb'[c]}")
    ss, sa = coefficients(params[:, 0], params[:, 1])
    return PriorFit(Prior(ss, sa, float(eta)), rms, counts, warns, time.perf_counter() - t0, objective, profile)


__all__ = ["PriorFit", "fit_prior", "gather_samples", "pair_weights", "radial_grid", "coefficients", "FIT_MIN_SNR", "OBJECTIVES"]
