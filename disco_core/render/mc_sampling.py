"""Importance sampling of a measured model's response for Monte Carlo renderers (paper §8).

"[The model] can still be treated as a 'black box' by a Monte Carlo raytracer or a photon mapping
system. Both require only a probabilistic evaluation of the local and global throughput factors
which can be sped up using an inverted cumulative density function" (§8). Given a point where light
enters (``entry_face``, ``entry_bary``), :meth:`ExitSampler.sample_exit` draws exit points with
probability close to proportional to the model's response and returns the estimator weight
``value / pdf`` per channel, so that for any function ``g`` on the surface

    E[weight * g(exit)] = ∫ B(x) g(x) dA(x)      (B: radiosity per unit flux entering, mm^-2)

— exactly the model as :func:`~disco_core.render.relight.relight_full` renders it (unbiased).

**Global term** (§3.1, CONTRACTS3 §4). Flux entering with barycentrics ``b`` in a face with corners
``k_0..k_2`` leaves with the density ``G(x) = T_rho(x) sum_j beta_j(x) c_j``, ``c = sum_i b_i F'[:, k_i]``
(beta: x's barycentrics, F' = F, or ``max(F - dF, 0) diag(s)`` where the local term carries the near part;
s: the column balance of :class:`~disco_core.render.local.LocalOperator`).
Per column k the inverted cumulative distribution over exit *vertices*: ``cdf[k, j] = sum_{j' <= j}
s[j', k] A_j'`` (s: the channel mean of F', A: vertex areas), float32, N^2 * 4 bytes (34 MB at
N = 2930; a float64 CDF would be 69 MB). A sample picks one of the three entry columns (probability
``∝ b_i Z_i``, ``Z_k = cdf[k, -1]``), an exit vertex j by bisection in that column's CDF (all samples
at once), one of j's faces (``∝`` its area) and a point in it with density ``∝ beta_j`` (``beta_j ~
Beta(2, 2)``, the rest split uniformly) — vertex j's hat density ``beta_j / A_j``. Together this is the
density ``∝ sum_j beta_j(x) s-weighted c_j`` of the issue's triangle scheme (the integral over a face
of the Gouraud-interpolated column is ``area / 3 x`` the sum of its corners; a corner drawn ``∝`` its
value, then a point from the corner's hat density), with a vertex CDF half the size of a face CDF.
The pdf evaluated for the weight is the one actually sampled (the float32 CDF's differences), and
a fraction ``MC_DEFENSIVE`` of the samples is drawn uniformly by area ("defensive" importance
sampling): every point where the response is positive has a positive density, so the estimator
stays unbiased where float32 rounding gives a tiny entry zero probability. T_rho is not in the pdf
(it is a texture): the weight carries it. Channels share one pdf (the channel mean), the weight is
``(3,)``.

**Local term** (§7, when the model has kernels). The kernels of
:class:`~disco_core.render.local.LocalOperator` (column t: the radiosity at every chart texel u for
unit flux entering at chart texel t) as inverted CDFs over each column's non-zeros, with
``pdf ∝ |K| area_u`` — a residual kernel may be negative at its rim, so the estimator weight carries
the sign (per non-zero: the float64 cumulative sum, the exit row int32 and the 3 values float32,
24 bytes: 30 MB for the 1.2M non-zeros of a 25,600-texel atlas with 7x7 kernels, ~200 MB at 512^2
on the cow). An entry point stands for its chart texel (``texel_of_surface``), as in the light map;
the global term then enters with the texel's barycentrics (the light map's hat projection). A local
exit is the texel's surface point; its ``pdf`` is the texel's probability over its area. Which term
a sample takes is drawn ``∝`` the terms' masses (``sum |K| area``, ``sum b_i Z_i``).

Departure: local exits are texel centres (the renderer interpolates the local texture bilinearly
between them; the integral over a texel is the same to the texel quadrature's accuracy).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..constants import EPS_DIV, MC_DEFENSIVE
from ..dtypes import finite_or_zero
from ..errors import InputError
from ..model.bundle import Model
from .relight import TERMS, has_local_term, parse_terms

#: rows of F read at a time while building the CDFs
_ROW_BLOCK = 256


def _search_rows(cdf: np.ndarray, rows: np.ndarray, target: np.ndarray) -> np.ndarray:
    """First ``j`` with ``cdf[rows[s], j] > target[s]`` for every sample s (vectorised bisection over
    the N columns: log2(N) gathers for all samples at once); ``N - 1`` where none is."""
    n = cdf.shape[1]
    lo = np.zeros(len(rows), np.int64)
    hi = np.full(len(rows), n - 1, np.int64)
    while True:  # ~log2(N) rounds, each vectorised over all samples
        active = lo < hi
        if not active.any():
            return lo
        mid = (lo + hi) // 2
        right = cdf[rows, mid] <= target
        lo = np.where(active & right, mid + 1, lo)
        hi = np.where(active & ~right, mid, hi)


def _point_in_face_towards(rng, m: np.ndarray, n: int) -> np.ndarray:
    """``(n, 3)`` barycentrics with density ``∝ beta_m`` on a triangle: ``beta_m ~ Beta(2, 2)``, the
    other two ``(1 - beta_m) (s, 1 - s)`` with ``s`` uniform (the conditional of a uniform point)."""
    bm = rng.beta(2.0, 2.0, n)
    s = rng.random(n)
    b = np.empty((n, 3))
    idx = np.arange(n)
    b[idx, m] = bm
    b[idx, (m + 1) % 3] = (1.0 - bm) * s
    b[idx, (m + 2) % 3] = (1.0 - bm) * (1.0 - s)
    return b


def _uniform_in_face(rng, n: int) -> np.ndarray:
    u, v = rng.random(n), rng.random(n)
    su = np.sqrt(u)
    return np.column_stack([1.0 - su, su * (1.0 - v), su * v])


@dataclass(eq=False)
class _LocalPart:
    """The local kernels as CSC over sources: column t's non-zeros ``indptr[t]:indptr[t+1]`` hold the
    exit chart rows ``rows``, the values ``vals (nnz, 3)`` (mm^-2 per unit flux) and the cumulative
    scalar pdf mass ``cum`` (float64, over all non-zeros); ``mass (n_chart,)`` per source."""

    texels: np.ndarray
    pos: np.ndarray
    indptr: np.ndarray
    rows: np.ndarray
    vals: np.ndarray
    cum: np.ndarray
    mass: np.ndarray
    area: np.ndarray
    face: np.ndarray
    bary: np.ndarray

    @staticmethod
    def from_operator(op, atlas) -> "_LocalPart":
        from .lightmap import chart_position, texel_geometry

        M = op.mats[0].tocsr()
        perm = M.copy()
        perm.data = np.arange(M.nnz, dtype=np.float64)  # where each CSR value goes in CSC order
        perm = perm.tocsc()
        order = perm.data.astype(np.int64)
        vals = np.stack([np.asarray(op.mats[c].tocsr().data, np.float64)[order] for c in range(3)], axis=1)
        vals = finite_or_zero(vals)
        _, _, area = texel_geometry(atlas)
        rows = perm.indices.astype(np.int32)
        indptr = perm.indptr.astype(np.int64)
        cum = np.cumsum(np.abs(vals).mean(axis=1) * area[rows])
        ids = np.asarray(op.texels, np.int64)
        part = _LocalPart(ids, chart_position(atlas), indptr, rows, vals.astype(np.float32), cum, np.zeros(0), area,
                          np.asarray(atlas.face).ravel()[ids].astype(np.int64),
                          np.asarray(atlas.bary, np.float64).reshape(-1, 3)[ids])
        part.mass = part.before(indptr[1:]) - part.before(indptr[:-1])  # exactly what the search sees
        return part

    def before(self, i: np.ndarray) -> np.ndarray:
        """``cum[i - 1]`` (0 for i = 0): the cumulative mass before non-zero i."""
        i = np.asarray(i, np.int64)
        return np.where(i > 0, self.cum[np.maximum(i - 1, 0)], 0.0)

    @property
    def nbytes(self) -> int:
        return int(self.cum.nbytes + self.vals.nbytes + self.rows.nbytes + self.indptr.nbytes)


@dataclass(eq=False)
class ExitSampler:
    """Inverted cumulative distributions of one model's response (see the module docstring).

    ``cdf (N, N) float32`` (row k: column k of F' over the exit vertices), ``total (N,) float64``;
    ``local``: the kernels' CDFs (None without a local term); ``terms``; ``seconds`` (build time);
    ``nbytes`` (memory of the tables)."""

    model: Model
    terms: tuple
    cdf: np.ndarray
    total: np.ndarray
    near_F: tuple | None  # (dF per channel, far_scale (N, 3) | None) of the local operator, None: F as is
    local: _LocalPart | None
    fan_indptr: np.ndarray
    fan_face: np.ndarray
    fan_corner: np.ndarray
    fan_cum: np.ndarray
    face_cum: np.ndarray
    seconds: float = 0.0

    @classmethod
    def build(cls, model: Model, terms=TERMS, split: str = "window") -> "ExitSampler":
        """Precompute the CDFs of ``model`` for ``terms`` (``("local", "global")``, ``("global",)`` or
        ``("local",)``; the local term only where the model has kernels — ``split`` as in
        :class:`~disco_core.render.local.LocalOperator`). Reads F once, in row blocks."""
        t0 = time.perf_counter()
        want = parse_terms(terms)
        if "local" in want and not has_local_term(model):
            if want == ("local",):
                raise InputError("the model has no local term (no atlas or no kernels)", fix="sample the global term")
            want = ("global",)
        mesh = model.mesh
        N = mesh.n_vertices
        if np.shape(model.F) != (N, N, 3):
            raise InputError(f"F has shape {np.shape(model.F)}, expected ({N}, {N}, 3)")
        near, local = None, None
        if "local" in want:
            from .local import LocalOperator

            op = LocalOperator.build(model, split=split)
            local = _LocalPart.from_operator(op, model.atlas)
            near = (op.near_F, op.far_scale) if "global" in want else None
        A = mesh.vertex_areas
        cdf = np.zeros((N, N), np.float32)
        carry = np.zeros(N)
        if "global" in want:
            for r0 in range(0, N, _ROW_BLOCK):  # row blocks of the (memory-mapped) F
                blk = np.asarray(_F_rows(model, near, r0, r0 + _ROW_BLOCK), np.float64).mean(axis=2)  # (rows, N)
                cs = np.cumsum(blk * A[r0:r0 + len(blk), None], axis=0) + carry[None, :]
                cdf[:, r0:r0 + len(blk)] = cs.T
                carry = cs[-1]
        total = cdf[:, -1].astype(np.float64)
        flat = mesh.faces.ravel()
        order = np.argsort(flat, kind="stable")
        indptr = np.zeros(N + 1, np.int64)
        indptr[1:] = np.cumsum(np.bincount(flat, minlength=N))
        fan_face, fan_corner = order // 3, order % 3
        return cls(model, want, cdf, total, near, local, indptr, fan_face, fan_corner,
                   np.cumsum(mesh.face_areas[fan_face]), np.cumsum(mesh.face_areas), time.perf_counter() - t0)

    @property
    def nbytes(self) -> int:
        return int(self.cdf.nbytes + (self.local.nbytes if self.local is not None else 0))

    # ---------------------------------------------------------------- global term, pieces
    def _entry_mix(self, face: np.ndarray, bary: np.ndarray):
        """Per entry: ``(columns (m, 3), b (m, 3), mass (m,))`` of the global term, and the local
        source row (-1 = none)."""
        model = self.model
        src = np.full(len(face), -1, np.int64)
        if self.local is not None:
            from ..geometry.atlas import texel_of_surface

            tx = texel_of_surface(model.atlas, face, bary)
            src = np.where(tx >= 0, self.local.pos[np.maximum(tx, 0)], -1)
            ok = src >= 0
            face = np.where(ok, self.local.face[np.maximum(src, 0)], face)  # the light map's hat projection
            bary = np.where(ok[:, None], self.local.bary[np.maximum(src, 0)], bary)
        b = np.clip(np.where(np.isfinite(bary), bary, 0.0), 0.0, None)
        b = b / np.maximum(b.sum(axis=1, keepdims=True), EPS_DIV)
        cols = model.mesh.faces[face]
        mass = (b * self.total[cols]).sum(axis=1) if "global" in self.terms else np.zeros(len(face))
        return cols, b, mass, src

    def _prob(self, cols: np.ndarray, verts: np.ndarray) -> np.ndarray:
        """``P_k(j)`` = the probability column k's CDF gives vertex j (broadcast shapes)."""
        hi = self.cdf[cols, verts].astype(np.float64)
        lo = np.where(verts > 0, self.cdf[cols, np.maximum(verts - 1, 0)].astype(np.float64), 0.0)
        tot = self.total[cols]
        return np.where(tot > 0, (hi - lo) / np.where(tot > 0, tot, 1.0), 0.0)

    def _global_pdf(self, cols, b, mass, xf, xb) -> np.ndarray:
        """Density (mm^-2) of the global sampler at exit points (face ``xf``, bary ``xb``)."""
        mesh = self.model.mesh
        V = mesh.faces[xf]  # (s, 3) exit corners
        w = np.where(mass[:, None] > 0, b * self.total[cols] / np.where(mass > 0, mass, 1.0)[:, None], 0.0)
        P = self._prob(cols[:, None, :], V[:, :, None])  # (s, exit corner m, entry column i)
        pf = np.einsum("smi,si,sm->s", P, w, xb / mesh.vertex_areas[V])
        area = float(mesh.face_areas.sum())
        return np.where(mass > 0, (1.0 - MC_DEFENSIVE) * pf + MC_DEFENSIVE / area, 1.0 / area)

    def _global_value(self, cols, b, xf, xb) -> np.ndarray:
        """``(s, 3)`` global radiosity per unit flux at the exits: T_rho(x) sum_m beta_m sum_i b_i F'[v_m, k_i]."""
        model = self.model
        V = model.mesh.faces[xf]
        r = np.repeat(V, 3, axis=1).ravel()  # (s * 9): exit corner m = e // 3
        k = np.tile(cols, (1, 3)).ravel()  # entry column i = e % 3
        Fv = np.asarray(model.F[r, k], np.float64) * float(model.F_scale)
        Fv = np.where(np.isfinite(Fv), Fv, 0.0)
        if self.near_F is not None:
            dF, scale = self.near_F
            for c in range(3):
                Fv[:, c] = np.maximum(Fv[:, c] - np.asarray(dF[c][r, k], np.float64).ravel(), 0.0)
                if scale is not None:
                    Fv[:, c] *= scale[k, c]
        wgt = (np.repeat(xb, 3, axis=1) * np.tile(b, (1, 3))).ravel()
        val = (Fv * wgt[:, None]).reshape(len(xf), 9, 3).sum(axis=1)
        T = getattr(model, "T_rho", None)
        if T is not None and getattr(model, "atlas", None) is not None and len(xf):
            from ..geometry.atlas import sample_atlas, surface_to_uv

            Tc = np.asarray(finite_or_zero(np.asarray(T, np.float32)))
            val = val * sample_atlas(model.atlas, Tc, surface_to_uv(model.atlas, xf, xb)).astype(np.float64)
        return val

    def _sample_global(self, cols, b, mass, rng):
        """Exit (face, bary) of the global sampler for each entry row (one sample each)."""
        mesh = self.model.mesh
        n = len(cols)
        xf = np.zeros(n, np.int64)
        xb = np.zeros((n, 3))
        defensive = (rng.random(n) < MC_DEFENSIVE) | (mass <= 0)
        d = np.flatnonzero(defensive)
        if len(d):  # uniform by area
            u = rng.random(len(d)) * self.face_cum[-1]
            xf[d] = np.minimum(np.searchsorted(self.face_cum, u, side="right"), mesh.n_faces - 1)
            xb[d] = _uniform_in_face(rng, len(d))
        g = np.flatnonzero(~defensive)
        if len(g):
            w = b[g] * self.total[cols[g]]
            ci = (w.cumsum(axis=1) <= (rng.random(len(g)) * mass[g])[:, None]).sum(axis=1)
            ci = np.minimum(ci, 2)
            k = cols[g, ci]
            j = _search_rows(self.cdf, k, rng.random(len(g)) * self.total[k])
            # one of j's faces, by area
            lo = np.where(self.fan_indptr[j] > 0, self.fan_cum[np.maximum(self.fan_indptr[j] - 1, 0)], 0.0)
            hi = self.fan_cum[self.fan_indptr[j + 1] - 1]
            pos = np.searchsorted(self.fan_cum, lo + rng.random(len(g)) * (hi - lo), side="right")
            pos = np.clip(pos, self.fan_indptr[j], self.fan_indptr[j + 1] - 1)
            xf[g] = self.fan_face[pos]
            xb[g] = _point_in_face_towards(rng, self.fan_corner[pos], len(g))
        return xf, xb

    def _sample_local(self, src, rng):
        """Non-zero indices drawn in the sources' columns, and their probabilities: the differences of
        the stored cumulative sums (exact in float64 for neighbours), i.e. what the search draws."""
        L = self.local
        start = L.before(L.indptr[src])
        idx = np.searchsorted(L.cum, start + rng.random(len(src)) * L.mass[src], side="right")
        idx = np.clip(idx, L.indptr[src], np.maximum(L.indptr[src + 1] - 1, L.indptr[src]))
        P = (L.cum[idx] - L.before(idx)) / np.maximum(L.mass[src], EPS_DIV)
        return idx, P

    # ---------------------------------------------------------------- public
    def sample_exit(self, entry_face, entry_bary, n: int, rng, return_pdf: bool = False):
        """Draw ``n`` exit points per entry point.

        ``entry_face`` int or ``(m,)``, ``entry_bary (3,)`` or ``(m, 3)``; ``rng`` a numpy Generator.
        Returns ``(exit_face, exit_bary, weight)`` shaped ``(n,)``, ``(n, 3)``, ``(n, 3)`` for one entry,
        ``(m, n)``, ``(m, n, 3)``, ``(m, n, 3)`` for m: ``weight`` = response / pdf (mm^-2 / mm^-2 per
        unit flux entering, per channel; may be negative for a residual kernel), ``E[weight * g(exit)]
        = ∫ B g dA``. With ``return_pdf``, a fourth array: the pdf (mm^-2; a local exit's texel
        probability over its area), term choice included; 0 where the response is 0 everywhere.
        """
        face = np.asarray(entry_face, np.int64)
        single = face.ndim == 0
        face = face.reshape(-1)
        bary = np.asarray(entry_bary, np.float64).reshape(-1, 3)
        if len(bary) != len(face) or (len(face) and (face.min() < 0 or face.max() >= self.model.mesh.n_faces)):
            raise InputError(f"entry_face {np.shape(entry_face)} / entry_bary {np.shape(entry_bary)}: expected "
                             f"faces in [0, {self.model.mesh.n_faces}) and one (3,) barycentric each")
        n = int(n)
        m = len(face)
        cols, b, gmass, src = self._entry_mix(face, bary)
        lmass = np.where(src >= 0, self.local.mass[np.maximum(src, 0)], 0.0) if self.local is not None else np.zeros(m)
        tot = gmass + lmass
        q_loc = np.where(tot > 0, lmass / np.where(tot > 0, tot, 1.0), 0.0)
        # one row per sample
        rep = np.repeat(np.arange(m), n)
        cols_s, b_s, gm_s, src_s, q_s = cols[rep], b[rep], gmass[rep], src[rep], q_loc[rep]
        is_loc = rng.random(len(rep)) < q_s
        xf, xb = np.zeros(len(rep), np.int64), np.zeros((len(rep), 3))
        weight, pdf = np.zeros((len(rep), 3)), np.zeros(len(rep))
        g = np.flatnonzero(~is_loc)
        if len(g):
            xf[g], xb[g] = self._sample_global(cols_s[g], b_s[g], gm_s[g], rng)
            p = self._global_pdf(cols_s[g], b_s[g], gm_s[g], xf[g], xb[g])
            val = self._global_value(cols_s[g], b_s[g], xf[g], xb[g]) if "global" in self.terms else 0.0
            qg = 1.0 - q_s[g]
            weight[g] = val / (qg * p)[:, None]
            pdf[g] = np.where(gm_s[g] > 0, qg * p, 0.0)
        lo = np.flatnonzero(is_loc)
        if len(lo):
            L = self.local
            idx, P = self._sample_local(src_s[lo], rng)
            u = L.rows[idx]
            xf[lo], xb[lo] = L.face[u], L.bary[u]
            weight[lo] = L.vals[idx] * L.area[u][:, None] / (q_s[lo] * P)[:, None]
            pdf[lo] = q_s[lo] * P / L.area[u]
        weight, pdf = finite_or_zero(weight), finite_or_zero(pdf)
        shape = (n,) if single else (m, n)
        out = (xf.reshape(shape), xb.reshape(shape + (3,)), weight.reshape(shape + (3,)))
        return out + (pdf.reshape(shape),) if return_pdf else out

    def global_pdf(self, entry_face, entry_bary, exit_face, exit_bary) -> np.ndarray:
        """The global sampler's density (mm^-2, defensive part included, term choice excluded) at exit
        points ``exit_face (s,)``, ``exit_bary (s, 3)`` for one entry point; integrates to 1 over the surface."""
        xf = np.asarray(exit_face, np.int64).reshape(-1)
        cols, b, mass, _ = self._entry_mix(np.asarray(entry_face, np.int64).reshape(1),
                                           np.asarray(entry_bary, np.float64).reshape(1, 3))
        rep = np.zeros(len(xf), np.int64)
        return self._global_pdf(cols[rep], b[rep], mass[rep], xf, np.asarray(exit_bary, np.float64).reshape(-1, 3))

    def global_response(self, entry_face, entry_bary, exit_face, exit_bary) -> np.ndarray:
        """``(s, 3)`` the global term's radiosity per unit flux (mm^-2) at exit points for one entry point
        (T_rho included) — the value the weight divides by the pdf."""
        xf = np.asarray(exit_face, np.int64).reshape(-1)
        cols, b, _, _ = self._entry_mix(np.asarray(entry_face, np.int64).reshape(1),
                                        np.asarray(entry_bary, np.float64).reshape(1, 3))
        rep = np.zeros(len(xf), np.int64)
        xb = np.asarray(exit_bary, np.float64).reshape(-1, 3)
        return finite_or_zero(self._global_value(cols[rep], b[rep], xf, xb))


def _F_rows(model: Model, near, r0: int, r1: int) -> np.ndarray:
    """``F'[r0:r1] (rows, N, 3) float64``: F x F_scale, minus the local term's near part when given, clamped
    at 0, column-balanced (``near = (dF, far_scale)``) and finite."""
    blk = np.asarray(model.F[r0:r1], np.float64) * float(model.F_scale)
    blk = np.where(np.isfinite(blk), blk, 0.0)
    if near is not None:
        dF, scale = near
        for c in range(3):
            blk[:, :, c] -= dF[c][r0:r1].toarray()
        blk = np.maximum(blk, 0.0)
        return blk if scale is None else blk * scale[None]
    return np.maximum(blk, 0.0)


__all__ = ["ExitSampler", "MC_DEFENSIVE"]
