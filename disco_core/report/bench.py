"""``disco bench``: speed tables (numbers live here, never in tests).

- ``exr``: frame storage as a speed decision — write/read frames per second and bytes per frame for
  each storage dtype and compression, on realistic noisy frames.
- ``resampling``: §5's goal — resampling throughput in frames/s and its ratio to merely decoding the
  same EXR frames (target: at most 1.5x).
- ``holefill``: the paper's explicit iteration against the sparse direct solve: seconds and error
  of the filled entries against ground truth.
"""
from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

from ..fsutil import atomic_write_bytes


def table(rows: list[dict], title: str) -> str:
    """A markdown table of ``rows`` (same keys), floats with 4 significant digits."""
    if not rows:
        return f"## {title}\n\n(no rows)\n"
    keys = list(rows[0])
    fmt = lambda v: f"{v:.4g}" if isinstance(v, float) else str(v)
    out = [f"## {title}", "", "| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    out += ["| " + " | ".join(fmt(r[k]) for k in keys) + " |" for r in rows]
    return "\n".join(out) + "\n"


def bench_exr(n: int = 300, shape=(128, 160)) -> list[dict]:
    from ..capture.exr import COMPRESSIONS, read_frame, write_frame

    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:shape[0], 0:shape[1]]
    # a laser-spot frame: exponential glow over an object silhouette, plus read noise
    r = np.hypot(yy - shape[0] * 0.45, xx - shape[1] * 0.55)
    obj = ((yy - shape[0] / 2) ** 2 / (0.4 * shape[0]) ** 2 + (xx - shape[1] / 2) ** 2 / (0.4 * shape[1]) ** 2) < 1
    img = (500 * np.exp(-r / 6.0) * obj + rng.normal(0, 1e-3, shape) * obj).astype(np.float32)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for storage in ("half", "float"):
            for comp in COMPRESSIONS:
                t = time.perf_counter()
                for i in range(n):
                    write_frame(f"{d}/{storage}_{comp}_{i}.exr", img, storage, comp)
                tw = time.perf_counter() - t
                t = time.perf_counter()
                for i in range(n):
                    read_frame(f"{d}/{storage}_{comp}_{i}.exr")
                tr = time.perf_counter() - t
                rows.append({"storage": storage, "compression": comp, "write_fps": n / tw, "read_fps": n / tr,
                             "bytes_per_frame": os.path.getsize(f"{d}/{storage}_{comp}_0.exr")})
    return rows


def _demo_capture(out: Path) -> Path:
    from ..simulate.rig import simulate_capture
    from ..simulate.scene import default_scene_path, load_scene

    cap = out / "capture"
    if not (cap / "manifest.json").is_file():
        simulate_capture(load_scene(default_scene_path()), cap)
    return cap


def bench_resampling(out: Path) -> list[dict]:
    from ..capture.dataset import CaptureDataset
    from ..process.resample import bench_resampling as _bench

    r = _bench(CaptureDataset(_demo_capture(out)))
    return [r]


def bench_holefill(out: Path) -> list[dict]:
    from ..process.holefill_bench import bench_holefill as _bench

    return _bench()


def run_bench(what: str, out: Path) -> str:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    parts = []
    if what in ("exr", "all"):
        parts.append(table(bench_exr(), "EXR frame storage (160x128 frames)"))
    if what in ("resampling", "all"):
        parts.append(table(bench_resampling(out), "Resampling throughput vs decoding (demo capture)"))
    if what in ("holefill", "all"):
        parts.append(table(bench_holefill(out), "Hole filling: paper's explicit iteration vs direct solve"))
    text = "\n".join(parts)
    atomic_write_bytes(out / f"bench_{what}.md", text.encode())
    return text
