"""The local term's filter kernels as stored in a model (paper §7, after Lensch et al. 2003).

Every texel of the atlas carries the parameters of the fall-off fitted in §7.1,

    m(d) = c1 * exp(alpha1 * d) + c2 * exp(alpha2 * d)        (d: 3D distance in mm)

with ``alpha1`` (the far, slow part) and ``alpha2`` (the near, fast part) shared by the colour
channels and ``c1, c2`` per channel. ``m(d)`` estimates ``R_d(x_t, x)`` (mm^-2) for light entering
at the texel's surface point ``x_t`` and leaving at distance ``d``. The §7.1 multiplicative correction
texture ``C`` is stored beside, one value per texel and channel: the measurement at texel ``u`` is
``m(d) / C(u)``, so the kernel of texel ``t`` at offset ``o`` is ``K_t[o] = m_t(|x_{t+o} - x_t|) / C(t+o)``
(the paper: "evaluate m(d) for their respective center location and divide the result values by C").

This module is the contract between the fit (:mod:`disco_core.process.local_fit`), the estimation
pass, the bundle and the renderer: the parameter layout, the flags and :func:`falloff`.

Layout of ``kernel_params (S, S, 8) float32``::

    [alpha1, alpha2, c1_R, c1_G, c1_B, c2_R, c2_G, c2_B]      alpha in mm^-1 (<= 0), c in mm^-2 (>= 0)
"""
from __future__ import annotations

import numpy as np

#: number of parameters per texel
N_PARAMS = 8
ALPHA1, ALPHA2 = 0, 1
C1 = slice(2, 5)
C2 = slice(5, 8)

# kernel_flags (S, S) uint8 bit mask: why a kernel is what it is
FLAG_MEASURED = 1  # fitted from at least one laser spot
FLAG_FEW_POINTS = 2  # too few samples for the two-exponential fit: one exponential (c2 = 0)
FLAG_ALPHA_MERGED = 4  # alpha1 ~ alpha2: merged into one exponential
FLAG_NO_FAR_SIGNAL = 8  # the far part had no signal above noise: alpha1 from the prior / neighbours
FLAG_INTERPOLATED = 16  # filled by the atlas filtering of §7.2 (no spot of its own)
FLAG_UNSEEN = 32  # the texel's surface was never seen: the kernel is a default
FLAG_C_CLAMPED = 64  # the correction C hit its clamp (fit near zero or data near zero)
FLAG_NAMES = {FLAG_MEASURED: "measured", FLAG_FEW_POINTS: "few_points", FLAG_ALPHA_MERGED: "alpha_merged",
              FLAG_NO_FAR_SIGNAL: "no_far_signal", FLAG_INTERPOLATED: "interpolated", FLAG_UNSEEN: "unseen",
              FLAG_C_CLAMPED: "c_clamped"}

#: the correction C is clamped to [1 / C_CLAMP, C_CLAMP]
C_CLAMP = 8.0


def falloff(d, params) -> np.ndarray:
    """Evaluate ``m(d)``: ``d (...)`` mm and ``params (..., 8)`` (broadcast) -> ``(..., 3)`` mm^-2.

    Never NaN or Inf: exponents are clipped to <= 0 and non-finite parameters give 0.
    """
    d = np.asarray(d, dtype=np.float64)
    p = np.asarray(params, dtype=np.float64)
    p = np.where(np.isfinite(p), p, 0.0)
    a1 = np.minimum(p[..., ALPHA1], 0.0)
    a2 = np.minimum(p[..., ALPHA2], 0.0)
    e1 = np.exp(np.maximum(a1 * d, -700.0))[..., None]
    e2 = np.exp(np.maximum(a2 * d, -700.0))[..., None]
    return np.maximum(p[..., C1], 0.0) * e1 + np.maximum(p[..., C2], 0.0) * e2


__all__ = ["N_PARAMS", "ALPHA1", "ALPHA2", "C1", "C2", "falloff", "C_CLAMP", "FLAG_NAMES",
           "FLAG_MEASURED", "FLAG_FEW_POINTS", "FLAG_ALPHA_MERGED", "FLAG_NO_FAR_SIGNAL", "FLAG_INTERPOLATED",
           "FLAG_UNSEEN", "FLAG_C_CLAMPED"]
