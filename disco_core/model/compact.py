"""A compact F: a hierarchical matrix of clustered blocks (paper §6's throughput matrix, stored small).

A dense F is ``12 N^2`` bytes (float32 RGB). Its far field — light that entered a few diffusion lengths
away — varies smoothly across both the entry and the exit cluster, so a block of F between two distant
clusters of vertices is numerically low-rank, while the near field (the blocks between neighbouring
clusters) is not. :func:`compress_F` stores F as an H-matrix (Hackbusch 1999; the structure that
clustered-block SVD schemes for measured scattering use):

- **cluster tree**: balanced recursive bisection of the vertex positions along each cluster's principal
  axis, down to leaves of at most ``leaf_size`` vertices; vertices are renumbered so every cluster is a
  contiguous range (``perm``); all clusters of one level have the same size within one vertex;
- **block tree**: a pair of clusters (I, J) of one level is *admissible* when
  ``|c_I - c_J| - r_I - r_J >= eta * max(r_I, r_J)`` (centres and bounding radii in mm). An admissible
  block is stored as a truncated SVD per channel, ``F_IJ,c ~ U_c V_c^T`` (one rank for the three channels,
  the smallest whose discarded singular values stay under the block's share of the tolerance, and at least
  ``min_rank``). When that rank exceeds ``max_rank`` the block is split into its four children instead; a
  non-admissible pair of leaves is stored dense (the near field), or low-rank where that is smaller;
- **tolerance**: ``tol`` is relative Frobenius error per channel, shared out over the blocks in
  proportion to their area (``tol^2 |F_c|^2 |I||J| / N^2`` per block). The Frobenius norm is ruled by
  the near field, so by that measure alone every far block is small enough to drop. Together, though, the
  far blocks carry the light that crosses the object: on the tuning cow, dropping them lost 2.4-3.5 % of
  the light on the side facing away from a directional light. ``min_rank = 1`` keeps each non-zero far
  block's dominant term. That costs 1.3x the size (tuning cow 9.3 -> 12.0 MB of 365 MB) and cuts the
  F Phi error tenfold (0.0044 -> 0.0004), with the shadow side within 0.2 %;
- **storage**: near blocks and factors as float16, each array scaled to a quarter of the half range (the
  scale is stored with it); factor ranks are bucketed per (level, rank), so a product is a few dozen
  batched matrix products.

:class:`CompactF` reads like the dense ``(N, N, 3)`` array where the code reads F: ``F Phi``
(:meth:`CompactF.matvec`, a few ms), row blocks ``F[r0:r1]``, columns ``F[:, cols]``, entries
``F[r, k]``. Rows and columns are products with one-hot vectors, so reading all of F costs about
N products (fine for one-off reads, e.g. the local operator's build); relighting uses only
:meth:`~CompactF.matvec`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..dtypes import F16_PEAK
from ..errors import InputError

#: defaults (tuned on the tuning scenes' models, reported in docs/benchmarks.md)
LEAF_SIZE = 32
ETA = 0.5
MAX_RANK = 8
TOL = 0.003
MIN_RANK = 1
#: one-hot vectors per product when reading rows or columns
_ONE_HOT_BLOCK = 64
#: :func:`compress_F` keeps its permuted copy of F in memory up to this size, else memory-maps it on disk
MAX_MEMORY_BYTES = 1 << 31
#: blocks factored at once (bytes of float32 blocks; the SVD's work arrays are a few times that)
_SVD_CHUNK_BYTES = 1 << 26
#: blocks of more rows than this get a randomized SVD of ``max_rank + _OVERSAMPLE`` directions
_RANDOMIZED_MIN = 64
_OVERSAMPLE = 8


def _to_f16(a: np.ndarray) -> tuple[np.ndarray, float]:
    peak = float(np.max(np.abs(a), initial=0.0))
    scale = peak / F16_PEAK if peak > 0 else 1.0
    return (a / scale).astype(np.float16), scale


@dataclass
class ClusterTree:
    """Clusters as contiguous ranges of the permuted vertex order, level by level (level 0: all)."""

    perm: np.ndarray  # (N,) permuted position -> vertex
    starts: list  # per level (n_l,) int64 start positions
    sizes: list  # per level (n_l,) int64
    centres: list | None = None  # per level (n_l, 3) mm (while building)
    radii: list | None = None  # per level (n_l,) mm (while building)
    children: list | None = None  # per level (n_l, 2) child indices on level + 1 (-1 at the leaves)

    @property
    def n_levels(self) -> int:
        return len(self.starts)

    def padded_index(self, level: int) -> np.ndarray:
        """``(n_l, m_l)`` permuted positions of each cluster's vertices, padded with N (a zero row)."""
        st, sz = self.starts[level], self.sizes[level]
        m = int(sz.max())
        idx = st[:, None] + np.arange(m)[None, :]
        return np.where(np.arange(m)[None, :] < sz[:, None], idx, len(self.perm))

    def cluster_of(self, level: int) -> np.ndarray:
        """``(N,)`` cluster index on ``level`` of each permuted position."""
        return np.repeat(np.arange(len(self.starts[level])), self.sizes[level])


def balanced_ranges(N: int, n_levels: int) -> tuple[list, list]:
    """``(starts, sizes)`` per level of the balanced bisection of N positions (each range splits into
    its first ``(n + 1) // 2`` and the rest): what :func:`build_cluster_tree` makes, from N alone."""
    starts, sizes = [np.array([0], np.int64)], [np.array([N], np.int64)]
    for _ in range(n_levels - 1):
        first = (sizes[-1] + 1) // 2
        sizes.append(np.stack([first, sizes[-1] - first], axis=1).reshape(-1))
        starts.append(np.stack([starts[-1], starts[-1] + first], axis=1).reshape(-1))
    return starts, sizes


def build_cluster_tree(points: np.ndarray, leaf_size: int = LEAF_SIZE) -> ClusterTree:
    """Balanced principal-axis bisection of ``points (N, 3)`` until clusters hold ``<= leaf_size``."""
    N = len(points)
    if N == 0:
        raise InputError("cannot cluster an empty mesh")
    depth = int(np.ceil(np.log2(max(1.0, N / max(1, leaf_size)))))
    order = np.arange(N)
    segs = [(0, N)]
    starts, sizes, centres, radii, children = [], [], [], [], []
    for level in range(depth + 1):
        st = np.array([a for a, _ in segs], np.int64)
        sz = np.array([b - a for a, b in segs], np.int64)
        cen = np.array([points[order[a:b]].mean(axis=0) for a, b in segs])
        rad = np.array([np.linalg.norm(points[order[a:b]] - c, axis=1).max() for (a, b), c in zip(segs, cen)])
        starts.append(st), sizes.append(sz), centres.append(cen), radii.append(rad)
        if level == depth:
            children.append(-np.ones((len(segs), 2), np.int64))
            break
        new = []
        for a, b in segs:  # one cluster per iteration: O(levels x clusters), not a per-vertex loop
            p = points[order[a:b]]
            axis = np.linalg.svd(p - p.mean(axis=0), full_matrices=False)[2][0]
            o = np.argsort(p @ axis, kind="stable")
            order[a:b] = order[a:b][o]
            mid = a + (b - a + 1) // 2
            new += [(a, mid), (mid, b)]
        children.append(np.arange(2 * len(segs)).reshape(-1, 2))
        segs = new
    return ClusterTree(order, starts, sizes, centres, radii, children)


@dataclass
class CompactF:
    """F as an H-matrix (see the module docstring): reads like ``(N, N, 3)``, values already times F_scale."""

    tree: ClusterTree
    near_pairs: np.ndarray  # (n, 2) leaf cluster pairs (I rows, J columns)
    near: np.ndarray  # (n, m, m, 3) float16, padded
    near_scale: float
    lowrank: list  # [{"level", "rank", "pairs" (n, 2), "U" (n, m, k, 3) f16, "U_scale", "V" (n, m, k, 3) f16, "V_scale"}]
    params: dict = field(default_factory=dict)
    _cache: dict = field(default_factory=dict, repr=False)

    # -- ndarray-like surface -------------------------------------------------------------------------
    @property
    def n(self) -> int:
        return len(self.tree.perm)

    @property
    def shape(self) -> tuple:
        return (self.n, self.n, 3)

    ndim = 3
    dtype = np.dtype(np.float32)

    @property
    def nbytes(self) -> int:
        """Bytes of the stored arrays (factors, near blocks, the permutation and pair lists)."""
        b = self.near.nbytes + self.near_pairs.nbytes + self.tree.perm.nbytes
        for bk in self.lowrank:
            b += bk["U"].nbytes + bk["V"].nbytes + bk["pairs"].nbytes
        return int(b)

    def _inv(self) -> np.ndarray:
        if "inv" not in self._cache:
            inv = np.empty(self.n, np.int64)
            inv[self.tree.perm] = np.arange(self.n)
            self._cache["inv"] = inv
        return self._cache["inv"]

    def _f32(self, key, arr, scale):
        if key not in self._cache:
            self._cache[key] = arr.astype(np.float32) * np.float32(scale)
        return self._cache[key]

    # -- products -------------------------------------------------------------------------------------
    def _plan(self, transpose: bool):
        """Per block kind: ``(gather (n, m) positions of the input, scatter (n, m) positions of the output,
        factors)``, made once; plus every scatter position raveled in order (one ``bincount`` per product)."""
        key = ("plan", transpose)
        if key not in self._cache:
            rows, cols = (1, 0) if transpose else (0, 1)
            steps = []
            leaf = self.tree.n_levels - 1
            if len(self.near_pairs):
                idx = self.tree.padded_index(leaf)
                D = self._f32("near", self.near, self.near_scale)
                D = D.transpose(0, 3, 2, 1) if transpose else D.transpose(0, 3, 1, 2)  # (n, 3, out, in)
                steps.append(("near", idx[self.near_pairs[:, cols]], idx[self.near_pairs[:, rows]],
                              np.ascontiguousarray(D)))
            for b, bk in enumerate(self.lowrank):
                idx = self.tree.padded_index(bk["level"])
                U = self._f32(("U", b), bk["U"], bk["U_scale"])
                V = self._f32(("V", b), bk["V"], bk["V_scale"])
                A, Bm = (U, V) if transpose else (V, U)  # F x = U (V^T x); F^T x = V (U^T x)
                steps.append(("lowrank", idx[bk["pairs"][:, cols]], idx[bk["pairs"][:, rows]],
                              (np.ascontiguousarray(A.transpose(0, 3, 2, 1)),  # (n, 3, k, m_in)
                               np.ascontiguousarray(Bm.transpose(0, 3, 1, 2)))))  # (n, 3, m_out, k)
            scatter = np.concatenate([s[2].ravel() for s in steps]) if steps else np.zeros(0, np.int64)
            self._cache[key] = (steps, scatter)
        return self._cache[key]

    def _product(self, x: np.ndarray, transpose: bool) -> np.ndarray:
        """``(L, N, 3)`` -> ``F x`` (or ``F^T x``) per channel, float64."""
        x = np.asarray(x, np.float64)
        if x.ndim == 2:
            x = x[None]
        N, L = self.n, x.shape[0]
        if x.shape[1:] != (N, 3):
            raise InputError(f"the flux has shape {x.shape}, expected (n_lights, {N}, 3)")
        xp = np.zeros((N + 1, 3, L), np.float32)  # permuted, a zero row for the padding, lights last
        xp[:N] = x[:, self.tree.perm].transpose(1, 2, 0)
        steps, scatter = self._plan(transpose)
        parts = []
        for kind, gather, _, fac in steps:  # batched matrix products over (block, channel)
            X = xp[gather].transpose(0, 2, 1, 3)  # (n, 3, m, L)
            Y = fac @ X if kind == "near" else fac[1] @ (fac[0] @ X)  # (n, 3, m_out, L)
            parts.append(Y.transpose(1, 3, 0, 2).reshape(3 * L, -1))  # (channel x light, n m_out)
        out = np.zeros((3, L, N + 1))
        if parts:
            vals = np.concatenate(parts, axis=1)  # every block's output, in the order of ``scatter``
            for j in range(3 * L):  # channels x lights: one bincount each (sums the blocks per position)
                out.reshape(3 * L, N + 1)[j] = np.bincount(scatter, weights=vals[j], minlength=N + 1)
        res = np.empty((L, N, 3))
        res[:, self.tree.perm] = out[:, :, :N].transpose(1, 2, 0)
        return res

    def matvec(self, phi) -> np.ndarray:
        """``B[l, r, c] = sum_k F[r, k, c] phi[l, k, c]``: ``phi (n_lights, N, 3)`` -> float64, same shape."""
        return self._product(phi, transpose=False)

    def rmatvec(self, x) -> np.ndarray:
        """``sum_r F[r, k, c] x[l, r, c]`` (F transposed)."""
        return self._product(x, transpose=True)

    def rows(self, r) -> np.ndarray:
        """``(len(r), N, 3) float32`` dense rows (vertex indices ``r``)."""
        r = np.atleast_1d(np.asarray(r, np.int64))
        out = np.empty((len(r), self.n, 3), np.float32)
        for a in range(0, len(r), _ONE_HOT_BLOCK):
            rr = r[a:a + _ONE_HOT_BLOCK]
            e = np.zeros((len(rr), self.n, 3))
            e[np.arange(len(rr)), rr] = 1.0
            out[a:a + len(rr)] = self.rmatvec(e)
        return out

    def columns(self, k) -> np.ndarray:
        """``(N, len(k), 3) float32`` dense columns."""
        k = np.atleast_1d(np.asarray(k, np.int64))
        out = np.empty((self.n, len(k), 3), np.float32)
        for a in range(0, len(k), _ONE_HOT_BLOCK):
            kk = k[a:a + _ONE_HOT_BLOCK]
            e = np.zeros((len(kk), self.n, 3))
            e[np.arange(len(kk)), kk] = 1.0
            out[:, a:a + len(kk)] = self.matvec(e).transpose(1, 0, 2)
        return out

    def entries(self, r, k) -> np.ndarray:
        """``(..., 3) float32`` entries ``F[r, k]`` for broadcast index arrays ``r``, ``k``."""
        r, k = np.broadcast_arrays(np.asarray(r, np.int64), np.asarray(k, np.int64))
        shape = r.shape
        pr, pk = self._inv()[r.ravel()], self._inv()[k.ravel()]
        out = np.zeros((len(pr), 3), np.float32)
        tables = self._block_tables()
        for level in range(self.tree.n_levels):
            cl = self.tree.cluster_of(level)
            I, J = cl[pr], cl[pk]
            kind, pos = tables[level]
            hit = kind[I, J] >= 0
            if not hit.any():
                continue
            sel = np.nonzero(hit)[0]
            bkind, bpos = kind[I[sel], J[sel]], pos[I[sel], J[sel]]
            ar = pr[sel] - self.tree.starts[level][I[sel]]
            ak = pk[sel] - self.tree.starts[level][J[sel]]
            for b in np.unique(bkind):
                s = bkind == b
                if b == len(self.lowrank):  # near block
                    D = self._f32("near", self.near, self.near_scale)
                    out[sel[s]] = D[bpos[s], ar[s], ak[s]]
                else:
                    bk = self.lowrank[b]
                    U = self._f32(("U", b), bk["U"], bk["U_scale"])
                    V = self._f32(("V", b), bk["V"], bk["V_scale"])
                    out[sel[s]] = np.einsum("nkc,nkc->nc", U[bpos[s], ar[s]], V[bpos[s], ak[s]])
        return out.reshape(shape + (3,))

    def _block_tables(self):
        """Per level ``(kind, pos)`` ``(n_l, n_l)`` int: which bucket (``len(lowrank)`` = near) and where."""
        if "tables" not in self._cache:
            tabs = []
            for level in range(self.tree.n_levels):
                n = len(self.tree.starts[level])
                kind, pos = -np.ones((n, n), np.int64), -np.ones((n, n), np.int64)
                for b, bk in enumerate(self.lowrank):
                    if bk["level"] == level and len(bk["pairs"]):
                        kind[bk["pairs"][:, 0], bk["pairs"][:, 1]] = b
                        pos[bk["pairs"][:, 0], bk["pairs"][:, 1]] = np.arange(len(bk["pairs"]))
                if level == self.tree.n_levels - 1 and len(self.near_pairs):
                    kind[self.near_pairs[:, 0], self.near_pairs[:, 1]] = len(self.lowrank)
                    pos[self.near_pairs[:, 0], self.near_pairs[:, 1]] = np.arange(len(self.near_pairs))
                tabs.append((kind, pos))
            self._cache["tables"] = tabs
        return self._cache["tables"]

    def __array__(self, dtype=None, copy=None):
        full = self.rows(np.arange(self.n))
        return full if dtype is None else full.astype(dtype)

    def __getitem__(self, key):
        key = key if isinstance(key, tuple) else (key,)
        if len(key) > 3 or any(k is Ellipsis or k is None for k in key):
            raise InputError(f"a compact F cannot be indexed with {key!r}",
                             fix="index rows, columns, (row, column) pairs and a channel, as F[r], F[:, k], F[r, k, c]")
        a = key[0]
        b = key[1] if len(key) > 1 else slice(None)
        rest = key[2:]
        is_idx = lambda v: isinstance(v, (int, np.integer)) or (isinstance(v, np.ndarray) and v.dtype.kind in "iu")
        if is_idx(a) and is_idx(b):  # paired entries
            return self.entries(a, b)[(Ellipsis,) + rest]
        full = slice(None)
        if isinstance(a, slice) and a == full and not (isinstance(b, slice) and b == full):
            cols = np.arange(self.n)[b]
            out = self.columns(cols)
            return (out[:, 0] if np.ndim(cols) == 0 else out)[(slice(None),) * (1 if np.ndim(cols) == 0 else 2) + rest]
        rows = np.arange(self.n)[a]
        out = self.rows(rows)
        if np.ndim(rows) == 0:
            return out[0][(b,) + rest]
        return out[(slice(None), b) + rest]


def compress_F(F, F_scale: float, points: np.ndarray, tol: float = TOL, leaf_size: int = LEAF_SIZE,
               eta: float = ETA, max_rank: int = MAX_RANK, workdir=None,
               max_memory_bytes: int = MAX_MEMORY_BYTES, min_rank: int = MIN_RANK) -> CompactF:
    """The H-matrix of ``F_scale x F`` (``F (N, N, 3)``, any float dtype, may be memory-mapped) on the
    vertex positions ``points (N, 3)`` mm. F is read once and permuted into cluster order: a float32 copy of
    ``12 N^2`` bytes, in memory up to ``max_memory_bytes``, else a temporary memory map under ``workdir``
    (default: the system's temp folder), removed after."""
    import tempfile

    N = int(np.shape(F)[0])
    if 12 * N * N <= max_memory_bytes:
        return _compress(F, F_scale, points, tol, leaf_size, eta, max_rank, min_rank, None)
    with tempfile.TemporaryDirectory(prefix="disco-compact-", dir=workdir) as tmp:
        return _compress(F, F_scale, points, tol, leaf_size, eta, max_rank, min_rank, Path(tmp) / "F_perm.npy")


def _compress(F, F_scale, points, tol, leaf_size, eta, max_rank, min_rank, scratch) -> CompactF:
    N = int(np.shape(F)[0])
    if np.shape(F) != (N, N, 3) or np.shape(points) != (N, 3):
        raise InputError(f"F has shape {np.shape(F)} and the vertices {np.shape(points)}; expected (N, N, 3), (N, 3)")
    tree = build_cluster_tree(np.asarray(points, np.float64), leaf_size)
    perm = tree.perm
    Fp = (np.empty((N, N, 3), np.float32) if scratch is None else
          np.lib.format.open_memmap(scratch, mode="w+", dtype=np.float32, shape=(N, N, 3)))
    norm2 = np.zeros(3)
    for r0 in range(0, N, 256):  # rows in cluster order, a block at a time
        blk = np.asarray(F[np.sort(perm[r0:r0 + 256])], np.float32)  # sorted: a memory map is read forwards
        blk = blk[np.argsort(np.argsort(perm[r0:r0 + 256]))][:, perm] * np.float32(F_scale)
        if not np.all(np.isfinite(blk)):
            raise InputError("F holds NaN or Inf", fix="re-run `disco process`")
        Fp[r0:r0 + 256] = blk
        norm2 += np.einsum("rkc,rkc->c", blk, blk, dtype=np.float64)
    leaf = tree.n_levels - 1
    near_pairs, near_blocks = [], []
    buckets: dict = {}  # (level, rank) -> [(pairs (n, 2), U (n, m, k, 3), V (n, m, k, 3))]
    pairs = np.zeros((1, 2), np.int64)
    for level in range(tree.n_levels):  # the block tree a level at a time: batched SVDs, no loop over blocks
        if not len(pairs):
            break
        I, J = pairs[:, 0], pairs[:, 1]
        cen, rad = tree.centres[level], tree.radii[level]
        gap = np.linalg.norm(cen[I] - cen[J], axis=1) - rad[I] - rad[J]
        adm = gap >= eta * np.maximum(rad[I], rad[J])
        m = int(tree.sizes[level].max())
        split = []
        if level == leaf:  # admissible: up to max_rank; near: low-rank only where smaller than dense
            limit = np.where(adm, max_rank, min(max_rank, (m * m) // (2 * (m + m))))
            todo = np.arange(len(pairs))
        else:
            limit = np.full(len(pairs), max_rank)
            todo = np.nonzero(adm)[0]
            split.append(pairs[~adm])
        chunk = max(1, _SVD_CHUNK_BYTES // (48 * m * m))
        for c0 in range(0, len(todo), chunk):
            sel = todo[c0:c0 + chunk]
            blocks, k, U, V = _factor_blocks(Fp, tree, level, pairs[sel], tol ** 2 * norm2 / float(N * N),
                                             np.where(adm[sel], min_rank, 0), max_rank)
            fits = k <= limit[sel]
            if level == leaf:
                near_pairs.append(pairs[sel][~fits]), near_blocks.append(blocks[~fits])
            else:
                split.append(pairs[sel][~fits])
            for r in np.unique(k[fits & (k > 0)]):
                w = np.nonzero(fits & (k == r))[0]
                buckets.setdefault((level, int(r)), []).append((pairs[sel][w], U[w, :, :r], V[w, :, :r]))
        if level < leaf:
            sp = np.concatenate(split) if split else np.zeros((0, 2), np.int64)
            ch = tree.children[level]
            pairs = np.concatenate([np.stack([ch[sp[:, 0], a], ch[sp[:, 1], b]], axis=1)
                                    for a in (0, 1) for b in (0, 1)]) if len(sp) else np.zeros((0, 2), np.int64)
    del Fp  # (a memory map: closed before its folder goes)
    ml = int(tree.sizes[leaf].max())
    near = np.concatenate(near_blocks) if near_blocks else np.zeros((0, ml, ml, 3), np.float32)
    near16, near_scale = _to_f16(near)
    lowrank = []
    for (level, k), items in sorted(buckets.items()):
        U16, us = _to_f16(np.concatenate([u for _, u, _ in items]))
        V16, vs = _to_f16(np.concatenate([v for _, _, v in items]))
        lowrank.append({"level": level, "rank": k, "pairs": np.concatenate([p for p, _, _ in items]),
                        "U": U16, "U_scale": us, "V": V16, "V_scale": vs})
    return CompactF(tree, np.concatenate(near_pairs) if near_pairs else np.zeros((0, 2), np.int64), near16,
                    near_scale, lowrank,
                    {"tol": tol, "leaf_size": leaf_size, "eta": eta, "max_rank": max_rank, "min_rank": min_rank})


def _factor_blocks(Fp, tree: ClusterTree, level: int, pairs: np.ndarray, tau2_per_entry: np.ndarray,
                   min_rank: np.ndarray, max_rank: int):
    """The blocks of cluster pairs ``pairs (n, 2)`` on ``level`` of the permuted ``Fp`` and their SVDs:
    ``(blocks (n, m, m, 3) zero-padded, k (n,), U (n, m, m, 3), V (n, m, m, 3))``. ``k`` is the smallest
    rank whose dropped singular values stay under ``tau2_per_entry (3,) x`` the block's entry count in every
    channel, raised to ``min_rank (n,)`` for a non-zero block; ``U = u s`` and ``V = v`` hold every rank
    found (the caller keeps ``k``). Blocks larger than ``_RANDOMIZED_MIN`` get only their first
    ``max_rank + _OVERSAMPLE`` directions (randomized); a block that needs more has ``k`` beyond them, so it
    is split, as with the full SVD."""
    N = len(tree.perm)
    idx = tree.padded_index(level)
    rows, cols = idx[pairs[:, 0]], idx[pairs[:, 1]]
    blocks = np.asarray(Fp[np.minimum(rows, N - 1)[:, :, None], np.minimum(cols, N - 1)[:, None, :]], np.float32)
    blocks *= ((rows < N)[:, :, None] & (cols < N)[:, None, :])[..., None]  # padding is 0: ranks unchanged
    X = blocks.transpose(0, 3, 1, 2)  # (n, 3, m, m)
    m = X.shape[-1]
    r = max_rank + _OVERSAMPLE
    if m <= max(_RANDOMIZED_MIN, 2 * r):
        u, s, vt = np.linalg.svd(X, full_matrices=False)  # (n, 3, m, m), (n, 3, m)
        rest = np.zeros(s.shape[:-1])
    else:  # a randomized range finder (Halko et al. 2011) with one power iteration: O(m^2 r), not O(m^3)
        omega = np.random.default_rng(level).standard_normal((m, r)).astype(np.float32)
        Y = X @ omega
        Y = X @ (X.transpose(0, 1, 3, 2) @ Y)
        Q = np.linalg.qr(Y)[0]  # (n, 3, m, r)
        ub, s, vt = np.linalg.svd(Q.transpose(0, 1, 3, 2) @ X, full_matrices=False)  # (n, 3, r, r), (n, 3, r), (n, 3, r, m)
        u = Q @ ub
        total = np.einsum("ncij,ncij->nc", X, X, dtype=np.float64)
        rest = np.maximum(total - (s.astype(np.float64) ** 2).sum(-1), 0.0)  # what the r directions miss
    s2 = s.astype(np.float64) ** 2
    tail = np.cumsum(np.concatenate([s2, rest[..., None]], axis=-1)[..., ::-1], axis=-1)[..., ::-1]
    entries = (tree.sizes[level][pairs[:, 0]] * tree.sizes[level][pairs[:, 1]]).astype(np.float64)
    budget = tau2_per_entry[None, :] * entries[:, None]  # (n, 3)
    ok = tail <= budget[..., None] * (1 + 1e-12) + 1e-300  # tail[k]: what rank k leaves out
    k = np.where(ok.any(-1), np.argmax(ok, axis=-1), s.shape[-1] + 1).max(axis=1)  # (n,): one rank for all channels
    nonzero = s.max(axis=(1, 2)) > 0
    k = np.where(nonzero & (k < min_rank), np.minimum(min_rank, s.shape[-1]), k)
    U = (u * s[:, :, None, :]).transpose(0, 2, 3, 1)  # (n, m, rank, 3)
    V = vt.transpose(0, 3, 2, 1)  # (n, m, rank, 3)
    return blocks, k, U, V


def save_compact(folder, C: CompactF) -> dict:
    """Write ``C``'s arrays into ``folder`` (atomically, one ``.npy`` each); returns the ``F`` section of
    ``model.json`` (relative file names, scales, levels, ranks)."""
    from ..fsutil import atomic_save_npy

    folder = Path(folder)
    rel = lambda name: f"{folder.name}/{name}.npy"
    atomic_save_npy(folder / "perm.npy", C.tree.perm)
    atomic_save_npy(folder / "near_pairs.npy", C.near_pairs)
    atomic_save_npy(folder / "near.npy", C.near)
    blocks = []
    for i, bk in enumerate(C.lowrank):
        for part in ("pairs", "U", "V"):
            atomic_save_npy(folder / f"lr{i:02d}_{part}.npy", bk[part])
        blocks.append({"level": int(bk["level"]), "rank": int(bk["rank"]), "U_scale": float(bk["U_scale"]),
                       "V_scale": float(bk["V_scale"]),
                       "files": {part: rel(f"lr{i:02d}_{part}") for part in ("pairs", "U", "V")}})
    return {"format": "hmatrix", "n_levels": int(C.tree.n_levels), "near_scale": float(C.near_scale),
            "files": {"perm": rel("perm"), "near_pairs": rel("near_pairs"), "near": rel("near")},
            "lowrank": blocks, "params": dict(C.params), "bytes": C.nbytes}


def load_compact(root, fmeta: dict, N: int, where: str) -> CompactF:
    """The :class:`CompactF` of a bundle's ``F`` section (paths relative to ``root``); every array's
    shape, dtype and index range is checked against N vertices."""
    from ..errors import SchemaError
    from ..fsutil import load_npy, safe_join

    def arr(relpath, dtype, ndim):
        a = load_npy(safe_join(root, relpath, where))
        if a.dtype != np.dtype(dtype) or a.ndim != ndim:
            raise SchemaError(f"{relpath} is {a.dtype} with {a.ndim} dimensions, expected {np.dtype(dtype)} / {ndim}",
                              where, "re-run `disco process --f-dtype compact`")
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            raise SchemaError(f"{relpath} holds NaN or Inf", where, "re-run `disco process --f-dtype compact`")
        return a

    try:
        files, n_levels = fmeta["files"], int(fmeta["n_levels"])
        perm = arr(files["perm"], np.int64, 1)
        if len(perm) != N or not np.array_equal(np.sort(perm), np.arange(N)):
            raise SchemaError(f"{files['perm']} is not a permutation of the {N} vertices", where)
        starts, sizes = balanced_ranges(N, n_levels)
        tree = ClusterTree(perm, starts, sizes)

        def pairs(relpath, level):
            p = arr(relpath, np.int64, 2)
            if p.shape[1:] != (2,) or (len(p) and (p.min() < 0 or p.max() >= len(sizes[level]))):
                raise SchemaError(f"{relpath} names clusters outside level {level}'s {len(sizes[level])}", where)
            return p

        def factors(a, relpath, n, level, k):
            want = (n, int(sizes[level].max()), k, 3) if k is not None else (n,) + (int(sizes[level].max()),) * 2 + (3,)
            if a.shape != want:
                raise SchemaError(f"{relpath} has shape {a.shape}, expected {want}", where)
            return a

        leaf = n_levels - 1
        near_pairs = pairs(files["near_pairs"], leaf)
        near = factors(arr(files["near"], np.float16, 4), files["near"], len(near_pairs), leaf, None)
        lowrank = []
        for b in fmeta["lowrank"]:
            level, k = int(b["level"]), int(b["rank"])
            if not 0 <= level < n_levels or k < 1:
                raise SchemaError(f"low-rank bucket with level {level} / rank {k}", where)
            pr = pairs(b["files"]["pairs"], level)
            lowrank.append({"level": level, "rank": k, "pairs": pr,
                            "U": factors(arr(b["files"]["U"], np.float16, 4), b["files"]["U"], len(pr), level, k),
                            "V": factors(arr(b["files"]["V"], np.float16, 4), b["files"]["V"], len(pr), level, k),
                            "U_scale": float(b["U_scale"]), "V_scale": float(b["V_scale"])})
        scales = [float(fmeta["near_scale"])] + [b["U_scale"] for b in lowrank] + [b["V_scale"] for b in lowrank]
        if not all(np.isfinite(x) and x > 0 for x in scales):
            raise SchemaError("a compact F scale is not a positive finite number", where)
        return CompactF(tree, near_pairs, near, float(fmeta["near_scale"]), lowrank, dict(fmeta.get("params", {})))
    except (KeyError, TypeError, ValueError) as exc:
        raise SchemaError(f"bad compact F section: {exc!r}", where, "re-run `disco process --f-dtype compact`") from exc


__all__ = ["CompactF", "save_compact", "load_compact", "balanced_ranges", "ClusterTree", "build_cluster_tree", "compress_F", "LEAF_SIZE", "ETA", "MAX_RANK", "TOL"]
