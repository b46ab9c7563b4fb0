"""``disco bench scaling``: resampling the demo capture locally and on Dask LocalClusters of 1 and 2
worker processes (:mod:`disco_core.process.distributed`), with the work per worker and the bytes moved.

On this two-core machine two workers compete with the client and the scheduler for the cores; the
table shows what distribution costs and gains here, not what a cluster of machines would give.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

TITLE = "Resampling on Dask: local, 1 and 2 LocalCluster workers (demo capture, splat sums of F)"


def bench_scaling(capture: Path, workers=(1, 2)) -> list[dict]:
    """Rows: mode, workers, tasks, seconds, frames/s, speed-up over the local run, frames and busy seconds
    per worker, MB of partial state per task, MB sent by the workers, and F's largest relative difference
    from the local run."""
    from ..capture.dataset import CaptureDataset
    from ..process.distributed import connect
    from ..process.resample import resample_capture

    ds = CaptureDataset(capture)
    frames = 3 * sum(int(v.lasers.size) for v in ds.views)
    t = time.perf_counter()
    ref = resample_capture(ds)
    t_local = time.perf_counter() - t
    rows = [{"mode": "local", "workers": 0, "tasks": 1, "seconds": t_local, "frames/s": frames / t_local,
             "speed-up": 1.0, "frames per worker": str(frames), "busy s per worker": "-",
             "MB per task": float("nan"), "MB sent by workers": 0.0, "F max rel diff": 0.0}]
    pos = ref.F > 0
    for n in workers:
        with connect(workers=int(n)) as cl:
            resample_capture(ds, engine=cl)  # warm the workers (imports, Embree scenes)
            t = time.perf_counter()
            res = resample_capture(ds, engine=cl)
            sec = time.perf_counter() - t
            st = cl.stats
        pw = list(st["per_worker"].values())
        rows.append({"mode": "dask", "workers": int(n), "tasks": int(st["tasks"]), "seconds": sec,
                     "frames/s": frames / sec, "speed-up": t_local / sec,
                     "frames per worker": " / ".join(str(w["frames"]) for w in pw),
                     "busy s per worker": " / ".join(f"{w['seconds']:.1f}" for w in pw),
                     "MB per task": float(np.mean(st["partial_state_bytes"])) / 1e6,
                     "MB sent by workers": st["bytes_sent_by_workers"] / 1e6,
                     "F max rel diff": float(np.max(np.abs(res.F[pos] - ref.F[pos]) / ref.F[pos]))})
    return rows


__all__ = ["TITLE", "bench_scaling"]
