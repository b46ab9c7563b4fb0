"""The exit side at the user's resolution: a per-vertex factor of F (paper §6.1, §6.3; reciprocity, §3).

**Why.** The prior-residual global term (:mod:`.residual`) estimates the residual on a transport mesh
about one spot spacing apart (:mod:`.transport`) and carries it to the user's mesh by interpolation. The
columns (where light enters) cannot be finer than the spots, but the rows (where it leaves) were measured
by the cameras at every vertex — and the interpolation throws that away. A surface feature a few spot
spacings wide, a painted patch 10 mm across with spots 2.9 mm apart, came out blurred and far too bright
(F inside the patch 2-19x the truth on a tuning cow; the detail texture cannot help, since it is
normalised to leave the vertices' radiosity unchanged, §6.3).

**How.** The accepted spots' samples are read a second time at the user mesh's vertices
(:func:`.resample.resample_capture` with ``splat=False``; the same samples when F is estimated on the
user's mesh). The model predicts each sample ``y_sr`` (spot s, row r) as

    pred_sr = a(r) * a(s) * P_spot(s, r) * q~(r, s)

with ``P_spot`` the prior through the spot's beam into r's hat on the user mesh (:func:`.prior.spot_prior`,
the measurement's own form), ``q~`` the interpolated residual at row r for light entering at the spot
(``P q P^T`` at the spot's barycentrics), ``a(s)`` the factor interpolated at the spot's hit (light
entering there passes the same surface: reciprocity), and ``a`` per vertex and colour, solved as a fixed
point of the ratio of sums ``a(r) = sum_s w y_sr / sum_s w a(s) P_spot q~`` (half steps in ``ln a``: a
full step swings between ``a^2`` and 1 where the nearby spots share r's factor) over the samples the model
predicts ``FACTOR_MIN_SNR`` noise sigmas above zero (selected by the prediction, so the selection does not
bias the ratio). Each vertex's estimate is shrunk towards 1 by its own noise (empirical Bayes in ``ln a``:
``ln a * tau^2 / (tau^2 + var)``; ``var`` from the two halves of the spots, even and odd, ``(ln a_even -
ln a_odd)^2 / 4`` averaged over the mesh and divided among the vertices by their effective sample counts;
``tau^2`` the spread of ``ln a`` over the mesh beyond that noise), so a clean scan keeps its detail and a
noisy one is not speckled by it.
F then becomes ``a(r) F[r, k] a(k)`` (:func:`.residual.form`), symmetric as before.

The paper's estimator (``--global-estimator paper``) has rows at vertex resolution already and does not
use this. For the residual estimator it is **off by default** (``--exit-factor`` turns it on): on the
tuning cow it brings the painted patch's interior from 2-19x the truth to within the hat average's own
excess, but a few regions (hooves near the ground, where the frames show more light than any reciprocal
transport explains — interreflection, grazing views) are brightened several-fold by ``a(r) a(k)``, and
the relit error rises (docs/processing.md).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..geometry.mesh import Mesh
from .prior import BeamHits, Prior, spot_prior
from .spot_samples import distinct_spots

FACTOR_MIN_SNR = 3.0  # samples the model predicts at least this many noise sigmas above zero
FACTOR_CLAMP = 20.0  # a stays within [1 / clamp, clamp]
FACTOR_ITERATIONS = 16  # fixed-point rounds (the entry side a(s) of the spots near r), half steps in ln a
FACTOR_MIN_SAMPLES = 4  # a vertex with fewer usable samples keeps a = 1


@dataclass
class ExitFactor:
    """``a (N, 3) float32`` per vertex and colour (1 where nothing was measured) and statistics."""

    a: np.ndarray
    stats: dict


def spot_columns(mesh_faces: np.ndarray, spots: dict, P: sp.csr_matrix | None, n_user: int) -> sp.csr_matrix:
    """``(n_spots, N_transport)`` sparse: the spots' entry through their barycentrics on the user mesh,
    carried to the transport mesh by ``P`` (``None``: the user mesh is the transport mesh)."""
    f = mesh_faces[np.asarray(spots["face"], np.int64)]  # (s, 3)
    b = np.asarray(spots["bary"], np.float64)
    s = f.shape[0]
    B = sp.csr_matrix((b.ravel(), (np.repeat(np.arange(s), 3), f.ravel())), shape=(s, n_user))
    return B if P is None else (B @ P).tocsr()


def _shrink(ln_a: np.ndarray, var: np.ndarray, has: np.ndarray) -> tuple[np.ndarray, float]:
    """``ln a * tau^2 / (tau^2 + var)`` on the vertices ``has``; 0 elsewhere; returns it and ``tau^2``."""
    out = np.zeros_like(ln_a)
    if not has.any():
        return out, 0.0
    x, v = ln_a[has], var[has]
    tau2 = max(float(np.var(x) - np.mean(v)), 1e-6)
    out[has] = x * tau2 / (tau2 + v)
    return out, tau2


def estimate_exit_factor(mesh: Mesh, samples, spots: dict, beams: BeamHits, prior: Prior, q: np.ndarray,
                         P: sp.csr_matrix | None, progress=None) -> ExitFactor:
    """The exit factor (module docstring). ``samples``: :class:`~.spot_samples.SpotSamples` on ``mesh``
    (the user's), ``spots`` their spot table (faces on ``mesh``), ``beams`` their beams on ``mesh``, ``q
    (Nt, Nt, 3)`` the hole-filled residual on the transport mesh, ``P (N, Nt)`` the interpolation (None:
    the same mesh)."""
    t0 = time.perf_counter()
    N = mesh.n_vertices
    C = spot_columns(mesh.faces, spots, P, N)  # (s, Nt)
    spot_of, first = distinct_spots(spots)  # cameras at one turntable angle share spots
    prior_cache: dict[int, np.ndarray] = {}
    r_all, s_all, c_all, y_all, p_all, w_all = [], [], [], [], [], []
    t_prior = 0.0
    qT: dict[int, np.ndarray] = {}
    for bi, blk in enumerate(samples.blocks):
        c = blk.color
        t1 = time.perf_counter()
        need = [u for u in np.unique(spot_of[blk.spots]) if u not in prior_cache]
        if need:
            prior_cache.update(zip(need, spot_prior(prior, mesh, beams, first[need]).astype(np.float32)))
        t_prior += time.perf_counter() - t1
        Ps = np.stack([prior_cache[u][blk.rows, c] for u in spot_of[blk.spots]])  # (a, n)
        if c not in qT:
            qT[c] = np.ascontiguousarray(np.asarray(q[:, :, c], np.float32).T)
        Qt = np.asarray(C[blk.spots] @ qT[c]).T  # (Nt, a): q~ at the spot's entry
        Qr = Qt if P is None else np.asarray(P[blk.rows] @ Qt)  # rows of the user mesh
        if P is None:
            Qr = Qr[blk.rows]
        pred = Ps * Qr.T  # (a, n)
        sig = blk.sigma()
        ok = pred >= FACTOR_MIN_SNR * sig
        if blk.mask is not None:
            ok &= blk.mask
        ai, ni = np.nonzero(ok)
        r_all.append(blk.rows[ni].astype(np.int32))
        s_all.append(blk.spots[ai].astype(np.int32))
        c_all.append(np.full(ai.size, c, np.int8))
        y_all.append(blk.values[ai, ni].astype(np.float32))
        p_all.append(pred[ai, ni].astype(np.float32))
        w_all.append(blk.conf[ni].astype(np.float32))
        if progress is not None:
            progress(bi + 1, len(samples.blocks))
    r, s, ch = (np.concatenate(x) if x else np.zeros(0, np.int32) for x in (r_all, s_all, c_all))
    y, p, w = (np.concatenate(x).astype(np.float64) if x else np.zeros(0) for x in (y_all, p_all, w_all))
    del r_all, s_all, c_all, y_all, p_all, w_all
    faces = mesh.faces[np.asarray(spots["face"], np.int64)]
    bary = np.asarray(spots["bary"], np.float64)
    a = np.ones((N, 3))
    tau2 = [0.0, 0.0, 0.0]
    n_vertices = [0, 0, 0]
    idx = r.astype(np.int64) * 3 + ch
    count = np.bincount(idx, minlength=3 * N).reshape(N, 3)
    half = (s % 2).astype(bool)  # the split halves: even and odd spots
    noise_var = [0.0, 0.0, 0.0]
    for _ in range(FACTOR_ITERATIONS):
        a_s = np.einsum("sj,sjc->sc", bary, a[faces])[s, ch]  # the entry side at each sample's spot
        x = w * a_s * p
        num = np.bincount(idx, weights=w * y, minlength=3 * N).reshape(N, 3)
        den = np.bincount(idx, weights=x, minlength=3 * N).reshape(N, 3)
        sq = np.bincount(idx, weights=x * x, minlength=3 * N).reshape(N, 3)
        halves = [(np.bincount(idx[m], weights=(w * y)[m], minlength=3 * N).reshape(N, 3),
                   np.bincount(idx[m], weights=x[m], minlength=3 * N).reshape(N, 3)) for m in (half, ~half)]
        good = (den > 0) & (count >= FACTOR_MIN_SAMPLES) & (num > 0)
        raw = np.where(good, num / np.where(good, den, 1.0), 1.0)
        ln_raw = np.log(np.clip(raw, 1.0 / FACTOR_CLAMP, FACTOR_CLAMP))
        # the estimate's noise from its two halves, (ln a_even - ln a_odd)^2 / 4, averaged over the mesh and
        # spread over the vertices by their effective sample counts (den^2 / sum x^2)
        both = good & (halves[0][0] > 0) & (halves[0][1] > 0) & (halves[1][0] > 0) & (halves[1][1] > 0)
        n_eff = np.where(good, den ** 2 / np.where(good, sq, 1.0), 0.0)
        target = np.zeros((N, 3))
        for c in range(3):
            b = both[:, c]
            n_vertices[c] = int(good[:, c].sum())
            if b.sum() < 8:
                continue
            la = [np.log(h[0][b, c] / h[1][b, c]) for h in halves]
            d2 = (la[0] - la[1]) ** 2 / 4.0
            v0 = float(np.mean(d2 * n_eff[b, c]))  # noise variance times the effective count
            noise_var[c] = v0 / float(np.mean(n_eff[b, c]))
            var_ln = np.where(good[:, c], v0 / np.maximum(n_eff[:, c], 1e-9), np.inf)
            target[:, c], tau2[c] = _shrink(ln_raw[:, c], var_ln, good[:, c])
        # a geometric-mean step: the plain update a <- raw swings between a^2 and 1 where the spots near r
        # share its factor (raw ~ a(r) a(s) / a_old(s)); halving the step in ln a converges (as in Sinkhorn's
        # symmetric scaling)
        a = np.exp(0.5 * (np.log(a) + target))
    a32 = a.astype(np.float32)
    stats = {"samples": int(y.size), "vertices_measured": n_vertices,
             "tau": [float(np.sqrt(t)) for t in tau2], "noise": [float(np.sqrt(v)) for v in noise_var],
             "quantiles": {q_: [float(np.quantile(a[:, c], q_)) for c in range(3)] for q_ in (0.0, 0.01, 0.5, 0.99, 1.0)},
             "prior_seconds": t_prior, "seconds": time.perf_counter() - t0}
    return ExitFactor(a32, stats)


__all__ = ["ExitFactor", "estimate_exit_factor", "spot_columns", "FACTOR_MIN_SNR", "FACTOR_CLAMP", "FACTOR_ITERATIONS",
           "FACTOR_MIN_SAMPLES"]
