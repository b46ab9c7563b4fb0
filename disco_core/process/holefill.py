"""Hole filling of the global term F (paper §6.2), with the filters of :mod:`.filtering`.

Input: ``F (N, N, 3)`` mm^-2, ``F[r, k]`` light in at vertex k, out at vertex r, with ``observed (N, N)``
entries, ``lit (N,)`` and optionally ``weight (N, N)`` (confidence mass of each observation).
Everything is filtered in the paper's space: the logarithm, in luminance + chromaticity
(``ln Y, u', v'`` — ``color_space="yuv"``) or per channel (``"rgb"``). Before the log every channel is
clamped to ``floor_rk = max(log_floor_abs, log_floor_rel * sqrt(peak_r * peak_k))`` (``peak_k`` the
largest known luminance of column k; the geometric mean keeps the floor symmetric), so zeros,
negative noise and values spanning 120 dB all have finite logs.

The steps, in the paper's order:

1. **Symmetrise** (mask-aware, in linear RGB): where only one of ``(r,k), (k,r)`` is observed it is
   copied to the other (light transport is reciprocal — this fills many entries for free); where both
   are, they are averaged, weighted by ``weight`` if given. These entries are "known" from now on.
   *Addition:* every diagonal ``F_kk`` still unknown (never-lit vertices, or a spot hidden from the
   cameras) is then filled by the paper's **diagonal interpolation** — filtering the diagonal
   ``F_nn`` over the one-ring — and used as a fixed value in steps 2 and 4 (the paper does this for
   never-lit columns only; a column filter cannot create the peak at its own light point). A diagonal
   with no known diagonal in reach on the mesh is left to steps 2 and 4.
2. **Columns**: in every lit column k the missing rows r are filtered over the one-ring of r.
3. **Symmetrise** (measured beats interpolated; two interpolated values are averaged).
4. **Never-lit columns**: after step 3 the only unknowns are the block ``C x C`` of never-lit
   vertices. **Far interpolation** fills ``F_kc`` from ``F_kn``, ``n`` in the one-ring of c — a filter
   across the column index, so every row k of the block has the same unknown set C (one
   factorisation, ``|C| * 3`` right-hand sides), with the diagonal ``F_kk`` of step 1 held fixed.
   **Close points** ``(k, c)``, ``k`` in the one-ring of ``c``, are then set to
   ``close_blend * D_kc + (1 - close_blend) * far_kc``. The diagonal-neighbour estimate ``D_kc`` is
   Figure 6's rule: the diagonal neighbours of ``(k, c)`` are the ``F_nn``, ``n`` in the one-ring of
   c, and the value a diagonal neighbour contributes is the *distance-weighted average response of its
   one-ring vertices at the same distance*: ``G_n(e_kc) = sum_m phi_m F_mn / sum_m phi_m`` over
   ``m`` in the one-ring of n, ``phi_m = 1 / (|e_mn - e_kc| + s)`` (``s`` =
   ``CLOSE_DISTANCE_SOFTENING_REL`` times the median edge); ``D_kc = sum_n w_cn G_n(e_kc) /
   sum_n w_cn``. Responses ``F_mn`` that are themselves unknown close points make ``D = A D + b`` one
   sparse linear system over all close points (it transports the near-field response of lit
   neighbours into the never-lit region). ``far_kc`` is the far interpolation at ``(k, c)``, i.e. the
   one-ring average of row k at c. Direct solver: ``D`` is solved exactly; the far field is solved
   with the diagonal fixed; then, until they settle (``FAR_OUTER_TOL``), the close points are set to
   the blend and the far interpolation is solved again with the diagonal *and* the close points fixed
   (per-row point constraints on one shared factorisation, by the capacitance method of
   :func:`.constrained_solve`), so far field and close points converge together. Explicit solver:
   one iteration updates the far entries by the far rule, an auxiliary ``D`` by the diagonal-neighbour
   rule ``D += alpha (A D + b - D)``, and the close points by ``alpha (close_blend D +
   (1 - close_blend) far - x)`` — the same steady state.
5. **Symmetrise** at the end, back to linear RGB.

Memory: the ``(N, N, 3)`` filter-space array is float32 (:data:`FILTER_DTYPE`; log values keep ~1e-6
absolute precision there); the output array holds the step-1 linear values of the known entries from
the start (clamped at the floor at the end), so measurements never pass through the log planes and
round-trip exactly; whole-matrix passes work on ``_BLOCK`` rows at a time.

Solvers: ``"explicit"`` runs the paper's iteration (``iterations`` steps of ``alpha``, starting from
each column's mean); ``"direct"`` solves the steady state of the least-squares iteration (a Laplace
problem) with SuperLU, and for ``psi="median"`` the weighted-L1 steady state by IRLS (in step 4 the
close points then come from the least-squares sweeps and only the far field is IRLS-filled).
Columns count as lit when they hold an observation (``lit`` is checked against that and the
differences are counted in ``stats``: ``lit_without_data``, ``data_in_unlit_columns``).

Departures from the paper, and why: the diagonal interpolation runs first, for every unknown
diagonal (above); step 1 averages in linear RGB (the observations' noise is additive there) while
steps 3 and 5 average in the filter space; a symmetric pair is averaged only when both sides are
equally trustworthy (measured > interpolated > floor); the explicit step is normalised per vertex and
the median's signs are edge-weighted (see :mod:`.filtering`); the close-point rule reads Figure 6 as
"the response of neighbouring light points at the same distance", as written above.

Unobservable parts: unknown entries with no path on the mesh to any known value of their column (a
mesh component that was never seen, or never lit anywhere) are set to the floor with the white
chromaticity, flagged in ``FillResult.floored`` and counted in ``stats`` (``floor_vertices`` lists
vertices with no known value at all). No NaN or Inf leaves :func:`fill_holes`.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph
from scipy.sparse.linalg import splu

from ..constants import CLOSE_DISTANCE_SOFTENING_REL, LOG_FLOOR_ABS, LOG_FLOOR_REL
from ..errors import InputError, ProcessingError
from ..optics.color import RGB_TO_XYZ, WHITE_UV, rgb_to_yuv, yuv_to_rgb
from .filtering import (PSI_CHOICES, FilterGraph, PointConstrainedFill, constrained_solve, explicit_fill,
                        median_irls, solve_dirichlet, symmetrise)

SOLVERS = ("direct", "explicit")
#: dtype of the (N, N, 3) filter-space array: log values (|ln F| < ~40) and u'v' keep ~1e-6 absolute
#: precision in float32 (1e-6 relative in F), far below the 5 % noise of a measurement; the sparse
#: solves still run in float64 on the gathered right-hand sides. Measured entries do not pass through
#: it (they keep their linear float32 values), so the 120 dB round trip stays exact.
FILTER_DTYPE = np.float32
#: ranks of an entry for the mask-aware symmetrisation: higher wins, equal ranks are averaged
UNKNOWN, FLOOR, FILLED, KNOWN = 0, 1, 2, 3
_BLOCK = 128  # rows per block for the whole-matrix passes (bounded temporaries: ~9 MB each at N = 2930)
#: direct solver, step 4: sweeps of (close points <- blend of D and the far average; far re-solved)
#: until the close points move less than FAR_OUTER_TOL (log units); each sweep shrinks it ~3x
FAR_OUTER_MAX_SWEEPS = 12
FAR_OUTER_TOL = 1e-3
COLOR_SPACES = ("yuv", "rgb")


# ------------------------------------------------------------------------------------ colour / log space

def _check_space(color_space: str) -> None:
    if color_space not in COLOR_SPACES:
        raise InputError(f"unknown colour space {color_space!r}", "hole filling", f"use one of {COLOR_SPACES}")


def to_filter_space(rgb, floor, color_space: str = "yuv") -> np.ndarray:
    """Linear RGB ``(..., 3)`` mm^-2 -> filter planes ``(..., 3) float64``.

    ``floor (...)`` (or a scalar, > 0): every channel is first clamped to at least ``floor``.
    ``yuv`` gives ``(ln Y, u', v')``; ``rgb`` gives ``(ln R, ln G, ln B)``.
    """
    _check_space(color_space)
    fl = np.asarray(floor, dtype=np.float64)[..., None]
    c = np.maximum(np.asarray(rgb, dtype=np.float64), fl)
    if color_space == "rgb":
        return np.log(c)
    yuv = rgb_to_yuv(c)
    yuv[..., 0] = np.log(np.maximum(yuv[..., 0], fl[..., 0]))
    return yuv


def from_filter_space(planes, color_space: str = "yuv") -> np.ndarray:
    """Inverse of :func:`to_filter_space`: ``(..., 3)`` -> linear RGB ``(..., 3) float64``, ``>= 0``."""
    _check_space(color_space)
    p = np.asarray(planes, dtype=np.float64)
    if color_space == "rgb":
        return np.exp(np.minimum(p, 700.0))
    yuv = p.copy()
    yuv[..., 0] = np.exp(np.minimum(p[..., 0], 700.0))
    return np.maximum(yuv_to_rgb(yuv), 0.0)


def floor_planes(floor, color_space: str = "yuv") -> np.ndarray:
    """Filter planes ``(..., 3)`` of the grey colour ``(floor, floor, floor)``."""
    _check_space(color_space)
    fl = np.log(np.asarray(floor, dtype=np.float64))
    if color_space == "rgb":
        return np.repeat(fl[..., None], 3, axis=-1)
    return np.stack([fl, np.full_like(fl, WHITE_UV[0]), np.full_like(fl, WHITE_UV[1])], axis=-1)


# ------------------------------------------------------------------------------------------- options

@dataclass
class FillOptions:
    solver: str = "direct"  # "explicit" = the paper's iteration, "direct" = sparse solve of its steady state
    psi: str = "least_squares"  # or "median" (paper's psi = sign(x)); for the direct solver median = IRLS
    iterations: int = 200  # explicit solver
    alpha: float = 0.9  # explicit step, relative to the per-vertex stability limit (median: times sigma)
    tolerance: float = 1e-6  # explicit solver: stop when the largest update (log units) is below
    color_space: str = "yuv"  # "yuv" (paper: log Y + chromaticity) or "rgb" (log of each channel)
    log_floor_rel: float = LOG_FLOOR_REL
    close_blend: float = 0.5  # weight of diagonal interpolation for close points
    log_floor_abs: float = LOG_FLOOR_ABS
    irls_sweeps: int = 8  # direct solver with psi="median"


@dataclass
class FillResult:
    F: np.ndarray  # (N, N, 3) float32 mm^-2
    filled: np.ndarray  # (N, N) bool: not observed at (r, k) nor (k, r) — interpolated or floored
    stats: dict
    floored: np.ndarray | None = field(default=None)  # (N, N) bool: left at the floor (no data reachable)


def _check(options: FillOptions, F, observed, lit, weight, n: int):
    if options.solver not in SOLVERS:
        raise InputError(f"unknown solver {options.solver!r}", "FillOptions.solver", f"use one of {SOLVERS}")
    if options.psi not in PSI_CHOICES:
        raise InputError(f"unknown psi {options.psi!r}", "FillOptions.psi", f"use one of {PSI_CHOICES}")
    if options.color_space not in COLOR_SPACES:
        raise InputError(f"unknown colour space {options.color_space!r}", "FillOptions.color_space",
                         f"use one of {COLOR_SPACES}")
    if not (0.0 < options.alpha <= 1.0):
        raise InputError(f"alpha = {options.alpha} outside (0, 1]", "FillOptions.alpha", "use e.g. 0.9")
    if not (0.0 <= options.close_blend <= 1.0):
        raise InputError(f"close_blend = {options.close_blend} outside [0, 1]", "FillOptions.close_blend")
    if not (options.log_floor_rel > 0 and options.log_floor_abs > 0):
        raise InputError("log floors must be positive", "FillOptions.log_floor_rel/abs")
    F = np.asarray(F)
    if F.shape != (n, n, 3):
        raise InputError(f"F has shape {F.shape}, expected ({n}, {n}, 3) for a mesh of {n} vertices",
                         "fill_holes", "resample F on the same mesh")
    observed = np.asarray(observed, dtype=bool)
    if observed.shape != (n, n):
        raise InputError(f"observed has shape {observed.shape}, expected ({n}, {n})", "fill_holes")
    lit = np.asarray(lit, dtype=bool).reshape(-1)
    if lit.shape != (n,):
        raise InputError(f"lit has shape {lit.shape}, expected ({n},)", "fill_holes")
    if weight is not None:
        weight = np.asarray(weight)
        if weight.shape != (n, n):
            raise InputError(f"weight has shape {weight.shape}, expected ({n}, {n})", "fill_holes")
    return F, observed, lit, weight


def _clean_weight(w) -> np.ndarray:
    """Confidence weights as float64 in [0, 1e30]; NaN and negative count as 0."""
    return np.clip(np.nan_to_num(np.asarray(w, np.float64), nan=0.0, posinf=1e30, neginf=0.0), 0.0, 1e30)


def _symmetrise_observed(F, obs, weight, X) -> None:
    """Step 1 into ``X (N, N, 3)`` (float32): weighted mean of the observed ones of (r,k), (k,r),
    computed in float64 per block."""
    n = F.shape[0]
    for i0 in range(0, n, _BLOCK):
        I = slice(i0, min(i0 + _BLOCK, n))
        for j0 in range(i0, n, _BLOCK):
            J = slice(j0, min(j0 + _BLOCK, n))
            oa, ob = obs[I, J], obs[J, I].T
            A = np.where(oa[..., None], np.asarray(F[I, J], np.float64), 0.0)
            B = np.where(ob[..., None], np.asarray(F[J, I], np.float64).transpose(1, 0, 2), 0.0)
            if weight is None:
                wa, wb = oa.astype(np.float64), ob.astype(np.float64)
            else:
                wa = np.where(oa, _clean_weight(weight[I, J]), 0.0)
                wb = np.where(ob, _clean_weight(weight[J, I]).T, 0.0)
                zero = (wa + wb) <= 0  # observed but all weights zero: plain mean
                wa, wb = np.where(zero, oa, wa), np.where(zero, ob, wb)
            den = np.maximum(wa + wb, 1e-300)[..., None]
            out = (wa[..., None] * A + wb[..., None] * B) / den
            X[I, J], X[J, I] = out, out.transpose(1, 0, 2)


def _column_peaks(X, known, color_space) -> np.ndarray:
    """(N,) largest known luminance (yuv) or channel (rgb) of each column of linear ``X``."""
    n = X.shape[0]
    peak = np.full(n, -np.inf)
    for i0 in range(0, n, _BLOCK):
        I = slice(i0, min(i0 + _BLOCK, n))
        v = X[I] @ RGB_TO_XYZ[1] if color_space == "yuv" else X[I].max(axis=2)
        peak = np.maximum(peak, np.where(known[I], v, -np.inf).max(axis=0))
    good = np.isfinite(peak) & (peak > 0)
    fill = float(np.median(peak[good])) if good.any() else 1.0
    return np.where(good, peak, fill)


def _floor(peak_r, peak_k, o: FillOptions) -> np.ndarray:
    return np.maximum(o.log_floor_abs, o.log_floor_rel * np.sqrt(np.multiply.outer(peak_r, peak_k)))


def _fill(g, X, unknown, o: FillOptions, hook=None) -> tuple[np.ndarray, dict]:
    """One filtering pass over the columns of ``X`` with the chosen solver and psi."""
    if o.solver == "explicit":
        return explicit_fill(g, X, unknown, o.iterations, o.alpha, o.psi, o.tolerance, hook=hook)
    if o.psi == "median":
        return median_irls(g, X, unknown, sweeps=o.irls_sweeps)
    return solve_dirichlet(g, X, unknown)


def _defect(g: FilterGraph, X: np.ndarray, mask: np.ndarray) -> float:
    """RMS of ``x_r - sum_n wn_rn x_n`` (the least-squares steady-state residual) over ``mask`` entries."""
    cols = np.flatnonzero(mask.any(axis=0))
    if len(cols) == 0:
        return 0.0
    Wn, tot, cnt = g.Wn.astype(np.float32), 0.0, 0
    for c0 in range(0, len(cols), _BLOCK):
        cc = cols[c0:c0 + _BLOCK]
        T = np.asarray(X[:, cc], np.float32).reshape(X.shape[0], -1)
        r = (Wn @ T - T).reshape(X.shape[0], len(cc), -1)
        m = mask[:, cc]
        tot += float(np.sum(np.where(m[..., None], r, 0.0) ** 2))
        cnt += int(m.sum()) * X.shape[2]
    return float(np.sqrt(tot / max(cnt, 1)))


# ----------------------------------------------------------------------------------- close points

def _expand(vertices: np.ndarray, indptr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All CSR positions of the rows ``vertices``: ``(owner index (K,), position (K,))``."""
    cnt = indptr[vertices + 1] - indptr[vertices]
    owner = np.repeat(np.arange(len(vertices)), cnt)
    pos = np.repeat(indptr[vertices] - np.r_[0, np.cumsum(cnt)[:-1]], cnt) + np.arange(int(cnt.sum()))
    return owner, pos


def _close_operator(g: FilterGraph, unknown_pos: np.ndarray, values: np.ndarray):
    """The close-point rule ``D = A z + b`` over the unknown CSR positions ``unknown_pos (2E,) bool``
    (position p = row c, column k stands for ``F[k, c]``); ``values (2E, P)`` at known positions.

    Returns ``(pu, A (nu, nu) csr, b (nu, P), keep (nu,))`` — ``keep``: coupled to known data."""
    pu = np.flatnonzero(unknown_pos)
    loc = np.full(len(unknown_pos), -1, np.int64)
    loc[pu] = np.arange(len(pu))
    plen = g.length[g.csr_edge]
    soft = CLOSE_DISTANCE_SOFTENING_REL * float(np.median(g.length)) if g.n_edges else 1.0
    o1, q = _expand(g.rowof[pu], g.indptr)  # (p, q): n = indices[q] in the one-ring of c
    wq = g.w[g.csr_edge[q]] / np.maximum(g.degree[g.rowof[q]], 1e-300)
    o2, r = _expand(g.indices[q], g.indptr)  # (p, q, r): m = indices[r] in the one-ring of n
    own = o1[o2]
    phi = 1.0 / (np.abs(plen[r] - plen[pu[own]]) + soft)
    phi /= np.bincount(o2, phi, len(q))[o2]
    coef = wq[o2] * phi
    ru = loc[r]
    unk = ru >= 0
    nu = len(pu)
    A = sp.csr_matrix((coef[unk], (own[unk], ru[unk])), shape=(nu, nu))
    P = values.shape[1]
    b = np.stack([np.bincount(own[~unk], coef[~unk] * values[r[~unk], p], nu) for p in range(P)], axis=1)
    touch = np.bincount(own[~unk], coef[~unk], nu) > 0
    ncomp, lab = csgraph.connected_components(A, directed=False)
    keep = (np.bincount(lab, touch, ncomp) > 0)[lab] if nu else np.zeros(0, bool)
    return pu, A, b, keep


def _close_solve(A, b, keep) -> np.ndarray:
    """Direct steady state of the close-point rule: ``(I - A_kk) z = b_k`` on the kept unknowns."""
    z = np.zeros_like(b)
    if keep.any():
        Ak = A[keep][:, keep]
        M = (sp.identity(Ak.shape[0], format="csc") - Ak).tocsc()
        z[keep] = splu(M).solve(b[keep])
    return z


# ------------------------------------------------------------------------------------ never-lit block

def _far_fill(g: FilterGraph, X, unknown, o: FillOptions, stats: dict) -> np.ndarray:
    """Step 4 on ``X (N, N, P)`` in place for the ``unknown (N, N)`` entries (the never-lit block).
    Returns the isolated (N, N) mask."""
    N, P = X.shape[0], X.shape[2]
    iso_full = np.zeros((N, N), bool)
    R = np.flatnonzero(unknown.any(axis=1))  # rows with unknowns, one column of T each
    if len(R) == 0:
        return iso_full
    jof = np.full(N, -1, np.int64)
    jof[R] = np.arange(len(R))
    T = np.ascontiguousarray(X[R].transpose(1, 0, 2))  # T[c, j] = F[R[j], c]: filter across columns
    unk_T = unknown[R].T
    # close points: CSR position p (row c, column k) stands for F[k, c]
    cpos, kpos = g.rowof, g.indices
    band_unk = unknown[kpos, cpos]
    pu, A, b, keep = _close_operator(g, band_unk, X[kpos, cpos])
    br, bj = cpos[pu], jof[kpos[pu]]  # where each unknown close point lives in T
    stats["n_close_points"] = int(len(pu))
    beta = o.close_blend
    if o.solver == "explicit":
        flat = (br * (len(R) * P) + bj * P)[:, None] + np.arange(P)[None, :]  # into the (N, m*P) block
        kk = np.flatnonzero(keep)
        state = {"D": None}

        def hook(Tb, upd):  # close points: blend of the far step and the diagonal-neighbour rule
            prev = (Tb.reshape(-1)[flat] - upd.reshape(-1)[flat]).astype(np.float64)
            D = prev if state["D"] is None else state["D"]
            D = D + o.alpha * (A @ D + b - D)  # the diagonal-neighbour rule, iterated alongside
            state["D"] = D
            step = -beta * upd.reshape(-1)[flat[kk]] + o.alpha * beta * (D[kk] - prev[kk])
            Tb.reshape(-1)[flat[kk]] += step.astype(np.float32)

        iso_T, info = explicit_fill(g, T, unk_T, o.iterations, o.alpha, o.psi, o.tolerance, hook=hook)
        stats["iterations_far"] = info["iterations"]
    else:
        base = unk_T.any(axis=1)
        base[R] = True
        cons = base[:, None] & ~unk_T  # the fixed diagonal (and anything else known inside the block)
        band = np.zeros_like(unk_T)
        band[br, bj] = True
        iso_v, info = constrained_solve(g, T, base, cons)
        D = _close_solve(A, b, keep)
        Wn = g.Wn
        change, sweeps = 0.0, 0
        fill = PointConstrainedFill(g, T, base, cons | band)  # one factorisation for all sweeps
        for sweeps in range(1, FAR_OUTER_MAX_SWEEPS + 1):  # close = blend(D, far); far meets them
            far = (Wn @ T.reshape(N, -1)).reshape(T.shape)[br, bj]
            v = np.where(keep[:, None], beta * D + (1 - beta) * far, far)
            change = float(np.max(np.abs(v - T[br, bj]))) if len(v) else 0.0
            T[br, bj] = v
            fill.apply(T)
            if change < FAR_OUTER_TOL:
                break
        stats["far_outer_sweeps"], stats["far_outer_change"] = sweeps, change
        if o.psi == "median":
            median_irls(g, T, unk_T & ~band, sweeps=o.irls_sweeps)
        iso_T = iso_v[:, None] & unk_T
        stats["far_constraints_max"] = info["constraints_max"]
        stats["residual_far"] = _defect(g, T, unk_T & ~band)
    X[R] = np.where(unknown[R][..., None], T.transpose(1, 0, 2), X[R])
    iso_full[R] = iso_T.T
    return iso_full


# -------------------------------------------------------------------------------------------- driver

#: how many columns of F before filling a bundle keeps for the paper's Figure 4
N_DIAGNOSTIC_COLUMNS = 8


def diagnostic_columns(lit: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """Lit columns whose diagonal was measured, spread over the share of missing rows, the one
    closest to half missing first (the paper's Figure 4 shows such a column)."""
    n = len(lit)
    cand = np.flatnonzero(lit & observed[np.arange(n), np.arange(n)])
    if cand.size == 0:
        cand = np.flatnonzero(lit)
    if cand.size == 0:
        return np.zeros(0, np.int64)
    missing = (~observed[:, cand]).mean(axis=0)
    order = cand[np.argsort(missing, kind="stable")]
    pick = np.unique(np.linspace(0, len(order) - 1, min(N_DIAGNOSTIC_COLUMNS, len(order))).astype(int))
    cols = order[pick]
    half = np.argmin(np.abs((~observed[:, cols]).mean(axis=0) - 0.5))
    return np.r_[cols[half], np.delete(cols, half)]


def fill_holes(F, observed, lit, mesh, weight=None, options: FillOptions | None = None,
               progress: Callable[[int, int], None] | None = None) -> FillResult:
    """Fill the missing entries of the global term (paper §6.2); see the module docstring.

    ``F (N, N, 3)`` mm^-2 (unobserved entries are ignored, may hold anything); ``observed (N, N) bool``;
    ``lit (N,) bool``; ``weight (N, N)`` optional confidence of each observed entry; ``mesh`` the
    :class:`~disco_core.geometry.mesh.Mesh` of N vertices. Returns a :class:`FillResult` with a symmetric
    ``F (N, N, 3) float32`` (finite, >= 0), the ``filled`` and ``floored`` masks and ``stats``.
    """
    o = options or FillOptions()
    t_all = time.perf_counter()
    N = mesh.n_vertices
    F, observed, lit, weight = _check(o, F, observed, lit, weight, N)
    g = FilterGraph.from_mesh(mesh)
    sec: dict[str, float] = {}
    st: dict = {"solver": o.solver, "psi": o.psi, "color_space": o.color_space, "n_vertices": N}
    tick = lambda i: progress(i, 5) if progress is not None else None

    # 1. symmetrise the observations (linear RGB, into the output array), then move into log space
    t = time.perf_counter()
    finite = np.empty((N, N), bool)
    for i0 in range(0, N, _BLOCK):
        finite[i0:i0 + _BLOCK] = np.isfinite(F[i0:i0 + _BLOCK]).all(axis=2)
    obs = observed & finite
    del finite
    st["n_observed"] = int(obs.sum())
    st["n_nonfinite_observed"] = int((observed & ~obs).sum())
    out = np.empty((N, N, 3), np.float32)  # known entries keep these linear values to the end
    _symmetrise_observed(F, obs, weight, out)
    known = obs | obs.T
    rank = np.where(known, KNOWN, UNKNOWN).astype(np.int8)
    st["n_known_after_symmetrisation"] = int(known.sum())
    st["n_symmetry_copies"] = int((known & ~obs).sum())
    lit_eff = obs.any(axis=0)
    st["lit_columns"] = int(lit_eff.sum())
    st["lit_without_data"] = int((lit & ~lit_eff).sum())
    st["data_in_unlit_columns"] = int((~lit & lit_eff).sum())
    peak = _column_peaks(out, known, o.color_space)
    X = np.empty((N, N, 3), FILTER_DTYPE)  # the filter space (log), float32: see FILTER_DTYPE
    for i0 in range(0, N, _BLOCK):
        I = slice(i0, min(i0 + _BLOCK, N))
        fl = _floor(peak[I], peak, o)
        X[I] = np.where(known[I][..., None], to_filter_space(out[I], fl, o.color_space),
                        floor_planes(fl, o.color_space))

    def set_floor(mask):
        r, k = np.nonzero(mask)
        X[r, k] = floor_planes(np.maximum(o.log_floor_abs, o.log_floor_rel * np.sqrt(peak[r] * peak[k])),
                               o.color_space)
        rank[r, k] = FLOOR

    # 1b. diagonal interpolation of every unknown F_kk
    st["n_diagonal_filled"] = 0
    diag_unknown = rank.diagonal() == UNKNOWN
    if diag_unknown.any():
        d = X[np.arange(N), np.arange(N)][:, None, :].copy()
        iso, info = _fill(g, d, diag_unknown[:, None], o)
        ok = diag_unknown & ~iso[:, 0]  # no known diagonal in reach: left to steps 2 and 4
        X[ok, ok] = d[ok, 0]
        rank[ok, ok] = FILLED
        st["iterations_diagonal"] = info.get("iterations", 0)
        st["n_diagonal_filled"] = int(ok.sum())
    sec["symmetrise_diagonal"] = time.perf_counter() - t
    tick(1)

    # 2. missing rows of lit columns
    t = time.perf_counter()
    unk2 = (rank == UNKNOWN) & lit_eff[None, :]
    st["n_column_filled"] = int(unk2.sum())
    iso, info = _fill(g, X, unk2, o)
    rank[unk2] = FILLED
    set_floor(iso)
    st["column_groups"] = info.get("groups", 0)
    st["iterations_columns"] = info.get("iterations", 0)
    st["residual_columns"] = _defect(g, X, unk2 & ~iso)
    sec["columns"] = time.perf_counter() - t
    tick(2)

    # 3. symmetrise
    t = time.perf_counter()
    symmetrise(X, rank)
    sec["symmetrise_3"] = time.perf_counter() - t
    tick(3)

    # 4. the never-lit block: far, diagonal and close-point interpolation
    t = time.perf_counter()
    unk4 = rank == UNKNOWN
    st["n_far_filled"] = int(unk4.sum())
    iso = _far_fill(g, X, unk4, o, st)
    rank[unk4] = FILLED
    set_floor(iso)
    sec["far"] = time.perf_counter() - t
    tick(4)

    # 5. symmetrise, back to linear RGB
    t = time.perf_counter()
    symmetrise(X, rank)
    for i0 in range(0, N, _BLOCK):  # filled entries from the filter space; known ones stay linear
        I = slice(i0, min(i0 + _BLOCK, N))
        fl = _floor(peak[I], peak, o)[..., None]
        out[I] = np.where(known[I][..., None], np.maximum(out[I], fl), from_filter_space(X[I], o.color_space))
    del X
    if not np.isfinite(out).all():
        raise ProcessingError("hole filling produced non-finite values", "fill_holes",
                              "report this with the input arrays")
    sec["symmetrise_5"] = time.perf_counter() - t
    floored = rank == FLOOR  # symmetric: a copy of the floor is the floor, a filled value beats it
    st["n_floor_entries"] = int(floored.sum())
    st["floor_vertices"] = np.flatnonzero(~known.any(axis=0) & floored.all(axis=0)).tolist()
    sec["total"] = time.perf_counter() - t_all
    st["seconds"] = sec
    tick(5)
    return FillResult(F=out, filled=~known, stats=st, floored=floored)
