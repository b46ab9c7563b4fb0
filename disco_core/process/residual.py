"""The prior-residual global term: F = prior x residual (paper §6.1 resampling, §6.2 interpolation).

**Why.** The paper splats each spot's response onto the three vertices of its triangle and fills the
rest by filtering ``ln F`` (§6.1, §6.2). That is right when spots are dense. A real scan has fewer
spots than a fine mesh has vertices, and then each measured column is the response of a spot that sits
up to an edge away from its vertex — on the side of the vertex's *lit* neighbours, so a lit column reads
high at lit rows and low at unlit ones — and the columns the laser never reached are interpolated from
those, their near peak and their energy lost (a cow with 2.9 mm spots on 2k vertices: never-lit columns
carried half the truth's energy; the relit images were blotchy and lost to a homogeneous fit).

**How.** Each accepted spot's samples are divided by what a physical prior predicts for that very spot
— its exact point of entry and its beam (:func:`.prior.spot_prior`):

    q_sr = y_sr / P_spot(s, r)          (the spot's residual at row r; ~1 where the prior is right)

The residual varies slowly with where the light enters (the prior carries the steep part), so it is
moved to the vertices near the spot as a *ratio of sums* — ``q[r, k] = sum_s w_sk y_sr / sum_s w_sk
P_spot(s, r)`` — so that near the diagonal the spots whose prior predicts the most light at r (the
nearest) dominate, as in the paper's splat, and a sharp change of the surface (a painted patch's edge)
is not smeared by far spots' equal votes; the weights ``w_sk`` are Gaussian in the distance with a Gaussian weight of the distance — per vertex the bandwidth
``h_j`` is the distance to its ``neighbours``-th nearest distinct spot (so dense and sparse parts of a
scan, and a mesh coarser or finer than the spots, all get a few spots' worth), at least half the
mesh's median edge, out to ``reach`` bandwidths, across surfaces whose normals agree — each
vertex's column is a weighted mean of its nearby spots' residuals (confidence-weighted like §6.1's
splat: viewing and incidence cosines). Entries whose mean lies below ``detect_sigma`` noise sigmas are
censored (as in :mod:`.resample`). The residual matrix is then hole-filled with the paper's own filters
(§6.2, :func:`.holefill.fill_holes`: symmetrised, columns, never-reached columns by far, diagonal and
close-point interpolation) — in ``ln q``, which is smooth where ``ln F`` is not — and the model is

    F[r, k] = P_vertex(r, k) * q[r, k]          (:func:`.prior.vertex_prior`)

symmetrised. Where no data reaches, ``q`` comes from the neighbourhood and F is the fitted material
shaped by it; the beam's blur and the spot's offset are gone, because the prior predicted both.

The paper's splat-and-filter estimator stays selectable (``ProcessOptions.global_estimator =
"paper"``): the cost and gain of the departure are measured in docs/processing.md.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from ..constants import DETECT_SIGMA
from ..errors import InputError
from ..geometry.mesh import Mesh, interpolated_normals
from .holefill import FillOptions, diagnostic_columns, fill_holes
from .prior import BeamHits, Prior, spot_prior, vertex_prior
from .shape_prior import at_spots
from .spot_samples import distinct_spots

#: a column's total diffuse reflectance (sum_r F[r, k] A_r) may not exceed this. Energy conservation with
#: the boundary's transmission divided out at both ends (Eq. 1 inverted) bounds it by 1 / (F_t(0) (1 -
#: F_dr,ext)) = 1.08 (eta 1.3) to 1.15 (eta 1.5); the lumped sum of hat-averaged entries adds up to ~30 %
#: near the diagonal. 1.6 leaves a sound F alone (the demo's columns reach 1.29) and catches the gross
#: excess of a steep channel carried to the wrong distance (thin skin limbs: up to 27)
ENERGY_LIMIT = 1.6
ENERGY_TOL = 2e-3  # ... to within this fraction (the symmetric scaling converges geometrically)
#: a column's total may not exceed this many times the median total of the columns around it (within
#: LOCAL_ENERGY_RADIUS spot spacings): total reflectance varies with the material, over millimetres, not
#: from one vertex to the next (a thin ear's blue column at 4x its neighbours' on the tuning Monte Carlo
#: figure: the residual's ratio of light that went through the ear, carried to its near field)
LOCAL_ENERGY_FACTOR = 1.5
LOCAL_ENERGY_RADIUS = 2.0
#: ... the neighbourhood: at most this many nearest vertices
_LOCAL_ENERGY_NEIGHBOURS = 48

#: :attr:`ResidualOptions.shape_bound` by default (chosen on the tuning scenes, docs/tuning.md)
SHAPE_BOUND = 2.0

#: rows per block when forming F = P_vertex x q
_ROW_BLOCK = 128


@dataclass
class ResidualOptions:
    """The transfer of spot residuals to vertices (module docstring)."""

    bandwidth_mm: float | None = None  # a fixed Gaussian bandwidth h (mm); None: adaptive, per vertex
    neighbours: int = 1  # adaptive: h_j = distance from vertex j to its neighbours-th nearest distinct spot
    max_bandwidth_spacings: float = 4.0  # ... but at most this many median spot spacings (beyond: not reached)
    reach: float = 2.0  # vertices within reach * h_j of a spot receive its residual
    min_normal_cos: float = 0.5  # ... and only where the vertex normal agrees with the spot's
    detect_sigma: float = DETECT_SIGMA  # censoring threshold (noise sigmas of the mean)
    min_prior_snr: float = 1.0  # an entry steers the fill only where the prior predicts this many noise sigmas
    #: how far the shape factor at the spot may depart from the one at the vertex pair (a ratio >= 1). The
    #: measured light is divided by ``P_spot x kappa_spot`` (kappa from the spot's own face: it carries the
    #: shape's change between spot and vertex) and F multiplies ``P_vertex x kappa[r, k]``; where the two
    #: kappas part by orders of magnitude (a narrow gap the voxel solve resolves at one and not at the other)
    #: that turned noise-level light into F entries hundreds of times the prior. The ratio of sums' divisor is
    #: held within this factor of ``kappa[r, k] x sum P_spot``. 1: the vertex pair's shape factor alone (a
    #: measured entry is then the spots' light moved by the dipole); inf: the spot's as it is
    shape_bound: float = SHAPE_BOUND

    def check(self) -> None:
        if self.bandwidth_mm is not None and not (self.bandwidth_mm > 0 and np.isfinite(self.bandwidth_mm)):
            raise InputError(f"bandwidth_mm = {self.bandwidth_mm}", "ResidualOptions", "give a length > 0 (mm)")
        if int(self.neighbours) < 1:
            raise InputError(f"neighbours = {self.neighbours}", "ResidualOptions", "give a whole number >= 1")
        if not (self.reach > 0 and np.isfinite(self.reach)):
            raise InputError(f"reach = {self.reach}", "ResidualOptions", "give a number of bandwidths > 0")
        if not (float(self.shape_bound) >= 1.0):
            raise InputError(f"shape_bound = {self.shape_bound}", "ResidualOptions",
                             "give a ratio >= 1 (1: the vertex pair's shape factor; inf: the spot's unbounded)")


def spot_spacing_mm(points: np.ndarray) -> float:
    """Median nearest-neighbour distance (mm) between the distinct spot points ``(n, 3)``."""
    u = np.unique(np.round(np.asarray(points, float), 4), axis=0)
    if len(u) < 2:
        return 0.0
    d, _ = cKDTree(u).query(u, k=2)
    return float(np.median(d[:, 1]))


@dataclass
class ResidualResult:
    """The residual on the estimation mesh: ``q (N, N, 3) float32`` (hole-filled), ``known (N, N)`` entries
    with a measured residual (symmetrised), ``reached (N,)`` columns some spot's residual reached,
    ``stats``. :func:`form` turns it into F."""

    q: np.ndarray
    known: np.ndarray
    reached: np.ndarray
    stats: dict = field(default_factory=dict)
    #: a few columns (the paper's Figure 4) before the fill: their indices, measured residual (0 where
    #: none) ``(N, c, 3)`` and known mask ``(N, c)``
    columns: np.ndarray | None = None
    columns_before: np.ndarray | None = None
    columns_known: np.ndarray | None = None


def bandwidths(mesh: Mesh, points, options: ResidualOptions) -> tuple[np.ndarray, float]:
    """``(h (N,) mm, spacing mm)``: each vertex's transfer bandwidth (module docstring; 0 = not reached)."""
    u = np.unique(np.round(np.asarray(points, float), 4), axis=0)
    spacing = spot_spacing_mm(u)
    N = mesh.n_vertices
    if options.bandwidth_mm is not None:
        return np.full(N, float(options.bandwidth_mm)), spacing
    k = min(int(options.neighbours), len(u))
    d, _ = cKDTree(u).query(mesh.vertices, k=k)
    dk = d if d.ndim == 1 else d[:, -1]
    h = np.maximum(dk, 0.5 * float(np.median(mesh.edge_lengths)))
    h = np.where(dk <= options.max_bandwidth_spacings * max(spacing, 1e-6), h, 0.0)
    return h, spacing


def transfer_weights(mesh: Mesh, points, normals, conf, h: np.ndarray, reach: float, min_cos: float) -> sp.csr_matrix:
    """``(n_spots, N)`` weights ``conf_s exp(-d^2 / 2 h_j^2)`` of the vertices j within ``reach h_j`` of each
    spot whose normals agree (``n_s . n_j >= min_cos``); ``h (N,)`` per vertex (0: never)."""
    X = mesh.vertices
    tree = cKDTree(X)
    P = np.asarray(points, float).reshape(-1, 3)
    lists = tree.query_ball_point(P, reach * float(h.max(initial=0.0)))
    cnt = np.array([len(l) for l in lists], np.int64)
    rows = np.repeat(np.arange(len(P)), cnt)
    cols = np.concatenate([np.asarray(l, np.int64) for l in lists]) if cnt.sum() else np.zeros(0, np.int64)
    d = np.linalg.norm(X[cols] - P[rows], axis=1)
    hj = h[cols]
    ok = (hj > 0) & (d < reach * hj)
    ok &= np.einsum("ij,ij->i", mesh.vertex_normals[cols], np.asarray(normals, float)[rows]) >= min_cos
    w = np.exp(-0.5 * (d[ok] / hj[ok]) ** 2) * np.asarray(conf, float)[rows[ok]]
    return sp.csr_matrix((w, (rows[ok], cols[ok])), shape=(len(P), mesh.n_vertices))


def accumulate(mesh: Mesh, samples, spots: dict, beams: BeamHits, prior: Prior, options: ResidualOptions,
               h: np.ndarray, spot_weight: np.ndarray | None = None,
               kappa: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """``(num, den, nsg)`` each ``(N, N, 3) float32`` — the transfer- and confidence-weighted sums of the
    samples, of the prior's predictions for them and of their noise sigmas, ``[r, k]`` = row r, column k
    (the residual is ``num / den``) — and statistics. ``spot_weight (n_spots,)`` multiplies each spot's
    weight (0: left out, as the cross-validation of :mod:`.residual_trust` does). ``kappa (N, N, 3)``: the
    shape factor of :mod:`.shape_prior`; the prior is then ``spot_prior x kappa``, kappa taken at the spot's
    face and held within ``options.shape_bound`` of kappa at the vertex pair ``[r, k]``."""
    N = mesh.n_vertices
    num = np.zeros((N, N, 3), np.float32)
    den = np.zeros((N, N, 3), np.float32)
    nsg = np.zeros((N, N, 3), np.float32)
    nrm = interpolated_normals(mesh, spots["face"], spots["bary"])
    conf = np.asarray(spots["cos_i"], float)
    if spot_weight is not None:
        conf = conf * np.asarray(spot_weight, float)
    T = transfer_weights(mesh, spots["point"], nrm, conf, h, options.reach, options.min_normal_cos)
    T.eliminate_zeros()
    st = {"prior_seconds": 0.0, "transfer_seconds": 0.0, "samples": 0}
    bound = float(options.shape_bound)
    kappa_at_spot = kappa is not None and bound > 1.0  # the divisor from the spot's shape factor
    plain = np.zeros((N, N, 3), np.float32) if kappa_at_spot and np.isfinite(bound) else None  # ... and without it
    views = sorted({b.view for b in samples.blocks})
    # one prior evaluation per distinct spot (cameras at one turntable angle see the same spots): all rows
    spot_of, first = distinct_spots(spots)
    cache: dict[int, np.ndarray] = {}
    for v in views:
        blocks = [b for b in samples.blocks if b.view == v]
        rows = blocks[0].rows
        vs = np.unique(np.concatenate([b.spots for b in blocks]))
        if spot_weight is not None:
            vs = vs[np.asarray(spot_weight)[vs] > 0]
            if vs.size == 0:
                continue
        t0 = time.perf_counter()
        need = np.unique(spot_of[vs])
        new = [u for u in need if u not in cache]
        if new:
            Pn = spot_prior(prior, mesh, beams, first[new]).astype(np.float32)  # (len(new), N, 3)
            Kn = at_spots(kappa, mesh.faces, spots["face"][first[new]], spots["bary"][first[new]]) \
                if kappa_at_spot else np.ones((len(new), 1, 1), np.float32)
            cache.update(zip(new, zip(Pn * Kn, Pn)))
        P = np.stack([cache[u][0] for u in spot_of[vs]])[:, rows]  # (len(vs), n, 3)
        P0 = None if plain is None else np.stack([cache[u][1] for u in spot_of[vs]])[:, rows]
        st["prior_seconds"] += time.perf_counter() - t0
        t1 = time.perf_counter()
        for b in blocks:
            if not np.array_equal(b.rows, rows):
                raise InputError(f"view {v}: colours with different usable rows", "spot samples")
            c = b.color
            keep = np.isin(b.spots, vs)
            if not keep.any():
                continue
            every = bool(keep.all())  # no copy of the block unless spots are left out
            bs = b.spots if every else b.spots[keep]
            vals = b.values if every else b.values[keep]
            sig = b.sigma() if every else b.sigma()[keep]
            iv = np.searchsorted(vs, bs)
            Pc = np.maximum(P[iv, :, c], np.float32(1e-30))
            m = np.ones(vals.shape, np.float32) if b.mask is None else (b.mask if every else b.mask[keep]).astype(np.float32)
            w_rows = b.conf[None, :] * m  # (a, n)
            Tb = T[bs]  # (a, N) sparse
            cols = np.unique(Tb.indices)
            if cols.size == 0:
                continue
            Tc = Tb[:, cols].T.tocsr()  # (|cols|, a)
            ix = np.ix_(rows, cols)  # ratio of sums: measured over predicted, weight x confidence
            num[ix + (c,)] += np.asarray(Tc @ (vals * w_rows)).T
            den[ix + (c,)] += np.asarray(Tc @ (Pc * w_rows)).T
            if plain is not None:
                plain[ix + (c,)] += np.asarray(Tc @ (np.maximum(P0[iv, :, c], np.float32(1e-30)) * w_rows)).T
            nsg[ix + (c,)] += np.asarray(Tc @ (sig * w_rows)).T
            st["samples"] += int(m.sum())
        st["transfer_seconds"] += time.perf_counter() - t1
    if kappa is not None and not kappa_at_spot:  # the prior of entry [r, k] is P_spot x kappa[r, k]
        den *= kappa
    elif plain is not None:  # P_spot x kappa_spot, held within the bound of P_spot x kappa[r, k]
        plain *= kappa
        np.clip(den, plain / np.float32(bound), plain * np.float32(bound), out=den)
        del plain
    return num, den, nsg, st


def estimate(mesh: Mesh, samples, spots: dict, beams: BeamHits, prior: Prior, options: ResidualOptions | None = None,
             fill: FillOptions | None = None, progress=None, spot_weight: np.ndarray | None = None,
             kappa: np.ndarray | None = None) -> ResidualResult:
    """The hole-filled residual of a capture on ``mesh`` (module docstring); :func:`form` makes F of it.
    ``spot_weight (n_spots,)``: 0 leaves a spot out (bandwidths from the others too). ``kappa``: the shape
    factor (:mod:`.shape_prior`); the residual is then relative to ``prior x kappa`` (multiply it in
    before :func:`form`)."""
    options = options or ResidualOptions()
    options.check()
    t0 = time.perf_counter()
    pts = np.asarray(spots["point"], float)
    h, spacing = bandwidths(mesh, pts if spot_weight is None else pts[np.asarray(spot_weight) > 0], options)
    num, den, nsg, st = accumulate(mesh, samples, spots, beams, prior, options, h, spot_weight, kappa)
    N = mesh.n_vertices
    seen = den > 0
    q = np.where(seen, num / np.maximum(den, 1e-30), 0.0).astype(np.float32)
    censored = seen & (num < np.float32(options.detect_sigma) * nsg)
    measured = seen & ~censored
    # the residual of an entry the prior predicts far below its noise says more about the noise than the
    # material: such entries neither steer the fill nor keep their ratio (below)
    informative = den >= np.float32(options.min_prior_snr) * nsg
    bound = np.where(seen, np.float32(options.detect_sigma) * nsg / np.maximum(den, 1e-30), 0.0).astype(np.float32)
    del num, nsg
    usable = measured & informative  # per channel: above the noise, and a prior that means something there
    known = usable.all(axis=2)
    partial = usable.any(axis=2) & ~known
    reached = known.any(axis=0)
    cols = diagnostic_columns(reached, known)
    cols_before = np.where(known[:, cols, None], q[:, cols], 0.0).astype(np.float32)
    cols_known = known[:, cols].copy()
    t1 = time.perf_counter()
    res = fill_holes(np.where(known[..., None], q, 0.0).astype(np.float32), known, reached, mesh,
                     weight=np.where(known, den.min(axis=2), 0.0).astype(np.float32), options=fill or FillOptions(),
                     progress=progress)
    t_fill = time.perf_counter() - t1
    Q = res.F
    # entries usable in some channel but not used by the fill: the usable channels win, the others stay
    # below their bound. A channel measured where the prior predicts less than its noise keeps no ratio of
    # its own: y / P_spot there is noise over a tiny prediction, and times the vertex's prior (a few mm
    # closer to r than the spot, e^3 more in a short-range channel) it had made far entries of F 10^4 too
    # large on a thin-limbed skin figure
    pr, pk = np.nonzero(partial)
    if pr.size:
        Q[pr, pk] = np.where(usable[pr, pk], q[pr, pk], np.minimum(Q[pr, pk], bound[pr, pk]))
    cr, ck = np.nonzero(censored.all(axis=2))
    if cr.size:
        Q[cr, ck] = np.minimum(Q[cr, ck], bound[cr, ck])
    del bound
    st.update(spot_spacing_mm=spacing, bandwidth_mm_median=float(np.median(h[h > 0])) if np.any(h > 0) else 0.0,
              reached_fraction=float(reached.mean()),
              known_fraction=float(known.mean()), censored_fraction=float(censored.any(axis=2).mean()),
              fill=res.stats, fill_seconds=t_fill, seconds=time.perf_counter() - t0)
    return ResidualResult(Q, known | known.T, reached, st, cols, cols_before, cols_known)


def form(prior: Prior, mesh: Mesh, q: np.ndarray, P: sp.csr_matrix | None = None, out: np.ndarray | None = None,
         progress=None, exit_factor: np.ndarray | None = None) -> np.ndarray:
    """``F (N, N, 3) float32`` on ``mesh``: ``F[r, k] = a(r) P_vertex(r, k) q_user[r, k] a(k)``, symmetrised,
    with ``q_user = q`` or, when the residual lives on a transport mesh, ``P q P^T`` (``P``: the barycentric
    interpolation, :mod:`.transport`), and ``a = exit_factor (N, 3)`` (:mod:`.exit_factor`; 1 when None).
    Blocks of rows; ``out`` may be a memory map."""
    N = mesh.n_vertices
    F = np.empty((N, N, 3), np.float32) if out is None else out
    qT = None if P is None else [np.ascontiguousarray(q[:, :, c], np.float32) for c in range(3)]
    Pf = None if P is None else P.tocsr().astype(np.float32)
    blocks = range(0, N, _ROW_BLOCK)
    for i, r0 in enumerate(blocks):
        r1 = min(N, r0 + _ROW_BLOCK)
        V = vertex_prior(prior, mesh, np.arange(r0, r1)).astype(np.float32)
        if P is None:
            V *= q[r0:r1]
        else:
            Pb = Pf[r0:r1]
            for c in range(3):
                V[:, :, c] *= np.asarray(Pf @ np.asarray(Pb @ qT[c]).T).T  # (P q P^T) rows r0:r1
        if exit_factor is not None:
            V *= exit_factor[r0:r1, None, :]
            V *= exit_factor[None, :, :]
        F[r0:r1] = V
        if progress is not None:
            progress(i + 1, len(blocks))
    for r0 in range(0, N, _ROW_BLOCK):  # symmetrise in place, block against block
        r1 = min(N, r0 + _ROW_BLOCK)
        for k0 in range(r0, N, _ROW_BLOCK):
            k1 = min(N, k0 + _ROW_BLOCK)
            m = 0.5 * (F[r0:r1, k0:k1] + F[k0:k1, r0:r1].transpose(1, 0, 2))
            F[r0:r1, k0:k1] = m
            F[k0:k1, r0:r1] = m.transpose(1, 0, 2)
    return F


def conserve_energy(F: np.ndarray, areas: np.ndarray, limit: float = ENERGY_LIMIT,
                    rounds: int = 12) -> tuple[np.ndarray, dict]:
    """Cap every column's total diffuse reflectance ``sum_r F[r, k] A_r`` at ``limit`` (energy conservation:
    light entering at k cannot leave more than once), in place, symmetrically: ``F <- D F D`` with ``d_k =
    min(1, limit / total_k)^(1/2)`` per channel, rounds until every total is within ``ENERGY_TOL``. Columns within the limit are unchanged up to
    their neighbours' factors, which are 1 unless those exceed it too. Where the residual's ratio of a
    steep, short-range channel (diffusion length under an edge) is carried to a vertex the spots missed by
    a fraction of an edge, a column could otherwise come out with many times the light it received."""
    capped = np.zeros((F.shape[0], 3), bool)
    worst = np.zeros(3)
    for _ in range(int(rounds)):
        tot = column_totals(F, areas)
        over = tot > limit * (1.0 + ENERGY_TOL)
        if not over.any():
            break
        worst = np.maximum(worst, tot.max(axis=0))
        capped |= over
        _scale_symmetric(F, np.sqrt(np.where(over, limit / np.maximum(tot, 1e-30), 1.0)))
    return F, {"limit": float(limit), "columns_capped": [int(x) for x in capped.sum(axis=0)],
               "worst_total_before": [float(x) for x in worst]}


def _scale_symmetric(F: np.ndarray, d: np.ndarray) -> None:
    """``F <- D F D`` in place, ``d (N, 3)`` per vertex and colour (blocks of rows; F may be a memory map)."""
    d = np.asarray(d, np.float32)
    for r0 in range(0, F.shape[0], _ROW_BLOCK):
        r1 = min(F.shape[0], r0 + _ROW_BLOCK)
        F[r0:r1] *= d[r0:r1, None, :]
        F[r0:r1] *= d[None, :, :]


def column_totals(F: np.ndarray, areas: np.ndarray) -> np.ndarray:
    """``(N, 3)``: each column's total diffuse reflectance ``sum_r F[r, k] A_r`` (blocks of rows)."""
    A = np.asarray(areas, np.float64)
    tot = np.zeros((F.shape[0], 3))
    for r0 in range(0, F.shape[0], _ROW_BLOCK):
        r1 = min(F.shape[0], r0 + _ROW_BLOCK)
        tot += np.einsum("r,rkc->kc", A[r0:r1], F[r0:r1], dtype=np.float64)
    return tot


def cap_local_excess(F: np.ndarray, mesh: Mesh, radius_mm: float, factor: float = LOCAL_ENERGY_FACTOR,
                     rounds: int = 12) -> tuple[np.ndarray, dict]:
    """Scale down, in place and symmetrically (``F <- D F D``, as :func:`conserve_energy`), every column
    whose total exceeds ``factor`` times the median total of the columns within ``radius_mm`` of its
    vertex (at most 48 nearest), per channel. A column at or below its neighbourhood is unchanged up to
    its neighbours' factors; a painted patch (darker) is never raised."""
    N = F.shape[0]
    tree = cKDTree(mesh.vertices)
    _, nb = tree.query(mesh.vertices, k=min(_LOCAL_ENERGY_NEIGHBOURS, N), distance_upper_bound=float(radius_mm))
    nb = np.asarray(nb).reshape(N, -1)
    valid = nb < N
    capped = np.zeros((N, 3), bool)
    worst = np.zeros(3)
    for _ in range(int(rounds)):
        tot = column_totals(F, mesh.vertex_areas)
        padded = np.vstack([tot, np.full((1, 3), np.nan)])
        med = np.nanmedian(np.where(valid[..., None], padded[np.minimum(nb, N)], np.nan), axis=1)  # (N, 3)
        limit = factor * med
        over = tot > limit * (1.0 + ENERGY_TOL)
        if not over.any():
            break
        worst = np.maximum(worst, np.max(np.where(over, tot / np.maximum(med, 1e-30), 0.0), axis=0))
        capped |= over
        _scale_symmetric(F, np.sqrt(np.where(over, limit / np.maximum(tot, 1e-30), 1.0)))
    return F, {"factor": float(factor), "radius_mm": float(radius_mm),
               "columns_capped": [int(x) for x in capped.sum(axis=0)],
               "worst_over_neighbourhood": [float(x) for x in worst]}


__all__ = ["ResidualOptions", "conserve_energy", "cap_local_excess", "column_totals", "ResidualResult", "estimate", "form", "accumulate", "bandwidths", "transfer_weights", "spot_spacing_mm"]
