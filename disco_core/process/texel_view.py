"""The texel -> image mapping of one view (paper §5: "generate the mapping from our texture atlas into the input
images"), for the second pass (:mod:`.local_term`, :mod:`.detail`).

Every chart texel's surface point is projected into the camera; a texel is *seen* when it lies in the frame
with a one-pixel margin, faces the camera under a non-grazing angle (``min_cos_view``), the camera ray hits the
mesh at the texel point (``visible_from``, ``VISIBILITY_TOL_MM``) and the four pixels of its bilinear stencil see
the same surface: their rays hit within ``STENCIL_TOL_PX`` foreshortened pixel footprints of the texel point, on
triangles whose normals agree (``STENCIL_MIN_COS_NORMAL``), each under a non-grazing angle — the test
:mod:`.precompute` makes for vertices. Each stencil pixel's own F_t,o (at its own surface point and smooth
normal) is divided out before interpolating; values are interpolated bilinearly, or log-bilinearly where all
four pixels are ``LOG_INTERP_SNR`` noise floors up (exact for a local exponential), as :mod:`.sampling` does for
vertices; the viewing cosine is the texel's confidence. Computed once per view, vectorised (one ray cast for
the candidate texels, one for their stencil pixels).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..constants import (GRAZING_LIMIT_DEG, LOG_INTERP_SNR, STENCIL_MIN_COS_NORMAL, STENCIL_TOL_PX,
                         VISIBILITY_TOL_MM)
from ..geometry.mesh import interpolated_normals
from ..geometry.raycast import first_hits, visible_from
from ..optics.fresnel import fresnel_transmittance
from .precompute import _background_pixels

_COS_GRAZING = math.cos(math.radians(GRAZING_LIMIT_DEG))


@dataclass
class TexelView:
    """One view's mapping of the seen chart texels into its image (``m`` texels)."""

    view: int
    node: np.ndarray  # (m,) int64 texel-graph node (index into the chart texel ids)
    point: np.ndarray  # (m, 3) float64 surface point (mm)
    stencil: np.ndarray  # (m, 4) int64 flat pixel indices (row * W + column) of the bilinear corners
    w: np.ndarray  # (m, 4) float32 bilinear weights (sum 1)
    inv_ft: np.ndarray  # (m, 4) float32 1 / F_t,o of each stencil pixel (its own surface point and normal)
    conf: np.ndarray  # (m,) float32 viewing cosine
    background: np.ndarray  # (k,) int64 flat indices of pixels that see no object (noise estimate)

    @property
    def m(self) -> int:
        return int(self.node.size)


def texel_view(mesh, points, normals, cam, eta: float, min_cos_view: float = _COS_GRAZING,
               view: int = 0) -> TexelView:
    """The §5 mapping of texel surface points ``points (T, 3)`` (normals ``(T, 3)`` unit) into ``cam``.

    Returns the :class:`TexelView` of the texels that are seen (see the module docstring); ``node`` indexes
    ``points``. Vectorised: one ray cast for the candidates and one for the stencil pixels.
    """
    P = np.asarray(points, np.float64)
    Nn = np.asarray(normals, np.float64)
    W, H = int(cam.width), int(cam.height)
    uv, depth = cam.project(P)
    c = cam.center
    to_cam = c - P
    dist = np.linalg.norm(to_cam, axis=1)
    to_cam /= np.maximum(dist, 1e-12)[:, None]
    cos_view = np.einsum("ij,ij->i", Nn, to_cam)
    cand = np.flatnonzero((depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < W - 1) & (uv[:, 1] >= 0)
                          & (uv[:, 1] < H - 1) & (cos_view >= min_cos_view))
    if cand.size:
        cand = cand[visible_from(mesh, P[cand], c, normals=Nn[cand], tol_mm=VISIBILITY_TOL_MM)]
    u0 = np.clip(np.floor(uv[cand, 0]), 0, max(W - 2, 0)).astype(np.int64)
    v0 = np.clip(np.floor(uv[cand, 1]), 0, max(H - 2, 0)).astype(np.int64)
    fu = np.clip(uv[cand, 0] - u0, 0.0, 1.0)
    fv = np.clip(uv[cand, 1] - v0, 0.0, 1.0)
    st = np.stack([v0 * W + u0, v0 * W + u0 + 1, (v0 + 1) * W + u0, (v0 + 1) * W + u0 + 1], axis=1)
    w = np.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv], axis=1)
    inv_ft = np.ones((cand.size, 4))
    if cand.size:
        pix, pos = np.unique(st.ravel(), return_inverse=True)
        pos = pos.reshape(-1, 4)
        o, d = cam.pixel_rays(np.column_stack([pix % W, pix // W]).astype(np.float64))
        hit, hface, hp, hbary = first_hits(mesh, o, d)
        n_hit = interpolated_normals(mesh, np.maximum(hface, 0), hbary)
        cos_pix = np.clip(-np.einsum("ij,ij->i", d, n_hit), 0.0, 1.0)
        footprint = depth[cand] / max(float(cam.K[0, 0]), 1e-12) / np.maximum(cos_view[cand], min_cos_view)
        tol = STENCIL_TOL_PX * footprint + VISIBILITY_TOL_MM
        dev = np.linalg.norm(hp[pos] - P[cand][:, None, :], axis=2)
        agree = np.einsum("gjk,gk->gj", n_hit[pos], Nn[cand]) >= STENCIL_MIN_COS_NORMAL
        ok = np.all(hit[pos] & (dev <= tol[:, None]) & agree & (cos_pix[pos] >= min_cos_view), axis=1)
        inv_ft = 1.0 / np.maximum(fresnel_transmittance(cos_pix, eta), 1e-6)[pos]
        cand, st, w, inv_ft = cand[ok], st[ok], w[ok], inv_ft[ok]
    return TexelView(int(view), cand.astype(np.int64), P[cand], st, w.astype(np.float32),
                     inv_ft.astype(np.float32), np.clip(cos_view[cand], 0, 1).astype(np.float32),
                     _background_pixels(mesh, cam))


def stencil_values(flat_frames: np.ndarray, rows: np.ndarray, stencil: np.ndarray, w: np.ndarray,
                   inv_ft: np.ndarray, floor: float) -> tuple[np.ndarray, np.ndarray]:
    """Interpolated ``value / F_t,o`` (frame units) for samples ``i``: frame ``rows[i]`` of
    ``flat_frames (b, H*W)`` at the stencil ``stencil[i] (L, 4)`` with weights ``w (L, 4)``.

    Log-bilinear where all four pixels exceed ``LOG_INTERP_SNR * floor`` (exact for a local exponential),
    bilinear elsewhere (unbiased under noise), as :func:`.sampling.interpolate_stencils`. Returns
    ``(values (L,) float64, corners (L, 4) float32)`` — the raw pixel values for the saturation test.
    """
    ff = np.ascontiguousarray(flat_frames, dtype=np.float32)
    idx = np.asarray(rows, np.int64)[:, None] * ff.shape[1] + stencil
    g = np.take(ff.reshape(-1), idx)  # (L, 4) float32
    gf = g * np.asarray(inv_ft, np.float32)
    w = np.asarray(w, np.float32)
    lin = (gf * w).sum(axis=1)
    thr = np.float32(max(LOG_INTERP_SNR * float(floor), 1e-30))
    ok = g.min(axis=1) > thr
    if ok.any():
        lin[ok] = np.exp((np.log(gf[ok]) * w[ok]).sum(axis=1))
    return lin.astype(np.float64), g


def noise_factor(w: np.ndarray, inv_ft: np.ndarray) -> np.ndarray:
    """(L,) the interpolated sample's noise for a pixel noise of 1 (frame units, F_t,o divided out):
    ``sqrt(sum_j (w_j / F_t,o,j)^2)``."""
    return np.sqrt(np.einsum("lj,lj->l", w * inv_ft, w * inv_ft))
