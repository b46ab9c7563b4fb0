"""``disco bench``: speed tables (numbers live here, never in tests).

- ``exr``: frame storage as a speed decision — write/read frames per second and bytes per frame for
  each storage dtype and compression, on real simulated frames (the demo scene's first view); the demo
  scene's choice (float, zip) and the measured table are in ``disco_core/data/demo_scene.toml``.
- ``resampling``: §5's goal — resampling throughput in frames/s and its ratio to merely decoding the
  same EXR frames (target: at most 1.5x).
- ``streaming``: resampling 10^5 frames of the paper's 768x496 (``--quick``: 10^4) against decoding them,
  with the resident memory (:mod:`.stream_bench`);
- ``scaling``: resampling the demo capture locally and on 1 and 2 Dask workers (:mod:`.scaling_bench`);
- ``holefill``: the paper's explicit iteration against the sparse direct solve: seconds and error
  of the filled entries against ground truth, and the figures of
  :mod:`disco_core.report.figures_holefill` (``--quick``: fewer iterations, < 60 s).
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


def _real_frames(work: Path, n: int) -> np.ndarray:
    """``(n, H, W) float32`` realistic laser frames: the demo scene's first view simulated into ``work``
    (float storage without compression, so the frames are the simulator's exact float32 values; ~5 s),
    ``n`` frames evenly spread over its three colours in acquisition order."""
    import dataclasses

    from ..capture.dataset import CaptureDataset
    from ..constants import CHANNELS
    from ..simulate.rig import simulate_capture
    from ..simulate.scene import default_scene_path, load_scene

    scene = dataclasses.replace(load_scene(default_scene_path()), frame_storage="float", frame_compression="none")
    cap = work / "capture"
    simulate_capture(scene, cap, truth_out=work / "capture.truth", max_views=1)
    ds = CaptureDataset(cap)
    lasers = ds.views[0].lasers
    pick = np.linspace(0, 3 * len(lasers) - 1, min(n, 3 * len(lasers))).astype(np.int64)
    return np.concatenate([ds.read_frames(0, c, lasers[pick[(pick // len(lasers)) == i] % len(lasers)])
                           for i, c in enumerate(CHANNELS)])


def bench_exr(n: int = 300, reps: int = 2) -> list[dict]:
    """Write/read frames per second and bytes per frame for each storage dtype and compression.

    Measured on REAL frames (:func:`_real_frames`: noise, 120 dB range, glints, the object's silhouette)
    since compression ratios depend on the noise; reading uses :func:`~disco_core.capture.exr.read_frame`
    like processing does. Best of ``reps`` passes over ``n`` frames per setting (~20 s in all).
    ``max_rel_error`` is the largest ``|stored - exact| / max(|exact|, floor)`` (half rounds, float is exact).
    """
    from ..capture.exr import COMPRESSIONS, STORAGE_DTYPES, read_frame, write_frame
    from ..simulate.scene import default_scene_path, load_scene

    floor = load_scene(default_scene_path()).camera_model.floor
    rows = []
    with tempfile.TemporaryDirectory() as d:
        frames = _real_frames(Path(d), n)
        n = len(frames)
        for storage in STORAGE_DTYPES:
            for comp in COMPRESSIONS:
                paths = [f"{d}/{storage}_{comp}_{i:05d}.exr" for i in range(n)]
                tw = tr = float("inf")
                for _ in range(max(1, reps)):
                    t = time.perf_counter()
                    for p, f in zip(paths, frames):
                        write_frame(p, f, storage, comp)
                    tw = min(tw, time.perf_counter() - t)
                    t = time.perf_counter()
                    back = [read_frame(p) for p in paths]
                    tr = min(tr, time.perf_counter() - t)
                err = max(float(np.max(np.abs(b - f) / np.maximum(np.abs(f), floor)))
                          for b, f in zip(back, frames))
                rows.append({"storage": storage, "compression": comp, "write_fps": n / tw, "read_fps": n / tr,
                             "bytes_per_frame": int(round(sum(os.path.getsize(p) for p in paths) / n)),
                             "max_rel_error": err})
                for p in paths:
                    os.unlink(p)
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
    from ..process.resample_bench import bench_resampling as _bench

    r = _bench(CaptureDataset(_demo_capture(out)))
    st = r.pop("stats", {})
    r.update({"paper_fps": 50.0, "frames_accepted": st.get("frames_accepted"),
              "hit_error_p95_mm": st.get("hit_error_p95_mm")})
    return [r]


def bench_holefill(out: Path, quick: bool = False, figures: Path | None = None) -> list[dict]:
    """§6.2's explicit iteration (``QUICK_ITERATIONS`` with ``quick``: < 60 s) against the direct solve
    on the demo cow; writes ``holefill_tradeoff.png`` and ``holefill_column.png`` into ``figures``
    (default ``out``)."""
    from ..process.holefill_bench import bench_with_column
    from .figures_holefill import write_holefill_figures

    rows, column = bench_with_column(quick=quick)
    write_holefill_figures(rows, Path(figures) if figures is not None else out, column)
    return rows


#: the scans of ``disco bench scan``: name -> vertex count of the mesh (None: the shipped figure as it is)
SCANS = {"scan_8k": None, "scan_20k": 20000}


def _scan_scene(d: Path, name: str) -> Path:
    """The scene file of scan ``name``: ``scan_8k.toml`` as shipped; ``scan_20k`` is the same scan on the figure
    with its long edges split at their midpoints (``trimesh.remesh.subdivide_to_size``) to about 20,000 vertices,
    written into ``d`` once."""
    from importlib import resources

    shipped = Path(str(resources.files(__package__.rsplit(".", 1)[0] + ".data").joinpath("bench/scan_8k.toml")))
    if SCANS[name] is None:
        return shipped
    scene = d / f"{name}.toml"
    if scene.is_file() and (d / f"{name}.ply").is_file():
        return scene
    import trimesh
    from trimesh.remesh import subdivide_to_size

    from ..geometry.mesh import make_mesh
    from ..simulate.scene import load_scene

    base = load_scene(shipped).mesh
    edge = float(np.median(base.trimesh.edges_unique_length))
    best = None
    for q in np.linspace(1.2, 1.6, 9):  # the longest edge allowed, in median edges: the count nearest the target
        v, f = subdivide_to_size(base.vertices, base.faces, max_edge=q * edge)
        tm = trimesh.Trimesh(v, f, process=False)
        tm.merge_vertices()
        if best is None or abs(len(tm.vertices) - SCANS[name]) < abs(len(best.vertices) - SCANS[name]):
            best = tm
    mesh = make_mesh(best.vertices, best.faces, name)
    d.mkdir(parents=True, exist_ok=True)
    mesh.trimesh.export(d / f"{name}.ply")
    text = shipped.read_text().replace('path = "package:figure.ply"', f'path = "{name}.ply"')
    text = text.replace('center = true', 'center = false').replace('name = "scan_8k"', f'name = "{name}"')
    scene.write_text(text)
    return scene


def bench_scan(out: Path, scans=("scan_8k",)) -> list[dict]:
    """Process each scan of ``scans`` (:data:`SCANS`; simulated once into ``out/<scan>``) with the default
    options in a child process: its peak memory (resident, and anonymous: what it holds itself rather than
    pages of memory-mapped files) against F's bytes (``12 N^2``: float32 RGB on the scan's vertices), the
    stages' seconds — the hole filling among them — and the spots against the vertices; then ``F Phi`` of
    the bundle's memory-mapped F (one light, warm) and its compact form (size, build, product). The checks of
    the prior-residual estimator's design: peak memory <= 4 x F's bytes, hole filling <= 60 s."""
    import json
    import shutil

    from ..model.bundle import load_bundle
    from ..model.compact import compress_F
    from ..render.fphi import fphi
    from .compact_bench import _rel_rms
    from .validation import _run

    rows = []
    for name in scans:
        d = Path(out) / name
        cap = d / "capture"
        if not (d / "capture.done").is_file():
            shutil.rmtree(cap, ignore_errors=True)
            d.mkdir(parents=True, exist_ok=True)
            _run(["simulate", str(_scan_scene(d, name)), "--out", str(cap)], None)
            (d / "capture.done").write_text("ok")
        bundle = d / "scan.disco"
        shutil.rmtree(bundle, ignore_errors=True)
        r = _run(["process", str(cap), "--out", str(bundle), "--closure-frames", "0"], None)
        st = json.loads((bundle / "model.json").read_text())["statistics"]
        g = st.get("global", {})
        N = int(st["n_vertices"])
        fb = 12.0 * N * N / 2**20
        res = g.get("residual", {})
        stages = json.JSONDecoder().raw_decode(r["stdout"].lstrip())[0]  # `disco process` prints its stages first
        m = load_bundle(bundle)
        phi = np.random.default_rng(0).random((1, N, 3)) * m.mesh.vertex_areas[None, :, None]
        fphi(m.F, phi, m.F_scale)  # pages in
        t = time.perf_counter()
        B = fphi(m.F, phi, m.F_scale)
        t_dense = time.perf_counter() - t
        t = time.perf_counter()
        C = compress_F(m.F, m.F_scale, m.mesh.vertices)
        t_build = time.perf_counter() - t
        C.matvec(phi)
        t = time.perf_counter()
        Bc = C.matvec(phi)
        t_comp = time.perf_counter() - t
        err = _rel_rms(Bc, B)
        c_mb = C.nbytes / 2**20
        del m, C
        rows.append({"scan": name, "vertices": N,
                     "transport vertices": int(g.get("transport", {}).get("transport_vertices", N)),
                     "spots": int(g.get("transport", {}).get("spots_predicted", 0)), "F MB": fb,
                     "peak MB": r["peak_mb"], "peak / F": r["peak_mb"] / fb, "peak anon MB": r["peak_anon_mb"],
                     "anon / F": r["peak_anon_mb"] / fb,
                     "hole filling s": float(res.get("fill_seconds", float("nan"))),
                     "forming F s": float(stages.get("form", float("nan"))), "total s": r["seconds"],
                     "F Phi ms": 1e3 * t_dense, "compact MB": c_mb,
                     "compact build s": t_build, "compact F Phi ms": 1e3 * t_comp, "compact B rel err": err})
    return rows


def run_bench(what: str, out: Path, quick: bool = False, figures: Path | None = None) -> str:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    parts = []
    if what in ("exr", "all"):
        parts.append(table(bench_exr(), "EXR frame storage (demo scene, first view, 160x128 frames)"))
    if what in ("resampling", "all"):
        parts.append(table(bench_resampling(out), "Resampling throughput vs decoding (demo capture)"))
    if what in ("streaming", "all"):
        from .stream_bench import FRAMES, TITLE as STREAM_TITLE, bench_streaming

        n = FRAMES // 10 if quick else FRAMES
        parts.append(table(bench_streaming(out, n) + bench_streaming(out, n, verify_crc=False), STREAM_TITLE))
    if what in ("scaling", "all"):
        from .scaling_bench import TITLE as SCALING_TITLE, bench_scaling

        parts.append(table(bench_scaling(_demo_capture(out)), SCALING_TITLE))
    if what in ("holefill", "all"):
        parts.append(table(bench_holefill(out, quick, figures),
                           "Hole filling: paper's explicit iteration vs direct solve"))
    if what in ("relight", "all"):
        from ..render.relight_bench import FPHI_TITLE, FULL_TITLE, TITLE, bench_fphi, bench_full_relight, bench_relight

        fp = bench_fphi()
        parts.append(table(fp["rows"], FPHI_TITLE))
        parts.append(f"read bandwidth {fp['bandwidth_GBps']:.1f} GB/s ({fp['how']})\n" + "\n".join(fp["lines"]) + "\n")
        parts.append(table(bench_relight(), TITLE))
        parts.append(table(bench_full_relight(figures=Path(figures) if figures is not None else out), FULL_TITLE))
    if what in ("environment", "all"):
        from ..render.environment_bench import TITLE as ENV_TITLE, bench_environment

        parts.append(table(bench_environment(), ENV_TITLE))
    if what in ("compact", "all"):
        from .compact_bench import SYNTH_TITLE, bench_compact_synthetic

        parts.append(table(bench_compact_synthetic(), SYNTH_TITLE))
    if what in ("scan", "all"):
        scans = ("scan_8k",) if quick else tuple(SCANS)
        parts.append(table(bench_scan(out, scans), "Sparse scans of 8k and 20k vertices: processing time and peak "
                                                   "memory, relighting with F memory-mapped and compact"))
    if what == "montecarlo":  # minutes: not part of 'all'
        from ..simulate.montecarlo.bench import TITLE as MC_TITLE
        from ..simulate.montecarlo.bench import bench_montecarlo

        parts.append(table(bench_montecarlo(quick), MC_TITLE))
    text = "\n".join(parts)
    atomic_write_bytes(out / f"bench_{what}.md", text.encode())
    return text
