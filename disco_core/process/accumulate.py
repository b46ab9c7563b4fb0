"""Accumulating resampled samples into the global term F (paper §6.1: "We combine measurements of the
same subsurface reflectance function observed from different viewpoints and with varying laser
colors"), for :mod:`.resample`.

``F[r, k, c] = num[r, k, c] / den[r, k, c]`` with, over all accepted samples (view, colour, spot s,
observed vertex r, vertex k of the spot's triangle with barycentric weight b_k)::

    num += conf_view(r) * conf_light(s) * b_k * R_d sample        den += conf_view(r) * conf_light(s) * b_k

How, and why this way (all measured on the demo, 2930 vertices, 9444 frames):

- per view, a compact accumulator ``(3, rows, n)`` (rows = incident vertices the view lights, n = its
  usable vertices) receives each batch as one sparse-dense product; it is scattered into the global
  ``(N, N, 3)`` array once per view with ``np.add.at`` on flat indices in memory order (per-batch
  scattering into the global array cost several times more);
- the denominator is never stored densely: for an unmasked sample it factorises as
  ``conf_view(r) * [conf_light * b_k summed over the view's frames]``, so ``den`` is a sum over views of
  outer products, ``(N x V) @ (V x N)`` per channel, evaluated block by block when F is finished; the
  few masked samples (glints, saturation, exclusion) are kept as a sparse correction. That halves
  the memory (one ``(N, N, 3)`` float32 array: the numerator, divided in place into F) and removes
  half of the scattering and of the first-touch page faults;
- finishing works in cache-sized blocks of rows;
- censoring (:mod:`.resample`) needs, per entry, the weighted mean of the samples' noise sigmas
  ``sum w s / sum w``. A sample's sigma factorises like ``den``: ``s = sigma_vc(r) / (F_t,i P_c)`` with
  ``sigma_vc(r)`` the view's and colour's pixel sigma through the vertex's inversion factors, so
  ``sum w s`` is again a sum over views of outer products (``noise_row`` x ``nsum``), and so is
  ``sum w^2 s^2`` (for the standard error): three more ``(N x V) @ (V x N)`` products per channel at
  the finish, no second ``(N, N, 3)`` array. The comparison ``F < k S`` is made as ``num < k sum w s``
  before the division, and a censored channel's ``den`` is set to inf (``num / inf = 0``).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import scipy.sparse as sp

#: a denominator that the masked-sample corrections bring below this fraction of its unmasked value is
#: float rounding and counts as unobserved
DEN_EPS = 1e-4


def alloc_f32(shape, workdir: Path | None, name: str) -> np.ndarray:
    """Zeroed float32 array, memory-mapped as ``workdir/name.npy`` when ``workdir`` is given."""
    if workdir is None:
        return np.zeros(shape, np.float32)
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    return np.lib.format.open_memmap(workdir / f"{name}.npy", mode="w+", dtype=np.float32, shape=shape)


class ViewAccumulator:
    """One view's sums: ``num (3, rows, n)`` float32, ``lsum (3, rows)`` float64 (conf_light * b_k per
    incident row), the noise factors (``noise_row (3, n)``: a sample's noise sigma in R_d units times its
    viewing confidence, without the spot's ``F_t,i * P_c``; ``nsum``, ``n2sum (3, rows)``: the sums of
    ``conf_light * b_k / (F_t,i * P_c)`` and of its square) and the masked samples' denominators as COO
    triplets (observed, incident, value)."""

    def __init__(self, N: int, n: int, expected_rows: np.ndarray):
        self.N, self.n = int(N), int(n)
        self.row_of = np.full(N, -1, np.int64)
        self.rows = np.unique(expected_rows).astype(np.int64)
        self.row_of[self.rows] = np.arange(self.rows.size)
        cap = self.rows.size + 64
        self.num = np.zeros((3, cap, n), np.float32)
        self.lsum = np.zeros((3, cap), np.float64)
        self.nsum = np.zeros((3, cap), np.float64)
        self.n2sum = np.zeros((3, cap), np.float64)
        self.noise_row = np.zeros((3, n), np.float64)
        self.masked: list[list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = [[], [], []]

    def positions(self, verts: np.ndarray) -> np.ndarray:
        """Row positions of incident vertices ``verts (m,)`` (unique), adding rows for new ones."""
        new = np.unique(verts[self.row_of[verts] < 0])
        if new.size:
            start = self.rows.size
            self.rows = np.concatenate([self.rows, new])
            self.row_of[new] = start + np.arange(new.size)
            if self.rows.size > self.num.shape[1]:
                grow = self.rows.size + 64 - self.num.shape[1]
                self.num = np.concatenate([self.num, np.zeros((3, grow, self.n), np.float32)], axis=1)
                self.lsum = np.concatenate([self.lsum, np.zeros((3, grow))], axis=1)
                self.nsum = np.concatenate([self.nsum, np.zeros((3, grow))], axis=1)
                self.n2sum = np.concatenate([self.n2sum, np.zeros((3, grow))], axis=1)
        return self.row_of[verts]

    def add_masked(self, c: int, observed: np.ndarray, incident: np.ndarray, value: np.ndarray) -> None:
        """Denominator entries of masked samples (global vertex indices), subtracted when finishing."""
        if observed.size:
            self.masked[c].append((observed, incident, value))


class GlobalAccumulator:
    """All views: ``num (N, N, 3)`` float32 (becomes F), per-view factors of ``den`` and of the noise sums,
    sparse corrections."""

    def __init__(self, N: int, workdir: Path | None = None):
        self.N = int(N)
        self.num = alloc_f32((N, N, 3), workdir, "F")
        self.conf: list[np.ndarray] = []  # per view (N,) float64 viewing confidence of the observed rows
        self.lsum: list[np.ndarray] = []  # per view (3, N) float64 summed conf_light * b_k of incident cols
        self.nrow: list[np.ndarray] = []  # per view (3, N) noise sigma (R_d units) x conf_view, observed rows
        self.nsum: list[np.ndarray] = []  # per view (3, N) summed conf_light * b_k / (F_t,i P_c), incident cols
        self.n2sum: list[np.ndarray] = []  # per view (3, N) the same, squared terms
        self.corr = [sp.csr_matrix((N, N)) for _ in range(3)]

    def flush(self, acc: ViewAccumulator, idx: np.ndarray, conf_v: np.ndarray) -> None:
        """Add one view: ``idx (n,)`` its usable (observed) vertices, ``conf_v (n,)`` their confidence."""
        m, N = acc.rows.size, self.N
        if m == 0 or idx.size == 0:
            return
        order = np.argsort(acc.rows)
        rows = acc.rows[order]
        # observed-major, ascending: consecutive writes are neighbours in memory (measured 2-3x faster
        # than the incident-major order of the per-view block)
        lin = ((idx[:, None] * N + rows[None, :]) * 3).ravel()
        flat = self.num.reshape(-1)
        for c in range(3):
            np.add.at(flat, lin + c, np.ascontiguousarray(acc.num[c, :m][order].T).ravel())
        conf = np.zeros(N)
        conf[idx] = conf_v
        nrow = np.zeros((3, N))
        nrow[:, idx] = acc.noise_row
        self.conf.append(conf)
        self.nrow.append(nrow)
        for dst, src in ((self.lsum, acc.lsum), (self.nsum, acc.nsum), (self.n2sum, acc.n2sum)):
            x = np.zeros((3, N))
            x[:, acc.rows] = src[:, :m]
            dst.append(x)
        for c in range(3):
            if acc.masked[c]:
                o, k, v = (np.concatenate(x) for x in zip(*acc.masked[c]))
                self.corr[c] = self.corr[c] + sp.coo_matrix((v, (o, k)), shape=(N, N)).tocsr()

    def merge(self, other: "GlobalAccumulator") -> None:
        """Add ``other``'s views (which come after this accumulator's): numerators add, the per-view
        factors are appended in order, the masked-sample corrections add."""
        if other.N != self.N:
            raise ValueError(f"accumulators of {self.N} and {other.N} vertices")
        np.add(self.num, other.num, out=self.num)
        for name in ("conf", "lsum", "nrow", "nsum", "n2sum"):
            getattr(self, name).extend(getattr(other, name))
        self.corr = [a + b for a, b in zip(self.corr, other.corr)]

    @property
    def nbytes(self) -> int:
        """Bytes of the numerator, the per-view factors and the corrections (what a worker sends)."""
        lists = sum(x.nbytes for name in ("conf", "lsum", "nrow", "nsum", "n2sum") for x in getattr(self, name))
        return int(self.num.nbytes + lists + sum(m.data.nbytes + m.indices.nbytes + m.indptr.nbytes for m in self.corr))

    def finish(self, censor: str | None = None, detect_sigma: float = 3.0,
               noise_out: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, dict]:
        """``(F (N, N, 3) float32, weight (N, N) float32, censored (N, N) bool or None, stats)``.

        F = num / den (0 where den is 0), in ``[0, float32 max]`` (NaN -> 0), computed in place in
        ``num``; weight = min of den over channels.

        ``num`` is exactly 0 wherever ``den`` is (a sample enters both with the same weight, a masked one
        with value 0), so ``num / max(den, tiny)`` needs no mask. A denominator that the masked-sample
        corrections bring below ``DEN_EPS`` times its unmasked value is float rounding: set to 0.

        ``censor``: ``None`` keeps every mean (the paper); ``"sample"`` sets a channel to 0 where its mean
        is below ``detect_sigma`` times the weighted mean of its samples' noise sigmas
        ``S = sum w s / sum w``; ``"mean"`` uses the standard error of the mean ``sqrt(sum w^2 s^2) / sum w``
        instead. ``censored`` marks entries censored in all three channels (observed, known to be below
        the noise). The masked samples' noise is not subtracted (they lie next to the spot, far above
        it). ``noise_out (N, N, 3)``: receives the threshold's sigma (diagnostics).
        """
        N = self.N
        F = self.num
        weight = np.zeros((N, N), np.float32)
        stats = {"censored_channels": 0, "censored_entries": 0}
        censored = np.zeros((N, N), bool) if censor else None
        if not self.conf:
            return F, weight, censored, stats
        f32 = lambda x: np.ascontiguousarray(x, dtype=np.float32)
        C = f32(np.stack(self.conf).T)  # (N, V)
        L = f32(np.stack(self.lsum).transpose(1, 0, 2))  # (3, V, N)
        if censor:
            NR = np.stack(self.nrow).transpose(1, 2, 0)  # (3, N, V)
            if censor == "mean":
                NR, NL = f32(NR * NR), f32(np.stack(self.n2sum).transpose(1, 0, 2))
            else:
                NR, NL = f32(NR), f32(np.stack(self.nsum).transpose(1, 0, 2))
        corr = [m.tocoo() for m in self.corr]
        step = max(1, (1 << 16) // max(N, 1))
        den = np.empty((3, step, N), np.float32)
        thr = np.empty((3, step, N), np.float32) if censor else None
        tiny, big = np.float32(1e-30), np.float32(np.finfo(np.float32).max)
        k_sig = np.float32(detect_sigma)
        low = np.empty((3, step, N), bool) if censor else None
        for r0 in range(0, N, step):
            r1 = min(N, r0 + step)
            d = den[:, :r1 - r0]
            blk = F[r0:r1]
            for c in range(3):
                np.matmul(C[r0:r1], L[c], out=d[c])  # BLAS: (b, V) @ (V, N)
                if censor:  # the entry's sigma times its den: num < k * that  <=>  F < k * sigma
                    t = thr[c, :r1 - r0]
                    np.matmul(NR[c, r0:r1], NL[c], out=t)
                    if censor == "mean":
                        np.sqrt(t, out=t)
                    if noise_out is not None:
                        noise_out[r0:r1, :, c] = t / np.maximum(d[c], tiny)
                    t *= k_sig
                    np.less(blk[:, :, c], t, out=low[c, :r1 - r0])
                m = corr[c]
                sel = (m.row >= r0) & (m.row < r1)
                if sel.any():
                    rr, kk = m.row[sel] - r0, m.col[sel]
                    full = d[c, rr, kk]
                    left = full - m.data[sel].astype(np.float32)
                    d[c, rr, kk] = np.where(left > DEN_EPS * full, left, 0.0)
            np.fmax(np.minimum(np.minimum(d[0], d[1]), d[2]), np.float32(0.0), out=weight[r0:r1])
            if censor:  # a censored channel: num / inf = 0
                lw = low[:, :r1 - r0]
                np.copyto(d, np.float32(np.inf), where=lw)
                stats["censored_channels"] += int(np.count_nonzero(lw))
                np.logical_and(np.logical_and(lw[0], lw[1]), lw[2], out=censored[r0:r1])
            np.maximum(d, tiny, out=d)
            np.divide(blk, d.transpose(1, 2, 0), out=blk)
            np.fmax(blk, np.float32(0.0), out=blk)  # fmax also maps NaN to 0 (and -0 to 0)
            np.fmin(blk, big, out=blk)
        if censor:
            np.logical_and(censored, weight > 0, out=censored)  # all samples masked: unobserved, not censored
            stats["censored_entries"] = int(np.count_nonzero(censored))
        return F, weight, censored, stats
