"""The dtype policy (DESIGN.md, "Numbers"): float32 for images and models, float64 for fits and sums.

One helper decides the dtype at each public entry point (scikit-image's ``_supported_float_type``).
"""
from __future__ import annotations

import numpy as np

from .errors import InputError

IMAGE_DTYPE = np.float32
MODEL_DTYPE = np.float32
FIT_DTYPE = np.float64
#: float16 storage (a float16 F, the compact F's arrays) scales each array so its peak sits here: a quarter of
#: the half range (65504), so sums of a few stored values cannot overflow
F16_PEAK = 65504.0 / 4


def as_float_array(x, dtype=FIT_DTYPE, shape: tuple | None = None, name: str = "array") -> np.ndarray:
    """Coerce ``x`` to a float array of ``dtype``; check ``shape`` (``None`` entries are free).

    Raises ``InputError`` naming the received and expected shape, or non-finite values.
    """
    a = np.asarray(x, dtype=dtype)
    if shape is not None:
        if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
            exp = "(" + ", ".join("n" if s is None else str(s) for s in shape) + ")"
            raise InputError(f"{name} has shape {a.shape}, expected {exp}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name} contains NaN or Inf values", fix="mask invalid data instead of storing it")
    return a


def finite_or_zero(a: np.ndarray) -> np.ndarray:
    """Replace NaN/Inf by 0 in place-free fashion; used at public exits as a last guard."""
    return np.where(np.isfinite(a), a, 0).astype(a.dtype, copy=False)
