"""Kernel parameters and the correction C on the atlas: their accumulation over laser spots (§7.1: the four
texels around the peak receive the spot's kernel) and their interpolation over the atlas (§7.2), for the
second pass of :mod:`.local_term`.

§7.2: "Interpolation of filter kernels is performed by vector filtering over the surface of the object ... We
use the same filtering framework as for the transfer coefficients F but on the texture atlas domain ... Each
boundary texel links therefore to a corresponding non-boundary texel in a different map of the atlas that is
used instead of the boundary texel during filtering ... we also propagate the multiplicative correction
textures C." Here the vector is the kernel's *parameters* (the paper notes "the functional approximation allows
for an easy interpolation independent of size"), as planes ``alpha1, alpha2, ln c1 RGB, ln c2 RGB`` (alphas
linear, c in log; :func:`to_planes`), and ``ln C``; the filter is the steady state of §6.2's least-squares
iteration (:func:`.filtering.solve_dirichlet`) on the texel graph (``geometry.atlas.texel_graph``), measured
texels fixed. Texels with no path to a measured one get the confidence-weighted median kernel and C = 1.
"""
from __future__ import annotations

import numpy as np

from ..constants import LOCAL_ALPHA1_DEFAULT, LOCAL_C_FLOOR_REL
from ..model.kernels import (ALPHA1, ALPHA2, C_CLAMP, FLAG_C_CLAMPED, FLAG_INTERPOLATED, FLAG_MEASURED, FLAG_NAMES,
                             FLAG_UNSEEN, N_PARAMS)
from .filtering import solve_dirichlet
from .local_fit import finish_correction


class KernelAccumulator:
    """Per chart texel: the weighted sums of the receiving spots' parameter planes (``alpha1, alpha2,
    ln c1 RGB, ln c2 RGB``), their flags, and the correction's log sums."""

    def __init__(self, ids: np.ndarray):
        T = int(ids.size)
        self.ids = ids  # (T,) flat atlas index of each texel-graph node
        self.w = np.zeros(T)
        self.planes = np.zeros((T, N_PARAMS))
        self.flags = np.zeros(T, np.uint8)
        self.c_log = np.zeros((T, 3))
        self.c_w = np.zeros(T)
        self.fits: list = []
        self.spots = 0
        self.example: dict | None = None
        self.example_score = -1.0


def to_planes(params: np.ndarray) -> np.ndarray:
    """``(..., 8)`` kernel parameters -> the planes filtered in §7.2: alphas linear, ``ln c`` (c floored at
    ``LOCAL_C_FLOOR_REL`` of the spot's largest c, so a missing near part stays finite)."""
    p = np.asarray(params, np.float64)
    out = p.copy()
    cmax = np.maximum(np.max(p[..., 2:], axis=-1, keepdims=True), 1e-30)
    out[..., 2:] = np.log(np.maximum(p[..., 2:], LOCAL_C_FLOOR_REL * cmax))
    return out


def from_planes(planes: np.ndarray) -> np.ndarray:
    """Inverse of :func:`to_planes` (float32, never NaN)."""
    p = np.asarray(planes, np.float64).copy()
    p[..., :2] = np.minimum(p[..., :2], 0.0)
    p[..., 2:] = np.exp(np.clip(p[..., 2:], -700.0, 80.0))
    return np.where(np.isfinite(p), p, 0.0).astype(np.float32)


def _fill_atlas(graph, X: np.ndarray, known: np.ndarray, default: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """§7.2: ``X (T, P)`` filled at ``~known`` by the harmonic interpolant on the texel graph (known fixed);
    texels with no path to a known one get ``default (P,)``. Returns ``(X float64, isolated (T,) bool)``."""
    Y = np.asarray(X, np.float64).copy()[:, None, :]
    unknown = ~np.asarray(known, bool)
    if not unknown.any():
        return Y[:, 0], np.zeros(len(Y), bool)
    if not known.any():
        return np.broadcast_to(default, Y[:, 0].shape).copy(), unknown.copy()
    Y[unknown, 0] = default
    iso, _ = solve_dirichlet(graph, Y, unknown[:, None])
    iso = iso[:, 0]
    Y[iso, 0] = default
    return Y[:, 0], iso


def _weighted_median(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``(P,)`` per-column weighted median of ``x (n, P)`` with weights ``w (n,)`` (n > 0)."""
    order = np.argsort(x, axis=0)
    cw = np.cumsum(w[order], axis=0)
    k = np.argmax(cw >= 0.5 * cw[-1], axis=0)
    return x[order[k, np.arange(x.shape[1])], np.arange(x.shape[1])]


def finish_kernels(acc: KernelAccumulator, graph, ids: np.ndarray, seen: np.ndarray,
                   atlas) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """Kernel params ``(S, S, 8)``, flags ``(S, S) uint8`` and C ``(S, S, 3)`` on the whole atlas (§7.2
    interpolation, gutter filled, never NaN) and statistics; ``ids (T,)`` the chart texels (texel-graph nodes),
    ``seen (T,)`` whether any view saw them."""
    from ..geometry.atlas import fill_gutter

    S, T = int(atlas.size), ids.size
    measured = acc.w > 0
    planes = np.where(measured[:, None], acc.planes / np.where(measured, acc.w, 1.0)[:, None], 0.0)
    if measured.any():
        default = _weighted_median(planes[measured], acc.w[measured])
    else:
        default = to_planes(np.r_[LOCAL_ALPHA1_DEFAULT, LOCAL_ALPHA1_DEFAULT, np.zeros(6)])
    planes, iso_k = _fill_atlas(graph, planes, measured, default)
    C, clamped = finish_correction(acc.c_log, acc.c_w)
    c_known = acc.c_w > 0
    logC, iso_c = _fill_atlas(graph, np.log(C), c_known, np.zeros(3))
    flags = np.where(measured, acc.flags | FLAG_MEASURED, FLAG_INTERPOLATED).astype(np.uint8)
    flags |= np.where(~seen, FLAG_UNSEEN, 0).astype(np.uint8)
    flags |= np.where(clamped, FLAG_C_CLAMPED, 0).astype(np.uint8)
    P = np.zeros((S * S, N_PARAMS), np.float32)
    P[:, ALPHA1] = P[:, ALPHA2] = LOCAL_ALPHA1_DEFAULT
    P[ids] = from_planes(planes)
    Cf = np.ones((S * S, 3), np.float32)
    Cf[ids] = np.exp(np.clip(logC, -np.log(C_CLAMP), np.log(C_CLAMP))).astype(np.float32)
    Fl = np.zeros(S * S, np.uint8)
    Fl[ids] = flags
    P = fill_gutter(atlas, P.reshape(S, S, N_PARAMS))
    Cf = fill_gutter(atlas, Cf.reshape(S, S, 3))
    Fl = fill_gutter(atlas, Fl.reshape(S, S, 1))[..., 0]
    stats = {"texels": int(T), "kernel_measured_fraction": float(measured.mean()) if T else 0.0,
             "kernel_interpolated_fraction": float((~measured & ~iso_k).mean()) if T else 0.0,
             "kernel_default_fraction": float(iso_k.mean()) if T else 0.0,
             "unseen_fraction": float((~seen).mean()) if T else 0.0,
             "correction_measured_fraction": float(c_known.mean()) if T else 0.0,
             "correction_clamped_fraction": float(clamped.mean()) if T else 0.0,
             "spots_fitted": int(acc.spots),
             "flag_counts": {name: int(np.count_nonzero(flags & bit)) for bit, name in FLAG_NAMES.items()}}
    return (np.where(np.isfinite(P), P, 0.0).astype(np.float32), Fl.astype(np.uint8),
            np.where(np.isfinite(Cf), Cf, 1.0).astype(np.float32), stats)
