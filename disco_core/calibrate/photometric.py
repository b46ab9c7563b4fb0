"""Photometric calibration: white balance of the three lasers (paper §4.4: "we sequentially illuminate a
white, scattering calibration target with the three lasers and sum up the contribution of all image
pixels"), and the integrated signal of a laser spot that white balance and drift monitoring share.

The white balance ``wb`` is what ``capture.dataset.Manifest.white_balance`` means: channel values are
multiplied by it after dividing by the laser power, so with ``S_c`` the summed target image of laser
``c`` (background removed) and ``P_c`` its nominal power, ``wb_c = (S_g / P_g) / (S_c / P_c)`` (green is
the reference, as the camera's luminance is closest to it); a spectrally flat target then comes out
grey. Departure: the sum is taken over a window around the spot minus the median of a ring around the
window (the paper sums all pixels; a dark frame's offset times all pixels would otherwise dominate).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..constants import CHANNELS, WB_WINDOW_PX
from ..errors import InputError
from .common import CalibrationError


def spot_window(image: np.ndarray, radius: int | None = None) -> tuple[tuple[int, int], int]:
    """Centre ``(row, col)`` and half-size (pixels) of the window holding a laser spot's image: the
    brightest pixel of the 3x3-smoothed image; the radius reaches where the smoothed image falls below
    0.1 % of its peak (at least ``WB_WINDOW_PX``) unless given."""
    from scipy import ndimage

    f = np.nan_to_num(np.asarray(image, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    if f.ndim != 2:
        raise InputError(f"image has shape {f.shape}", "spot_window", "give one (H, W) frame")
    s = ndimage.uniform_filter(f, 3, mode="constant")
    r0, c0 = np.unravel_index(int(np.argmax(s)), s.shape)
    if radius is None:
        above = np.argwhere(s > 1e-3 * s[r0, c0])
        radius = max(WB_WINDOW_PX, int(np.abs(above - [r0, c0]).max()) + 2 if len(above) else WB_WINDOW_PX)
    return (int(r0), int(c0)), int(radius)


def integrated_signal(image: np.ndarray, centre: tuple[int, int], radius: int) -> float:
    """Sum of ``image (H, W)`` over the square window ``centre +- radius`` minus the median of the
    two-pixel ring around it times the window's pixel count (frame units x pixels)."""
    f = np.nan_to_num(np.asarray(image, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    H, W = f.shape
    r0, c0 = centre
    a0, a1, b0, b1 = max(0, r0 - radius), min(H, r0 + radius + 1), max(0, c0 - radius), min(W, c0 + radius + 1)
    win = f[a0:a1, b0:b1]
    o0, o1, p0, p1 = max(0, a0 - 2), min(H, a1 + 2), max(0, b0 - 2), min(W, b1 + 2)
    outer = f[o0:o1, p0:p1].copy()
    ring = np.ones(outer.shape, bool)
    ring[a0 - o0:a1 - o0, b0 - p0:b1 - p0] = False
    bg = float(np.median(outer[ring])) if ring.any() else 0.0
    return float(win.sum() - bg * win.size)


@dataclass(frozen=True)
class WhiteBalance:
    """``white_balance (3,)`` (g = 1), the summed spot signals ``sums (3,)`` and the powers used."""

    white_balance: np.ndarray
    sums: np.ndarray
    power_mw: np.ndarray

    def to_dict(self) -> dict:
        return {"white_balance": [float(v) for v in self.white_balance], "sums": [float(v) for v in self.sums],
                "power_mw": [float(v) for v in self.power_mw], "channels": list(CHANNELS)}


def white_balance(images, power_mw, names=None) -> WhiteBalance:
    """White balance from one image per laser (r, g, b) of a white scattering target (§4.4).

    ``images``: three ``(H, W)`` frames (or ``(H, W, C)``, averaged) in r, g, b order, ``power_mw (3,)`` the
    lasers' nominal powers. The window is found on the sum of the three (one window for all). Raises
    ``CalibrationError`` when a laser's spot is not brighter than the background.
    """
    imgs = [np.asarray(im, np.float64) for im in images]
    imgs = [im.mean(axis=2) if im.ndim == 3 else im for im in imgs]
    names = list(names) if names is not None else [f"laser {c}" for c in CHANNELS]
    if len(imgs) != 3:
        raise InputError(f"{len(imgs)} images", "white_balance", "give one image per laser: r, g, b")
    if any(im.shape != imgs[0].shape or im.ndim != 2 for im in imgs):
        raise InputError("the three images differ in size", "white_balance", "use images of one camera")
    p = np.asarray(power_mw, float).reshape(-1)
    if p.shape != (3,) or not np.all(p > 0):
        raise InputError(f"laser powers {p.tolist()}", "white_balance", "give three positive powers (mW)")
    centre, radius = spot_window(sum(im / max(float(im.max()), 1e-30) for im in imgs))
    sums = np.array([integrated_signal(im, centre, radius) for im in imgs])
    bad = [n for n, s in zip(names, sums) if not s > 0]
    if bad:
        raise CalibrationError(f"no laser signal above the background in {bad}", "white_balance",
                               "check that each laser was on and the target in view")
    per_mw = sums / p
    return WhiteBalance(per_mw[1] / per_mw, sums, p)


def load_frame(path: str | Path) -> np.ndarray:
    """A target image as ``(H, W) float64``: EXR (first of Y, or the mean of R, G, B) or PNG/TIFF (linear
    16-bit or 8-bit values as they are)."""
    p = Path(path)
    if not p.is_file():
        raise InputError("image not found", str(p))
    if p.suffix.lower() == ".exr":
        from ..capture.exr import read_exr

        ch = read_exr(p)
        if "Y" in ch:
            return np.asarray(ch["Y"], np.float64)
        if {"R", "G", "B"} <= set(ch):
            return np.mean([ch[c] for c in ("R", "G", "B")], axis=0).astype(np.float64)
        return np.asarray(next(iter(ch.values())), np.float64)
    import cv2

    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError("cannot decode the image", str(p), "give EXR, PNG or TIFF files")
    img = np.asarray(img, np.float64)
    return img.mean(axis=2) if img.ndim == 3 else img
