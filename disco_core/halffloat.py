"""float16 -> float32 at memory speed (EXR frames are half floats, paper §4.1's HDR frames).

numpy converts float16 elementwise in software (~2.2 ms for one 768x496 frame here, more than decoding
it); the compiled loop uses the CPU's conversion instruction (``fpext half``, :mod:`.numba_support`) and
checks finiteness in the same pass (~0.1 ms). Without numba numpy's conversion is used.
"""
from __future__ import annotations

import numpy as np

from .numba_support import HAVE_NUMBA, njit, to_float32


@njit(nogil=True, cache=True)
def _convert(bits, out):  # pragma: no cover - compiled (tested against numpy's conversion)
    bad = 0
    for i in range(bits.size):
        b = bits[i]
        bad |= (b & 0x7C00) == 0x7C00  # exponent all ones: Inf or NaN
        out[i] = to_float32(b)
    return bad == 0


def half_to_float32(a: np.ndarray, out: np.ndarray | None = None) -> tuple[np.ndarray, bool]:
    """``(float32 copy of the float16 array a, whether every value is finite)``; ``out``: a C-contiguous
    float32 array of ``a``'s shape to write into."""
    a = np.asarray(a)
    if a.dtype != np.float16:
        raise TypeError(f"half_to_float32 takes float16, got {a.dtype}")
    if out is not None and not (out.dtype == np.float32 and out.shape == a.shape and out.flags.c_contiguous):
        raise ValueError(f"out must be a C-contiguous float32 array of shape {a.shape}")
    if not HAVE_NUMBA:
        if out is None:
            out = a.astype(np.float32)
        else:
            np.copyto(out, a)
        return out, bool(np.isfinite(out).all())
    bits = np.ascontiguousarray(a).view(np.uint16).reshape(-1)
    if out is None:
        out = np.empty(a.shape, np.float32)
    ok = _convert(bits, out.reshape(-1))
    return out, bool(ok)


__all__ = ["half_to_float32"]
