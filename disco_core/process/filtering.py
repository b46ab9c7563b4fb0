"""The mesh filtering framework of paper §6.2 (also meant for §7.2's atlas-domain filtering).

The paper fills missing throughput factors by the iteration (Perona-Malik on a mesh)

    x_r <- x_r + alpha (1 - c_r) sum_{n in N(r)} psi((x_n - x_r) / e_nr, sigma)

with ``psi`` least squares (``2 x / sigma^2``) or median (``sign x``), ``c_r = 1`` on measurements,
``N(r)`` the one-ring and ``e_nr`` the edge lengths (Desbrun et al. 1999). This module holds the pieces,
for any graph given by edges and lengths (a mesh's one-rings, or an atlas's texel 4-neighbourhood);
the log / colour space of F lives with the driver, :mod:`.holefill`:

- :class:`FilterGraph` — edges, the weights ``w = 1 / e`` (lengths floored at ``FILTER_MIN_EDGE_REL``
  times the median edge, so sliver or zero-length edges cannot overflow), CSR views;
- :func:`symmetrise` — the mask-aware ``(F + F^T) / 2`` between the steps of §6.2;
- :func:`solve_dirichlet` — "faithful, then better": the steady state of the least-squares iteration is
  the discrete harmonic interpolant ``sum_n w_rn (x_n - x_r) = 0`` at unknown ``r`` with the known
  values as Dirichlet data. Solved exactly with SuperLU. Columns whose unknown rows follow the same
  pattern share one factorisation (rows of the mask hashed by ``np.packbits``) and are solved together
  as right-hand sides with their colour planes; small groups are stacked into one block-diagonal
  system so that many distinct patterns cost one ``splu`` call per batch, not one per column. A group
  with more right-hand sides than boundary vertices solves for the harmonic basis of each boundary
  vertex instead and combines it with one dense product; small systems use dense Cholesky;
- :class:`PointConstrainedFill` — one unknown set for every column plus a few per-column fixed
  points (the far interpolation of never-lit columns with their diagonal and close points held):
  one factorisation and the capacitance method;
- :func:`median_irls` — the direct counterpart of ``psi = sign``: the weighted-L1 (median) steady state
  by iteratively reweighted least squares;
- :func:`explicit_fill` — the paper's iteration itself, vectorised over columns (one sparse matrix
  times a dense float32 ``(rows, columns*planes)`` block per iteration, in chunks of columns with
  similar holes, updating only the rows that hold an unknown).

Departures, and why: the explicit step is normalised per vertex, ``alpha * sum_n w_rn (x_n - x_r) /
sum_n w_rn`` (Jacobi; stable for ``alpha <= 1``) — a global step would have to stay below
``1 / max_r sum_n w_rn``, which a single sliver edge makes tiny. For ``psi = sign`` the step is
``alpha * sigma`` in log units with ``sigma`` the median absolute difference of the known data across
edges, and the signs are weighted by ``w_rn / sum_n w_rn`` so that edge length still counts (the
paper's ``sign((x_n - x_r) / e_nr)`` would ignore ``e``). Unknown entries with no path to any known
value in their column (a mesh component never observed) are not touched and are reported in the
returned ``isolated`` mask; the caller decides their value.

Shapes: ``X (N, M, P)`` float32 or float64 (filled in place, its dtype kept; the direct solves
compute in float64, the explicit iteration in float32) — N graph vertices (rows), M columns, P planes;
``unknown (N, M) bool``.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Callable

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph
from scipy.linalg import cho_factor, cho_solve
from scipy.sparse.linalg import splu

from ..constants import FILTER_MIN_EDGE_REL, IRLS_EPS_LOG
from ..errors import InputError

PSI_CHOICES = ("least_squares", "median")
#: most unknowns stacked into one block-diagonal factorisation (SuperLU's sweet spot measured on the cow)
MAX_BATCH_UNKNOWNS = 20_000
#: systems up to this size are factored densely (Cholesky)
DENSE_MAX_UNKNOWNS = 700
#: most float64 right-hand-side elements in one batch (~128 MB)
MAX_BATCH_RHS = 16_000_000
#: columns iterated together by the explicit solver when no hook couples them (bounded temporaries)
_EXPLICIT_CHUNK = 256


@dataclass(eq=False)
class FilterGraph:
    """An undirected graph with edge lengths: ``a, b (E,) int64`` (``a < b``), ``length (E,)`` mm
    (floored), ``w (E,)`` = 1 / length."""

    n: int
    a: np.ndarray
    b: np.ndarray
    length: np.ndarray
    w: np.ndarray

    @staticmethod
    def from_edges(n: int, edges, lengths, min_length_rel: float = FILTER_MIN_EDGE_REL) -> "FilterGraph":
        """``edges (E, 2)`` int, ``lengths (E,)`` mm; duplicate and self edges are dropped."""
        e = np.sort(np.asarray(edges, dtype=np.int64).reshape(-1, 2), axis=1)
        ln = np.asarray(lengths, dtype=np.float64).reshape(-1)
        if len(ln) != len(e):
            raise InputError(f"{len(e)} edges but {len(ln)} lengths", "filter graph")
        if e.size and (e.min() < 0 or e.max() >= n):
            raise InputError(f"edge indices out of range [0, {n})", "filter graph")
        ln = np.where(np.isfinite(ln), ln, 0.0)
        ok = e[:, 0] != e[:, 1]
        e, ln = e[ok], ln[ok]
        e, first = np.unique(e, axis=0, return_index=True)
        ln = ln[first]
        med = float(np.median(ln[ln > 0])) if np.any(ln > 0) else 1.0
        ln = np.maximum(ln, min_length_rel * med)
        return FilterGraph(int(n), e[:, 0].copy(), e[:, 1].copy(), ln, 1.0 / ln)

    @staticmethod
    def from_mesh(mesh) -> "FilterGraph":
        """The one-ring graph of a :class:`~disco_core.geometry.mesh.Mesh` with its edge lengths."""
        return FilterGraph.from_edges(mesh.n_vertices, mesh.edges, mesh.edge_lengths)

    @property
    def n_edges(self) -> int:
        return int(len(self.a))

    @cached_property
    def _csr_ids(self) -> sp.csr_matrix:
        """CSR whose data is the directed-edge id + 1 (``e`` for a->b, ``E + e`` for b->a), sorted."""
        E = self.n_edges
        ids = np.arange(1, 2 * E + 1, dtype=np.float64)
        m = sp.coo_matrix((ids, (np.r_[self.a, self.b], np.r_[self.b, self.a])), shape=(self.n, self.n)).tocsr()
        m.sort_indices()
        return m

    @cached_property
    def csr_edge(self) -> np.ndarray:
        """(2E,) undirected edge id of each CSR position (row = from, column = to)."""
        return (self._csr_ids.data.astype(np.int64) - 1) % max(self.n_edges, 1)

    @cached_property
    def indptr(self) -> np.ndarray:
        return self._csr_ids.indptr.astype(np.int64)

    @cached_property
    def indices(self) -> np.ndarray:
        return self._csr_ids.indices.astype(np.int64)

    @cached_property
    def rowof(self) -> np.ndarray:
        """(2E,) row (from-vertex) of each CSR position."""
        return np.repeat(np.arange(self.n), np.diff(self.indptr))

    @cached_property
    def W(self) -> sp.csr_matrix:
        """(n, n) symmetric weights ``1 / e``."""
        return sp.csr_matrix((self.w[self.csr_edge], self.indices, self.indptr), shape=(self.n, self.n))

    @cached_property
    def degree(self) -> np.ndarray:
        """(n,) ``sum_n w_rn``."""
        return np.bincount(self.a, self.w, self.n) + np.bincount(self.b, self.w, self.n)

    @cached_property
    def Wn(self) -> sp.csr_matrix:
        """(n, n) row-normalised weights ``w_rn / sum_n w_rn`` (zero rows for isolated vertices)."""
        inv = np.where(self.degree > 0, 1.0 / np.maximum(self.degree, 1e-300), 0.0)
        return sp.csr_matrix(sp.diags(inv) @ self.W)



# ------------------------------------------------------------------------------------------ symmetry

def symmetrise(X: np.ndarray, rank: np.ndarray, block: int = 512) -> None:
    """In place ``F <- (F + F^T) / 2``, mask-aware (paper §6.2, between steps).

    ``X (N, N, P)``, ``rank (N, N) int8``: how trustworthy each entry is (e.g. 0 unknown, 1 floor,
    2 filled, 3 measured). The entry of higher rank wins (a measurement is never averaged with an
    interpolated value); equal ranks are averaged.
    ``rank`` becomes ``max(rank, rank^T)``. Works on blocks of ``block`` rows (bounded memory).
    """
    n = X.shape[0]
    starts = list(range(0, n, block))
    for i0 in starts:
        I = slice(i0, min(i0 + block, n))
        for j0 in starts:
            if j0 < i0:
                continue
            J = slice(j0, min(j0 + block, n))
            A, rA = X[I, J], rank[I, J]
            B, rB = X[J, I].transpose(1, 0, 2), rank[J, I].T
            out = np.where((rA > rB)[..., None], A, np.where((rB > rA)[..., None], B, 0.5 * (A + B)))
            r = np.maximum(rA, rB)
            X[I, J], rank[I, J] = out, r
            X[J, I], rank[J, I] = out.transpose(1, 0, 2), r.T


# ---------------------------------------------------------------------------------- direct solves

def group_patterns(masks: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Group identical rows of ``masks (M, N) bool``: ``(patterns (G, N), inverse (M,), counts (G,))``."""
    masks = np.ascontiguousarray(masks, dtype=bool)
    if masks.shape[0] == 0:
        return masks.copy(), np.zeros(0, np.int64), np.zeros(0, np.int64)
    packed = np.ascontiguousarray(np.packbits(masks, axis=1))
    keys = packed.view(np.dtype((np.void, packed.shape[1]))).ravel()
    _, first, inverse, counts = np.unique(keys, return_index=True, return_inverse=True, return_counts=True)
    return masks[first], inverse.ravel().astype(np.int64), counts.astype(np.int64)


def _batches(sizes: np.ndarray, widths: np.ndarray, planes: int) -> list[np.ndarray]:
    """Blocks sorted by width (descending) cut into batches under the unknowns / RHS budgets; a batch
    only stacks blocks at least half as wide as its first, so zero padding at most doubles the solve."""
    order = np.argsort(-widths, kind="stable")
    out, i = [], 0
    while i < len(order):
        width = int(widths[order[i]])
        cand = order[i:i + 4096]
        cum = np.cumsum(sizes[cand])
        ok = (cum <= MAX_BATCH_UNKNOWNS) & (cum * width * planes <= MAX_BATCH_RHS) & (2 * widths[cand] >= width)
        fit = int(np.argmin(ok)) if not ok.all() else len(cand)
        j = i + max(1, fit)
        out.append(order[i:j])
        i = j
    return out


@dataclass
class _System:
    """A stacked Dirichlet problem: unknown ``t`` is vertex ``vert[t]`` of block ``blk[t]``; ``keep``
    marks unknowns with a path to known data, ``new`` their index in the kept system ``A``."""

    blk: np.ndarray
    vert: np.ndarray
    keep: np.ndarray
    new: np.ndarray
    A: sp.csc_matrix | None
    tu: np.ndarray  # boundary edges: unknown end (local index), known end (vertex), weight
    nk: np.ndarray
    bw: np.ndarray

    def factor(self):
        """An object with ``.solve(B)``: dense Cholesky for small systems (SuperLU's many-right-hand-side
        solve is slow there), SuperLU otherwise."""
        if self.A.shape[0] <= DENSE_MAX_UNKNOWNS:
            return _Dense(self.A.toarray())
        return splu(self.A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})


class _Dense:
    def __init__(self, A: np.ndarray):
        self.c = cho_factor(A, lower=True, check_finite=False)

    def solve(self, B: np.ndarray) -> np.ndarray:
        return cho_solve(self.c, B, check_finite=False)


def _assemble(g: FilterGraph, masks: np.ndarray, wb: np.ndarray | None, build: bool = True) -> _System:
    """Assemble ``L_UU`` of every block ``masks[i] (N,)`` (weights ``g.w`` or ``wb (nb, E)``) as one
    block-diagonal matrix, dropping the components that touch no known vertex."""
    blk, vert = np.nonzero(masks)  # row-major: the local numbering below
    T = len(vert)
    lid = np.full(masks.shape, -1, np.int64)
    lid[blk, vert] = np.arange(T)
    ma, mb = masks[:, g.a], masks[:, g.b]
    bi, ei = np.nonzero(ma & mb)
    I, J = lid[bi, g.a[ei]], lid[bi, g.b[ei]]
    val = g.w[ei] if wb is None else wb[bi, ei]
    # boundary edges: exactly one end unknown; they carry the Dirichlet data
    ci, ce = np.nonzero(ma ^ mb)
    a_unk = ma[ci, ce]
    tu = np.where(a_unk, lid[ci, g.a[ce]], lid[ci, g.b[ce]])
    nk = np.where(a_unk, g.b[ce], g.a[ce])
    bw = g.w[ce] if wb is None else wb[ci, ce]
    bsum = np.bincount(tu, bw, T)
    ncomp, lab = csgraph.connected_components(sp.coo_matrix((np.ones(len(I)), (I, J)), shape=(T, T)),
                                              directed=False)
    keep = (np.bincount(lab, bsum > 0, ncomp) > 0)[lab] if T else np.zeros(0, bool)
    new = np.cumsum(keep) - 1
    A = None
    if build and keep.any():
        Tk = int(keep.sum())
        ek = keep[I]  # both ends share a component
        deg = np.bincount(I, val, T) + np.bincount(J, val, T) + bsum
        A = sp.coo_matrix((np.r_[deg[keep], -val[ek], -val[ek]],
                           (np.r_[np.arange(Tk), new[I[ek]], new[J[ek]]],
                            np.r_[np.arange(Tk), new[J[ek]], new[I[ek]]])), shape=(Tk, Tk)).tocsc()
    return _System(blk, vert, keep, new, A, tu, nk, bw)


def _boundary_rhs(sy: _System, X: np.ndarray, col_table: np.ndarray) -> np.ndarray:
    """``(Tk, width * P)``: ``sum_{known n} w_tn X[n, column]`` for every kept unknown and slot."""
    P, width = X.shape[2], col_table.shape[1]
    bk = sy.keep[sy.tu]
    cols = col_table[sy.blk[sy.tu[bk]]]  # (nbe, width)
    vals = X[sy.nk[bk][:, None], np.maximum(cols, 0)] * (cols >= 0)[..., None]  # (nbe, width, P)
    nbe, Tk = int(bk.sum()), int(sy.keep.sum())
    S = sp.csr_matrix((sy.bw[bk], (sy.new[sy.tu[bk]], np.arange(nbe))), shape=(Tk, nbe))
    return np.asarray(S @ vals.reshape(nbe, width * P), dtype=np.float64)


def _harmonic(sy: _System, lu, X: np.ndarray, col_table: np.ndarray) -> np.ndarray:
    """``(Tk, width * P)`` solution for the boundary data of ``X``. For one block with fewer boundary
    vertices than right-hand sides, solve for the harmonic basis of each boundary vertex instead and
    combine with one dense product (the solve is the cost; the product is BLAS)."""
    P, width = X.shape[2], col_table.shape[1]
    if col_table.shape[0] == 1:
        bk = sy.keep[sy.tu]
        src, inv = np.unique(sy.nk[bk], return_inverse=True)
        if len(src) < width * P:
            Tk = int(sy.keep.sum())
            B = sp.csr_matrix((sy.bw[bk], (sy.new[sy.tu[bk]], inv.ravel())), shape=(Tk, len(src))).toarray()
            Z = lu.solve(B)
            cols = col_table[0]
            vals = X[src[:, None], np.maximum(cols, 0)[None, :]] * (cols >= 0)[None, :, None]
            return Z @ vals.reshape(len(src), width * P)
    return lu.solve(_boundary_rhs(sy, X, col_table))


def _solve_batch(g: FilterGraph, X: np.ndarray, masks: np.ndarray, col_table: np.ndarray,
                 wb: np.ndarray | None, isolated: np.ndarray, solve: bool = True) -> int:
    """Solve the stacked problem of ``masks (nb, N)`` (block ``i`` serves the columns ``col_table[i]``,
    -1 padded) into ``X``; mark ``isolated``. Returns the number of unknowns solved."""
    if not masks.any():
        return 0
    sy = _assemble(g, masks, wb, build=solve)
    valid = col_table >= 0
    tt, ss = np.nonzero(~sy.keep[:, None] & valid[sy.blk])
    isolated[sy.vert[tt], col_table[sy.blk[tt], ss]] = True
    if sy.A is None:
        return int(sy.keep.sum()) if not solve else 0
    Tk = int(sy.keep.sum())
    Y = _harmonic(sy, sy.factor(), X, col_table).reshape(Tk, col_table.shape[1], X.shape[2])
    tt, ss = np.nonzero(sy.keep[:, None] & valid[sy.blk])
    X[sy.vert[tt], col_table[sy.blk[tt], ss]] = Y[sy.new[tt], ss]
    return Tk


class PointConstrainedFill:
    """Harmonic fill of every column of ``X (N, M, P)`` over ONE unknown set ``base_unknown (N,)``,
    where column ``j`` additionally keeps ``X[v, j]`` fixed at the vertices ``constraints[:, j]``
    (``(N, M) bool``, a few per column): one factorisation for all columns (capacitance method).

    With ``G = L_UU^{-1}`` and ``h_j`` the fill without the extra constraints ``S_j``, the constrained
    fill is ``h_j + G[:, S_j] a_j`` with ``G[S_j, S_j] a_j = x_S - h_j[S_j]`` (a small dense solve per
    column, batched). ``h``, the needed columns of ``G`` and the inverses of ``G[S_j, S_j]`` are kept,
    so :meth:`apply` with new constraint values (same boundary data) costs two small products.
    ``isolated (N,)`` marks unknown vertices with no path to known data (left untouched).
    """

    def __init__(self, g: FilterGraph, X: np.ndarray, base_unknown: np.ndarray, constraints: np.ndarray,
                 chunk: int = 256):
        N, M, P = X.shape
        sy = _assemble(g, base_unknown[None, :], None)
        self.isolated = np.zeros(N, bool)
        self.isolated[sy.vert[~sy.keep]] = True
        self.kv = sy.vert[sy.keep]  # kept vertex of each local index
        self.info = {"unknowns": int(len(self.kv)), "constraints_max": 0}
        self.chunks: list = []
        self.H = None
        if sy.A is None or M == 0:
            return
        lu = sy.factor()
        loc = np.full(N, -1, np.int64)
        loc[self.kv] = np.arange(len(self.kv))
        self.H = _harmonic(sy, lu, X, np.arange(M)[None, :]).reshape(len(self.kv), M, P)
        self.cm = constraints & (loc >= 0)[:, None]
        jj, vv = np.nonzero(self.cm.T)  # sorted by column
        cnt = np.bincount(jj, minlength=M)
        s = int(cnt.max()) if len(jj) else 0
        self.info["constraints_max"] = s
        if not s:
            return
        S = np.full((M, s), -1, np.int64)
        S[jj, np.arange(len(jj)) - np.r_[0, np.cumsum(cnt)[:-1]][jj]] = loc[vv]
        for c0 in range(0, M, chunk):
            Sc = S[c0:c0 + chunk]
            pad = Sc < 0
            verts = np.unique(Sc[~pad])
            E = np.zeros((len(self.kv), len(verts)))
            E[verts, np.arange(len(verts))] = 1.0
            Gc = lu.solve(E)  # (n_u, nv) columns of G
            pos = np.searchsorted(verts, np.maximum(Sc, 0))
            GSS = Gc[np.maximum(Sc, 0)[:, :, None], pos[:, None, :]]
            GSS = np.where(pad[:, :, None] | pad[:, None, :], 0.0, GSS) + pad[:, :, None] * np.eye(s)[None]
            self.chunks.append((c0, np.maximum(Sc, 0), pad, Gc[:, pos] * ~pad[None], np.linalg.inv(GSS)))

    def apply(self, X: np.ndarray) -> None:
        """Fill ``X`` in place, holding its current values at the constraints."""
        if self.H is None:
            return
        kv, H = self.kv, self.H.copy()
        for c0, Sc, pad, GS, Ginv in self.chunks:
            jc = np.arange(c0, c0 + len(Sc))
            rhs = np.where(pad[..., None], 0.0, X[kv[Sc], jc[:, None]] - self.H[Sc, jc[:, None]])
            H[:, jc] += np.einsum("ucs,csp->ucp", GS, np.einsum("cst,ctp->csp", Ginv, rhs))
        X[kv] = np.where(self.cm[kv][..., None], X[kv], H)


def constrained_solve(g: FilterGraph, X: np.ndarray, base_unknown: np.ndarray, constraints: np.ndarray,
                      chunk: int = 256) -> tuple[np.ndarray, dict]:
    """One-shot :class:`PointConstrainedFill`: fill ``X`` in place; returns ``(isolated (N,), info)``."""
    f = PointConstrainedFill(g, X, base_unknown, constraints, chunk)
    f.apply(X)
    return f.isolated, f.info


def solve_dirichlet(g: FilterGraph, X: np.ndarray, unknown: np.ndarray, edge_weights: np.ndarray | None = None,
                    solve: bool = True) -> tuple[np.ndarray, dict]:
    """Fill ``X[unknown]`` in place with the discrete harmonic interpolant, column by column.

    ``X (N, M, P)`` float32/64; ``unknown (N, M) bool``. ``edge_weights (m, E)``: per-column weights
    (IRLS) instead of ``g.w`` for the ``m`` columns that have unknowns (in column order) — then every
    column is its own block. With ``solve=False`` only the
    isolation analysis runs. Returns ``(isolated (N, M) bool, info)``; isolated entries are untouched.
    """
    N, M = unknown.shape
    isolated = np.zeros((N, M), bool)
    cols = np.flatnonzero(unknown.any(axis=0))
    info = {"columns": int(len(cols)), "groups": 0, "batches": 0, "unknowns": 0}
    if len(cols) == 0:
        return isolated, info
    P = X.shape[2]
    if edge_weights is None:
        patterns, inverse, counts = group_patterns(unknown[:, cols].T)
        order = np.argsort(inverse, kind="stable")
        starts = np.r_[0, np.cumsum(counts)[:-1]]
        width = int(counts.max())
        slot = np.arange(width)
        table = np.where(slot[None, :] < counts[:, None],
                         cols[order[np.minimum(starts[:, None] + slot[None, :], len(order) - 1)]], -1)
    else:
        patterns, counts = unknown[:, cols].T, np.ones(len(cols), np.int64)
        table = cols[:, None]
    info["groups"] = int(len(patterns))
    for batch in _batches(patterns.sum(axis=1), counts, P):
        wb = None if edge_weights is None else edge_weights[batch]
        ct = table[batch][:, :int(counts[batch].max())]
        info["unknowns"] += _solve_batch(g, X, patterns[batch], ct, wb, isolated, solve)
        info["batches"] += 1
    return isolated, info


def median_irls(g: FilterGraph, X: np.ndarray, unknown: np.ndarray, sweeps: int = 8,
                eps: float = IRLS_EPS_LOG, chunk: int = 256) -> tuple[np.ndarray, dict]:
    """Direct counterpart of ``psi = sign``: minimise ``sum_edges w_e |x_a - x_b|`` per column with the
    known values fixed, by IRLS (weights ``w_e / max(|dx_e|, eps)``; ``dx`` from plane 0, the log
    luminance, shared by the planes of a column). Starts from the least-squares solution. In place."""
    isolated, info = solve_dirichlet(g, X, unknown)
    cols = np.flatnonzero(unknown.any(axis=0))
    for _ in range(max(0, int(sweeps))):
        for c0 in range(0, len(cols), chunk):
            cc = cols[c0:c0 + chunk]
            d = np.abs(X[g.a[:, None], cc[None, :], 0] - X[g.b[:, None], cc[None, :], 0]).T  # (m, E)
            un = np.zeros_like(unknown)
            un[:, cc] = unknown[:, cc]
            solve_dirichlet(g, X, un, edge_weights=g.w[None, :] / np.maximum(d, eps))
    info["irls_sweeps"] = int(sweeps)
    return isolated, info


# ---------------------------------------------------------------------------------- explicit iteration

def edge_scale(g: FilterGraph, X: np.ndarray, known: np.ndarray) -> np.ndarray:
    """(P,) median absolute difference of known values across edges (the median step's sigma)."""
    both = known[g.a] & known[g.b]  # (E, M)
    if not both.any():
        return np.ones(X.shape[2])
    e, m = np.nonzero(both)
    take = np.linspace(0, len(e) - 1, min(len(e), 200_000)).astype(np.int64)
    d = np.abs(X[g.a[e[take]], m[take]] - X[g.b[e[take]], m[take]])
    return np.maximum(np.median(d, axis=0), 1e-6)


def explicit_fill(g: FilterGraph, X: np.ndarray, unknown: np.ndarray, iterations: int, alpha: float,
                  psi: str = "least_squares", tolerance: float = 0.0, sigma: np.ndarray | None = None,
                  hook: Callable[[np.ndarray, np.ndarray], None] | None = None) -> tuple[np.ndarray, dict]:
    """The paper's iteration on the columns of ``X (N, M, P)`` with unknowns, in place.

    Unknown entries start at their column's mean known value (per plane). Each iteration computes
    ``Y = Wn @ T`` (``T`` the float32 ``(N, m*P)`` block of the columns with unknowns, in chunks of
    ``_EXPLICIT_CHUNK`` columns when there is no hook) and moves unknown
    entries by ``alpha (Y - T)`` (least squares) or ``alpha sigma sum_n wn_rn sign(x_n - x_r)``
    (median). ``hook(T, upd)`` may change ``T`` after each update ``upd`` (the close rule of §6.2).
    Stops early when the largest update is below ``tolerance``. Returns ``(isolated, info)``.
    """
    if psi not in PSI_CHOICES:
        raise InputError(f"unknown psi {psi!r}", "hole filling", f"use one of {PSI_CHOICES}")
    N, M = unknown.shape
    P = X.shape[2]
    isolated, _ = solve_dirichlet(g, X, unknown, solve=False)
    cols = np.flatnonzero(unknown.any(axis=0))
    info = {"iterations": 0, "last_update": 0.0}
    if len(cols) == 0:
        return isolated, info
    un = unknown[:, cols]
    m = len(cols)
    Wn = g.Wn.astype(np.float32)
    if psi == "median":
        s = edge_scale(g, X, ~unknown) if sigma is None else np.asarray(sigma, float)
        step = s.astype(np.float32)  # (P,) sigma; alpha is applied with the mask
        # signed, weighted incidence: (Mab @ sign(T[b] - T[a])) gives sum_n wn_rn sign(x_n - x_r)
        wa = g.w / np.maximum(g.degree[g.a], 1e-300)
        wbb = g.w / np.maximum(g.degree[g.b], 1e-300)
        E = g.n_edges
        Mab = sp.csr_matrix((np.r_[wa, -wbb], (np.r_[g.a, g.b], np.r_[np.arange(E), np.arange(E)])),
                            shape=(N, E)).astype(np.float32)
    # Columns are independent problems: without a hook (which couples them) they are iterated in
    # chunks of columns with similar holes (ordered by the mean index of their unknown rows), and only
    # the rows with an unknown in the chunk are updated — the float32 working block stays small and
    # ~60 % of the rows drop out of the sparse product on the demo cow.
    if hook is None:
        key = (un * np.arange(N)[:, None]).sum(axis=0) / np.maximum(un.sum(axis=0), 1)
        order, chunk = np.argsort(key, kind="stable"), _EXPLICIT_CHUNK
    else:
        order, chunk = np.arange(m), max(m, 1)
    for c0 in range(0, m, chunk):
        sel = order[c0:c0 + chunk]
        cols_c, un_c = cols[sel], un[:, sel]
        mc = len(cols_c)
        # T: the float32 (N, mc*P) block: known values, unknowns at their column's mean known value;
        # U: (N, mc, 1) bool, the entries that move (isolated ones keep their value)
        sub = np.asarray(X[:, cols_c], np.float64)
        kn = ~un_c
        mean = np.einsum("nm,nmp->mp", kn.astype(np.float64), sub) / np.maximum(kn.sum(axis=0), 1)[:, None]
        U = (un_c & ~isolated[:, cols_c])[..., None]
        T = np.empty((N, mc * P), np.float32)
        T3 = T.reshape(N, mc, P)  # a view (T is C-contiguous): T's updates show in T3
        T3[...] = np.where(U, mean[None], sub)
        del sub
        ia = np.flatnonzero(U.any(axis=(1, 2))) if hook is None else np.arange(N)
        full = len(ia) == N
        AU = np.float32(alpha) * U[ia].astype(np.float32)  # (na, mc, 1): alpha where an entry moves
        if psi == "least_squares":
            Wa = Wn if full else Wn[ia]
        else:
            ea = np.flatnonzero(np.isin(g.a, ia) | np.isin(g.b, ia))  # edges that touch a moving row
            Mc = Mab if full else Mab[ia][:, ea]
            ga, gb = (g.a, g.b) if full else (g.a[ea], g.b[ea])
            step_c = np.tile(step, mc)[None, :]
        last = 0.0
        for it in range(int(iterations)):
            if psi == "least_squares":
                upd = Wa @ T  # (na, mc*P): the one temporary, updated in place
                upd -= T if full else T[ia]
            else:  # in column slices: the (E, slice) sign array stays small
                upd = np.empty((len(ia), mc * P), np.float32)
                for s0 in range(0, T.shape[1], 4096):
                    sl = slice(s0, s0 + 4096)
                    upd[:, sl] = step_c[:, sl] * (Mc @ np.sign(T[gb, sl] - T[ga, sl]))
            upd3 = upd.reshape(len(ia), mc, P)
            upd3 *= AU
            if full:
                T += upd
            else:
                T[ia] += upd
            if hook is not None:
                hook(T, upd)
            info["iterations"] = max(info["iterations"], it + 1)
            if tolerance > 0 and (it % 10 == 9 or it == iterations - 1):
                last = float(np.max(np.abs(upd))) if upd.size else 0.0
                if last < tolerance:
                    break
        info["last_update"] = max(info["last_update"], last)
        X[:, cols_c] = np.where(un_c[..., None], T3, X[:, cols_c])  # the unknowns only; X keeps its dtype
    return isolated, info
