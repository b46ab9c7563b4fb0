"""The detail texture T_rho (paper §6.3, "Detail Texture"; after Lensch et al. 2003).

"For a texel in T_rho that is visible and smoothly lit in an input image we record its RGB value t_uv. We
select the appropriate mesh triangle and interpolate t_int based on the throughput factors at the
corresponding vertex locations. The weighted average of the ratio t_uv / t_int over all appropriate input
images is stored in T_rho. At rendering time, we multiply the global response with T_rho."

Here, per accepted laser frame (view, colour, spot s) and seen chart texel u (:func:`detail_batch`, called by
the streaming pass of :mod:`.local_term` with the same texel -> image mapping and the same inversion of Eq. 1
as the local samples):

- ``t_uv``: the texel's R_d estimate from the frame;
- ``t_int``: the Gouraud interpolation of the *final* (hole-filled) F column of the spot at the texel,
  ``sum_j beta_j(u) sum_k b_k(s) F[j, k, c]`` (``b``: the spot's barycentrics in its face, ``beta``: the
  texel's in its face) — what the renderer's global term predicts there (CONTRACTS §4);
- "smoothly lit": the texel is farther than ``detail_radius_mm`` from the spot (the near field is the local
  term's) and F *predicts* it ``detail_min_snr`` noise sigmas above 0 (selecting by the prediction, not by the
  noisy value, keeps the selection from biasing the ratio);
- the ratio is taken against a **detail-free reference**: ``ln(t_uv / t_int) - ln(bias)``, ``bias =
  e^(alpha d) / sum_j beta_j e^(alpha d_j)`` the ratio that a smooth exponential fall-off from the spot (``d``
  to the texel, ``d_j`` to its triangle's vertices; ``alpha`` per channel, the far slope of F itself,
  :func:`far_exponents`) shows against its own Gouraud interpolation. Linear interpolation of a decaying
  exponential over a 1.6 mm triangle overestimates it by ~(alpha h)^2 / 8, some 5-10 % in the triangle's
  interior, in every frame alike: without this the texture darkens every triangle's interior by that much
  (measured on the pebble: relit mean ratio 0.94 instead of 1.0). Weighted mean of the corrected log ratios,
  weights ``cos_view * cos_i * min(predicted SNR, DETAIL_SNR_CAP)``; one sample's log ratio is clipped at
  ``2 ln(detail_clamp)``.
- ``strength`` (``LocalOptions.detail_strength``; default 0, no detail texture — chosen on the tuning scenes,
  docs/tuning.md; 0.5 before): the mean log ratio is scaled by it. The ratio
  measured from the far field (4-15 mm) overstates heterogeneity of the scattering coefficients — a vein's
  different sigma_tr acts exponentially over the samples' distance, while smooth light sees it through the
  ~2 mm of the albedo — and carries the mesh's residual interpolation error. Measured (``docs/processing.md``):
  on the pebble the smooth light's relit error is 0.074 without T_rho, 0.081 with the full ratio, 0.069 at 0.5;
  on the demo cow 0.050 / 0.063 / 0.052, the spot and shadow-edge lights gain 1-2 % at 0.5.

:class:`DetailAccumulator` keeps the per-texel sums; :func:`finish_detail` makes the texture: the mean
ratio clamped to ``[1 / clamp, clamp]``, 1 on texels no frame measured, then **normalised so that the
radiosity at the vertices is unchanged by construction** (the paper: "the radiosity remains unchanged at mesh
vertices and is consistently modulated at all other locations"), in two steps:

1. per chart, ``T <- T / I(T)`` with ``I(T)`` the Gouraud interpolation of T's values at the chart's atlas
   vertices (bilinear from the chart's own texels, :func:`vertex_taps`), iterated until
   ``|T(vertex) - 1| < DETAIL_NORM_TOL`` (a few rounds). A constant ratio — what F already carries — becomes
   exactly 1; detail between the vertices stays;
2. the renderer's bilinear look-up at a vertex on a chart border also reads gutter texels, i.e. the
   neighbouring chart's texels across the seam, which step 1 normalised for *their* vertices: that mixing
   leaves ~10 % (p99) at seam vertices. A polish (:func:`_polish`) multiplies T by the Gouraud interpolation of
   per-atlas-vertex factors solving ``lookup(T * I(x)) = 1`` at every atlas vertex in least squares,
   regularised towards ``x = 1`` (two vertices of one seam can read nearly the same texels); it is kept only
   where it brings the look-up (:func:`~disco_core.geometry.atlas.sample_atlas` itself) closer to 1. Measured
   on the pebble: median |T(vertex) - 1| ~1e-5, p99 ~1 %, max ~2 % (``stats["detail"]``).

The gutter is filled last (``fill_gutter``).

Departure from the paper, and why: the paper derives T_rho "during resampling", but t_int needs the
*final* F (after hole filling, §6.2), which resampling has not got yet; so T_rho is estimated in the second
streaming pass, after hole filling, together with the local term (its cost is in ``docs/processing.md``).
Log-space averaging (a ratio's natural mean, robust to a few bad frames) instead of the paper's unspecified
weighted average.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..constants import (DETAIL_NORM_ITERATIONS, DETAIL_NORM_TOL, DETAIL_POLISH_LAMBDA, DETAIL_POLISH_MAX,
                         DETAIL_SNR_CAP, LOCAL_ALPHA1_DEFAULT)
from ..geometry.atlas import bilinear_taps
from .local_fit import kernel_for_texels


def gouraud_matrix(mesh, face: np.ndarray, bary: np.ndarray) -> sp.csr_matrix:
    """``(m, N)`` CSR: row u interpolates vertex values at surface points ``face (m,)``, ``bary (m, 3)``."""
    m = len(face)
    return sp.csr_matrix((np.asarray(bary, np.float64).ravel(), (np.repeat(np.arange(m), 3),
                                                                 mesh.faces[np.asarray(face)].ravel())),
                         shape=(m, mesh.n_vertices))


def spot_columns(F: np.ndarray, faces_v: np.ndarray, bary: np.ndarray, c: int) -> np.ndarray:
    """``(N, b) float64``: ``sum_k b_k F[:, k, c]`` for spots with face vertices ``faces_v (b, 3)`` and
    barycentrics ``bary (b, 3)`` — the Gouraud-in-k column of F that a spot lights."""
    cols = np.asarray(F[:, np.asarray(faces_v).ravel(), c], np.float64).reshape(F.shape[0], -1, 3)
    return np.einsum("nbj,bj->nb", cols, np.asarray(bary, np.float64))


class DetailAccumulator:
    """Per-texel sums of weighted log ratios over all frames: ``wsum (T, 3)``, ``lsum (T, 3)``, ``count (T,)``
    (``T`` chart texels, the texel graph's nodes)."""

    def __init__(self, n_texels: int):
        self.wsum = np.zeros((int(n_texels), 3))
        self.lsum = np.zeros((int(n_texels), 3))
        self.count = np.zeros(int(n_texels), np.int64)
        self.samples = 0


def far_exponents(F: np.ndarray, mesh, dmin: float = 4.0, dmax: float = 12.0, n_columns: int = 256) -> np.ndarray:
    """``(3,)`` the far fall-off exponent of F per channel (mm^-1, < 0): the slope of ``ln F[j, k]`` over the
    distance ``d(j, k)`` in ``[dmin, dmax]`` mm, one intercept per column (within-column least squares), over
    up to ``n_columns`` evenly spread columns. ``LOCAL_ALPHA1_DEFAULT`` where there is not enough data."""
    N = mesh.n_vertices
    cols = np.unique(np.linspace(0, N - 1, min(n_columns, N)).astype(np.int64))
    V = mesh.vertices
    D = np.linalg.norm(V[:, None, :] - V[cols][None, :, :], axis=2)  # (N, k)
    out = np.full(3, LOCAL_ALPHA1_DEFAULT)
    for c in range(3):
        f = np.asarray(F[:, cols, c], np.float64)
        ok = (D > dmin) & (D < dmax) & (f > 0)
        n = ok.sum(axis=0)
        good = n >= 8
        if good.sum() < 4:
            continue
        y = np.where(ok, np.log(np.where(ok, f, 1.0)), 0.0)
        x = np.where(ok, D, 0.0)
        xm = x.sum(0) / np.maximum(n, 1)
        ym = y.sum(0) / np.maximum(n, 1)
        sxy = (np.where(ok, (x - xm) * (y - ym), 0.0)).sum(0)[good].sum()
        sxx = (np.where(ok, (x - xm) ** 2, 0.0)).sum(0)[good].sum()
        if sxx > 0 and sxy < 0:
            out[c] = sxy / sxx
    return out


def detail_batch(acc: DetailAccumulator, node: np.ndarray, c: int, t_uv: np.ndarray, sigma: np.ndarray,
                 t_int: np.ndarray, bias: np.ndarray, dist2: np.ndarray, conf: np.ndarray, options) -> None:
    """One batch of frames of one colour into ``acc``.

    ``t_uv (b, m)`` the frames' R_d estimates at the seen texels ``node (m,)``, ``sigma (b, m)`` their noise
    sigmas (R_d units), ``t_int (b, m)`` the Gouraud-interpolated F prediction, ``bias (b, m)`` the ratio a
    smooth, detail-free fall-off would show (:func:`detail_frames`), ``dist2 (b, m)`` squared distance (mm^2) to
    the spot, ``conf (b, m)`` confidence (cos_view * cos_i); ``options``: a :class:`.local_term.LocalOptions`
    (``detail_radius_mm``, ``detail_min_snr``, ``detail_clamp``). A pair is used where F *predicts* it
    ``detail_min_snr`` sigmas above the noise (no selection by the noisy value itself), weighted by
    ``conf * min(predicted SNR, DETAIL_SNR_CAP)``.
    """
    snr = t_int / np.maximum(sigma, 1e-30)
    use = (dist2 > float(options.detail_radius_mm) ** 2) & (snr >= options.detail_min_snr) & (conf > 0) & (t_uv > 0)
    lim = 2.0 * np.log(options.detail_clamp)
    with np.errstate(divide="ignore", invalid="ignore"):
        lr = np.log(np.where(use, t_uv / np.where(use, t_int * bias, 1.0), 1.0))
    np.clip(lr, -lim, lim, out=lr)
    w = np.where(use, conf * np.minimum(snr, DETAIL_SNR_CAP), 0.0)
    acc.wsum[node, c] += w.sum(axis=0)
    acc.lsum[node, c] += (w * lr).sum(axis=0)
    n = np.count_nonzero(use, axis=0)
    acc.count[node] += n
    acc.samples += int(n.sum())


@dataclass
class DetailView:
    """What :func:`detail_frames` needs of one view, prepared once (``m`` seen texels)."""

    node: np.ndarray  # (m,) texel-graph nodes
    stencil: np.ndarray  # (4 m,) corner-major flat pixel indices
    w4: tuple  # stencil weights as :func:`.sampling.interpolate_stencils` wants them
    G: sp.csr_matrix  # (m, N) Gouraud interpolation of vertex values at the texels
    point: np.ndarray  # (m, 3) float64 texel points
    pp: np.ndarray  # (m,) |point|^2
    nf: np.ndarray  # (m,) float32 noise factor (:func:`.texel_view.noise_factor`)
    conf: np.ndarray  # (m,) float32 viewing cosine


def detail_view(tv, mesh, face: np.ndarray, bary: np.ndarray) -> DetailView:
    """Prepare a :class:`DetailView` from a :class:`.texel_view.TexelView` ``tv``; ``face (m,)``, ``bary (m, 3)``
    the seen texels' surface points."""
    from .texel_view import noise_factor

    w4 = (np.ascontiguousarray(tv.w.T), np.ascontiguousarray((tv.w * tv.inv_ft).T),
          np.einsum("nj,nj->n", tv.w, np.log(tv.inv_ft)).astype(np.float32))
    return DetailView(tv.node, np.ascontiguousarray(tv.stencil.T).ravel(), w4, gouraud_matrix(mesh, face, bary),
                      tv.point, np.einsum("ij,ij->i", tv.point, tv.point), noise_factor(tv.w, tv.inv_ft).astype(np.float32),
                      tv.conf)


def detail_frames(dacc: DetailAccumulator, dv: DetailView, F, mesh, spots: dict, ci: int, rb: np.ndarray,
                  flat: np.ndarray, gain: float, sigma_px: float, floor: float, sat, options, alpha: float) -> None:
    """T_rho samples of one colour's frames ``flat (b, H*W)`` (spot-table rows ``rb`` of ``spots``) at every texel
    the view sees (``dv``: :func:`detail_view`) into ``dacc`` (:func:`detail_batch`).

    ``F (N, N, 3)`` the final F, ``gain`` = pi * white_balance_c / (value_per_radiance * P_c), ``sigma_px`` /
    ``floor`` the colour's pixel noise sigma and noise floor (frame units), ``sat`` the saturation value or None,
    ``alpha`` the colour's far exponent (:func:`far_exponents`): ``bias = e^(alpha d) / sum_j beta_j e^(alpha d_j)``
    is what a detail-free exponential fall-off from the spot shows against its own Gouraud interpolation over the
    texel's triangle (``d``: spot to texel, ``d_j``: spot to the triangle's vertices). Frames go 16 at a time, dense over the view's texels (bounded ``(16, 4, m)`` float32 temporaries; the
    distance to the spot by one matrix product, ``t_int`` by one sparse product).
    """
    from .sampling import interpolate_stencils

    m = dv.node.size
    gain_m = np.full(m, gain, np.float32)
    for s in range(0, rb.size, 16):
        r = rb[s:s + 16]
        g = np.take(flat[s:s + 16], dv.stencil, axis=1).reshape(len(r), 4, m)
        per = (spots["gain"][r] / np.maximum(spots["ft_i"][r], 1e-6)).astype(np.float32)[:, None]  # drift too
        t_uv = interpolate_stencils(g, dv.w4, gain_m, "log", floor)
        t_uv *= per
        sig = (np.float32(sigma_px * gain) * dv.nf)[None, :] * per
        cols = spot_columns(F, mesh.faces[spots["face"][r]], spots["bary"][r], ci)  # (N, b)
        t_int = np.asarray(dv.G @ cols, np.float32).T  # (b, m)
        sp_ = np.asarray(spots["point"][r], np.float64)
        ss = np.einsum("ij,ij->i", sp_, sp_)
        d2 = np.maximum(dv.pp[None, :] + ss[:, None] - 2.0 * (sp_ @ dv.point.T), 0.0)
        V = mesh.vertices
        dv2 = np.maximum(np.einsum("ij,ij->i", V, V)[:, None] + ss[None, :] - 2.0 * (V @ sp_.T), 0.0)  # (N, b)
        smooth = np.asarray(dv.G @ np.exp(alpha * np.sqrt(dv2)), np.float64).T  # (b, m)
        bias = (np.exp(alpha * np.sqrt(d2)) / np.maximum(smooth, 1e-300)).astype(np.float32)
        conf = dv.conf[None, :] * spots["cos_i"][r][:, None]
        if sat is not None:
            conf = np.where(g.max(axis=1) >= sat, np.float32(0.0), conf)
        detail_batch(dacc, dv.node, ci, t_uv, sig, t_int, bias, d2, conf, options)


def vertex_taps(atlas, vertex_points=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The bilinear taps of every atlas vertex restricted to its own chart: ``(taps (Va, 4) int64 flat texel
    indices, weights (Va, 4) float64 renormalised over the taps that are chart texels of the vertex's chart,
    own (Va,) bool: some such tap exists)``. A tap in the gutter stands for another chart's texel, which that
    chart normalises: counting it would couple the charts' normalisations (and they oscillate). A vertex with
    no such tap (a sharp chart corner) takes its chart's texel nearest to ``vertex_points (Va, 3)`` (mm) when
    given."""
    S = int(atlas.size)
    uv = np.asarray(atlas.uv, np.float64)
    taps, w = kernel_for_texels(uv, S)
    chart = np.asarray(atlas.chart).reshape(-1)
    ct = np.asarray(atlas.chart_texel).reshape(-1)
    face_chart = np.asarray(atlas.face_chart, np.int64)
    vchart = np.full(len(uv), -1, np.int64)
    np.maximum.at(vchart, np.asarray(atlas.uv_faces).ravel(), np.repeat(face_chart, 3))
    valid = ct[taps] & (chart[taps] == vchart[:, None]) & (vchart[:, None] >= 0)
    wv = np.where(valid, w, 0.0)
    sw = wv.sum(axis=1)
    own = sw > 1e-3
    lone = np.flatnonzero(~own & (vchart >= 0))
    if lone.size and vertex_points is not None:  # no tap in its own chart (a sharp corner): the chart's nearest
        from scipy.spatial import cKDTree   # texel in 3D (the chart id as a far-apart 4th coordinate)

        cid = np.flatnonzero(ct)
        P = np.asarray(atlas.point).reshape(-1, 3)[cid].astype(np.float64)
        big = 1e3 * (1.0 + float(np.ptp(P, axis=0).max(initial=1.0)))
        _, k = cKDTree(np.column_stack([P, big * chart[cid]])).query(
            np.column_stack([np.asarray(vertex_points, np.float64)[lone], big * vchart[lone]]))
        hit = chart[cid[k]] == vchart[lone]
        taps[lone[hit], 0] = cid[k[hit]]
        wv[lone[hit]] = [1.0, 0.0, 0.0, 0.0]
        sw[lone[hit]], own[lone[hit]] = 1.0, True
    return taps, wv / np.where(own, sw, 1.0)[:, None], own


def _vertex_interp(atlas, ids: np.ndarray, T_full: np.ndarray, taps) -> tuple[np.ndarray, np.ndarray]:
    """``(Tv (Va, 3), interp (T, 3))``: T sampled at the atlas vertices from their own chart's texels (1 where
    a vertex has none), and the Gouraud interpolation of those values at the chart texels ``ids``."""
    tp, tw, own = taps
    flat = np.asarray(T_full, np.float64).reshape(-1, 3)
    Tv = np.where(own[:, None], np.einsum("vk,vkc->vc", tw, flat[tp]), 1.0)
    f = atlas.face.reshape(-1)[ids]
    b = atlas.bary.reshape(-1, 3)[ids].astype(np.float64)
    return Tv, np.einsum("tj,tjc->tc", b, Tv[atlas.uv_faces[f]])


def vertex_sampling_matrix(atlas, ids: np.ndarray) -> sp.csr_matrix:
    """``(Va, T)`` CSR: the renderer's bilinear look-up of a chart-texel texture at every atlas vertex, as
    :func:`~disco_core.geometry.atlas.sample_atlas` does it: chart and gutter taps (renormalised; four empty
    taps take the nearest chart texel), a gutter texel standing for the chart texels its fill reads (the
    atlas's ``seam_operator`` — the bilinear reconstruction across the seam — where the atlas has one, else its
    link). ``ids (T,)`` the chart texels' flat indices. :func:`finish_detail` checks the result against
    ``sample_atlas`` itself."""
    S = int(atlas.size)
    T = ids.size
    node = np.full(S * S, -1, np.int64)
    node[ids] = np.arange(T)
    g = np.flatnonzero(np.asarray(atlas.gutter_texel).ravel())
    seam = getattr(atlas, "seam_operator", None)
    if seam is not None:
        Pg = sp.csr_matrix(seam)[:, ids]
    else:
        Pg = sp.csr_matrix((np.ones(g.size), (np.arange(g.size), node[np.asarray(atlas.link).ravel()[g]])),
                           shape=(g.size, T))
    Pg = Pg.tocoo()
    fill = sp.csr_matrix((np.r_[np.ones(T), Pg.data], (np.r_[ids, g[Pg.row]], np.r_[np.arange(T), Pg.col])),
                         shape=(S * S, T))
    q = np.clip(np.asarray(atlas.uv, np.float64), 0.0, 1.0) * S - 0.5
    Va = len(q)
    idx, w = bilinear_taps(atlas.uv, S, (np.asarray(atlas.chart_texel) | np.asarray(atlas.gutter_texel)).ravel())
    den = w.sum(axis=1)
    empty = den <= 1e-12
    r = np.clip(np.rint(q).astype(np.int64), 0, S - 1)
    idx[empty, 0] = np.asarray(atlas.nearest_chart).reshape(-1)[r[empty, 1] * S + r[empty, 0]]
    w[empty, 0], w[empty, 1:] = 1.0, 0.0
    w /= np.where(empty, 1.0, den)[:, None]
    Wt = sp.csr_matrix((w.ravel(), (np.repeat(np.arange(Va), 4), idx.ravel())), shape=(Va, S * S))
    return (Wt @ fill).tocsr()


def _polish(T: np.ndarray, B: sp.csr_matrix, Gx: sp.csr_matrix) -> np.ndarray:
    """``T (T, 3)`` times the Gouraud interpolation of per-atlas-vertex factors ``x`` chosen so that the
    renderer's look-up at every vertex, ``B (T * Gx x) = A x``, is 1: the least-squares solution of ``A x = 1``
    regularised towards ``x = 1`` (``DETAIL_POLISH_LAMBDA``; at a seam vertex whose look-up is mostly another
    chart's texels two rows are nearly equal and unregularised factors would swing), clipped to
    ``[1 / DETAIL_POLISH_MAX, DETAIL_POLISH_MAX]``."""
    from scipy.sparse.linalg import spsolve

    out = np.array(T, np.float64)
    Va = B.shape[0]
    one = np.ones(Va)
    for c in range(out.shape[1]):
        A = (B @ sp.diags(out[:, c]) @ Gx).tocsr()
        M = (A.T @ A + DETAIL_POLISH_LAMBDA * sp.identity(Va)).tocsc()
        x = spsolve(M, A.T @ one + DETAIL_POLISH_LAMBDA)
        x = np.clip(np.where(np.isfinite(x), x, 1.0), 1.0 / DETAIL_POLISH_MAX, DETAIL_POLISH_MAX)
        out[:, c] *= Gx @ x
    return out


def finish_detail(acc: DetailAccumulator, atlas, ids: np.ndarray, clamp: float, mesh=None,
                  strength: float = 1.0) -> tuple[np.ndarray, dict]:
    """The detail texture ``(S, S, 3) float32`` (1 = no modulation, gutter filled, never NaN) and statistics.

    ``ids (T,)``: flat atlas index of each accumulator row (the chart texels, ``texel_graph``'s ids);
    ``clamp``: T_rho's range before normalisation; ``mesh``: the atlas's mesh (vertex positions for the atlas
    vertices at sharp chart corners; without it those are left out of the per-chart normalisation);
    ``strength``: the mean log ratio is scaled by this before the clamp and the normalisation (module docstring).
    """
    from ..geometry.atlas import fill_gutter, sample_atlas

    S = int(atlas.size)
    has = acc.wsum > 0
    lim = np.log(clamp)
    logT = float(strength) * np.where(has, acc.lsum / np.where(has, acc.wsum, 1.0), 0.0)
    clamped = np.abs(logT) >= lim
    T = np.exp(np.clip(logT, -lim, lim))
    full = np.ones((S * S, 3))
    taps = vertex_taps(atlas, None if mesh is None else mesh.vertices[np.asarray(atlas.vmap)])
    err = np.inf
    it = 0
    for it in range(1, DETAIL_NORM_ITERATIONS + 1):
        full[ids] = T
        Tv, interp = _vertex_interp(atlas, ids, full, taps)
        err = float(np.max(np.abs(Tv - 1.0))) if Tv.size else 0.0
        if err < DETAIL_NORM_TOL:
            break
        T = T / np.maximum(interp, 1e-6)
    full[ids] = T
    err = float(np.max(np.abs(_vertex_interp(atlas, ids, full, taps)[0] - 1.0))) if len(atlas.uv) else 0.0
    B = vertex_sampling_matrix(atlas, ids)
    f = atlas.face.reshape(-1)[ids]
    Gx = sp.csr_matrix((atlas.bary.reshape(-1, 3)[ids].astype(np.float64).ravel(),
                        (np.repeat(np.arange(ids.size), 3), np.asarray(atlas.uv_faces)[f].ravel())),
                       shape=(ids.size, len(atlas.uv)))
    uv = np.asarray(atlas.uv, np.float64)

    def rendered_dev(T_):  # |T_rho - 1| at the atlas vertices as the renderer looks it up
        full[ids] = T_
        return np.abs(np.asarray(sample_atlas(atlas, full.reshape(S, S, 3).astype(np.float32), uv), np.float64)
                      - 1.0).max(axis=1) if len(uv) else np.zeros(1)

    dev0 = rendered_dev(T)
    if float(dev0.max(initial=0.0)) > DETAIL_NORM_TOL:
        Tp = _polish(T, B, Gx)
        devp = rendered_dev(Tp)
        if np.percentile(devp, 99) < np.percentile(dev0, 99):  # the look-up matrix matches the renderer's
            T = Tp
    full[ids] = T
    out = fill_gutter(atlas, full.reshape(S, S, 3).astype(np.float32))
    out = np.where(np.isfinite(out), out, 1.0).astype(np.float32)
    dev = rendered_dev(T)
    lg = np.log(np.maximum(T, 1e-30))
    meas = has.all(axis=1)
    stats = {"texels_measured_fraction": float(np.mean(has.any(axis=1))) if len(has) else 0.0,
             "samples": int(acc.samples), "clamped_fraction": float(np.mean(clamped.any(axis=1))) if len(has) else 0.0,
             "log_std": [float(x) for x in lg[meas].std(axis=0)] if meas.any() else [0.0] * 3,
             "normalisation_rounds": it, "vertex_chart_max_dev": err,
             "vertex_own_chart_fraction": float(np.mean(taps[2])) if len(taps[2]) else 0.0,
             "vertex_bilinear_dev_p99_before_polish": float(np.percentile(dev0, 99)),
             "vertex_bilinear_dev_median": float(np.median(dev)), "vertex_bilinear_dev_p99": float(np.percentile(dev, 99)),
             "vertex_bilinear_dev_max": float(dev.max())}
    return out, stats
