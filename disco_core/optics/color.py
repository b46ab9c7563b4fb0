"""Colour spaces for filtering F (paper §6.2): linear RGB <-> luminance + chromaticity.

The paper filters in CIE YU*V*: luminance Y kept linear (we filter log Y, §6.2's log space) and
chrominance in a near-uniform space. We use CIE 1976 UCS chromaticity (u', v') as the chrominance
pair: U*, V* of CIE 1964 are 13 W*(u - u0) and so scale with lightness, which would mix the
luminance fall-off back into the chrominance; u', v' do not. RGB primaries: linear Rec. 709 / sRGB,
D65 (the lasers are white-balanced into this space).

Arrays: ``rgb (..., 3)``; ``yuv (..., 3)`` = (Y, u', v').
"""
from __future__ import annotations

import numpy as np

RGB_TO_XYZ = np.array([
    [0.4124564, 0.3575761, 0.1804375],
    [0.2126729, 0.7151522, 0.0721750],
    [0.0193339, 0.1191920, 0.9503041],
])
XYZ_TO_RGB = np.linalg.inv(RGB_TO_XYZ)
#: chromaticity of RGB = (1, 1, 1) (D65 white)
WHITE_UV = (0.19783982482140777, 0.46833630293240974)


def rgb_to_yuv(rgb) -> np.ndarray:
    """Linear RGB (..., 3) -> (Y, u', v'). Non-positive colours get the white point chromaticity."""
    xyz = np.asarray(rgb, dtype=np.float64) @ RGB_TO_XYZ.T
    X, Y, Z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    den = X + 15.0 * Y + 3.0 * Z
    ok = den > 1e-300
    safe = np.where(ok, den, 1.0)
    u = np.where(ok, 4.0 * X / safe, WHITE_UV[0])
    v = np.where(ok, 9.0 * Y / safe, WHITE_UV[1])
    return np.stack([Y, u, v], axis=-1)


def yuv_to_rgb(yuv) -> np.ndarray:
    """(Y, u', v') -> linear RGB (..., 3)."""
    yuv = np.asarray(yuv, dtype=np.float64)
    Y, u, v = yuv[..., 0], yuv[..., 1], np.maximum(yuv[..., 2], 1e-12)
    X = Y * 9.0 * u / (4.0 * v)
    Z = Y * (12.0 - 3.0 * u - 20.0 * v) / (4.0 * v)
    return np.stack([X, Y, Z], axis=-1) @ XYZ_TO_RGB.T
