"""numba for the compiled kernels, optional at import time: each has a numpy reference path that runs without it.

Used by the Monte Carlo truth's walk (``simulate/montecarlo``; :func:`available` gates it, and the walk runs the
numpy path and says so in its statistics) and by ``F Phi`` at the memory limit (``render/fphi.py``, which falls
back to BLAS on blocks; the Blender extension ships no numba). ``njit`` compiles with numba when it is importable
(``cache=True`` keeps the machine code next to the source, so a process pays the compile once per
installation), else returns the plain Python function, only reached through the gated paths. """
from __future__ import annotations

try:  # pragma: no cover - exercised in environments without numba
    import numba as _numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    _numba = None
    HAVE_NUMBA = False


def njit(*args, **kwargs):
    """``numba.njit`` (error_model="numpy": a division by zero gives inf/NaN as numpy does, no exception
    checks in the loops) or the identity decorator without numba."""
    if HAVE_NUMBA:
        kwargs.setdefault("error_model", "numpy")
        return _numba.njit(*args, **kwargs)
    if len(args) == 1 and callable(args[0]) and not kwargs:
        return args[0]
    return lambda f: f


if HAVE_NUMBA:
    from llvmlite import ir as _ir
    from numba import types as _types
    from numba.extending import intrinsic as _intrinsic

    @_intrinsic
    def to_float32(typingctx, x):
        """float32 of a float32 (itself) or of a float16's bits held as uint16 (``fpext half``: F16C's
        ``vcvtph2ps`` on x86-64; exact, subnormals included)."""
        if x == _types.uint16:
            def codegen(context, builder, signature, args):
                return builder.fpext(builder.bitcast(args[0], _ir.HalfType()), _ir.FloatType())
        elif x == _types.float32:
            def codegen(context, builder, signature, args):
                return args[0]
        else:
            return None
        return _types.float32(x), codegen
else:  # pragma: no cover - only reached through gated paths
    import numpy as _np

    def to_float32(x):
        return _np.float32(x)


def available() -> str | None:
    """None when the compiled kernel can run here, else why not."""
    if not HAVE_NUMBA:
        return "numba is not installed"
    return None


def threads() -> int:
    """Threads the compiled kernel runs on: ``NUMBA_NUM_THREADS`` (numba's default: every core)."""
    return int(_numba.config.NUMBA_NUM_THREADS) if HAVE_NUMBA else 1


__all__ = ["njit", "HAVE_NUMBA", "available", "threads", "to_float32"]
