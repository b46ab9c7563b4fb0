"""Laser spot detection in a batch of frames (paper §5: "We first decide whether the image tuple is
valid, i.e., whether the laser spot is visible"; §6.1: the position of the incident light).

Per frame, vectorised over the whole batch:

1. the integer peak = argmax of the frame, or of a window around the expected spot when the caller
   knows it (the resampler passes the calibrated projector's prediction: a spot farther away would
   fail its hit check anyway, and reading 1/30 of the pixels is what keeps spot detection cheap);
2. visibility: the peak must exceed ``threshold`` times its *local robust background*, the median
   of the pixels on the square ring at Chebyshev distance ``ring_px`` around the peak (and an
   absolute ``min_peak``), and lie at least one pixel inside the frame. A laser spot seen directly
   is a sharp peak (the beam plus the 1/r^3 near field of the dipole); light that reaches the camera
   only through the object (spot hidden behind a part) is blurred over the part's thickness and
   fails the test. The paper gives no criterion; this one is scale-free (works across 120 dB).
   Geometry decides the rest: the resampler also checks the back-projected peak against the
   projector's predicted hit (:mod:`.resample`).
3. the sub-pixel peak: least-squares fit of a 2D quadratic to the *logarithm* of the 3x3
   neighbourhood, i.e. a 2D Gaussian fit (exact for a point-sampled Gaussian of any orientation and
   elongation — the spot is elliptical at oblique incidence). Where a neighbour is not positive or
   the fitted surface has no maximum, the intensity centroid of the 3x3 neighbourhood is used.
   The offset from the integer peak is clipped to one pixel.

Pixel convention: ``(u, v)`` = (column, row) with pixel centres at integers (``geometry.frames``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..constants import SPOT_RING_PX, SPOT_THRESHOLD
from ..errors import FrameError

# 3x3 neighbourhood offsets (row-major) and the pseudo-inverse of the quadratic design matrix
_DY, _DX = np.mgrid[-1:2, -1:2]
_DX, _DY = _DX.ravel().astype(np.float64), _DY.ravel().astype(np.float64)
_DESIGN = np.column_stack([np.ones(9), _DX, _DY, _DX * _DX, _DX * _DY, _DY * _DY])  # (9, 6)
_PINV = np.linalg.pinv(_DESIGN)  # (6, 9)


def _ring_offsets(r: int) -> tuple[np.ndarray, np.ndarray]:
    """Row and column offsets of the square ring at Chebyshev distance ``r`` (8r pixels)."""
    dy, dx = np.mgrid[-r:r + 1, -r:r + 1]
    on = np.maximum(np.abs(dy), np.abs(dx)) == r
    return dy[on].astype(np.int64), dx[on].astype(np.int64)


@dataclass
class SpotBatch:
    """Spots of ``b`` frames."""

    visible: np.ndarray  # (b,) bool
    peak_px: np.ndarray  # (b, 2) int64 integer peak (column, row)
    peak_uv: np.ndarray  # (b, 2) float64 sub-pixel peak (column, row)
    peak_value: np.ndarray  # (b,) float32 frame value at the integer peak
    background: np.ndarray  # (b,) float32 median of the ring around the peak
    contrast: np.ndarray  # (b,) float64 peak / max(background, floor); 0 for non-positive peaks
    fitted: np.ndarray  # (b,) bool the Gaussian fit was used (else the centroid)

    def __len__(self) -> int:
        return int(self.visible.size)


def subpixel_peaks(frames: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel maxima near integer peaks ``(rows, cols) (b,)`` of ``frames (b, H, W)``.

    Returns ``(uv (b, 2) float64, fitted (b,) bool)`` (see the module docstring for the method).
    """
    b, H, W = frames.shape
    ar = np.arange(b)[:, None]
    rr = np.clip(rows[:, None] + _DY.astype(np.int64)[None, :], 0, H - 1)
    cc = np.clip(cols[:, None] + _DX.astype(np.int64)[None, :], 0, W - 1)
    nb = frames[ar, rr, cc].astype(np.float64)  # (b, 9)
    positive = np.all(nb > 0, axis=1)
    lg = np.log(np.where(nb > 0, nb, 1.0))
    a = lg @ _PINV.T  # (b, 6): c0, cx, cy, cxx, cxy, cyy
    hxx, hxy, hyy = 2 * a[:, 3], a[:, 4], 2 * a[:, 5]
    det = hxx * hyy - hxy * hxy
    fitted = positive & (hxx < 0) & (det > 1e-12 * np.maximum(hxx * hxx, 1e-300))
    safe = np.where(fitted, det, 1.0)
    dx = np.where(fitted, (-hyy * a[:, 1] + hxy * a[:, 2]) / safe, 0.0)
    dy = np.where(fitted, (hxy * a[:, 1] - hxx * a[:, 2]) / safe, 0.0)
    # centroid fallback
    w = np.maximum(nb, 0.0)
    ws = w.sum(axis=1)
    cdx = np.where(ws > 0, (w * _DX).sum(axis=1) / np.where(ws > 0, ws, 1.0), 0.0)
    cdy = np.where(ws > 0, (w * _DY).sum(axis=1) / np.where(ws > 0, ws, 1.0), 0.0)
    dx = np.clip(np.where(fitted, dx, cdx), -1.0, 1.0)
    dy = np.clip(np.where(fitted, dy, cdy), -1.0, 1.0)
    return np.column_stack([cols + dx, rows + dy]), fitted


def _window_argmax(f: np.ndarray, centers: np.ndarray, radius: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Argmax of each frame inside a square window of ``radius`` around ``centers (b, 2)`` (column, row).

    Returns ``(rows, cols, on_edge)``; ``on_edge``: the maximum lies on the window's border (the
    frame's peak is elsewhere). Reads ``(2 radius + 1)^2`` pixels per frame instead of all of them.
    """
    b, H, W = f.shape
    r = int(radius)
    c = np.rint(np.asarray(centers, float)).astype(np.int64)
    cu = np.clip(c[:, 0], 0, W - 1)
    cv = np.clip(c[:, 1], 0, H - 1)
    off = np.arange(-r, r + 1)
    rr = np.clip(cv[:, None] + off[None, :], 0, H - 1)  # (b, w)
    cc = np.clip(cu[:, None] + off[None, :], 0, W - 1)
    lin = (rr[:, :, None] * W + cc[:, None, :]).reshape(b, -1)  # (b, w*w)
    win = np.take_along_axis(f.reshape(b, H * W), lin, axis=1)
    k = np.argmax(win, axis=1)
    i, j = k // off.size, k % off.size
    rows, cols = rr[np.arange(b), i], cc[np.arange(b), j]
    on_edge = ((i == 0) & (rows > 0)) | ((i == off.size - 1) & (rows < H - 1)) | \
              ((j == 0) & (cols > 0)) | ((j == off.size - 1) & (cols < W - 1))
    return rows, cols, on_edge


def detect_spots(frames, threshold: float = SPOT_THRESHOLD, ring_px: int = SPOT_RING_PX,
                 min_peak: float = 0.0, noise_floor: float = 0.0, centers=None, radius: int = 0) -> SpotBatch:
    """Detect the laser spot in each of ``frames (b, H, W) float32`` (frame units).

    ``threshold``: peak / local background needed for a visible spot; ``ring_px``: ring radius in
    pixels; ``min_peak``: absolute minimum peak value; ``noise_floor``: the background is never taken
    below this (frame units; guards the ratio where the ring lies on the black background).
    ``centers (b, 2)``, ``radius``: search only a window around the expected spot (the projector's
    prediction); rows of ``centers`` holding NaN are searched in the whole frame. A peak on the window's
    border is not a visible spot.
    """
    f = np.asarray(frames)
    if f.ndim == 2:
        f = f[None]
    if f.ndim != 3:
        raise FrameError(f"frames have shape {f.shape}, expected (b, H, W)")
    if f.dtype != np.float32:
        f = f.astype(np.float32)
    b, H, W = f.shape
    if b == 0:
        z = np.zeros(0)
        return SpotBatch(z.astype(bool), np.zeros((0, 2), np.int64), np.zeros((0, 2)), z.astype(np.float32),
                         z.astype(np.float32), z, z.astype(bool))
    flat = f.reshape(b, H * W)
    ar = np.arange(b)
    on_edge = np.zeros(b, bool)
    full = np.ones(b, bool)
    rows = np.zeros(b, np.int64)
    cols = np.zeros(b, np.int64)
    if centers is not None and int(radius) > 0:
        centers = np.asarray(centers, float).reshape(b, 2)
        w = np.all(np.isfinite(centers), axis=1)
        full = ~w
        if w.any():  # all rows at once (no copy of the frames); the NaN rows are redone below
            rw, cw, ew = _window_argmax(f, np.where(w[:, None], centers, 0.0), int(radius))
            rows[w], cols[w], on_edge[w] = rw[w], cw[w], ew[w]
    if full.any():
        am = np.argmax(flat[full], axis=1)
        rows[full], cols[full] = am // W, am % W
    peak = f[ar, rows, cols]
    if not np.all(np.isfinite(peak)):
        raise FrameError("frames hold NaN or Inf values", fix="re-read the frames; read_frame rejects them")
    uv, fitted = subpixel_peaks(f, rows, cols)
    r = max(int(ring_px), 1)
    dy, dx = _ring_offsets(r)
    rr = np.clip(rows[:, None] + dy[None, :], 0, H - 1)
    cc = np.clip(cols[:, None] + dx[None, :], 0, W - 1)
    bg = np.median(f[ar[:, None], rr, cc], axis=1)
    floor = max(float(noise_floor), 1e-30)
    contrast = np.where(peak > 0, peak.astype(np.float64) / np.maximum(bg.astype(np.float64), floor), 0.0)
    inside = (rows >= 1) & (rows <= H - 2) & (cols >= 1) & (cols <= W - 2)
    visible = inside & ~on_edge & (peak > min_peak) & (contrast > threshold)
    return SpotBatch(visible, np.column_stack([cols, rows]).astype(np.int64), uv, peak.astype(np.float32),
                     bg.astype(np.float32), contrast, fitted)
