"""The local term: per-spot near-field samples on the atlas, the fit of m(d), and the kernels' interpolation
over the atlas (paper §7, §7.1, §7.2; the texel -> image mapping of §5).

A second streaming pass over the accepted laser frames, after hole filling (:func:`estimate_local`):

1. **per view, once**, the texel -> image mapping of the chart texels (:mod:`.texel_view`, §5: "generate the
   mapping from our texture atlas into the input images": visibility, same-surface stencils, F_t,o, confidence);
2. **per accepted spot** (the table ``Resampled.spots`` that resampling records): the seen texels within
   ``fit_radius_mm`` (3D) of the hit point, their values turned into R_d exactly as resampling does::

       R_d = pi * value / (value_per_radiance * F_t,o * F_t,i * P_c) * white_balance_c

   with ``d`` the 3D distance to the hit point (the paper's "distance to the sub-pixel peak"). Frames are read
   view by view, colour by colour, only those of accepted spots, in batches (never all in memory); the three
   colours of one (view, laser) spot are gathered so the fit sees ``(S, n, 3)``. Samples with a saturated
   stencil pixel, and in frames flagged specular those within ``specular_radius_mm``, are dropped.
3. **fit** (:mod:`.local_fit`, §7.1's order: far part in log space, near part, colours), then the spot's
   parameters go to the **four texels around the peak's atlas position** (bilinear weights times the spot's
   confidence ``cos_i * cos_view``; gutter texels are redirected to their link; alphas are averaged
   linearly, c in log), and the correction C (measured / m) to the ``(kernel_size + 1)^2`` texels of the
   atlas window around the peak (the paper's 8 x 8 for 7 x 7 kernels), accumulated by :mod:`.local_fit`.
4. **§7.2 interpolation** (:mod:`.kernel_atlas`): kernel parameters (planes ``alpha1, alpha2, ln c1 RGB, ln c2 RGB``) and
   ``ln C`` are filled over all chart texels with the filtering framework of §6.2 on the atlas's texel graph
   (``geometry.atlas.texel_graph``: four-neighbours, gutter texels replaced by their links), measured texels
   fixed (:func:`.filtering.solve_dirichlet`, the steady state of the least-squares filter). Texels with no
   path to a measured one (a chart part never reached) get the confidence-weighted median of the measured
   parameters and C = 1; flags say which (``FLAG_INTERPOLATED``, ``FLAG_UNSEEN`` for texels no view saw).
   The gutter is filled last (``fill_gutter``). Nothing returned holds NaN or Inf.

The detail texture T_rho (§6.3) is accumulated in the same pass (:mod:`.detail`).

Departures from the paper, and why: the hit point is resampling's (by default the calibrated projector's
ray, ``ResampleOptions.hit_source``), not the peak back-projected from each image; samples are selected by
3D distance (``fit_radius_mm``) rather than an atlas window, so they do not depend on the chart layout;
C is accumulated in log space over all spots that cover a texel; the frames' F_t,o and noise conventions are
resampling's so that the local samples and F are in the same units (``tests/core/test_local_term.py``); beyond
the near part and the correction window a spot's samples are thinned to ~``max_fit_samples`` (the texels
oversample the image 4-25 times; the fit's time is linear in the samples); spots without near samples
(``FLAG_FEW_POINTS``: c2 = 0 because nothing was seen within xi2, e.g. at grazing views) do not vote for the
kernels (``few_points_weight``): their near peak is unknown, not absent, and §7.2 fills those texels from
their neighbours. Measured numbers: ``docs/processing.md`` ("Local term estimation").
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
from scipy.spatial import cKDTree

from ..constants import GRAZING_LIMIT_DEG, SPECULAR_RADIUS_MM
from ..errors import InputError, ProcessingError
from ..geometry.mesh import interpolated_normals
from ..model.kernels import FLAG_FEW_POINTS, FLAG_MEASURED, FLAG_NO_FAR_SIGNAL, N_PARAMS
from .detail import DetailAccumulator, detail_frames, detail_view, far_exponents, finish_detail
from .kernel_atlas import KernelAccumulator, finish_kernels, to_planes
from .local_fit import accumulate_correction, fit_local, kernel_for_texels, robust_prior
from .sampling import estimate_noise, estimate_sigma
from .stream import prefetch
from .texel_view import TexelView, noise_factor, stencil_values, texel_view

_COS_GRAZING = math.cos(math.radians(GRAZING_LIMIT_DEG))
KERNEL_SIZES = (0, 5, 7, 9)


@dataclass
class LocalOptions:
    """Options of the second pass (:func:`estimate_local`)."""

    kernel_size: int = 7  # 0 = no local term, else 5, 7 or 9 texels (odd)
    fit_radius_mm: float = 4.5  # texels this close (3D) to the hit point are the spot's samples
    xi1_mm: float = 3.0  # §7.1: the far part is fitted to samples with d > xi1 ...
    xi2_mm: float = 1.0  # ... the near part to d < xi2
    max_fit_samples: int = 500  # a spot's samples are thinned to about this many (the near ones all kept)
    few_points_weight: float = 0.0  # weight of spots without near samples (FLAG_FEW_POINTS) in the kernels
    min_cos_view: float = _COS_GRAZING
    specular_radius_mm: float = SPECULAR_RADIUS_MM  # dropped around spots resampling flagged specular
    batch: int = 64  # frames per read
    prefetch: bool = True
    detail_radius_mm: float = 4.0  # T_rho: texels farther than this from the spot are "smoothly lit"
    detail_min_snr: float = 10.0  # ... and this many noise sigmas above 0
    detail_clamp: float = 4.0  # T_rho in [1 / clamp, clamp]
    detail_max_frames: int = 400  # T_rho from at most this many frames per view and colour (evenly spread)
    detail_strength: float = 0.0  # T_rho = (measured ratio)^strength before normalisation; 0 (default): no
    #   detail texture — neutral on the diffusion tuning scenes, worse on the Monte Carlo tuning figure (tuning.md);
    #   0.5 was the default before (docs/processing.md)
    kernel_pooling: str = "global"  # "texel": every texel its own interpolated fit (paper §7.2); "global": one
    #   robust kernel shape (the median of the measured texels' parameters) everywhere, C still per texel —
    #   measured better on the demo rig under all four held-out lights (docs/local-term.md)
    correction_strength: float = 0.5  # C = (measured C)^strength: 1 = the paper's C (§7.1), 0 = none; the
    #   per-texel mean log ratio is shrunk towards 1 like T_rho's (docs/local-term.md: 0.5 measured best)

    def check(self) -> None:
        if int(self.kernel_size) not in KERNEL_SIZES:
            raise InputError(f"kernel_size {self.kernel_size}", "LocalOptions", f"use one of {KERNEL_SIZES}")
        for name in ("fit_radius_mm", "xi1_mm", "xi2_mm", "detail_radius_mm", "detail_clamp"):
            v = getattr(self, name)
            if not (math.isfinite(v) and (v > 0 or (v == 0 and name == "detail_radius_mm"))):
                raise InputError(f"{name} = {v}", "LocalOptions", "give a positive number")
        if self.detail_clamp < 1:
            raise InputError(f"detail_clamp = {self.detail_clamp} < 1", "LocalOptions")
        if int(self.batch) < 1 or int(self.max_fit_samples) < 16 or int(self.detail_max_frames) < 1:
            raise InputError(f"batch {self.batch}, max_fit_samples {self.max_fit_samples}, detail_max_frames "
                             f"{self.detail_max_frames}", "LocalOptions",
                             "need batch >= 1, max_fit_samples >= 16, detail_max_frames >= 1")
        for name in ("detail_strength", "correction_strength"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 1.0):
                raise InputError(f"{name} = {v}", "LocalOptions", "give a number in [0, 1]")
        if self.kernel_pooling not in KERNEL_POOLING:
            raise InputError(f"kernel_pooling {self.kernel_pooling!r}", "LocalOptions", f"use one of {KERNEL_POOLING}")
        if not 0.0 <= self.few_points_weight <= 1.0:
            raise InputError(f"few_points_weight = {self.few_points_weight}", "LocalOptions", "give a weight in [0, 1]")


#: the choices of LocalOptions.kernel_pooling
KERNEL_POOLING = ("global", "texel")


def pool_kernels(params: np.ndarray, flags: np.ndarray) -> tuple[np.ndarray, list[float]]:
    """One kernel shape for every texel: the median of the measured texels' parameters (alphas linear,
    ``c`` in log), written wherever a texel has parameters. ``params (S, S, 8)``, ``flags (S, S)``; returns
    the pooled ``params`` (float32) and the 8 pooled values. Without any measured texel, ``params`` is
    returned unchanged.

    Why (measured, docs/local-term.md): at the demo rig's 0.7 mm pixels and 2 mm beam the per-texel fits
    scatter more than the material's real variation, and that scatter shows as speckle in every relit
    image; the pooled shape keeps what the local term is for — the sharp near field at light edges —
    and the per-texel correction C keeps the fixed surface detail."""
    P = np.asarray(params, np.float64)
    meas = (np.asarray(flags) & FLAG_MEASURED) > 0
    if not meas.any():
        return np.asarray(params, np.float32), []
    L = P[meas].copy()
    L[:, 2:] = np.log(np.maximum(L[:, 2:], 1e-30))
    med = np.median(L, axis=0)
    med[2:] = np.exp(med[2:])
    has = np.any(P != 0, axis=-1)
    out = np.where(has[..., None], med, P).astype(np.float32)
    return out, [float(v) for v in med]


def shrink_correction(C: np.ndarray, strength: float) -> np.ndarray:
    """``C ** strength`` (float32, 1 where C is not finite and positive): the per-texel mean log ratio of
    §7.1 shrunk towards 0 (C = 1). Why (measured, docs/local-term.md): on the demo rig a texel's C averages
    a few dozen spots whose fit residuals (beam blur, 0.7 mm pixels, the pooled shape) are of the size of the
    surface detail, so the full C adds about as much speckle as detail; half of it (like T_rho's
    ``detail_strength``) relights the held-out lights better (the back light does not depend on C)."""
    C = np.asarray(C, np.float64)
    ok = np.isfinite(C) & (C > 0)
    return np.where(ok, np.exp(float(strength) * np.log(np.where(ok, C, 1.0))), 1.0).astype(np.float32)


# ------------------------------------------------------------------------------------------ the pass

@dataclass
class LocalResult:
    """What the second pass estimates; textures on the whole atlas (gutters filled), ``None`` when off."""

    kernel_params: np.ndarray | None  # (S, S, 8) float32, layout of disco_core.model.kernels
    kernel_flags: np.ndarray | None  # (S, S) uint8 FLAG_* bits
    correction: np.ndarray | None  # (S, S, 3) float32 the correction C (measured = m / C)
    T_rho: np.ndarray | None  # (S, S, 3) float32 detail texture (1 = no modulation)
    stats: dict = field(default_factory=dict)
    #: one well-observed spot (Figure 8): ``view, laser, face, bary, point`` of the hit, its samples ``d`` (mm to the
    #: hit), ``d_texel`` (mm to the texel nearest the peak), ``texel`` (flat atlas index), ``values (n, 3)``
    #: (mm^-2), ``valid``, ``noise (3,)``, the fitted ``params (8,)`` and ``flags``
    example: dict | None = None


def _frames_of(ds, view: int, colors, spots: dict, rows: np.ndarray, batch: int):
    """``(colour index, spot-table rows (b,), frames (b, H, W))`` of the accepted spots ``rows`` of a view,
    colour by colour, in batches (only the frames of accepted spots are read)."""
    for ci, color in enumerate(colors):
        r = rows[spots["color"][rows] == ci]
        r = r[np.argsort(spots["laser"][r], kind="stable")]
        for s in range(0, r.size, batch):
            rb = r[s:s + batch]
            yield ci, rb, ds.read_frames(view, color, spots["laser"][rb])


def _pick_detail_frames(dsel: np.ndarray, spots: dict, rows: np.ndarray, limit: int) -> None:
    """Mark in ``dsel`` the frames of a view (spot-table ``rows``) that T_rho reads: per colour all, or ``limit``
    evenly spread over the laser order (the raster) when there are more. On the demo cow (1.2 mm spot grid)
    that is one frame in three; a texel still gets hundreds of samples (``stats["detail"]["samples"]``)."""
    for ci in range(3):
        r = rows[spots["color"][rows] == ci]
        r = r[np.argsort(spots["laser"][r], kind="stable")]
        if r.size > limit:
            r = r[np.unique(np.round(np.linspace(0, r.size - 1, limit)).astype(np.int64))]
        dsel[r] = True


def _ranges(starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Concatenated ``arange(s, s + n)`` for every (s, n), vectorised."""
    total = int(counts.sum())
    if total == 0:
        return np.zeros(0, np.int64)
    off = np.repeat(starts - (np.cumsum(counts) - counts), counts)
    return off + np.arange(total)


@dataclass
class _ViewSpots:
    """The local spots of one view (all three colours accepted, the spot seen) and their samples."""

    laser: np.ndarray  # (s,) sorted laser indices
    rows: np.ndarray  # (s, 3) spot-table rows per colour
    pj: np.ndarray  # (P,) spot of each sample (sorted)
    pq: np.ndarray  # (P,) texel of the view (TexelView index)
    d: np.ndarray  # (P,) mm to the hit point
    start: np.ndarray  # (s,) first sample of each spot
    count: np.ndarray  # (s,)
    values: np.ndarray  # (P, 3) float64 R_d (mm^-2)
    sigma: np.ndarray  # (P, 3) float64 noise sigma (mm^-2)
    valid: np.ndarray  # (P, 3) bool


def _thin(pj: np.ndarray, d: np.ndarray, node: np.ndarray, n_spots: int, keep_mm: float, target: int) -> np.ndarray:
    """``(P,) bool`` samples to keep: all within ``keep_mm`` of their spot, the others thinned so that a spot keeps
    about ``target`` samples. Deterministic (a hash of the texel), so neighbouring spots keep the same texels;
    the texels oversample the image 4-25 times, so thinning loses little (and the fit's time is linear in n)."""
    near = d < keep_mm
    n_near = np.bincount(pj, near, n_spots)
    n_far = np.bincount(pj, ~near, n_spots)
    p = np.clip((target - n_near) / np.maximum(n_far, 1), 0.0, 1.0)
    u = ((node.astype(np.uint64) * np.uint64(2654435761)) % np.uint64(1 << 32)).astype(np.float64) / float(1 << 32)
    return near | (u < p[pj])


def _view_spots(spots: dict, rows: np.ndarray, tv: TexelView, radius: float, keep_mm: float = np.inf,
                target: int = 1 << 30) -> _ViewSpots:
    """The local spots among the spot-table ``rows`` of one view (seen, all three colours accepted) and their
    samples: the texels of ``tv`` within ``radius`` mm of the hit (one KD-tree query for the view), thinned
    beyond ``keep_mm`` to about ``target`` per spot (:func:`_thin`). Values are filled colour by colour."""
    seen = rows[spots["seen"][rows]]
    las, col = spots["laser"][seen], spots["color"][seen].astype(np.int64)
    key = np.unique(las)
    table = np.full((key.size, 3), -1, np.int64)
    table[np.searchsorted(key, las), col] = seen
    full = np.all(table >= 0, axis=1)
    key, table = key[full], table[full]
    pts = spots["point"][table[:, 1]] if key.size else np.zeros((0, 3))
    if key.size and tv.m:
        sdm = cKDTree(pts).sparse_distance_matrix(cKDTree(tv.point), radius, output_type="ndarray")
        order = np.lexsort((sdm["j"], sdm["i"]))
        pj, pq, d = sdm["i"][order].astype(np.int64), sdm["j"][order].astype(np.int64), sdm["v"][order]
        keep = _thin(pj, d, tv.node[pq], key.size, keep_mm, target)
        pj, pq, d = pj[keep], pq[keep], d[keep]
    else:
        pj = pq = np.zeros(0, np.int64)
        d = np.zeros(0)
    count = np.bincount(pj, minlength=key.size).astype(np.int64)
    start = np.cumsum(count) - count
    P = pj.size
    return _ViewSpots(key, table, pj, pq, d, start, count, np.zeros((P, 3)), np.zeros((P, 3)), np.zeros((P, 3), bool))


def _local_batch(vs: _ViewSpots, tv: TexelView, spots: dict, ci: int, rb: np.ndarray, flat: np.ndarray,
                 gain: float, sigma_px: float, floor: float, sat, options: LocalOptions) -> None:
    """The samples of the local spots among the frames ``flat (b, H*W)`` (spot-table rows ``rb``)."""
    k = np.searchsorted(vs.laser, spots["laser"][rb])
    k = np.minimum(k, max(vs.laser.size - 1, 0))
    mine = (vs.laser.size > 0) & (vs.rows[k, ci] == rb) if vs.laser.size else np.zeros(rb.size, bool)
    fb, js = np.flatnonzero(mine), k[mine]
    if js.size == 0:
        return
    idx = _ranges(vs.start[js], vs.count[js])
    if idx.size == 0:
        return
    fr = np.repeat(fb, vs.count[js])
    q = vs.pq[idx]
    vals, corners = stencil_values(flat, fr, tv.stencil[q], tv.w[q], tv.inv_ft[q], floor)
    r = rb[fr]
    scale = gain * spots["gain"][r] / (np.maximum(spots["ft_i"][r].astype(np.float64), 1e-6))  # and drift
    ok = np.ones(idx.size, bool)
    if sat is not None:
        ok &= corners.max(axis=1) < sat
    ok &= ~(spots["specular"][r] & (vs.d[idx] < options.specular_radius_mm))
    vs.values[idx, ci] = vals * scale
    vs.sigma[idx, ci] = sigma_px * noise_factor(tv.w[q], tv.inv_ft[q]) * scale
    vs.valid[idx, ci] = ok


def _fit_view(acc: KernelAccumulator, vs: _ViewSpots, tv: TexelView, spots: dict, atlas, node_of: np.ndarray,
              mesh, cam, options: LocalOptions) -> None:
    """Fit m(d) to the view's local spots (§7.1) and accumulate parameters and C on the atlas."""
    s = vs.laser.size
    if s == 0 or vs.pj.size == 0:
        return
    S, T = int(atlas.size), acc.w.size
    n = int(vs.count.max())
    pos = np.arange(vs.pj.size) - vs.start[vs.pj]
    d = np.zeros((s, n))
    v = np.zeros((s, n, 3))
    ok = np.zeros((s, n), bool)
    wt = np.zeros((s, n))
    node = np.zeros((s, n), np.int64)
    d[vs.pj, pos] = vs.d
    v[vs.pj, pos] = vs.values
    ok[vs.pj, pos] = vs.valid.all(axis=1)
    wt[vs.pj, pos] = tv.conf[vs.pq]
    node[vs.pj, pos] = tv.node[vs.pq]
    sigp = np.full((s, n, 3), np.nan)
    sigp[vs.pj, pos] = np.where(vs.valid.all(axis=1)[:, None], vs.sigma, np.nan)
    sigp[~ok.any(axis=1), 0, :] = 0.0  # no valid sample: no all-NaN median
    noise = np.nanmedian(sigp, axis=1)  # (s, 3) the spot's typical sample sigma
    prior = robust_prior(acc.fits) if acc.fits else None
    if prior is not None and sum(int(np.sum((f.flags & FLAG_NO_FAR_SIGNAL) == 0)) for f in acc.fits) < 8:
        prior = None
    fit = fit_local(d, v, ok, wt, noise, options.xi1_mm, options.xi2_mm, prior)
    acc.fits.append(fit)
    g = vs.rows[:, 1]
    good = (fit.flags & FLAG_MEASURED) != 0
    acc.spots += int(good.sum())
    # the spot's confidence: incidence and viewing cosines at the hit
    nrm = interpolated_normals(mesh, spots["face"][g], spots["bary"][g])
    to_cam = cam.center - spots["point"][g]
    cos_v = np.clip(np.einsum("ij,ij->i", nrm, to_cam) / np.maximum(np.linalg.norm(to_cam, axis=1), 1e-12), 0, 1)
    few = (fit.flags & FLAG_FEW_POINTS) != 0
    w_spot = np.where(good, spots["cos_i"][g] * cos_v, 0.0) * np.where(few, options.few_points_weight, 1.0)
    # the four receiving texels (gutter -> link)
    fv = atlas.uv_faces[spots["face"][g]]
    uv_hit = np.einsum("sj,sjk->sk", spots["bary"][g].astype(np.float64), np.asarray(atlas.uv, np.float64)[fv])
    tex, bw = kernel_for_texels(uv_hit, S)
    recv = node_of[np.where(atlas.link.reshape(-1)[tex] >= 0, atlas.link.reshape(-1)[tex], 0)]
    recv = np.where(atlas.link.reshape(-1)[tex] >= 0, recv, -1)
    wr = w_spot[:, None] * bw
    keep = (recv >= 0) & (wr > 0)
    rn, rs, rw = recv[keep], np.nonzero(keep)[0], wr[keep]
    acc.w += np.bincount(rn, rw, T)
    planes = to_planes(fit.params)
    for p in range(N_PARAMS):
        acc.planes[:, p] += np.bincount(rn, rw * planes[rs, p], T)
    np.bitwise_or.at(acc.flags, rn, fit.flags[rs])
    # the correction C on the (kernel_size + 1)^2 atlas window around the peak
    r = (int(options.kernel_size) - 1) // 2
    x = np.clip(uv_hit[:, 0] * S - 0.5, 0, S - 1)
    y = np.clip(uv_hit[:, 1] * S - 0.5, 0, S - 1)
    off = np.arange(-r, r + 2)
    wi = np.clip(np.floor(y).astype(np.int64)[:, None, None] + off[None, :, None], 0, S - 1)
    wj = np.clip(np.floor(x).astype(np.int64)[:, None, None] + off[None, None, :], 0, S - 1)
    lk = atlas.link.reshape(-1)[(wi * S + wj).reshape(s, -1)]
    wnode = np.where(lk >= 0, node_of[np.maximum(lk, 0)], -1)
    wkeys = (np.arange(s)[:, None] * T + wnode)[wnode >= 0]
    in_win = ok & np.isin(np.arange(s)[:, None] * T + node, wkeys)
    m = fit.evaluate(d)
    ls, ws = accumulate_correction(node, m, v, in_win & good[:, None], np.where(in_win, w_spot[:, None] * wt, 0.0),
                                   T, noise)
    acc.c_log += ls
    acc.c_w += ws
    # the example spot of Figure 8: the most signal samples among spots fitted without trouble
    clean = good & ((fit.flags & (FLAG_FEW_POINTS | FLAG_NO_FAR_SIGNAL)) == 0)
    snr = np.where(ok, v[..., 1] / np.maximum(noise[:, 1:2], 1e-300), 0.0)
    score = np.where(clean, np.count_nonzero(snr > 10, axis=1) * w_spot, -1.0)
    b = int(np.argmax(score))
    if score[b] > acc.example_score:
        acc.example_score = float(score[b])
        c0 = int(np.argmax(bw[b]))  # the texel nearest the peak
        near = atlas.point.reshape(-1, 3)[tex[b, c0]].astype(np.float64)
        pts = tv.point[vs.pq[vs.start[b]:vs.start[b] + vs.count[b]]]
        acc.example = {"view": int(tv.view), "laser": int(vs.laser[b]), "d": d[b, :vs.count[b]],
                       "texel": acc.ids[tv.node[vs.pq[vs.start[b]:vs.start[b] + vs.count[b]]]],
                       "d_texel": np.linalg.norm(pts - near, axis=1), "values": v[b, :vs.count[b]],
                       "valid": ok[b, :vs.count[b]], "noise": noise[b], "params": fit.params[b].astype(np.float64),
                       "flags": int(fit.flags[b]), "point": spots["point"][g[b]].astype(np.float64),
                       "face": int(spots["face"][g[b]]), "bary": spots["bary"][g[b]].astype(np.float64)}


def _save_partial(checkpoint, state: dict) -> None:
    """The pass's sums after a view, with the checkpoint's fingerprint (:func:`~disco_core.fsutil.save_state`)."""
    if checkpoint is None:
        return
    from ..fsutil import save_state

    path, fp = checkpoint
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    save_state(path, {"fingerprint": fp, **state})


def _load_partial(checkpoint) -> dict | None:
    """The saved sums of an interrupted pass with the same fingerprint, else None (also for a file the
    restricted reader refuses: the pass then starts again)."""
    if checkpoint is None or not Path(checkpoint[0]).is_file():
        return None
    from ..errors import DiscoError
    from ..fsutil import load_state

    try:
        state = load_state(checkpoint[0])
    except DiscoError:
        return None
    return state if isinstance(state, dict) and state.get("fingerprint") == checkpoint[1] else None


def estimate_local(dataset, atlas, spots: dict, F: np.ndarray, options: LocalOptions | None = None,
                   detail: bool = True, progress: Callable[[int, int], object] | None = None,
                   checkpoint: tuple[Path, str] | None = None) -> LocalResult:
    """The second pass (module docstring): kernels and C (``options.kernel_size > 0``) and T_rho (``detail``).

    ``dataset``: the :class:`CaptureDataset` (or its folder); ``atlas``: a :class:`~disco_core.geometry.atlas.Atlas`
    of the dataset's mesh; ``spots``: ``Resampled.spots`` (the accepted spots); ``F (N, N, 3)`` the final
    (hole-filled) global term in mm^-2 (for T_rho's t_int). ``progress(done, total)`` after every batch
    (returning ``False`` cancels). ``checkpoint``: ``(file, fingerprint)`` — the pass's sums are saved there
    after every view (atomically), and a pass interrupted with the same fingerprint continues after its
    last finished view with the same result. Returns a :class:`LocalResult` (textures ``None`` where not
    asked for).
    """
    from ..capture.dataset import CaptureDataset
    from ..geometry.atlas import texel_graph
    from .resample import _manifest_saturation, effective_optics

    options = options or LocalOptions()
    options.check()
    local = int(options.kernel_size) > 0
    if not local and not detail:
        return LocalResult(None, None, None, None, {"skipped": True})
    t0 = time.perf_counter()
    ds = dataset if isinstance(dataset, CaptureDataset) else CaptureDataset(dataset)
    man, mesh = ds.manifest, ds.mesh
    if F.shape != (mesh.n_vertices, mesh.n_vertices, 3):
        raise InputError(f"F has shape {F.shape}, expected ({mesh.n_vertices}, {mesh.n_vertices}, 3)", str(ds.root))
    eta, _ = effective_optics(man)
    vpr = float(man.value_per_radiance)
    power = np.array([float(l.get("power_mw", 0.0)) for l in man.lasers])
    wb = np.asarray(man.white_balance, float)
    sat = _manifest_saturation(ds)
    graph, ids = texel_graph(atlas)
    ids = np.asarray(ids, np.int64)
    S, T = int(atlas.size), ids.size
    node_of = np.full(S * S, -1, np.int64)
    node_of[ids] = np.arange(T)
    P = atlas.point.reshape(-1, 3)[ids].astype(np.float64)
    Nn = atlas.normal.reshape(-1, 3)[ids].astype(np.float64)
    tface = atlas.face.reshape(-1)[ids].astype(np.int64)
    tbary = atlas.bary.reshape(-1, 3)[ids].astype(np.float64)
    seen = np.zeros(T, bool)
    dsel = np.zeros(len(spots["view"]), bool)  # the frames T_rho reads
    # samples kept unthinned: the near part (1.5 xi2) and the correction window around the peak
    texel_mm = float(np.sqrt(float(np.sum(atlas.area, dtype=np.float64)) / max(T, 1)))
    keep_mm = max(1.5 * options.xi2_mm, 1.5 * (int(options.kernel_size) // 2 + 1) * texel_mm * np.sqrt(2.0))
    kacc = KernelAccumulator(ids) if local else None
    dacc = DetailAccumulator(T) if detail else None
    alpha_far = far_exponents(F, mesh) if detail else None
    tm = dict(texel_view_s=0.0, read_s=0.0, local_samples_s=0.0, detail_s=0.0, fit_s=0.0)
    total = int(sum(np.count_nonzero(spots["view"] == v.index) for v in ds.views))
    done = 0
    finished: list[int] = []  # views whose sums are in the accumulators
    saved = _load_partial(checkpoint)
    if saved is not None:
        kacc, dacc, seen, dsel, done, finished = (saved[k] for k in ("kacc", "dacc", "seen", "dsel", "done", "views"))
    for view in ds.views:
        if view.index in finished:
            continue
        rows = np.flatnonzero(spots["view"] == view.index)
        if rows.size == 0:
            continue
        t = time.perf_counter()
        tv = texel_view(mesh, P, Nn, view.camera, eta, options.min_cos_view, view.index)
        seen[tv.node] = True
        dv = detail_view(tv, mesh, tface[tv.node], tbary[tv.node]) if detail else None
        if detail:
            _pick_detail_frames(dsel, spots, rows, int(options.detail_max_frames))
        vs = _view_spots(spots, rows, tv, options.fit_radius_mm, keep_mm, int(options.max_fit_samples)) \
            if local else None
        tm["texel_view_s"] += time.perf_counter() - t
        if tv.m == 0:
            done += rows.size
            continue
        floor = sigma_px = None
        ci_now = -1
        need = np.zeros(len(spots["view"]), bool)  # read only the frames one of the two estimates uses
        if detail:
            need[rows] |= dsel[rows]
        if local and vs.rows.size:
            need[vs.rows.ravel()] = True
        stream = prefetch(_frames_of(ds, view.index, man.colors, spots, rows[need[rows]], int(options.batch)),
                          options.prefetch)
        try:
            while True:
                t = time.perf_counter()
                item = next(stream, None)
                tm["read_s"] += time.perf_counter() - t
                if item is None:
                    break
                ci, rb, frames = item
                flat = frames.reshape(len(rb), -1)
                if ci != ci_now:  # the colour's noise, from its first batch (as resampling does)
                    ci_now = ci
                    floor = estimate_noise(frames, tv.background)
                    sigma_px = estimate_sigma(frames, tv.background)
                gain = float(np.pi / vpr * wb[ci] / power[ci])
                if local:
                    t = time.perf_counter()
                    _local_batch(vs, tv, spots, ci, rb, flat, gain, sigma_px, floor, sat, options)
                    tm["local_samples_s"] += time.perf_counter() - t
                if detail:
                    t = time.perf_counter()
                    k = np.flatnonzero(dsel[rb])
                    if k.size:
                        detail_frames(dacc, dv, F, mesh, spots, ci, rb[k], flat[k], gain, sigma_px, floor, sat, options,
                                      float(alpha_far[ci]))
                    tm["detail_s"] += time.perf_counter() - t
                done += len(rb)
                if progress is not None and progress(done, total) is False:
                    raise ProcessingError("local-term pass cancelled", f"view {view.index}")
        finally:
            stream.close()
        done += int(rows.size - need[rows].sum())  # frames neither estimate needed
        if local:
            t = time.perf_counter()
            _fit_view(kacc, vs, tv, spots, atlas, node_of, mesh, view.camera, options)
            tm["fit_s"] += time.perf_counter() - t
        finished.append(int(view.index))
        _save_partial(checkpoint, dict(kacc=kacc, dacc=dacc, seen=seen, dsel=dsel, done=done, views=finished))
    t = time.perf_counter()
    stats: dict = {"frames": int(done), "texels": int(T), "seen_fraction": float(seen.mean()) if T else 0.0}
    if saved is not None:
        stats["views_resumed"] = len(saved["views"])
    if detail:
        stats["far_exponents"] = [float(a) for a in alpha_far]
    params = flags = corr = T_rho = None
    if local:
        params, flags, corr, kst = finish_kernels(kacc, graph, ids, seen, atlas)
        if options.kernel_pooling == "global":
            params, kst["pooled"] = pool_kernels(params, flags)
        if options.correction_strength != 1.0:
            corr = shrink_correction(corr, options.correction_strength)
        kst["correction_strength"] = float(options.correction_strength)
        stats["kernels"] = kst
    tm["interpolate_s"] = time.perf_counter() - t
    t = time.perf_counter()
    if detail:
        T_rho, dst = finish_detail(dacc, atlas, ids, options.detail_clamp, mesh, options.detail_strength)
        stats["detail"] = dst
    tm["detail_finish_s"] = time.perf_counter() - t
    tm["total_s"] = time.perf_counter() - t0
    stats["seconds"] = tm
    return LocalResult(params, flags, corr, T_rho, stats, kacc.example if local else None)
