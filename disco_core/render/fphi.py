"""Radiosity ``B = F Phi`` at the memory limit (paper §8: the global term of a relit frame).

``F (N, N, 3)`` is read once per frame, so a frame costs at least F's bytes over the machine's read
bandwidth; everything else (the flux, the result) is ``O(N)``. :func:`fphi` reaches that limit:

- a compiled kernel (numba, threads over blocks of 4 rows) reads each row of F as it is stored — the
  channels interleaved, ``F[r].reshape(3 N)`` — against the flux laid out the same way, with 24 running
  sums per row (8 SIMD lanes x 3 channels) folded into the 3 channels at the end. Four rows share each
  load of the flux (it lives in L2 for N of a few thousand), and with several lights the four rows are
  re-read from cache, not from memory, so memory traffic stays one pass over F for any number of lights;
- float16 F is converted in registers (``fpext half -> float``: F16C's ``vcvtph2ps`` on x86-64, exact,
  subnormals included), so the half-size store is read at half the time instead of being copied out;
- sums are float32 (each of the 24 lanes adds ``N / 8`` products), relative to the float64 reference
  ~1e-6 (tested); the result is float64 times ``F_scale``.

Without numba, with a non-contiguous F, another dtype or more than :data:`MAX_KERNEL_LIGHTS` lights (then
the work is compute-bound and BLAS is the better tool), :func:`fphi_blocks` converts blocks of rows to
float32 and multiplies them per channel with BLAS — the reference path, ~6x (float32) and ~100x (float16:
numpy converts half floats at ~1 GB/s) the memory limit on two cores (``disco bench relight`` prints both).

:func:`read_bandwidth` measures the machine's streaming read bandwidth with the same kind of kernel (a
threaded sum over a buffer far larger than the caches), so the bench states F Phi's time against bytes
read over measured bandwidth. Kernel launches are serialised by a lock (numba's default thread pool must
not be entered from two Python threads at once), which also makes :func:`fphi` safe to call from threads.
"""
from __future__ import annotations

import threading
import time

import numpy as np

from ..dtypes import finite_or_zero
from ..errors import InputError
from ..numba_support import HAVE_NUMBA, njit, to_float32 as _to_float32

#: rows of F converted at a time on the BLAS path (a float32 block of 256 x N x 3 is 9 MB for N = 3000)
ROW_BLOCK = 256
#: the compiled kernel handles up to this many lights (beyond, the product is compute-bound: BLAS)
MAX_KERNEL_LIGHTS = 8
#: F dtypes the compiled kernel reads directly
KERNEL_DTYPES = (np.dtype(np.float32), np.dtype(np.float16))
#: one threaded kernel at a time: numba's default thread pool (workqueue) aborts the process on concurrent
#: launches from two Python threads (a live relight beside a render); the kernel uses every core anyway
_KERNEL_LOCK = threading.Lock()

if HAVE_NUMBA:
    from numba import prange
else:  # pragma: no cover - without numba the kernel is never called
    prange = range


@njit(parallel=True, fastmath=True, cache=True)
def _fphi_kernel(F, phi, out):  # pragma: no cover - compiled (its result is tested against fphi_blocks)
    """``out[l, r, c] = sum_k F[r, 3 k + c] phi[l, 3 k + c]``. ``F (N, 3N)`` float32 or uint16 (float16
    bits), ``phi (L, 3N)`` float32, ``out (L, N, 3)`` float32."""
    N = F.shape[0]
    M = F.shape[1]
    L = phi.shape[0]
    n24 = M // 24
    for b in prange((N + 3) // 4):
        r0 = 4 * b
        # the last block repeats row N-1 where it runs past the end (recomputed, written once)
        r1 = min(r0 + 1, N - 1)
        r2 = min(r0 + 2, N - 1)
        r3 = min(r0 + 3, N - 1)
        for l in range(L):
            a0 = np.zeros(24, np.float32)
            a1 = np.zeros(24, np.float32)
            a2 = np.zeros(24, np.float32)
            a3 = np.zeros(24, np.float32)
            for j in range(n24):
                for i in range(24):
                    k = 24 * j + i
                    p = phi[l, k]
                    a0[i] += _to_float32(F[r0, k]) * p
                    a1[i] += _to_float32(F[r1, k]) * p
                    a2[i] += _to_float32(F[r2, k]) * p
                    a3[i] += _to_float32(F[r3, k]) * p
            for q in range(4):
                r = r0 + q
                if r >= N:
                    break
                a = a0 if q == 0 else (a1 if q == 1 else (a2 if q == 2 else a3))
                s = np.zeros(3, np.float32)
                for i in range(24):
                    s[i % 3] += a[i]
                for k in range(24 * n24, M):
                    s[k % 3] += _to_float32(F[r, k]) * phi[l, k]
                out[l, r, 0] = s[0]
                out[l, r, 1] = s[1]
                out[l, r, 2] = s[2]


#: row length (float32 values) of the buffer :func:`read_bandwidth` sums
_BW_ROW = 8192


@njit(parallel=True, fastmath=True, cache=True)
def _sum_kernel(a):  # pragma: no cover - compiled
    """Sum of ``a (R, _BW_ROW) float32``, R a multiple of 4, read like :func:`_fphi_kernel` reads F:
    threads over blocks of 4 rows, 32 running sums per row (4 memory streams per thread)."""
    R = a.shape[0]
    M = a.shape[1]
    part = np.zeros(R // 4, np.float64)
    for b in prange(R // 4):
        r = 4 * b
        a0 = np.zeros(32, np.float32)
        a1 = np.zeros(32, np.float32)
        a2 = np.zeros(32, np.float32)
        a3 = np.zeros(32, np.float32)
        for j in range(M // 32):
            for i in range(32):
                k = 32 * j + i
                a0[i] += a[r, k]
                a1[i] += a[r + 1, k]
                a2[i] += a[r + 2, k]
                a3[i] += a[r + 3, k]
        part[b] = a0.sum() + a1.sum() + a2.sum() + a3.sum()
    return part.sum()


def _check(F, phi) -> np.ndarray:
    phi = np.asarray(phi)
    if phi.ndim == 2:
        phi = phi[None]
    N = F.shape[0] if np.ndim(F) else 0
    if np.ndim(F) != 3 or F.shape != (N, N, 3) or phi.ndim != 3 or phi.shape[1:] != (N, 3):
        raise InputError(f"F has shape {np.shape(F)} and the flux {phi.shape}; expected (N, N, 3) and "
                         "(n_lights, N, 3)")
    return phi


def kernel_reads(F, n_lights: int) -> bool:
    """True when :func:`fphi` uses the compiled kernel for this F and number of lights."""
    return (HAVE_NUMBA and isinstance(F, np.ndarray) and np.dtype(F.dtype) in KERNEL_DTYPES
            and 1 <= n_lights <= MAX_KERNEL_LIGHTS and F.shape[0] > 0 and F.flags.c_contiguous)


def fphi_blocks(F, phi, F_scale: float = 1.0, row_block: int = ROW_BLOCK) -> np.ndarray:
    """``B[l, r, c] = F_scale sum_k F[r, k, c] phi[l, k, c]`` by blocks of rows converted to float32 and
    one BLAS product per channel (the reference path; any float dtype, any layout, any number of lights).
    ``F (N, N, 3)``, ``phi (n_lights, N, 3)`` or ``(N, 3)`` -> ``(n_lights, N, 3) float64``."""
    phi = _check(F, phi)
    N = F.shape[0]
    phi_c = [np.ascontiguousarray(phi[:, :, c].T, dtype=np.float32) for c in range(3)]  # (N, n_lights)
    B = np.zeros((phi.shape[0], N, 3))
    for r0 in range(0, N, row_block):  # blocks of rows (memory maps), vectorised inside
        blk = np.asarray(F[r0:r0 + row_block], dtype=np.float32)
        for c in range(3):
            B[:, r0:r0 + len(blk), c] = (np.ascontiguousarray(blk[:, :, c]) @ phi_c[c]).T
    return finite_or_zero(B * float(F_scale))


def fphi(F, phi, F_scale: float = 1.0) -> np.ndarray:
    """``B[l, r, c] = F_scale sum_k F[r, k, c] phi[l, k, c]`` at the memory limit where it can be
    (:func:`kernel_reads`), else :func:`fphi_blocks`.

    ``F (N, N, 3)`` float32 or float16, possibly memory-mapped, or a :class:`~disco_core.model.compact.CompactF`
    (its :meth:`~disco_core.model.compact.CompactF.matvec`); ``phi (n_lights, N, 3)`` or ``(N, 3)``.
    Returns ``(n_lights, N, 3) float64``; a non-finite result entry is 0 (as :func:`fphi_blocks`)."""
    phi = _check(F, phi)
    if hasattr(F, "matvec"):  # a compact F (model/compact.py): its own product
        return finite_or_zero(F.matvec(phi) * float(F_scale))
    if not kernel_reads(F, phi.shape[0]):
        return fphi_blocks(F, phi, F_scale)
    N = F.shape[0]
    flat = F.reshape(N, 3 * N)
    if flat.dtype == np.float16:
        flat = flat.view(np.uint16)
    ph = np.ascontiguousarray(phi.reshape(phi.shape[0], 3 * N), dtype=np.float32)
    out = np.empty((phi.shape[0], N, 3), np.float32)
    with _KERNEL_LOCK:
        _fphi_kernel(flat, ph, out)
    return finite_or_zero(out.astype(np.float64) * float(F_scale))


def read_bandwidth(nbytes: int = 1 << 29, reps: int = 5) -> tuple[float, str]:
    """``(bytes/s, how)``: the best of ``reps`` threaded sums over a float32 buffer of ``nbytes`` (default
    512 MiB, far past the caches) — the streaming read bandwidth F Phi can reach. Without numba, numpy's
    one-thread sum (``how`` says which)."""
    rows = max(4, int(nbytes) // (4 * _BW_ROW) // 4 * 4)
    a = np.ones((rows, _BW_ROW), np.float32)
    fn, how = ((_sum_kernel, "threaded compiled sum, 4 rows per thread") if HAVE_NUMBA
               else (np.sum, "numpy sum (one thread)"))
    best = float("inf")
    with _KERNEL_LOCK:
        fn(a)  # compile / fault the pages in
        for _ in range(max(1, reps)):
            t = time.perf_counter()
            fn(a)
            best = min(best, time.perf_counter() - t)
    return a.nbytes / best, how


__all__ = ["fphi", "fphi_blocks", "kernel_reads", "read_bandwidth", "ROW_BLOCK", "MAX_KERNEL_LIGHTS"]
