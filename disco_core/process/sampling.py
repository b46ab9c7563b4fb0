"""Reading R_d samples at the vertices out of a batch of frames (paper §6.1: "Resampling then is the
look-up of the bi-linearly interpolated image intensity at each vertex location"; Eq. 1 inverted as
§3.2 says), and the per-view numbers the look-up needs, for :mod:`.resample`.

Departure from the paper (measured on the tests' sphere and the demo cow): the intensity's
*logarithm* is interpolated where all four stencil pixels are well above the noise (``log`` mode),
because R_d falls off exponentially and bilinear interpolation of the intensity overestimates it by
~(s d)^2 / 2 for a log-slope s over a pixel footprint d — about 1 % on average and 10-15 % close to the
spot on the demo's 0.65 mm pixels. Near the noise the intensity itself is interpolated (the logarithm
of a noisy value is biased, the value is not). Each pixel's own F_t,o is divided out first.

Noise: :func:`estimate_noise` (the background's RMS) sets the spot and log-interpolation thresholds;
:func:`estimate_sigma` (the read noise's sigma, corrected for a camera that clips at 0) is what
censoring compares the samples with (:mod:`.resample`).

**Hat-function sampling** (``ResampleOptions.sampling = "hat"``, :func:`hat_view`, :func:`hat_samples`;
a departure from the paper's point look-up, which stays selectable as ``"bilinear"``). F is a Galerkin
model with linear elements: the value the out-vertex r needs is the hat-function projection (lumped
mass) of the exitant radiosity, ``int hat_r B dA / int hat_r dA`` over the visible surface, not the
value at x_r. Near the spot, where B is sharply peaked, the two differ by tens of percent; far from it
they agree. The projection conserves the exitant flux (``sum_r A_r F[r, k]`` = the column's total), and
it is cheap: per view a sparse ``H (n, P)`` over the P object pixels, pixel p (camera ray hit: face,
barycentrics b) contributing ``b_j(p) a_p / F_t,o(p)`` to the three vertices j of its face, ``a_p`` its
footprint on the surface (``cos^3(alpha) t^2 / (f_x f_y cos theta_o)``), rows normalised by
``sum_p b_j(p) a_p``; per batch one sparse-dense product. Pixels seen under grazing angles are left out
(their F_t,o vanishes); a vertex is sampled only where the remaining pixels cover at least
``HAT_MIN_COVERAGE`` of its ``A_r``. No log-space interpolation here: the projection is linear in B.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp

from ..constants import CLIPPED_ZERO_FRACTION, HAT_MIN_COVERAGE, LOG_INTERP_SNR
from ..geometry.mesh import Mesh, interpolated_normals
from ..geometry.raycast import first_hits
from ..optics.fresnel import fresnel_transmittance
from .precompute import ViewPrecompute

_INV_LN2 = np.float32(1.0 / np.log(2.0))


def colour_context(pre: ViewPrecompute, ci: int, vpr: float, wb, power, noise_floor) -> dict:
    """Per (view, colour) factors of Eq. 1's inversion, value -> conf_v * R_d * F_t,i * P_c (the spot's
    factors follow per frame): ``gain (n,)`` = pi / value_per_radiance * white_balance_c * conf_view,
    the stencil weights ``w4 = (w (4, n), w / F_t,o (4, n), sum_j w_j ln(1 / F_t,o,j) (n,))`` and
    ``noise_row (n,) float64`` = ``gain * sum_j w_j / F_t,o,j``: a pixel noise of 1 (frame units) as a
    sample's sigma in R_d units, times conf_view, before the spot's ``F_t,i * P_c``."""
    gain = (np.pi / vpr * wb[ci]) * pre.conf[pre.idx]
    if pre.hat is not None:  # hat projection: H's rows already hold w / F_t,o
        return dict(pre=pre, ci=ci, w4=None, gain=gain.astype(np.float32), power=float(power[ci]),
                    floor=noise_floor, noise_row=gain * pre.hat.noise)
    wft = (pre.stencil_w / pre.stencil_ft).T  # (4, n)
    w4 = (np.ascontiguousarray(pre.stencil_w.T, dtype=np.float32), np.ascontiguousarray(wft, np.float32),
          np.einsum("nj,nj->n", pre.stencil_w, -np.log(pre.stencil_ft)).astype(np.float32))
    return dict(pre=pre, ci=ci, w4=w4, gain=gain.astype(np.float32), power=float(power[ci]), floor=noise_floor,
                noise_row=gain * wft.sum(axis=0))


def search_window(pre: ViewPrecompute, cam, hit_tolerance_mm: float, whole_frame: bool = False) -> int:
    """Radius (pixels) of the spot search around the projector's predicted spot: 1.5 hit tolerances at the
    nearest spot's image scale, plus the 3x3 fit and a margin (a spot farther away fails the hit check
    anyway), within [4, 64]; 0 (whole frame) when asked or when nothing is predicted."""
    if whole_frame or not pre.pred_hit.any():
        return 0
    _, depth = cam.project(pre.pred_point[pre.pred_hit])
    mm_per_px = max(float(depth.min()), 1e-6) / float(cam.K[0, 0])
    return int(np.clip(np.ceil(1.5 * hit_tolerance_mm / mm_per_px) + 3, 4, 64))


def estimate_noise(frames: np.ndarray, background: np.ndarray) -> float:
    """Noise floor (frame units): the RMS of the first 16 of ``frames (b, H, W)`` at the ``background``
    pixels (flat indices that see no object); 0 if there are fewer than 16 such pixels."""
    if background.size < 16:
        return 0.0
    m = min(len(frames), 16)
    x = np.take(frames[:m].reshape(m, -1), background, axis=1).astype(np.float64)
    return float(np.sqrt(np.mean(x * x)))


def estimate_sigma(frames: np.ndarray, background: np.ndarray) -> float:
    """Standard deviation (frame units) of the camera's read noise, from the first 16 of ``frames (b, H, W)``
    at the ``background`` pixels (no object, no signal); 0 if there are fewer than 16 such pixels.

    A camera that clips at 0 (the LARS model of the virtual rig; many real HDR cameras) records a
    background of ``max(0, n)``: at least ``CLIPPED_ZERO_FRACTION`` of the pixels exactly 0 reveals it, and
    then ``E[x^2] = sigma^2 / 2`` gives ``sigma = sqrt(2) * RMS``; otherwise the noise is symmetric and
    ``sigma`` is the RMS. This is the noise of one pixel, the scale of the rectification bias
    ``E[max(0, s + n)] - s`` that :mod:`.accumulate` censors.
    """
    if background.size < 16:
        return 0.0
    m = min(len(frames), 16)
    x = np.take(frames[:m].reshape(m, -1), background, axis=1).astype(np.float64)
    rms = float(np.sqrt(np.mean(x * x)))
    clipped = float(np.mean(x == 0.0)) >= CLIPPED_ZERO_FRACTION
    return rms * float(np.sqrt(2.0)) if clipped else rms


def interpolate_stencils(g: np.ndarray, w4: tuple, gain: np.ndarray, mode: str, floor: float) -> np.ndarray:
    """``(a, n) float32`` samples from stencil values ``g (a, 4, n)`` (corner-major), each divided by its
    pixel's F_t,o, interpolated with the weights of ``w4`` (:func:`colour_context`), times ``gain (n,)``.

    ``mode``: ``"linear"`` (the paper's bilinear intensity) or ``"log"`` (the logarithm where all four values
    exceed ``LOG_INTERP_SNR * floor``, the intensity elsewhere). log2/exp2 are numpy's fastest pair; the
    passes reuse one buffer (measured ~7 us per frame for 650 vertices).
    """
    w, wft, off = w4
    tmp = np.empty((g.shape[0], g.shape[2]), np.float32)
    lin = np.multiply(g[:, 0], wft[0])
    for j in range(1, 4):
        np.multiply(g[:, j], wft[j], out=tmp)
        lin += tmp
    if mode == "log":
        thr = np.float32(max(LOG_INTERP_SNR * floor, 1e-30))
        lg = np.maximum(g, thr)
        np.log2(lg, out=lg)
        ok = lg.min(axis=1) > np.log2(thr)
        s = np.multiply(lg[:, 0], w[0])
        for j in range(1, 4):
            np.multiply(lg[:, j], w[j], out=tmp)
            s += tmp
        s += off * _INV_LN2
        np.exp2(s, out=s)
        np.copyto(lin, s, where=ok)
    lin *= gain
    return lin


@dataclass
class HatProjection:
    """One view's hat-function projection (module docstring): ``pix (P,) int64`` flat indices of the
    object pixels used, ``H (n, P)`` CSR float32 (rows: the view's sampled vertices ``pre.idx``; entries
    ``b_j a_p / F_t,o(p)`` over ``sum_p b_j a_p``), ``noise (n,) float64`` its row sums (a pixel noise of 1
    as the sample's, the rectification bias adds linearly), ``coverage (n,)`` the covered fraction of A_r."""

    pix: np.ndarray
    H: sp.csr_matrix
    noise: np.ndarray
    coverage: np.ndarray


#: two neighbouring pixels whose surface points lie farther apart than this many pixel footprints see
#: different surfaces (an occluding contour; a continuous surface at the grazing limit of 80 deg: ~6)
CONTOUR_PX = 8.0


def contour_pixels(hit: np.ndarray, pt: np.ndarray, cam, margin: int) -> np.ndarray:
    """``(H*W,) bool``: object pixels within ``margin`` pixels (4-neighbour steps) of the silhouette or of an
    occluding contour (a neighbour on another surface, :data:`CONTOUR_PX`). ``hit (H*W,)``, ``pt (H*W, 3)``
    from the camera's pixel rays. Such a pixel is partly covered — its footprint holds background or another
    surface part — and reads low (a camera's mixed pixels; the Monte Carlo frames' box filter)."""
    H, W = int(cam.height), int(cam.width)
    out = np.zeros((H, W), bool)
    if margin <= 0:
        return out.ravel()
    m = hit.reshape(H, W)
    P = np.where(hit[:, None], pt, np.nan).reshape(H, W, 3)
    dist = np.linalg.norm(P - np.asarray(cam.center, float), axis=2)
    pix = dist / float(np.sqrt(cam.K[0, 0] * cam.K[1, 1]))  # footprint side (mm) at normal view
    edge = np.zeros((H, W), bool)
    for axis in (0, 1):
        a = [slice(None)] * 2
        b = [slice(None)] * 2
        a[axis], b[axis] = slice(1, None), slice(None, -1)
        a, b = tuple(a), tuple(b)
        both = m[a] & m[b]
        far = np.zeros_like(both)
        far[both] = (np.linalg.norm(P[a][both] - P[b][both], axis=1)
                     > CONTOUR_PX * np.minimum(pix[a][both], pix[b][both]))
        step = (m[a] != m[b]) | far
        edge[a] |= step & m[a]
        edge[b] |= step & m[b]
    edge[0, :] |= m[0, :]
    edge[-1, :] |= m[-1, :]
    edge[:, 0] |= m[:, 0]
    edge[:, -1] |= m[:, -1]
    for _ in range(margin - 1):  # grow inwards
        g = edge.copy()
        g[1:] |= edge[:-1]
        g[:-1] |= edge[1:]
        g[:, 1:] |= edge[:, :-1]
        g[:, :-1] |= edge[:, 1:]
        edge = g & m
    return edge.ravel()


def hat_view(pre: ViewPrecompute, mesh: Mesh, cam, eta: float, min_cos_view: float,
             min_coverage: float = HAT_MIN_COVERAGE, silhouette_px: int = 0) -> ViewPrecompute:
    """``pre`` with hat-function sampling: ``hat`` set, ``idx``/``usable``/``conf`` re-chosen.

    A vertex is sampled when it is visible and not grazing (as for the point look-up; the stencil check
    is not needed: every pixel goes to the vertices of the face it sees) and non-grazing pixels cover
    ``min_coverage`` of its hat integral ``A_r`` (``mesh.vertex_areas``). The stencil arrays are emptied.
    ``silhouette_px > 0``: the pixels within ``silhouette_px`` of the silhouette or an occluding contour are not used
    (:func:`contour_pixels`).
    """
    W, H = int(cam.width), int(cam.height)
    N = mesh.n_vertices
    o, d = cam.all_pixel_rays()
    hit, face, pt, bary = first_hits(mesh, o, d)
    rim = contour_pixels(hit, pt, cam, int(silhouette_px))
    p = np.flatnonzero(hit)
    nrm = interpolated_normals(mesh, face[p], bary[p])
    cos_o = np.clip(-np.einsum("ij,ij->i", d[p], nrm), 0.0, 1.0)
    keep = (cos_o >= min_cos_view) & ~rim[p]
    p, cos_o, fp, bp = p[keep], cos_o[keep], face[p][keep], bary[p][keep]
    t = np.linalg.norm(pt[p] - cam.center, axis=1)
    cos_a = np.abs(d[p] @ np.asarray(cam.R, float)[2])  # to the optical axis
    a_p = cos_a ** 3 * t * t / (float(cam.K[0, 0]) * float(cam.K[1, 1]) * cos_o)  # footprint, mm^2
    ft = np.maximum(fresnel_transmittance(cos_o, eta), 1e-6)
    wj = bp * a_p[:, None]  # (P, 3)
    cover = np.bincount(mesh.faces[fp].ravel(), wj.ravel(), N)
    A = np.maximum(mesh.vertex_areas, 1e-300)
    good = pre.visible & (pre.cos_view >= min_cos_view) & (cover >= min_coverage * A)
    idx = np.flatnonzero(good).astype(np.int64)
    row = np.full(N, -1, np.int64)
    row[idx] = np.arange(idx.size)
    r = row[mesh.faces[fp]].ravel()  # (P * 3,)
    col = np.repeat(np.arange(p.size), 3)
    val = (wj / ft[:, None]).ravel() / np.maximum(cover[mesh.faces[fp]].ravel(), 1e-300)
    m = (r >= 0) & (val > 0)
    Hm = sp.csr_matrix((val[m].astype(np.float32), (r[m], col[m])), shape=(idx.size, p.size))
    used = np.flatnonzero(np.diff(Hm.tocsc().indptr) > 0)  # pixels that feed a sampled vertex
    Hm = Hm[:, used].tocsr()
    Hm.sort_indices()
    hat = HatProjection(pix=p[used].astype(np.int64), H=Hm, noise=np.asarray(Hm.sum(axis=1), np.float64).ravel(),
                        coverage=(cover / A)[idx])
    conf = np.where(good, pre.cos_view, 0.0).astype(np.float32)
    z4 = np.zeros((idx.size, 4))
    return replace(pre, usable=good, conf=conf, idx=idx, stencil=z4.astype(np.int64),
                   stencil_w=z4.astype(np.float32), stencil_ft=z4 + 1.0, hat=hat)


def hat_samples(frames_flat: np.ndarray, hat: HatProjection, gain: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(vals (a, n) float32, pixels (a, P) float32)``: the hat projections of ``frames_flat (a, H*W)``
    times ``gain (n,)`` (one sparse-dense product), and the frames' values at ``hat.pix``."""
    x = np.take(frames_flat, hat.pix, axis=1)  # (a, P)
    vals = np.asarray((hat.H @ x.T).T, dtype=np.float32)
    vals *= gain
    return vals, x


def hat_saturated(x: np.ndarray, hat: HatProjection, sat: float) -> np.ndarray:
    """``(a, n) bool``: some pixel of the vertex's projection is clipped (``x (a, P) >= sat``)."""
    s = (x >= sat).astype(np.float32)
    return np.asarray((hat.H @ s.T).T) > 0
