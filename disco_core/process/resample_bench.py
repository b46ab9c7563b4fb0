"""Resampling against decoding (paper §5's goal: streaming costs little more than reading the frames), for
``disco bench resampling``."""
from __future__ import annotations

import math
import time

from ..capture.dataset import CaptureDataset
from .resample import ResampleOptions, resample_capture


def bench_resampling(dataset, options: ResampleOptions | None = None, repeat: int = 1) -> dict:
    """Time decoding all frames (``read_frames`` only) against the full :func:`resample_capture`.

    Returns ``{frames, decode_s, decode_fps, resample_s, resample_fps, ratio, stats}`` (ratio = resample /
    decode time; the goal is <= 1.5). With ``repeat > 1`` both are run alternately and the fastest of each
    is kept (other processes on the machine disturb single runs).
    """
    options = options or ResampleOptions()
    ds = dataset if isinstance(dataset, CaptureDataset) else CaptureDataset(dataset)
    decode, resample, res, frames = math.inf, math.inf, None, 0
    for _ in range(max(1, int(repeat))):
        frames = 0
        t0 = time.perf_counter()
        for view in ds.views:
            for color in ds.manifest.colors:
                for s in range(0, view.lasers.size, int(options.batch)):
                    frames += len(ds.read_frames(view.index, color, view.lasers[s:s + int(options.batch)]))
        decode = min(decode, time.perf_counter() - t0)
        t1 = time.perf_counter()
        res = resample_capture(ds, options)
        resample = min(resample, time.perf_counter() - t1)
    return {"frames": frames, "decode_s": decode, "decode_fps": frames / max(decode, 1e-12),
            "resample_s": resample, "resample_fps": frames / max(resample, 1e-12),
            "ratio": resample / max(decode, 1e-12), "stats": res.stats}
