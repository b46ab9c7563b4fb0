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
"""
from __future__ import annotations

import numpy as np

from ..constants import CLIPPED_ZERO_FRACTION, LOG_INTERP_SNR
from .precompute import ViewPrecompute

_INV_LN2 = np.float32(1.0 / np.log(2.0))


def colour_context(pre: ViewPrecompute, ci: int, vpr: float, wb, power, noise_floor) -> dict:
    """Per (view, colour) factors of Eq. 1's inversion, value -> conf_v * R_d * F_t,i * P_c (the spot's
    factors follow per frame): ``gain (n,)`` = pi / value_per_radiance * white_balance_c * conf_view,
    the stencil weights ``w4 = (w (4, n), w / F_t,o (4, n), sum_j w_j ln(1 / F_t,o,j) (n,))`` and
    ``noise_row (n,) float64`` = ``gain * sum_j w_j / F_t,o,j``: a pixel noise of 1 (frame units) as a
    sample's sigma in R_d units, times conf_view, before the spot's ``F_t,i * P_c``."""
    gain = (np.pi / vpr * wb[ci]) * pre.conf[pre.idx]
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
