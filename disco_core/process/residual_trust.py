"""How far the residual is trusted: chosen by the scan's own withheld spots (paper §6.1-§6.2; model selection).

**Why.** The prior-residual global term (:mod:`.residual`) is ``F = P_vertex * q``: a homogeneous
dipole fitted to the scan times the measured residual. Where the material varies (veins, a painted
patch) the residual carries it; where the material is nearly homogeneous, a residual estimated from a
sparse, noisy scan (a few spots per transport vertex, noise of the frames, the spots' own offsets) adds
more error than it removes — on a nearly homogeneous tuning figure the model with the full residual
lost to the homogeneous dipole under every light, and the prior alone did better. Which case a scan is
cannot be told from its ground truth (a real scan has none), but it can be told from the scan itself.

**How** (K-fold cross-validation over the distinct spots; cameras at one turntable angle share their
spots, so the folds are over distinct laser hit points, not frames):

1. the distinct spots are dealt into ``TRUST_FOLDS`` folds at random (``TRUST_SEED``);
2. per fold, the residual is estimated from the *other* folds' spots only
   (:func:`.residual.estimate` with ``spot_weight``: bandwidths, transfer and hole filling as in the
   real run);
3. each withheld spot's samples are predicted as ``P_spot(s, r) * q~(r, s)^lam`` — the prior through
   the spot's own beam (:func:`.prior.spot_prior`) times the residual interpolated at the spot's entry
   (its barycentrics on the transport mesh), raised to the trust ``lam``;
4. the prediction error ``sum w (y - pred)^2`` (w: the viewing confidence; linear, as relit images
   add F's entries up) is summed over the folds, per colour, for every ``lam`` of ``TRUST_GRID``
   (0: the fitted homogeneous material alone; 1: the residual as estimated), refined by a parabola
   through the grid's best point and its neighbours;
5. the real run's residual (all spots) becomes ``q^lam`` per colour.

The noise of the frames adds the same amount to every ``lam``'s error (the withheld samples do not
depend on it), so it does not bias the choice. A residual estimated from ``(K-1)/K`` of the spots is
noisier than the real run's, so the chosen ``lam`` errs on the side of the prior (with two folds,
half the spots). The cross-validated relative errors of both ends are in the statistics — what the
scan says about itself: how much better than a homogeneous material its measured transport predicts
light it was not fitted to.

``criterion="light"`` chooses by the error of the sums over a view's withheld spots instead (the frames
lit together: a broad light); both are in the statistics.

``ProcessOptions.global_term.residual_trust`` (``--residual-trust``): 1 (default) keeps the residual as
estimated, ``None`` (``cv``) chooses, another number in [0, 1] fixes ``lam``. Measured on the tuning
scenes (docs/tuning.md): the chosen trust (about 1/2) lowers the relit error of a nearly homogeneous
figure under every light but raises that of a cow whose residual carries a painted patch, so it is not
the default yet.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..geometry.mesh import Mesh
from .exit_factor import spot_columns
from .holefill import FillOptions
from .prior import BeamHits, Prior, spot_prior
from .residual import ResidualOptions, estimate
from .shape_prior import at_spots
from .spot_samples import distinct_spots

TRUST_GRID = (0.0, 0.25, 0.5, 0.75, 1.0)  # the trusts tried (0: prior alone, 1: full residual)
TRUST_FOLDS = 2  # folds over the distinct spots
TRUST_SEED = 0  # the folds' random deal (reproducible runs)


@dataclass
class Trust:
    """``lam (3,)`` per colour in [0, 1] and statistics (errors per grid point, seconds)."""

    lam: np.ndarray
    stats: dict


def prediction_errors(mesh: Mesh, samples, spots: dict, beams: BeamHits, prior: Prior, q: np.ndarray,
                      held: np.ndarray, grid=TRUST_GRID, cache: dict | None = None,
                      kappa: np.ndarray | None = None) -> dict:
    """The errors of predicting the ``held (n_spots,)`` spots' samples by ``P_spot q~^lam`` for each ``lam`` of
    ``grid``, per colour: ``"spot"`` ``(len(grid), 3)`` the weighted squared error over the samples,
    ``"light"`` the same of their sums over a view's withheld spots (the frames lit together: a broad
    light, as relit images see it), and ``"spot_energy"``, ``"light_energy"`` ``(3,)`` the weighted sums of
    the squared measurements. ``q (N, N, 3)`` the residual on ``mesh`` (the samples' mesh); ``cache``: spot
    priors by distinct spot; ``kappa``: the shape factor (:mod:`.shape_prior`), multiplying the prior."""
    spot_of, first = distinct_spots(spots)
    cache = {} if cache is None else cache
    C = spot_columns(mesh.faces, spots, None, mesh.n_vertices)  # (s, N): entry at the spot's barycentrics
    grid = np.asarray(grid, float)
    out = {"spot": np.zeros((grid.size, 3)), "light": np.zeros((grid.size, 3)), "spot_energy": np.zeros(3),
           "light_energy": np.zeros(3)}
    qT: dict[int, np.ndarray] = {}
    for blk in samples.blocks:
        sel = held[blk.spots]
        if not sel.any():
            continue
        c, ids = blk.color, blk.spots[sel]
        need = [u for u in np.unique(spot_of[ids]) if u not in cache]
        if need:
            Pn = spot_prior(prior, mesh, beams, first[need]).astype(np.float32)
            Pn *= at_spots(kappa, mesh.faces, spots["face"][first[need]], spots["bary"][first[need]])
            cache.update(zip(need, Pn))
        Ps = np.stack([cache[u][blk.rows, c] for u in spot_of[ids]]).astype(np.float64)  # (a, n)
        if c not in qT:
            qT[c] = np.ascontiguousarray(np.asarray(q[:, :, c], np.float32).T)  # [k, r]
        Qs = np.asarray(C[ids] @ qT[c])[:, blk.rows].astype(np.float64)  # (a, n): q~(r, s)
        lnQ = np.log(np.maximum(Qs, 1e-30))
        y = blk.values[sel].astype(np.float64)
        m = np.ones(y.shape) if blk.mask is None else blk.mask[sel].astype(np.float64)
        w = blk.conf[None, :].astype(np.float64) * m
        wr = blk.conf.astype(np.float64)  # a row of the summed light: its masked samples left out of both sides
        ys = np.sum(y * m, axis=0)
        out["spot_energy"][c] += float(np.sum(w * y * y))
        out["light_energy"][c] += float(np.sum(wr * ys * ys))
        for i, lam in enumerate(grid):
            pred = Ps * np.exp(lam * lnQ)
            out["spot"][i, c] += float(np.sum(w * (y - pred) ** 2))
            out["light"][i, c] += float(np.sum(wr * (ys - np.sum(pred * m, axis=0)) ** 2))
    return out


def _refine(grid: np.ndarray, e: np.ndarray) -> float:
    """The minimum of a parabola through the grid's best point and its neighbours (the best point at an end)."""
    i = int(np.argmin(e))
    if i == 0 or i == grid.size - 1:
        return float(grid[i])
    x, y = grid[i - 1:i + 2], e[i - 1:i + 2]
    a = np.polyfit(x, y, 2)
    if a[0] <= 0:
        return float(grid[i])
    return float(np.clip(-a[1] / (2 * a[0]), x[0], x[2]))


def choose_trust(mesh: Mesh, samples, spots: dict, beams: BeamHits, prior: Prior,
                 options: ResidualOptions | None = None, fill: FillOptions | None = None, folds: int = TRUST_FOLDS,
                 grid=TRUST_GRID, seed: int = TRUST_SEED, criterion: str = "spot",
                 kappa: np.ndarray | None = None) -> Trust:
    """The residual's trust per colour by K-fold cross-validation over the distinct spots (module docstring).
    ``mesh`` is the samples' (transport) mesh; returns lam = 1 when there are too few spots to split."""
    if criterion not in ("spot", "light"):
        raise InputError(f"criterion {criterion!r}", "choose_trust", "use 'spot' or 'light'")
    t0 = time.perf_counter()
    grid = np.asarray(grid, float)
    spot_of, first = distinct_spots(spots)
    n = first.size
    if n < 4 * folds:
        return Trust(np.ones(3), {"skipped": f"{n} distinct spots: too few to withhold any", "lam": [1.0] * 3})
    fold_of = np.random.default_rng(seed).permutation(n) % folds
    tot: dict = {}
    cache: dict = {}
    for f in range(folds):
        held = fold_of[spot_of] == f
        rr = estimate(mesh, samples, spots, beams, prior, options, fill, spot_weight=(~held).astype(np.float64),
                      kappa=kappa)
        for k, v in prediction_errors(mesh, samples, spots, beams, prior, rr.q, held, grid, cache, kappa).items():
            tot[k] = tot.get(k, 0.0) + v
    rel = {k: np.sqrt(tot[k] / np.maximum(tot[k + "_energy"], 1e-300)[None, :]) for k in ("spot", "light")}
    err, energy = tot[criterion], tot[criterion + "_energy"]
    lam = np.array([_refine(grid, err[:, c]) if energy[c] > 0 else 1.0 for c in range(3)])
    stats = {"lam": [float(x) for x in lam], "criterion": criterion, "grid": [float(x) for x in grid],
             "folds": int(folds), "distinct_spots": int(n),
             # [grid point][colour]: the relative error of the withheld spots' samples and of their sums
             "cv_rel_error": [[float(x) for x in row] for row in rel[criterion]],
             "cv_rel_error_spot": [[float(x) for x in row] for row in rel["spot"]],
             "cv_rel_error_light": [[float(x) for x in row] for row in rel["light"]],
             "cv_rel_error_prior": [float(x) for x in rel[criterion][0]],
             "cv_rel_error_full": [float(x) for x in rel[criterion][-1]],
             "seconds": time.perf_counter() - t0}
    return Trust(lam, stats)


def apply_trust(q: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """``q^lam`` per colour, in place where it can (``q (N, N, 3)`` positive; lam = 1 leaves a colour alone)."""
    for c in range(3):
        if lam[c] != 1.0:
            q[:, :, c] = np.exp(np.float32(lam[c]) * np.log(np.maximum(q[:, :, c], np.float32(1e-30))))
    return q


__all__ = ["Trust", "choose_trust", "apply_trust", "prediction_errors", "TRUST_GRID", "TRUST_FOLDS",
           "TRUST_SEED"]
