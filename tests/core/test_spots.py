"""Spot detection (paper §5, §6.1): visibility and the sub-pixel peak against known spot positions."""
from __future__ import annotations

import numpy as np
import pytest

from disco_core.errors import FrameError
from disco_core.process.spots import detect_spots

H, W = 48, 64


def _grid():
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    return u, v


def _gaussian(u0, v0, sx, sy, theta, peak=1.0):
    """Point-sampled anisotropic Gaussian spot centred at (u0, v0) (pixel centres at integers)."""
    u, v = _grid()
    c, s = np.cos(theta), np.sin(theta)
    du, dv = u - u0, v - v0
    a = (c * du + s * dv) / sx
    b = (-s * du + c * dv) / sy
    return peak * np.exp(-0.5 * (a * a + b * b))


def _dipole_like(u0, v0, z=1.2, peak=1.0):
    """The near field of a dipole, ~ z / (r^2 + z^2)^(3/2): not a Gaussian, heavy tails."""
    u, v = _grid()
    r2 = (u - u0) ** 2 + (v - v0) ** 2
    return peak * (z * z) ** 1.5 / (r2 + z * z) ** 1.5


def test_subpixel_gaussian_exact_for_any_orientation():
    rng = np.random.default_rng(1)
    n = 40
    true = np.column_stack([rng.uniform(10, W - 10, n), rng.uniform(10, H - 10, n)])
    frames = np.stack([_gaussian(u, v, rng.uniform(0.8, 2.5), rng.uniform(0.8, 2.5), rng.uniform(0, np.pi))
                       for u, v in true]).astype(np.float32)
    sb = detect_spots(frames, threshold=1.0)  # broad spots (sigma 2.5 px) have little ring contrast
    assert sb.visible.all()
    err = np.linalg.norm(sb.peak_uv - true, axis=1)
    assert err.max() < 0.02, err.max()
    assert sb.fitted.all()
    # the integer peak is the pixel nearest to the true centre for these round-ish spots
    assert np.all(np.abs(sb.peak_px - np.rint(true)) <= 1)


def test_subpixel_non_gaussian_spot_within_a_fifth_of_a_pixel():
    rng = np.random.default_rng(2)
    true = np.column_stack([rng.uniform(8, W - 8, 30), rng.uniform(8, H - 8, 30)])
    frames = np.stack([_dipole_like(u, v) + 1e-3 for u, v in true]).astype(np.float32)
    sb = detect_spots(frames)
    assert sb.visible.all()
    assert np.linalg.norm(sb.peak_uv - true, axis=1).max() < 0.2


def test_visibility_and_scale_free_over_120_db():
    """A sharp spot is visible at any exposure; a blurred glow (light seen through the object) is not;
    an empty frame and a spot on the border are not."""
    sharp = _gaussian(30.3, 20.7, 1.2, 1.0, 0.3) + 0.002 * _gaussian(30, 20, 12, 12, 0)
    glow = _gaussian(30.3, 20.7, 8.0, 6.0, 0.0) + 0.01
    border = _gaussian(0.2, 20.0, 1.0, 1.0, 0.0)
    empty = np.zeros((H, W))
    for scale in (1e-6, 1.0, 1e3):
        sb = detect_spots((np.stack([sharp, glow, border, empty]) * scale).astype(np.float32))
        assert sb.visible.tolist() == [True, False, False, False]
        assert np.all(np.isfinite(sb.contrast)) and np.all(np.isfinite(sb.peak_uv))
        assert abs(sb.peak_uv[0, 0] - 30.3) < 0.05 and abs(sb.peak_uv[0, 1] - 20.7) < 0.05
        assert sb.contrast[3] == 0.0


def test_noisy_frames_with_negative_pixels_fall_back_safely():
    rng = np.random.default_rng(3)
    f = _gaussian(22.6, 17.2, 1.3, 1.3, 0.0) + rng.normal(0, 0.02, (H, W))
    f[17, 21] = -0.5  # a negative neighbour: the log fit is impossible, the centroid is used
    sb = detect_spots(f.astype(np.float32)[None])
    assert np.all(np.isfinite(sb.peak_uv))
    assert np.linalg.norm(sb.peak_uv[0] - [22.6, 17.2]) < 1.0


def test_bad_input_raises():
    f = np.zeros((2, H, W), np.float32)
    f[1, 3, 3] = np.nan
    with pytest.raises(FrameError):
        detect_spots(f)
    with pytest.raises(FrameError):
        detect_spots(np.full((2, H, W), np.inf, np.float32))
    with pytest.raises(FrameError):
        detect_spots(np.zeros((2, 3, H, W), np.float32))
    assert len(detect_spots(np.zeros((0, H, W), np.float32))) == 0


def test_window_search_around_the_expected_spot():
    """With the projector's prediction the search is local: a brighter spot elsewhere is ignored, a spot
    outside the window (its peak on the window's border) is not visible, NaN centres search everywhere."""
    spot = _gaussian(40.4, 20.2, 1.1, 1.1, 0.0)
    other = 3.0 * _gaussian(10.0, 30.0, 1.1, 1.1, 0.0)
    frames = np.stack([spot + other, spot + other, spot + other]).astype(np.float32)
    centers = np.array([[41.0, 21.0], [20.0, 20.0], [np.nan, np.nan]])
    sb = detect_spots(frames, centers=centers, radius=6)
    assert sb.visible.tolist() == [True, False, True]
    assert np.linalg.norm(sb.peak_uv[0] - [40.4, 20.2]) < 0.05
    assert np.linalg.norm(sb.peak_uv[2] - [10.0, 30.0]) < 0.05  # whole frame: the brighter one
