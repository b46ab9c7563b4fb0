"""The fall-off fit of the local term, the correction texture C and the four receiving texels (paper §7.1).

Per laser spot, the samples around the sub-pixel peak are fitted with

    m(d) = c1 * exp(alpha1 * d) + c2 * exp(alpha2 * d)           (d: 3D distance to the peak, mm)

``alpha`` shared by the colour channels, ``c`` per channel (layout and :func:`~disco_core.model.kernels.falloff`
in :mod:`disco_core.model.kernels`), in the paper's stable order, vectorised over spots (no loop over spots;
spots are processed in chunks of at most :data:`CHUNK_SPOTS` to bound the temporaries):

(a) ``c2 = 0``; ``alpha1, c1`` by a weighted linear regression of ``log v`` on ``d`` over the points with
    ``d > xi1``: one slope and three intercepts, the joint least squares in closed form;
(b) ``alpha1, c1`` fixed; ``alpha2, c2`` on the points with ``d < xi2``: for each of
    :data:`~disco_core.constants.LOCAL_ALPHA2_GRID` log-spaced candidates ``alpha2`` (from
    ``LOCAL_MERGE_RATIO * alpha1`` to ``-LOCAL_ALPHA_MAX``) the non-negative ``c2`` per channel is closed form,
    so the whole search is two batched matrix products; a parabola through the best three candidates
    (in ``log |alpha2|``) refines it;
(c) both exponents fixed; ``c1, c2`` per channel on all points: 2x2 non-negative normal equations
    (the unconstrained solution or the best one-sided one), reweighted ``LOCAL_IRLS_ITERATIONS`` times;
(d) (ours, ``refine=True``) ``LOCAL_REFINE_ITERATIONS`` Levenberg-Marquardt steps on all eight parameters and
    all points from (c)'s solution, a step kept per spot only where it lowers the error; then (c) again.

Departures from the paper, and why:

- step (d): the beam (1/e^2 radius 1 mm) flattens the top of every spot and a sum of decaying exponentials
  is log-convex, so step (b) — on d < 1 mm, all flat top — picks a too slow ``alpha2`` that (c) cannot
  repair. On synthetic marble spots (:func:`~disco_core.report.figures_local.synthetic_spots`) the median
  worst error of m on [0.5, 6] mm is ~40 % with (a)-(c) alone and ~11 % with (d) (the best two-exponential
  fit to the noise-free truth: 9 %). ``refine=False`` gives the paper's fit alone.
- the paper gives no weights. Every step uses the error model ``var(v) = (s m)^2 + sigma^2`` with ``s =
  LOCAL_DETAIL_LOG`` the multiplicative surface detail (§7.1: "strong variations due to surface detail")
  and ``sigma`` the noise: step (a) uses the log-space weight ``1 / (s^2 + (sigma / v)^2)``, steps (b, c)
  linear-space weights ``1 / ((s m)^2 + sigma^2)`` (relative error near the peak, absolute in the noise),
  so 120 dB of range in one spot neither swamps the tail nor lets noise drive the fit. Log-space
  samples are only those above ``LOCAL_SIGNAL_SIGMA`` noise sigmas; the linear steps use every valid
  sample, negative ones included (no bias from censoring the noise).
- hard cases give a usable kernel and a flag (:mod:`disco_core.model.kernels` ``FLAG_*``), never NaN:
  no far signal (fewer than ``LOCAL_MIN_FAR_POINTS`` far signal points or than ``LOCAL_MIN_FAR_FRACTION`` of
  the far samples — a few noise peaks above the threshold are no fall-off —, too little spread in ``d``, or
  a slope that does not decay) -> ``alpha1`` from the prior (``alpha1_prior``; by default the median of
  the call's good spots, :func:`robust_prior`) and ``FLAG_NO_FAR_SIGNAL``; too few near points ->
  one exponential (``c2 = 0``, ``alpha2 = alpha1``), ``FLAG_FEW_POINTS``; a near exponential that is not
  significant (``LOCAL_NEAR_MIN_CHI2``) or has ``c2 = 0`` in every channel -> merged
  into one exponential, ``FLAG_ALPHA_MERGED``. ``alpha2 = alpha1`` whenever ``c2 = 0`` so that the
  parameters stay smooth for the interpolation of §7.2. ``|alpha2|`` is bounded so that
  ``LOCAL_MIN_NEAR_POINTS`` samples lie within ``LOCAL_NEAR_SUPPORT`` decay lengths (no spike on one sample).
- values are normalised per spot by their peak before fitting (and ``c`` scaled back), so the fit is
  scale-free (no overflow for an all-zero spot, no underflow for a 1e-6 one).

The correction texture (§7.1: "the difference between the measured data points and m(d) is then encoded
in a multiplicative correction texture C") is a weighted average over all spots, views and batches of
``log(m / v)`` per texel: :func:`accumulate_correction` (one batch) then :func:`finish_correction`.
:func:`kernel_for_texels` gives the four texels around a sub-pixel peak (bilinear weights) that receive
the spot's parameters (§7.1: "we shift the peak location to all four neighboring pixel locations").
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ..constants import (EPS_DIV, LOCAL_ALPHA1_DEFAULT, LOCAL_ALPHA2_GRID, LOCAL_ALPHA_MAX, LOCAL_ALPHA_MIN,
                         LOCAL_C_FLOOR_SIGMA, LOCAL_C_NOISE_REL, LOCAL_C_SNR_HALF, LOCAL_DETAIL_LOG,
                         LOCAL_IRLS_ITERATIONS, LOCAL_MERGE_RATIO, LOCAL_MIN_D_SPREAD_MM, LOCAL_MIN_FAR_FRACTION,
                         LOCAL_MIN_FAR_POINTS, LOCAL_MIN_NEAR_POINTS, LOCAL_NEAR_MIN_CHI2, LOCAL_NEAR_SUPPORT,
                         LOCAL_PRIOR_MIN_SPOTS, LOCAL_REFINE_ITERATIONS, LOCAL_SIGNAL_SIGMA, LOCAL_XI1_MM,
                         LOCAL_XI2_MM)
from ..errors import InputError
from ..model.kernels import (ALPHA1, ALPHA2, C1, C2, C_CLAMP, FLAG_ALPHA_MERGED, FLAG_FEW_POINTS, FLAG_MEASURED,
                             FLAG_NO_FAR_SIGNAL, N_PARAMS, falloff)

#: spots fitted together: at most CHUNK_SPOTS, and at most CHUNK_SAMPLES spots x samples (bounds the
#: (spots, samples, 9) temporaries of step (d) and the (spots, near samples, candidates) ones of step (b))
CHUNK_SPOTS = 2048
CHUNK_SAMPLES = 400_000
#: squared-error floor in peak-normalised units (a relative floor of 1e-12 of the spot's peak)
_TINY = 1e-24
#: fitted colours are kept below this (float32 storage)
_C_MAX = 1e30


@dataclass(frozen=True, eq=False)
class LocalFit:
    """Fitted fall-offs of S spots.

    ``params (S, 8) float32`` in the :mod:`~disco_core.model.kernels` layout (alpha mm^-1 <= 0, c in the
    units of the input values, >= 0); ``flags (S,) uint8`` ``FLAG_*`` bits; ``rms_log (S,) float32`` RMS of
    ``log(v / m)`` over the signal samples (the surface detail plus the model error; 0 where none);
    ``n_used (S,) int32`` valid samples used by the final colour fit.
    """

    params: np.ndarray
    flags: np.ndarray
    rms_log: np.ndarray
    n_used: np.ndarray

    def __len__(self) -> int:
        return int(self.params.shape[0])

    def evaluate(self, d) -> np.ndarray:
        """``m(d)`` of every spot at its samples: ``d (S, n)`` mm -> ``(S, n, 3)`` float64."""
        d = np.asarray(d, dtype=np.float64)
        if d.ndim != 2 or d.shape[0] != len(self):
            raise InputError(f"d has shape {d.shape}, expected ({len(self)}, n)")
        return falloff(d, self.params[:, None, :])


# ----------------------------------------------------------------------------------------------- inputs


def _noise_array(noise, S: int) -> np.ndarray:
    if noise is None:
        return np.zeros((S, 3))
    s = np.asarray(noise, dtype=np.float64)
    if s.ndim == 0:
        s = np.full((S, 3), float(s))
    elif s.shape == (3,):
        s = np.broadcast_to(s, (S, 3))
    elif s.shape != (S, 3):
        raise InputError(f"noise has shape {s.shape}, expected ({S}, 3), (3,) or a scalar")
    if not np.all(np.isfinite(s)) or np.any(s < 0):
        raise InputError("noise holds negative or non-finite sigmas", fix="give the noise standard deviation (>= 0)")
    return np.array(s, dtype=np.float64)


def _prepare(d, values, valid, weights, noise):
    """Coerce and mask the fit's inputs; see :func:`fit_local`."""
    d = np.asarray(d, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    if d.ndim != 2:
        raise InputError(f"d has shape {d.shape}, expected (S, n)")
    S, n = d.shape
    if v.shape != (S, n, 3):
        raise InputError(f"values has shape {v.shape}, expected ({S}, {n}, 3)")
    ok = np.ones((S, n), bool) if valid is None else np.asarray(valid, dtype=bool)
    if ok.shape != (S, n):
        raise InputError(f"valid has shape {ok.shape}, expected ({S}, {n})")
    w = np.ones((S, n)) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (S, n):
        raise InputError(f"weights has shape {w.shape}, expected ({S}, {n})")
    ok = ok & np.isfinite(d) & np.all(np.isfinite(v), axis=2) & np.isfinite(w) & (w > 0)
    if np.any(ok & (d < 0)):
        raise InputError("d holds negative distances", fix="d is the 3D distance of each sample to the peak (>= 0)")
    if np.any(np.isfinite(w) & (w < 0)):
        raise InputError("weights holds negative values", fix="give sample weights >= 0")
    d = np.where(ok, d, 0.0)
    v = np.where(ok[..., None], v, 0.0)
    w = np.where(ok, w, 0.0)
    return d, v, ok, w, _noise_array(noise, S)


def _normalise(v, ok, sig):
    """Per-spot peak scale ``(S,)`` (> 0) and the normalised values and sigmas."""
    peak = np.max(np.where(ok[..., None], v, 0.0), axis=(1, 2)) if v.shape[1] else np.zeros(v.shape[0])
    scale = np.where(peak > 0, peak, np.max(sig, axis=1))
    scale = np.where(scale > 0, scale, 1.0)
    return scale, v / scale[:, None, None], sig / scale[:, None]


def _signal(v, ok, sig):
    """(S, n, 3) bool: valid samples above ``LOCAL_SIGNAL_SIGMA`` noise sigmas (and > 0)."""
    return ok[..., None] & (v > LOCAL_SIGNAL_SIGMA * sig[:, None, :]) & (v > np.sqrt(_TINY))


def _log_weights(v, sig, w, mask):
    """Log-space inverse-variance weights ``w / (s^2 + (sigma / v)^2)`` on ``mask`` (S, n, 3)."""
    vs = np.where(mask, v, 1.0)
    rel = sig[:, None, :] / vs
    return np.where(mask, w[..., None] / (LOCAL_DETAIL_LOG ** 2 + rel * rel), 0.0)


# --------------------------------------------------------------------------------------------- step (a)


def _far_fit(d, v, ok, w, sig, xi1):
    """Step (a): ``alpha1 (S,)``, ``c1 (S, 3)`` (normalised units) and ``far_ok (S,)``."""
    sigm = _signal(v, ok, sig) & (d > xi1)[..., None]
    W = _log_weights(v, sig, w, sigm)
    y = np.log(np.where(sigm, v, 1.0))
    dd = d[..., None]
    s0, sd, sy, sdd, sdy = W.sum(1), (W * dd).sum(1), (W * y).sum(1), (W * dd * dd).sum(1), (W * dd * y).sum(1)
    has = s0 > 0
    s0s = np.where(has, s0, 1.0)
    num = np.where(has, sdy - sd * sy / s0s, 0.0).sum(1)
    den = np.where(has, sdd - sd * sd / s0s, 0.0).sum(1)
    tot = s0.sum(1)
    n_pts = np.count_nonzero(sigm.any(2), axis=1)
    spread_ok = den > (LOCAL_MIN_D_SPREAD_MM ** 2) * np.maximum(tot, EPS_DIV)
    alpha = np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)
    n_far = np.count_nonzero(ok & (d > xi1), axis=1)
    enough = (n_pts >= LOCAL_MIN_FAR_POINTS) & (n_pts >= LOCAL_MIN_FAR_FRACTION * n_far)
    far_ok = enough & spread_ok & (alpha <= -LOCAL_ALPHA_MIN)
    alpha = np.clip(alpha, -LOCAL_ALPHA_MAX, -LOCAL_ALPHA_MIN)
    logc = (sy - alpha[:, None] * sd) / s0s
    c1 = np.where(has, np.exp(np.minimum(logc, 700.0)), 0.0)
    return alpha, c1, far_ok


def _intercepts(d, v, ok, w, sig, alpha, xi2):
    """``c1 (S, 3)`` of a fixed slope ``alpha (S,)``: log-space intercepts over the signal points with
    ``d > xi2`` (all signal points where a spot has none there); 0 where a channel has no signal."""
    sigm = _signal(v, ok, sig)
    mid = sigm & (d > xi2)[..., None]
    sigm = np.where(mid.any(axis=(1, 2))[:, None, None], mid, sigm)
    W = _log_weights(v, sig, w, sigm)
    r = np.where(sigm, np.log(np.where(sigm, v, 1.0)) - alpha[:, None, None] * d[..., None], 0.0)
    s0 = W.sum(1)
    logc = (W * r).sum(1) / np.where(s0 > 0, s0, 1.0)
    return np.where(s0 > 0, np.exp(np.minimum(logc, 700.0)), 0.0)


# --------------------------------------------------------------------------------------------- step (b)


def _near_gain(d, rw, ww, g):
    """Gain (reduction of the weighted squared error) of the best non-negative ``c2`` per candidate.

    ``d (S, q)``, ``rw = omega * r (S, q, 3)``, ``ww = omega (S, q, 3)``, ``g (S, K)`` candidate exponents
    -> ``gain (S, K)``, ``A, B (S, 3, K)`` (``c2 = A / B``).
    """
    E = np.exp(np.maximum(d[:, :, None] * g[:, None, :], -700.0))  # (S, q, K)
    A = np.matmul(rw.transpose(0, 2, 1), E)
    B = np.matmul(ww.transpose(0, 2, 1), E * E)
    pos = (A > 0) & (B > 0)
    gain = np.where(pos, A * A / np.where(B > 0, B, 1.0), 0.0).sum(1)
    return gain, A, B


def _alpha2_bound(d, ok):
    """``(S,)`` the steepest resolvable near exponent |alpha2| of each spot (d-sorted samples): at least
    ``LOCAL_MIN_NEAR_POINTS`` samples within ``LOCAL_NEAR_SUPPORT`` decay lengths (a spike on one sample is
    surface detail or noise, not a fall-off), and never above ``LOCAL_ALPHA_MAX``."""
    k = LOCAL_MIN_NEAR_POINTS
    if d.shape[1] < k:
        return np.full(d.shape[0], LOCAL_ALPHA_MAX)
    dk = np.where(ok[:, k - 1], d[:, k - 1], 0.0)
    return np.minimum(LOCAL_ALPHA_MAX, LOCAL_NEAR_SUPPORT / np.maximum(dk, 1e-6))


def _near_fit(d, v, ok, w, sig, alpha1, c1, xi2):
    """Step (b) on the (d-sorted) samples: ``alpha2 (S,)``, ``c2 (S, 3)``, ``few (S,)``, ``merged (S,)`` and
    the bound ``|alpha2| <= hi (S,)``."""
    S = d.shape[0]
    near = ok & (d < xi2)
    q = int(near.sum(1).max()) if S else 0
    alpha2 = alpha1.copy()
    c2 = np.zeros((S, 3))
    sig_near = (_signal(v, ok, sig) & near[..., None])
    few = np.count_nonzero(sig_near.any(2), axis=1) < LOCAL_MIN_NEAR_POINTS
    lo = LOCAL_MERGE_RATIO * np.abs(alpha1)
    hi = _alpha2_bound(d, ok)
    few |= lo >= hi
    dof = 3 * np.count_nonzero(near, axis=1) - 4
    few |= dof < 1
    if q == 0 or np.all(few):
        return alpha2, c2, np.ones(S, bool), np.zeros(S, bool), hi
    dq, vq, nq, wq = d[:, :q], v[:, :q], near[:, :q], w[:, :q]
    r = vq - c1[:, None, :] * np.exp(alpha1[:, None] * dq)[..., None]
    vp = np.maximum(vq, 0.0)
    omega = np.where(nq[..., None], wq[..., None] / ((LOCAL_DETAIL_LOG * vp) ** 2 + sig[:, None, :] ** 2 + _TINY), 0.0)
    rw = omega * r
    J0 = (rw * r).sum(axis=(1, 2))
    K = LOCAL_ALPHA2_GRID
    t_lo = np.log(np.minimum(lo, hi))
    dt = (np.log(hi) - t_lo) / (K - 1)
    t = t_lo[:, None] + dt[:, None] * np.arange(K)[None, :]
    gain, A, B = _near_gain(dq, rw, omega, -np.exp(t))
    k = np.argmax(gain, axis=1)
    rows = np.arange(S)
    g_best = gain[rows, k]
    t_best = t[rows, k]
    A_best, B_best = A[rows, :, k], B[rows, :, k]
    # parabola through the three best candidates (in log |alpha2|), where the best is inside the grid
    inner = (k > 0) & (k < K - 1)
    km, kp = np.clip(k - 1, 0, K - 1), np.clip(k + 1, 0, K - 1)
    gm, gp = gain[rows, km], gain[rows, kp]
    curv = gm - 2.0 * g_best + gp
    step = np.where(inner & (curv < 0), 0.5 * (gm - gp) / np.where(curv < 0, curv, -1.0), 0.0)
    t_ref = t_best + np.clip(step, -0.5, 0.5) * dt
    g_ref, A_ref, B_ref = _near_gain(dq, rw, omega, -np.exp(t_ref)[:, None])
    better = g_ref[:, 0] > g_best
    t_best, g_best = np.where(better, t_ref, t_best), np.where(better, g_ref[:, 0], g_best)
    A_best, B_best = np.where(better[:, None], A_ref[..., 0], A_best), np.where(better[:, None], B_ref[..., 0], B_best)
    var_hat = np.maximum(J0 - g_best, 0.0) / np.maximum(dof, 1)
    energy = (omega * vq * vq).sum(axis=(1, 2))
    significant = (g_best > LOCAL_NEAR_MIN_CHI2 * var_hat) & (g_best > 1e-9 * energy)
    cand = np.where(B_best > 0, np.maximum(A_best, 0.0) / np.where(B_best > 0, B_best, 1.0), 0.0)
    merged = ~few & (~significant | np.all(cand <= 0, axis=1))
    keep = ~few & ~merged
    alpha2 = np.where(keep, -np.exp(t_best), alpha1)
    c2 = np.where(keep[:, None], cand, 0.0)
    return alpha2, c2, few, merged, hi


# --------------------------------------------------------------------------------------------- step (c)


def _nn2(a11, a12, a22, b1, b2, use2):
    """Non-negative minimiser of ``c^T A c - 2 b^T c`` per (spot, channel); ``use2 (S, 1)`` allows ``c2``."""
    det = a11 * a22 - a12 * a12
    full_ok = use2 & (det > 1e-12 * a11 * a22) & (a11 > 0) & (a22 > 0)
    dets = np.where(full_ok, det, 1.0)
    f1 = (a22 * b1 - a12 * b2) / dets
    f2 = (a11 * b2 - a12 * b1) / dets
    full_ok &= (f1 >= 0) & (f2 >= 0)
    o1 = np.where(a11 > 0, np.maximum(b1, 0.0) / np.where(a11 > 0, a11, 1.0), 0.0)
    o2 = np.where(use2 & (a22 > 0), np.maximum(b2, 0.0) / np.where(a22 > 0, a22, 1.0), 0.0)

    def J(x1, x2):
        return x1 * x1 * a11 + 2.0 * x1 * x2 * a12 + x2 * x2 * a22 - 2.0 * (x1 * b1 + x2 * b2)

    cands1 = np.stack([np.where(full_ok, f1, 0.0), o1, np.zeros_like(o1)])
    cands2 = np.stack([np.where(full_ok, f2, 0.0), np.zeros_like(o2), o2])
    cost = J(cands1, cands2)
    cost[0] = np.where(full_ok, cost[0], np.inf)
    best = np.argmin(cost, axis=0)
    return (np.take_along_axis(cands1, best[None], 0)[0], np.take_along_axis(cands2, best[None], 0)[0])


def _colour_fit(d, v, ok, w, sig, alpha1, alpha2, c1, c2, use2):
    """Step (c): ``c1, c2 (S, 3)`` on all valid samples with both exponents fixed."""
    e1 = np.exp(np.maximum(alpha1[:, None] * d, -700.0))
    e2 = np.exp(np.maximum(alpha2[:, None] * d, -700.0))
    okw = np.where(ok, w, 0.0)[..., None]
    F = np.stack([e1 * e1, e1 * e2, e2 * e2], -1)  # (S, n, 3)
    G = np.stack([e1, e2], -1)  # (S, n, 2)
    for _ in range(max(LOCAL_IRLS_ITERATIONS, 1)):
        m = c1[:, None, :] * e1[..., None] + c2[:, None, :] * e2[..., None]
        om = okw / ((LOCAL_DETAIL_LOG * m) ** 2 + sig[:, None, :] ** 2 + _TINY)
        a = np.matmul(om.transpose(0, 2, 1), F)  # (S, 3, 3): a11 a12 a22 per channel
        b = np.matmul((om * v).transpose(0, 2, 1), G)  # (S, 3, 2): b1 b2
        c1, c2 = _nn2(a[..., 0], a[..., 1], a[..., 2], b[..., 0], b[..., 1], use2[:, None])
    return c1, c2


def _model(d, a1, a2, c1, c2):
    """``e1, e2 (S, n)`` and ``m (S, n, 3)``."""
    e1 = np.exp(np.maximum(a1[:, None] * d, -700.0))
    e2 = np.exp(np.maximum(a2[:, None] * d, -700.0))
    return e1, e2, c1[:, None, :] * e1[..., None] + c2[:, None, :] * e2[..., None]


def _refine(d, v, ok, w, sig, a1, a2, c1, c2, free1, hi):
    """Step (d), a departure: Levenberg-Marquardt on all eight parameters and all samples, from the staged
    solution, with the weights of that solution held fixed; a step is kept per spot only where it lowers
    the weighted squared error. ``free1 (S,)``: ``alpha1`` may move (False: it came from the prior);
    ``hi (S,)``: the bound on ``|alpha2|`` of step (b); ``|alpha2| >= LOCAL_MERGE_RATIO |alpha1|`` is kept.
    The 8x8 normal equations come from 13 weighted sums per channel, two batched matrix products per step
    (channels-first ``(S, 3, n)`` layout: the long axis innermost)."""
    S = d.shape[0]
    m = _model(d, a1, a2, c1, c2)[2]
    om = np.where(ok, w, 0.0)[..., None] / ((LOCAL_DETAIL_LOG * m) ** 2 + sig[:, None, :] ** 2 + _TINY)
    om = np.ascontiguousarray(om.transpose(0, 2, 1))  # (S, 3, n)
    vt = np.ascontiguousarray(v.transpose(0, 2, 1))
    dn = d[:, None, :]
    W = np.concatenate([om, om * dn, om * dn * dn], 1)  # (S, 9, n): weights x d^0, d^1, d^2

    def state(b1, b2, k1, k2):
        f1 = np.exp(np.maximum(b1[:, None] * d, -700.0))
        f2 = np.exp(np.maximum(b2[:, None] * d, -700.0))
        r = vt - k1[:, :, None] * f1[:, None, :] - k2[:, :, None] * f2[:, None, :]
        return f1, f2, r, (om * r * r).sum(axis=(1, 2))

    e1, e2, r, J = state(a1, a2, c1, c2)
    lam = np.full(S, 1e-3)
    ch = np.arange(3)
    for _ in range(LOCAL_REFINE_ITERATIONS):
        P = np.stack([e1 * e1, e1 * e2, e2 * e2], -1)  # (S, n, 3)
        Sm = np.matmul(W, P).reshape(S, 3, 3, 3)  # [s, power, channel, product]
        orr = om * r
        Rm = np.matmul(np.concatenate([orr, orr * dn], 1), np.stack([e1, e2], -1)).reshape(S, 2, 3, 2)
        S0, S1, S2 = Sm[:, 0], Sm[:, 1], Sm[:, 2]  # (S, 3 channels, 3 products e1e1, e1e2, e2e2)
        H = np.zeros((S, N_PARAMS, N_PARAMS))
        H[:, 0, 0] = (c1 * c1 * S2[..., 0]).sum(1)
        H[:, 1, 1] = (c2 * c2 * S2[..., 2]).sum(1)
        H[:, 0, 1] = H[:, 1, 0] = (c1 * c2 * S2[..., 1]).sum(1)
        H[:, 0, 2 + ch] = H[:, 2 + ch, 0] = c1 * S1[..., 0]
        H[:, 0, 5 + ch] = H[:, 5 + ch, 0] = c1 * S1[..., 1]
        H[:, 1, 2 + ch] = H[:, 2 + ch, 1] = c2 * S1[..., 1]
        H[:, 1, 5 + ch] = H[:, 5 + ch, 1] = c2 * S1[..., 2]
        H[:, 2 + ch, 2 + ch] = S0[..., 0]
        H[:, 2 + ch, 5 + ch] = H[:, 5 + ch, 2 + ch] = S0[..., 1]
        H[:, 5 + ch, 5 + ch] = S0[..., 2]
        g = np.concatenate([(c1 * Rm[:, 1, :, 0]).sum(1)[:, None], (c2 * Rm[:, 1, :, 1]).sum(1)[:, None],
                            Rm[:, 0, :, 0], Rm[:, 0, :, 1]], 1)
        H[~free1, 0, :] = 0.0
        H[~free1, :, 0] = 0.0
        g[~free1, 0] = 0.0
        dg = np.einsum("sii->si", H)
        D = np.sqrt(dg + 1e-12 * np.maximum(dg.max(1, keepdims=True), _TINY))  # Jacobi scaling
        # (H + lam diag H) in the scaled variables: unit diagonal + lam (Marquardt's damping)
        A = H / (D[:, :, None] * D[:, None, :]) + (lam + 1e-12)[:, None, None] * np.eye(N_PARAMS)
        try:
            step = np.linalg.solve(A, (g / D)[..., None])[..., 0] / D
        except np.linalg.LinAlgError:  # a singular system despite the damping: no step this round
            step = np.zeros_like(g)
        step = np.where(np.isfinite(step), step, 0.0)
        n1 = np.clip(a1 + step[:, 0], -LOCAL_ALPHA_MAX, -LOCAL_ALPHA_MIN)
        n2 = np.minimum(np.maximum(a2 + step[:, 1], -hi), LOCAL_MERGE_RATIO * n1)
        k1 = np.maximum(c1 + step[:, 2:5], 0.0)
        k2 = np.maximum(c2 + step[:, 5:8], 0.0)
        f1, f2, rn, Jn = state(n1, n2, k1, k2)
        better = np.isfinite(Jn) & (Jn < J)
        b2 = better[:, None]
        a1, a2 = np.where(better, n1, a1), np.where(better, n2, a2)
        c1, c2 = np.where(b2, k1, c1), np.where(b2, k2, c2)
        e1, e2, r = np.where(b2, f1, e1), np.where(b2, f2, e2), np.where(b2[..., None], rn, r)
        J = np.where(better, Jn, J)
        lam = np.where(better, lam / 3.0, lam * 4.0)
    return a1, a2, c1, c2


# ------------------------------------------------------------------------------------------------ driver


def _fit_chunk(d, v, ok, w, sig, xi1, xi2, alpha1, c1, far_ok, refine):
    """Steps (b), (c) and the bookkeeping on one chunk (already normalised)."""
    S = d.shape[0]
    order = np.argsort(np.where(ok, d, np.inf), axis=1, kind="stable")
    d = np.take_along_axis(d, order, 1)
    ok = np.take_along_axis(ok, order, 1)
    w = np.take_along_axis(w, order, 1)
    v = np.take_along_axis(v, order[..., None], 1)
    c1 = np.where(far_ok[:, None], c1, _intercepts(d, v, ok, w, sig, alpha1, xi2))
    alpha2, c2, few, merged, hi = _near_fit(d, v, ok, w, sig, alpha1, c1, xi2)
    use2 = ~few & ~merged
    c1, c2 = _colour_fit(d, v, ok, w, sig, alpha1, alpha2, c1, c2, use2)
    if refine and np.any(use2):
        i = np.flatnonzero(use2)
        a1r, a2r, k1, k2 = _refine(d[i], v[i], ok[i], w[i], sig[i], alpha1[i], alpha2[i], c1[i], c2[i], far_ok[i],
                                   hi[i])
        alpha1, alpha2 = alpha1.copy(), alpha2.copy()
        alpha1[i], alpha2[i] = a1r, a2r
        c1[i], c2[i] = _colour_fit(d[i], v[i], ok[i], w[i], sig[i], a1r, a2r, k1, k2, use2[i])
    no_c2 = use2 & np.all(c2 <= 0, axis=1)
    merged |= no_c2
    alpha2 = np.where(no_c2, alpha1, alpha2)
    sigm = _signal(v, ok, sig)
    m = _model(d, alpha1, alpha2, c1, c2)[2]
    use = sigm & (m > np.sqrt(_TINY))
    lr = np.where(use, np.log(np.where(use, v, 1.0)) - np.log(np.where(use, m, 1.0)), 0.0)
    n_sig = np.count_nonzero(use, axis=(1, 2))
    rms = np.sqrt((lr * lr).sum(axis=(1, 2)) / np.maximum(n_sig, 1))
    flags = np.zeros(S, np.uint8)
    flags |= np.where(sigm.any(axis=(1, 2)), FLAG_MEASURED, 0).astype(np.uint8)
    flags |= np.where(few, FLAG_FEW_POINTS, 0).astype(np.uint8)
    flags |= np.where(merged & ~few, FLAG_ALPHA_MERGED, 0).astype(np.uint8)
    flags |= np.where(~far_ok, FLAG_NO_FAR_SIGNAL, 0).astype(np.uint8)
    return alpha1, alpha2, c1, c2, flags, rms, np.count_nonzero(ok, axis=1)


def fit_local(d, values, valid=None, weights=None, noise=None, xi1: float = LOCAL_XI1_MM,
              xi2: float = LOCAL_XI2_MM, alpha1_prior=None, refine: bool = True) -> LocalFit:
    """Fit ``m(d)`` to every laser spot's samples (§7.1), vectorised over spots.

    ``d (S, n)`` mm: 3D distance of each sample to the spot's sub-pixel peak (hit point);
    ``values (S, n, 3)``: the R_d estimates (any unit, e.g. mm^-2; may be <= 0 from noise);
    ``valid (S, n) bool`` (default all; non-finite samples are always invalid); ``weights (S, n)`` >= 0
    (default 1); ``noise``: sigma of the values, ``(S, 3)``, ``(3,)``, a scalar or ``None`` (0);
    ``xi1, xi2`` mm (the paper: 3 and 1); ``alpha1_prior`` (mm^-1, a scalar or ``(S,)``): the far exponent
    of spots without far signal — by default the median of this call's good spots
    (:func:`robust_prior`; ``LOCAL_ALPHA1_DEFAULT`` if fewer than ``LOCAL_PRIOR_MIN_SPOTS``).
    Returns a :class:`LocalFit`; never NaN or Inf.
    """
    d, v, ok, w, sig = _prepare(d, values, valid, weights, noise)
    S = d.shape[0]
    if not (np.isfinite(xi1) and np.isfinite(xi2) and 0 < xi2 <= xi1):
        raise InputError(f"xi1={xi1}, xi2={xi2} mm", fix="need 0 < xi2 <= xi1 (the paper: xi1 = 3, xi2 = 1)")
    params = np.zeros((S, N_PARAMS))
    flags = np.zeros(S, np.uint8)
    rms = np.zeros(S)
    n_used = np.zeros(S, np.int64)
    alpha1 = np.zeros(S)
    c1 = np.zeros((S, 3))
    far_ok = np.zeros(S, bool)
    scales = np.ones(S)
    step = max(16, min(CHUNK_SPOTS, CHUNK_SAMPLES // max(d.shape[1], 1)))
    chunks = [slice(i, min(i + step, S)) for i in range(0, S, step)]
    for sl in chunks:
        scales[sl], vn, sn = _normalise(v[sl], ok[sl], sig[sl])
        alpha1[sl], c1[sl], far_ok[sl] = _far_fit(d[sl], vn, ok[sl], w[sl], sn, xi1)
    if alpha1_prior is None:
        good = alpha1[far_ok]
        prior = np.full(S, float(np.median(good)) if good.size >= LOCAL_PRIOR_MIN_SPOTS else LOCAL_ALPHA1_DEFAULT)
    else:
        prior = np.asarray(alpha1_prior, dtype=np.float64)
        prior = np.full(S, float(prior)) if prior.ndim == 0 else prior
        if prior.shape != (S,) or not np.all(np.isfinite(prior)):
            raise InputError(f"alpha1_prior has shape {np.shape(alpha1_prior)} or non-finite values",
                             fix=f"give a finite scalar or ({S},) array of exponents (mm^-1, < 0)")
    prior = np.clip(prior, -LOCAL_ALPHA_MAX, -LOCAL_ALPHA_MIN)
    alpha1 = np.where(far_ok, alpha1, prior)
    for sl in chunks:
        vn = v[sl] / scales[sl, None, None]
        sn = sig[sl] / scales[sl, None]
        a1, a2, k1, k2, fl, rm, nu = _fit_chunk(d[sl], vn, ok[sl], w[sl], sn, xi1, xi2, alpha1[sl], c1[sl],
                                                far_ok[sl], refine)
        params[sl, ALPHA1] = a1
        params[sl, ALPHA2] = a2
        params[sl, C1] = k1 * scales[sl, None]
        params[sl, C2] = k2 * scales[sl, None]
        flags[sl], rms[sl], n_used[sl] = fl, rm, nu
    params = np.where(np.isfinite(params), params, 0.0)
    params[:, C1] = np.clip(params[:, C1], 0.0, _C_MAX)
    params[:, C2] = np.clip(params[:, C2], 0.0, _C_MAX)
    return LocalFit(params.astype(np.float32), flags, np.where(np.isfinite(rms), rms, 0.0).astype(np.float32),
                    n_used.astype(np.int32))


def robust_prior(fits: LocalFit | Sequence[LocalFit]) -> float:
    """The far exponent ``alpha1`` (mm^-1) to use where a spot has no far signal: the median over the
    spots of ``fits`` (one :class:`LocalFit` or several batches) that were measured and had far signal;
    ``LOCAL_ALPHA1_DEFAULT`` when there are fewer than ``LOCAL_PRIOR_MIN_SPOTS`` of them."""
    parts = [fits] if isinstance(fits, LocalFit) else list(fits)
    a = [f.params[:, ALPHA1][((f.flags & FLAG_MEASURED) != 0) & ((f.flags & FLAG_NO_FAR_SIGNAL) == 0)] for f in parts]
    a = np.concatenate(a) if a else np.zeros(0)
    return float(np.median(a)) if a.size >= LOCAL_PRIOR_MIN_SPOTS else float(LOCAL_ALPHA1_DEFAULT)


# ------------------------------------------------------------------------------------- correction texture


def accumulate_correction(texel_idx, m, values, valid, weights, n_texels: int, noise=None):
    """One batch of the correction texture: per texel the weighted sum of ``log(m / v)`` (§7.1).

    ``texel_idx (S, n)`` int: flat texel of each sample; ``m (S, n, 3)``: the fitted ``m(d)`` at the sample
    (:meth:`LocalFit.evaluate`); ``values (S, n, 3)``: the measured values (same units); ``valid (S, n)``
    bool; ``weights (S, n)`` >= 0 or ``None``; ``n_texels``; ``noise`` sigma ``(S, 3)``, ``(3,)``, scalar
    or ``None`` (then ``LOCAL_C_NOISE_REL`` of the spot's fitted peak per channel).
    Data and fit are floored at ``LOCAL_C_FLOOR_SIGMA`` sigmas (both in the noise: ratio 1; never a division
    by zero); each sample's ``log`` ratio is clipped at ``+-2 log C_CLAMP`` (one bad sample cannot dominate)
    and weighted by ``w * q / (1 + q)``, ``q = (min_c m_c / sigma_c / LOCAL_C_SNR_HALF)^2`` (samples in the noise
    say nothing about the surface). Returns ``(log_sum (n_texels, 3) float64, weight_sum (n_texels,) float64)``;
    add them over batches and views, then :func:`finish_correction`.
    """
    idx = np.asarray(texel_idx)
    if idx.ndim != 2 or not np.issubdtype(idx.dtype, np.integer):
        raise InputError(f"texel_idx has shape {idx.shape} and dtype {idx.dtype}, expected (S, n) integers")
    S, n = idx.shape
    mm = np.asarray(m, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    if mm.shape != (S, n, 3) or v.shape != (S, n, 3):
        raise InputError(f"m {mm.shape} and values {v.shape} must both be ({S}, {n}, 3)")
    ok = np.ones((S, n), bool) if valid is None else np.asarray(valid, dtype=bool)
    w = np.ones((S, n)) if weights is None else np.asarray(weights, dtype=np.float64)
    if ok.shape != (S, n) or w.shape != (S, n):
        raise InputError(f"valid {ok.shape} and weights {w.shape} must both be ({S}, {n})")
    n_texels = int(n_texels)
    ok = ok & np.all(np.isfinite(mm), 2) & np.all(np.isfinite(v), 2) & np.isfinite(w) & (w > 0)
    if np.any(ok & ((idx < 0) | (idx >= n_texels))):
        raise InputError(f"texel_idx outside [0, {n_texels})",
                         fix="pass flat texel indices (i * size + j) of the atlas")
    mm = np.where(ok[..., None], mm, 0.0)
    v = np.where(ok[..., None], v, 0.0)
    if noise is None:
        sig = LOCAL_C_NOISE_REL * np.max(np.maximum(mm, 0.0), axis=1) if n else np.zeros((S, 3))
    else:
        sig = _noise_array(noise, S)
    sig = np.maximum(sig, EPS_DIV)
    floor = LOCAL_C_FLOOR_SIGMA * sig[:, None, :]
    lr = np.log(np.maximum(mm, floor)) - np.log(np.maximum(v, floor))
    lim = 2.0 * np.log(C_CLAMP)
    lr = np.clip(lr, -lim, lim)
    snr = np.min(np.maximum(mm, 0.0) / sig[:, None, :], axis=2) / LOCAL_C_SNR_HALF
    q = snr * snr
    wt = np.where(ok, w * q / (1.0 + q), 0.0)
    flat = np.where(ok, idx, 0).ravel()
    wsum = np.bincount(flat, weights=wt.ravel(), minlength=n_texels)
    lsum = np.stack([np.bincount(flat, weights=(wt * lr[..., c]).ravel(), minlength=n_texels) for c in range(3)], 1)
    return lsum, wsum


def finish_correction(log_sum, weight_sum, min_weight: float = 0.0):
    """The correction texture from accumulated sums: ``log_sum (T, 3)``, ``weight_sum (T,)`` ->
    ``C (T, 3) float32`` (``exp`` of the weighted mean log ratio, clamped to ``[1 / C_CLAMP, C_CLAMP]``;
    1 where ``weight_sum <= min_weight``: no information) and ``clamped (T,) bool`` (the mean hit the clamp
    in some channel: set ``FLAG_C_CLAMPED``)."""
    ls = np.asarray(log_sum, dtype=np.float64)
    ws = np.asarray(weight_sum, dtype=np.float64)
    if ls.ndim != 2 or ls.shape[1] != 3 or ws.shape != (ls.shape[0],):
        raise InputError(f"log_sum {ls.shape} and weight_sum {ws.shape} must be (T, 3) and (T,)")
    has = np.isfinite(ws) & (ws > max(float(min_weight), 0.0)) & np.all(np.isfinite(ls), 1)
    mean = np.where(has[:, None], ls / np.where(has, ws, 1.0)[:, None], 0.0)
    lim = np.log(C_CLAMP)
    clamped = has & np.any(np.abs(mean) >= lim * (1.0 - 1e-9), axis=1)
    return np.exp(np.clip(mean, -lim, lim)).astype(np.float32), clamped


# ------------------------------------------------------------------------------------- receiving texels


def kernel_for_texels(peak_uv, size: int):
    """The four atlas texels around each sub-pixel peak and their bilinear weights (§7.1).

    ``peak_uv (S, 2)`` atlas uv of the spot's peak (texel (i, j) has its centre at ``((j + 0.5) / size,
    (i + 0.5) / size)``), ``size`` texels per side -> ``texels (S, 4) int64`` flat indices ``i * size + j``
    in the order (i0, j0), (i0, j0 + 1), (i0 + 1, j0), (i0 + 1, j0 + 1), and ``weights (S, 4) float64``
    (sum 1). At the atlas border the indices are clamped (a texel may appear twice; weights still sum 1).
    Empty or gutter texels are the caller's business (the atlas' ``link``).
    """
    uv = np.asarray(peak_uv, dtype=np.float64)
    size = int(size)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise InputError(f"peak_uv has shape {uv.shape}, expected (S, 2)")
    if size < 1:
        raise InputError(f"atlas size {size}", fix="size is the number of texels per side (>= 1)")
    if not np.all(np.isfinite(uv)):
        raise InputError("peak_uv holds NaN or Inf", fix="drop spots without an atlas position")
    x = np.clip(uv[:, 0] * size - 0.5, 0.0, size - 1.0)
    y = np.clip(uv[:, 1] * size - 0.5, 0.0, size - 1.0)
    j0 = np.minimum(np.floor(x).astype(np.int64), max(size - 2, 0))
    i0 = np.minimum(np.floor(y).astype(np.int64), max(size - 2, 0))
    fx, fy = x - j0, y - i0
    j1, i1 = np.minimum(j0 + 1, size - 1), np.minimum(i0 + 1, size - 1)
    texels = np.stack([i0 * size + j0, i0 * size + j1, i1 * size + j0, i1 * size + j1], 1)
    weights = np.stack([(1 - fy) * (1 - fx), (1 - fy) * fx, fy * (1 - fx), fy * fx], 1)
    return texels, weights


__all__ = ["LocalFit", "fit_local", "robust_prior", "accumulate_correction", "finish_correction",
           "kernel_for_texels"]
