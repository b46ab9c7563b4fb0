"""Streaming a view's frames batch by batch, decoded one batch ahead in a thread (paper §5: "efficient
algorithms to access the input data"), for :mod:`.resample`.

OpenEXR decoding and most numpy work release the GIL, so decoding the next batch overlaps processing
this one where a core is free; memory stays bounded at ``depth + 1`` batches, never the whole view.
"""
from __future__ import annotations

import queue
import threading
from typing import Iterator

import numpy as np

from ..capture.dataset import CaptureDataset


def view_frames(ds: CaptureDataset, view: int, colors, batch: int) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """``(colour index, lasers (b,), frames (b, H, W) float32)`` of one view, colour by colour."""
    for ci, color in enumerate(colors):
        for lasers, frames in ds.iter_frames(view, color, batch):
            yield ci, lasers, frames


def prefetch(gen: Iterator, enabled: bool = True, depth: int = 1) -> Iterator:
    """Items of ``gen``, produced ``depth`` ahead in a background thread (``enabled``). Exceptions raised in
    the thread are re-raised here; closing this generator stops the thread."""
    if not enabled:
        yield from gen
        return
    q: queue.Queue = queue.Queue(maxsize=max(1, int(depth)))
    stop = threading.Event()

    def put(x) -> bool:
        while not stop.is_set():
            try:
                q.put(x, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def run() -> None:
        try:
            for item in gen:
                if not put(("item", item)):
                    return
            put(("end", None))
        except BaseException as exc:  # handed to the consumer, which re-raises it
            put(("error", exc))

    th = threading.Thread(target=run, name="disco-frame-prefetch", daemon=True)
    th.start()
    try:
        while True:
            kind, item = q.get()
            if kind == "end":
                return
            if kind == "error":
                raise item
            yield item
    finally:
        stop.set()
        th.join(timeout=10.0)
