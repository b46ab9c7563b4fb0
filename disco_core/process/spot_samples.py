"""The accepted laser frames' samples, kept per spot (paper §6.1; for the prior-residual global term).

Resampling (§6.1) reads every accepted frame once and turns it into samples of R_d at the usable
vertices (the hat projection of the pixels, Eq. 1 inverted). The paper's estimator splats them at once
onto the three vertices of the spot's triangle. The prior-residual estimator (:mod:`.residual`) needs
them per spot: it divides each by what the physical prior predicts for *that* spot's beam, and only then
moves the result to vertices. :class:`SpotSamples` is the store between the two: one block per (view,
colour) — the rows of the spot table it holds, the samples ``(a, n) float32`` (R_d, mm^-2, with the
drift correction applied) over the view's usable vertices, the rejected samples' mask, and the pieces
of each sample's noise sigma (``sigma_row (n,)`` of the view and colour times ``spot_factor (a,)``).

Size: spots x usable vertices x 4 bytes (the demo: ~190 MB; a 10^6-frame scan would not fit in
memory and needs the blocks on disk — not done yet).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def distinct_spots(spots: dict) -> tuple[np.ndarray, np.ndarray]:
    """``(spot_of (n_spots,), first (n_distinct,))``: the distinct hit point of every row of the spot table
    (cameras at one turntable angle see the same spot; points equal to 0.1 um) and one row of each."""
    key = np.round(np.asarray(spots["point"], float), 4)
    _, first, spot_of = np.unique(key, axis=0, return_index=True, return_inverse=True)
    return spot_of.ravel(), first


@dataclass
class SampleBlock:
    """One (view, colour): ``spots (a,)`` rows of the spot table, ``rows (n,)`` vertex indices,
    ``conf (n,)`` viewing confidences, ``values (a, n)`` R_d samples (mm^-2), ``mask (a, n)`` bool (True:
    usable) or None (all usable), ``sigma_row (n,)`` and ``spot_factor (a,)`` (a sample's noise sigma,
    mm^-2, is their product)."""

    view: int
    color: int
    spots: np.ndarray
    rows: np.ndarray
    conf: np.ndarray
    values: np.ndarray
    mask: np.ndarray | None
    sigma_row: np.ndarray
    spot_factor: np.ndarray

    def sigma(self) -> np.ndarray:
        """``(a, n) float32`` noise sigma of every sample (mm^-2)."""
        return (self.spot_factor[:, None] * self.sigma_row[None, :]).astype(np.float32)


@dataclass
class SpotSamples:
    """All blocks of a capture, in acquisition order (see the module docstring)."""

    blocks: list[SampleBlock] = field(default_factory=list)
    _open: dict = field(default_factory=dict, repr=False)

    def add(self, view: int, color: int, spots, rows, conf, values, mask, sigma_row, spot_factor) -> None:
        """Append one batch of one (view, colour); batches of the same pair are merged into one block."""
        key = (int(view), int(color))
        parts = self._open.setdefault(key, [])
        parts.append((np.asarray(spots, np.int64), np.asarray(values, np.float32),
                      None if mask is None else np.asarray(mask, bool), np.asarray(spot_factor, np.float64)))
        self._open[key + ("meta",)] = (np.asarray(rows, np.int64), np.asarray(conf, np.float32),
                                       np.asarray(sigma_row, np.float64))

    def close(self) -> None:
        """Merge the open batches into blocks (call once after the last frame)."""
        for key in [k for k in self._open if len(k) == 2]:
            parts = self._open[key]
            rows, conf, sigma_row = self._open[key + ("meta",)]
            values = np.concatenate([p[1] for p in parts])
            if any(p[2] is not None for p in parts):
                mask = np.concatenate([np.ones(p[1].shape, bool) if p[2] is None else p[2] for p in parts])
            else:
                mask = None
            self.blocks.append(SampleBlock(key[0], key[1], np.concatenate([p[0] for p in parts]), rows, conf, values,
                                           mask, sigma_row, np.concatenate([p[3] for p in parts])))
        self._open.clear()
        self.blocks.sort(key=lambda b: (b.view, b.color))

    def extend(self, other: "SpotSamples", spot_offset: int = 0) -> None:
        """Append ``other``'s closed blocks (later views), their spot-table rows shifted by ``spot_offset``."""
        if other._open:
            raise ValueError("close() the samples before extending with them")
        for b in other.blocks:
            self.blocks.append(SampleBlock(b.view, b.color, b.spots + int(spot_offset), b.rows, b.conf, b.values,
                                           b.mask, b.sigma_row, b.spot_factor))
        self.blocks.sort(key=lambda b: (b.view, b.color))

    @property
    def n_samples(self) -> int:
        return int(sum(b.values.size for b in self.blocks))

    @property
    def nbytes(self) -> int:
        return int(sum(b.values.nbytes + (0 if b.mask is None else b.mask.nbytes) for b in self.blocks))


__all__ = ["SampleBlock", "SpotSamples", "distinct_spots"]
