"""``disco bench accuracy``: what accuracy costs in time (the paper's §5-§8 choices).

One capture of one object is processed again and again, varying ONE choice at a time from a base
configuration: the vertex count of the mesh, the number of views, the kernel size of the local term
(§7), the detail texture (§6.3) and the atlas size, the storage precision of F and the hole filling
(§6.2: direct solve or the paper's explicit iteration). For every point it records the processing
time, the model's size on disk, the relighting time per frame and the relighting error (``rel_rmse`` of
:func:`~disco_core.render.evaluate.image_metrics`) against the ground truth
(:func:`~disco_core.simulate.truth_render.truth_image`, computed ONCE and shared by all points, the
object being the same) under the scene's held-out lights from its held-out camera. It writes the
points as JSON, a markdown table and the plot of the error against processing time, relighting
time and model size with the Pareto fronts (:mod:`.figures_accuracy`); with ``docs`` also
``docs/accuracy-vs-time.md`` and its figure.

How each dimension is built (capture variants in :mod:`.accuracy_capture`):

- **Scene**: :func:`~.accuracy_capture.bench_scene` — the demo scene (cow, material, held-out lights
  and camera) with a smaller rig (:data:`BENCH_RIG`) so one capture simulates in well under a minute.
- **Vertex count**: the capture is simulated ONCE with the scene's (fine) surface and processed with
  its mesh replaced by a quadric decimation (:func:`~.accuracy_capture.decimate`): a decimated-model
  workflow; the truth stays the one object (departure from "simulate each resolution": one capture
  and one truth serve every point, as they would for a real object).
- **Views**: subsets of the same capture's views (:func:`~.accuracy_capture.spread_views`,
  :func:`~.accuracy_capture.capture_subset`: hard-linked frames, rewritten manifest).
- **Kernel size** (none, 5, 7, 9), the detail texture T_rho (off) and the atlas size: need the local
  term (``ProcessOptions.local.kernel_size``, ``.detail``, ``.atlas_size``) and full relighting
  (``render.relight.relight_full``); without them these dimensions are skipped, every point is
  processed global-only (processing does what is rendered) and the table says so
  (:func:`local_term_available`).
- **F precision**: ``ProcessOptions.f_dtype`` (``write_bundle(..., f_dtype)``).
- **Hole filling**: ``FillOptions(solver="explicit", iterations=n, tolerance=0)`` against the
  direct solve.

Times are wall-clock seconds on the machine that runs the bench (processing: the whole
:func:`~disco_core.process.pipeline.process_capture`, no checkpoint; relighting: one light per
frame at the held-out camera's size, warm, best of ``reps``, mean over the lights).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .. import __version__
from ..errors import InputError
from ..fsutil import atomic_write_bytes, atomic_write_json, read_json
from .accuracy_capture import BENCH_RIG, QUICK_RIG, bench_scene, capture_subset, decimate, spread_views

#: the sweep, one dimension at a time (the base is the full mesh, all views, float32, direct fill); the
#: base is measured again at the end (``repeat_base``): the difference of the two is the timing noise
SWEEP = {"vertices": (1500, 750), "views": (2, 4), "kernel": (0, 5, 7, 9), "detail": (False,), "atlas": (256,),
         "f_dtype": ("float16", "compact"), "hole_fill": (50, 200, 1000), "repeat_base": True}
#: ``--quick``: the base mesh decimated to ``base_vertices`` (processing time grows as N^2), a 256^2 atlas
QUICK_SWEEP = {"base_vertices": 1500, "base_atlas": 256, "vertices": (750,), "views": (2,), "kernel": (0,),
               "f_dtype": ("float16", "compact"), "hole_fill": (50,)}
#: kernel size of the base point when the local term exists (the issue: 7x7 by default)
BASE_KERNEL = 7
#: the Pareto fronts of the error against these costs (row key of the mark -> row key of the cost)
#: processing is ranked by its CPU seconds: on a machine shared with other jobs the wall-clock time
#: measures the other jobs as much as processing (the table gives both)
FRONTS = {"pareto_process": "process_cpu_s", "pareto_relight": "relight_ms_per_frame", "pareto_size": "model_mb"}
DOC_NAME = "accuracy-vs-time.md"
FIGURE_NAME = "accuracy_pareto.png"
JSON_NAME = "accuracy_bench.json"
#: thread settings of the BLAS recorded with the timings (on a loaded machine threads fight: OPENBLAS_NUM_THREADS=1)
BLAS_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


# ------------------------------------------------------------------------------------------- points

@dataclass(frozen=True)
class Point:
    """One configuration. ``None`` = the base's (full mesh, all views, processing's kernel)."""

    dimension: str
    value: str
    n_vertices: int | None = None
    n_views: int | None = None
    kernel_size: int | None = None
    detail: bool | None = None
    atlas_size: int | None = None
    f_dtype: str = "float32"
    solver: str = "direct"
    iterations: int = 0


def local_term_available() -> tuple[bool, str]:
    """Whether processing has a local term (``ProcessOptions().local.kernel_size``) and rendering
    ``relight_full``; with the reason when not."""
    from ..process.pipeline import ProcessOptions
    from ..render import relight

    if not hasattr(getattr(ProcessOptions(), "local", None), "kernel_size"):
        return False, "processing has no local term yet (ProcessOptions.local.kernel_size)"
    if not hasattr(relight, "relight_full"):
        return False, "rendering has no relight_full yet (disco_core.render.relight)"
    return True, ""


def sweep_points(n_views: int, sweep: dict | None = None, kernels: bool | None = None) -> tuple[list[Point], list[str]]:
    """The base and one point per value of each dimension of ``sweep`` (default :data:`SWEEP`) for a
    capture of ``n_views`` views (``sweep["base_vertices"]``, if given, decimates the base's mesh;
    ``sweep["base_atlas"]`` sets its atlas size, default processing's); ``kernels`` (default:
    :func:`local_term_available`) enables the kernel, detail and atlas dimensions. Returns
    ``(points, notes)`` — notes say what was skipped."""
    from ..process.pipeline import ProcessOptions

    sweep = SWEEP if sweep is None else sweep
    ok, why = local_term_available() if kernels is None else (bool(kernels), "disabled")
    # without full relighting the bundle is made global-only, so that processing does what is rendered
    has_local = hasattr(ProcessOptions(), "local")
    base_k, base_d = (BASE_KERNEL, True) if ok else ((0, False) if has_local else (None, None))
    base_a = int(sweep.get("base_atlas", getattr(ProcessOptions(), "atlas_size", 0))) if ok else None
    base = Point("base", "-", n_vertices=sweep.get("base_vertices"), kernel_size=base_k, detail=base_d,
                 atlas_size=base_a)
    pts, notes = [base], []
    pts += [dataclasses.replace(base, dimension="vertices", value=str(v), n_vertices=int(v))
            for v in sweep.get("vertices", ())]
    pts += [dataclasses.replace(base, dimension="views", value=str(v), n_views=int(v))
            for v in sweep.get("views", ()) if int(v) < n_views]
    if ok:
        pts += [dataclasses.replace(base, dimension="kernel", value="none" if int(k) == 0 else f"{k}x{k}",
                                    kernel_size=int(k)) for k in sweep.get("kernel", ()) if int(k) != base_k]
        pts += [dataclasses.replace(base, dimension="detail", value="off" if not d else "on", detail=bool(d))
                for d in sweep.get("detail", ()) if bool(d) != base_d]
        pts += [dataclasses.replace(base, dimension="atlas", value=f"{a}x{a}", atlas_size=int(a))
                for a in sweep.get("atlas", ()) if int(a) != base_a]
    elif sweep.get("kernel"):
        notes.append(f"kernel size {list(sweep['kernel'])} and the detail texture: skipped — {why}; "
                     "every point is processed and relit with the global term only")
    pts += [dataclasses.replace(base, dimension="f_dtype", value=str(d), f_dtype=str(d))
            for d in sweep.get("f_dtype", ()) if d != base.f_dtype]
    pts += [dataclasses.replace(base, dimension="hole_fill", value=f"explicit {n}", solver="explicit",
                                iterations=int(n)) for n in sweep.get("hole_fill", ())]
    if sweep.get("repeat_base", False) and len(pts) > 1:  # the base once more, last: the timing noise
        pts.append(dataclasses.replace(base, value="again"))
    return pts, notes


def pareto_front(cost, error) -> np.ndarray:
    """``(n,) bool``: the points no other point dominates when both ``cost`` and ``error`` are to be
    minimised (another point dominates when it is no worse in both and better in one). Points with a
    non-finite coordinate are never on the front and never dominate."""
    c = np.asarray(cost, np.float64).reshape(-1)
    e = np.asarray(error, np.float64).reshape(-1)
    if c.shape != e.shape:
        raise InputError(f"cost {c.shape} and error {e.shape} differ in length")
    ok = np.isfinite(c) & np.isfinite(e)
    c, e = np.where(ok, c, np.inf), np.where(ok, e, np.inf)
    no_worse = (c[None, :] <= c[:, None]) & (e[None, :] <= e[:, None]) & ok[None, :]
    better = (c[None, :] < c[:, None]) | (e[None, :] < e[:, None])
    return ok & ~(no_worse & better).any(axis=1)


# ------------------------------------------------------------------------------------ measuring

def _dir_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file())


def _cpu_s() -> float:
    """CPU seconds of this process, its threads and its finished children (the atlas subprocess)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def _options(p: Point):
    from ..process.holefill import FillOptions
    from ..process.pipeline import ProcessOptions

    opts = ProcessOptions(f_dtype=p.f_dtype, resume=False)
    if p.solver == "explicit":
        opts.fill = FillOptions(solver="explicit", iterations=int(p.iterations), tolerance=0.0)
    if p.kernel_size is not None:
        opts.local.kernel_size = int(p.kernel_size)
    if p.detail is not None:
        opts.detail = bool(p.detail)
    if p.atlas_size is not None:
        opts.atlas_size = int(p.atlas_size)
    return opts


def _has_local(model) -> bool:
    """The bundle carries an atlas (local kernels and/or the detail texture T_rho)."""
    return getattr(model, "atlas", None) is not None


def relight_images(model, lights, camera, fresnel: bool = True):
    """``(images (n_lights, H, W, 3), mask (H, W), terms)``: the full model (``relight_full``: local
    kernels, F and T_rho) when the bundle has an atlas, else the global term."""
    from ..render import relight
    from ..render.image import render_model_image

    if _has_local(model) and hasattr(relight, "relight_full"):
        rel = relight.relight_full(model, lights, fresnel=fresnel)
        img, mask = render_model_image(model, rel, camera, fresnel)
        terms = "local+global" if getattr(model, "kernel_size", 0) else "global+T_rho"
    else:
        img, mask = render_model_image(model, relight.relight_vertices(model, lights, fresnel), camera, fresnel)
        terms = "global"
    img = np.asarray(img)
    return (img[None] if img.ndim == 3 else img), np.asarray(mask, bool), terms


def relight_ms_per_frame(model, targets, fresnel: bool = True, reps: int = 3) -> float:
    """Milliseconds per frame (one light, one image from its camera): best of ``reps`` per light, mean
    over the lights of ``targets`` (warm: call after a first render)."""
    per = []
    for tg in targets:
        for l in tg.lights:
            best = float("inf")
            for _ in range(max(1, reps)):
                t = time.perf_counter()
                relight_images(model, [l], tg.camera, fresnel)
                best = min(best, time.perf_counter() - t)
            per.append(best)
    return 1e3 * float(np.mean(per)) if per else 0.0


@dataclass
class Target:
    """Held-out lights scored from one camera, with their ground truth: ``truth (n, H, W, 3)``
    radiance, ``mask (H, W)``."""

    camera: object
    lights: list
    truth: np.ndarray
    mask: np.ndarray


def truth_targets(scene, lights, n_samples: int) -> list[Target]:
    """The ground truth of ``lights`` (from the scene's held-out lights), each from its camera
    (``scene.camera_for(name)``: its own ``[evaluate.lights.camera]`` or ``[evaluate.camera]``), one
    :func:`~disco_core.simulate.truth_render.truth_image` per camera."""
    from ..render.image import camera_from_spec
    from ..simulate.truth_render import truth_image

    camera_for = getattr(scene, "camera_for", lambda name: scene.eval_camera)
    groups: dict[int, tuple] = {}
    for l in lights:
        spec = camera_for(l.name)
        groups.setdefault(id(spec), (spec, []))[1].append(l)
    out = []
    for spec, ls in groups.values():
        cam = camera_from_spec(spec)
        img, mask = truth_image(scene.mesh, scene.material, ls, cam, eta=scene.material.eta,
                                fresnel=scene.has("fresnel"), n_samples=n_samples)
        out.append(Target(cam, ls, img, mask))
    return out


def measure_point(capture, p: Point, work: Path, targets: list[Target], fresnel: bool, reps: int = 3,
                  keep: bool = False) -> dict:
    """Process ``capture`` with point ``p`` in ``work`` and score it against the ground truth of
    ``targets`` (:func:`truth_targets`): a row of the table (see :func:`run_accuracy_bench`)."""
    from ..capture.dataset import CaptureDataset
    from ..model.bundle import load_bundle
    from ..process.pipeline import process_capture
    from ..render.evaluate import image_metrics

    ds = CaptureDataset(capture)
    views = None if p.n_views is None else spread_views(ds.views, p.n_views)
    mesh = None if p.n_vertices is None else decimate(ds.mesh, p.n_vertices)
    shutil.rmtree(work, ignore_errors=True)
    sub = capture_subset(capture, work / "capture", views, mesh)
    bundle = work / "model.disco"
    t, cpu = time.perf_counter(), _cpu_s()
    stats = process_capture(sub, bundle, _options(p))
    process_s, process_cpu_s = time.perf_counter() - t, _cpu_s() - cpu
    model = load_bundle(bundle)
    scores, terms, n_pix = {}, "global", {}
    t = time.perf_counter()
    for tg in targets:  # the first render also warms the caches and the BVH
        img, mask, terms = relight_images(model, tg.lights, tg.camera, fresnel)
        m = mask & tg.mask
        for i, l in enumerate(tg.lights):
            scores[l.name] = image_metrics(img[i], tg.truth[i], m)
            n_pix[l.name] = int(m.sum())
    first_ms = 1e3 * (time.perf_counter() - t)
    names = [l.name for tg in targets for l in tg.lights]
    row = {"dimension": p.dimension, "value": p.value, "n_vertices": int(model.mesh.n_vertices),
           "n_views": len(views) if views is not None else len(ds.views),
           "kernel_size": int(getattr(model, "kernel_size", 0) or 0),
           "detail": getattr(model, "T_rho", None) is not None,
           "atlas_size": int(model.atlas.size) if getattr(model, "atlas", None) is not None else 0,
           "f_dtype": p.f_dtype, "hole_fill": p.solver if p.solver == "direct" else f"explicit {p.iterations}",
           "terms": terms, "process_s": process_s, "process_cpu_s": process_cpu_s,
           "process_stages": {k: float(v) for k, v in stats["stages"].items()},
           "model_mb": _dir_bytes(bundle) / 1e6,
           "relight_ms_per_frame": relight_ms_per_frame(model, targets, fresnel, reps),
           "relight_first_ms": first_ms,
           "rel_rmse": {n: float(scores[n]["rel_rmse"]) for n in names},
           "psnr_db": {n: float(scores[n]["psnr_db"]) for n in names},
           "mean_ratio": {n: float(scores[n]["mean_ratio"]) for n in names},
           "n_pixels": n_pix, "observed_fraction": float(stats.get("observed_fraction", 0.0))}
    row["rel_rmse_mean"] = float(np.mean(list(row["rel_rmse"].values()))) if names else 0.0
    del model
    if not keep:
        shutil.rmtree(work, ignore_errors=True)
    return row


# ------------------------------------------------------------------------------------------- driver

def _warm_up(capture, work: Path, base: Point) -> None:
    """One untimed processing of a tiny part of the capture (one view, a coarse mesh), so that the
    first measured point does not pay for imports, caches and first calls."""
    from ..capture.dataset import CaptureDataset
    from ..process.pipeline import process_capture

    ds = CaptureDataset(capture)
    shutil.rmtree(work, ignore_errors=True)
    sub = capture_subset(capture, work / "capture", [0], decimate(ds.mesh, max(ds.mesh.n_vertices // 4, 32)))
    process_capture(sub, work / "model.disco", _options(base))
    shutil.rmtree(work, ignore_errors=True)


def _fingerprint(scene) -> str:
    h = hashlib.sha256(scene.path.read_bytes() if scene.path.is_file() else b"")
    h.update(json.dumps({"cams": [(c.position.tolist(), c.width, c.height, c.fov_x_deg) for c in scene.cameras],
                         "tt": scene.turntable_deg, "step": scene.grid_step_mm, "v": __version__},
                        sort_keys=True).encode())
    return h.hexdigest()


def _capture(scene, out: Path, log: Callable[[str], None]) -> tuple[Path, float]:
    """Simulate the bench capture into ``out/capture``, or reuse it when made from the same scene."""
    from ..simulate.rig import simulate_capture

    cap, stamp = out / "capture", out / "capture.bench.json"
    fp = _fingerprint(scene)
    if (cap / "manifest.json").is_file() and stamp.is_file() and read_json(stamp).get("fingerprint") == fp:
        log(f"reusing the capture in {cap}")
        return cap, float(read_json(stamp).get("simulate_s", 0.0))
    shutil.rmtree(cap, ignore_errors=True)
    shutil.rmtree(Path(str(cap) + ".truth"), ignore_errors=True)
    stamp.unlink(missing_ok=True)
    t = time.perf_counter()
    simulate_capture(scene, cap)
    sim_s = time.perf_counter() - t
    atomic_write_json(stamp, {"fingerprint": fp, "simulate_s": sim_s})
    log(f"simulated the capture in {sim_s:.0f} s")
    return cap, sim_s


def run_accuracy_bench(out, quick: bool = False, docs=None, scene=None, sweep: dict | None = None,
                       n_lights: int | None = None, n_samples: int | None = None, reps: int = 3,
                       kernels: bool | None = None, log: Callable[[str], None] | None = None) -> dict:
    """Run the sweep and write ``out/accuracy_bench.json``, ``out/accuracy-vs-time.md`` and
    ``out/accuracy_pareto.png`` (with ``docs``: also ``docs/accuracy-vs-time.md``,
    ``docs/figures/accuracy_pareto.png`` and ``docs/figures/accuracy_bench.json``).

    ``scene`` (default: :func:`bench_scene` of the demo scene, :data:`QUICK_RIG` with ``quick``) is
    simulated once into ``out/capture`` (reused by a rerun on the same scene); ``sweep`` (default
    :data:`SWEEP` / :data:`QUICK_SWEEP`) lists the values per dimension; ``n_lights`` keeps the
    first held-out lights (``quick``: one); ``n_samples`` the truth renderer's samples; ``kernels``
    False processes and relights global-only (default: when the local term exists). Returns
    ``{"rows": [...], "notes", "lights", "setup", "files"}``; each row holds ``dimension``,
    ``value``, ``n_vertices``, ``n_views``, ``kernel_size``, ``f_dtype``, ``hole_fill``, ``terms``,
    ``process_s``, ``model_mb``, ``relight_ms_per_frame``, ``rel_rmse`` (per light),
    ``rel_rmse_mean`` and ``pareto_process``, ``pareto_relight``, ``pareto_size`` (on the front of
    :data:`FRONTS`).
    """
    from ..capture.dataset import CaptureDataset
    from ..simulate.truth_render import TRUTH_SAMPLES

    log = log or (lambda s: None)
    load0 = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    scene = bench_scene(rig=QUICK_RIG if quick else BENCH_RIG) if scene is None else scene
    sweep = (QUICK_SWEEP if quick else SWEEP) if sweep is None else sweep
    if scene.eval_camera is None or not scene.eval_lights:
        raise InputError("the scene has no [evaluate.camera] or no [[evaluate.lights]]", str(scene.path),
                         "add held-out lights and a camera to score against")
    lights = list(scene.eval_lights)[: (1 if quick else None) if n_lights is None else int(n_lights)]
    fresnel = scene.has("fresnel")
    cap, sim_s = _capture(scene, out, log)
    ds = CaptureDataset(cap)
    t = time.perf_counter()
    targets = truth_targets(scene, lights, n_samples or TRUTH_SAMPLES)
    truth_s = time.perf_counter() - t
    log(f"ground truth for {len(lights)} lights from {len(targets)} cameras in {truth_s:.1f} s (computed once, "
        "shared by all points)")
    points, notes = sweep_points(len(ds.views), sweep, kernels)
    _warm_up(cap, out / "work", points[0])
    rows = []
    for i, p in enumerate(points):
        rows.append(measure_point(cap, p, out / "work", targets, fresnel, reps))
        r = rows[-1]
        log(f"[{i + 1}/{len(points)}] {p.dimension}={p.value}: process {r['process_s']:.1f} s, "
            f"{r['model_mb']:.1f} MB, relight {r['relight_ms_per_frame']:.1f} ms, rel_rmse {r['rel_rmse_mean']:.4f}")
    setup = {"scene": scene.name, "mesh_vertices": int(scene.mesh.n_vertices), "views": len(ds.views),
             "cameras": len(scene.cameras), "turntable_deg": list(scene.turntable_deg),
             "grid_step_mm": scene.grid_step_mm, "frame": [scene.camera.width, scene.camera.height],
             "frames": int(3 * sum(v.lasers.size for v in ds.views)), "simulate_s": sim_s, "truth_s": truth_s,
             "cameras_by_light": {l.name: [int(tg.camera.width), int(tg.camera.height)]
                                  for tg in targets for l in tg.lights},
             "truth_samples": int(n_samples or TRUTH_SAMPLES), "reps": int(reps), "quick": bool(quick),
             "cpu_count": os.cpu_count(), "load_avg_start": load0,
             "load_avg": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
             "blas_threads": {k: os.environ[k] for k in BLAS_ENV if os.environ.get(k)},
             "disco_version": __version__, "numpy": np.__version__}
    result = {"rows": rows, "notes": notes, "lights": [l.name for tg in targets for l in tg.lights], "setup": setup}
    result["files"] = [str(f) for f in write_report(result, out, docs)]
    return result


def write_report(result: dict, out, docs=None) -> list[Path]:
    """Write ``result`` (of :func:`run_accuracy_bench`, or its JSON read back) as
    ``out/accuracy_bench.json``, ``out/accuracy-vs-time.md`` and ``out/accuracy_pareto.png``; with ``docs`` also
    ``docs/accuracy-vs-time.md`` and ``docs/figures/accuracy_pareto.png`` + ``accuracy_bench.json``.
    Returns the files written."""
    from .figures_accuracy import figure_pareto

    result = {k: v for k, v in result.items() if k != "files"}
    err = [r["rel_rmse_mean"] for r in result["rows"]]
    for key, cost in FRONTS.items():
        for r, on in zip(result["rows"], pareto_front([r[cost] for r in result["rows"]], err)):
            r[key] = bool(on)
    dests = [(Path(out), Path(out), "")]  # (markdown folder, figure folder, figure path relative to the markdown)
    if docs is not None:
        dests.append((Path(docs), Path(docs) / "figures", "figures/"))
    files = []
    for doc_dir, fig_dir, rel in dests:
        fig_dir.mkdir(parents=True, exist_ok=True)
        files.append(figure_pareto(fig_dir / FIGURE_NAME, result["rows"]))
        atomic_write_json(fig_dir / JSON_NAME, result)
        atomic_write_bytes(doc_dir / DOC_NAME, markdown(result, rel + FIGURE_NAME).encode())
        files += [fig_dir / JSON_NAME, doc_dir / DOC_NAME]
    return files


# ------------------------------------------------------------------------------------------- report

def _load(v) -> str:
    return "/".join(f"{x:.1f}" for x in v) if v else "?"


def _name(r: dict) -> str:
    if r["dimension"] == "base":
        return "base" if r["value"] in ("-", "") else f"base ({r['value']})"
    return f"{r['dimension']}={r['value']}"


def table_rows(result: dict) -> list[dict]:
    """The markdown table's rows: dimension, value, process s, model MB, relight ms/frame, rel_rmse
    per light and mean, and the Pareto marks (P: processing time, R: relighting time, S: size)."""
    out = []
    for r in result["rows"]:
        d = {"dimension": r["dimension"], "value": r["value"], "vertices": r["n_vertices"], "views": r["n_views"],
             "process s": r["process_s"], "process CPU s": r["process_cpu_s"], "model MB": r["model_mb"],
             "relight ms/frame": r["relight_ms_per_frame"]}
        d.update({f"rel_rmse {n}": r["rel_rmse"][n] for n in result["lights"]})
        d["rel_rmse mean"] = r["rel_rmse_mean"]
        d["front"] = "".join(m for m, k in zip("PRS", FRONTS) if r.get(k)) or "-"
        out.append(d)
    return out


def markdown(result: dict, figure: str) -> str:
    """``accuracy-vs-time.md``: setup, base, the table, the figure, the fronts and the notes."""
    from .bench import table

    s = result["setup"]
    blas = "".join(f", {k}={v}" for k, v in (s.get("blas_threads") or {}).items())
    base = next((r for r in result["rows"] if r["dimension"] == "base"), None)  # the first measurement
    lines = ["# What accuracy costs in time", "",
             "Written by `disco bench accuracy` (`disco_core/report/accuracy_bench.py`)"
             + (" with `--quick`" if s["quick"] else "") + "; regenerate with "
             "`disco bench accuracy --out bench_out/accuracy --docs docs` — do not edit by hand.", "",
             f"One capture of the `{s['scene']}` scene ({s['mesh_vertices']} vertices) on a bench rig: "
             f"{s['cameras']} cameras x {len(s['turntable_deg'])} turntable angles = {s['views']} views, "
             f"{s['frame'][0]}x{s['frame'][1]} frames, laser grid {s['grid_step_mm']} mm, {s['frames']} frames "
             f"(simulated in {s['simulate_s']:.0f} s). Every point processes it with ONE choice changed from "
             "the base and is relit under the scene's held-out lights ("
             + ", ".join(f"`{n}` ({'x'.join(map(str, s['cameras_by_light'][n]))} px)" for n in result["lights"])
             + ", each from its held-out camera); the error is the relative RMSE against the ground truth "
             "rendered from the material field "
             f"(`truth_image`, {s['truth_samples']} surface samples, computed once: the object is the same "
             "for every point).", ""]
    if base is not None:
        kernel = f"kernel {base['kernel_size']}x{base['kernel_size']}" if base["kernel_size"] else "no local term"
        kernel += ", detail texture T_rho" if base.get("detail") else ", no detail texture"
        kernel += f", atlas {base['atlas_size']}x{base['atlas_size']}" if base.get("atlas_size") else ""
        lines += [f"Base: {base['n_vertices']} vertices, {base['n_views']} views, {kernel}, F {base['f_dtype']}, "
                  f"hole filling {base['hole_fill']}, relit with the {base['terms']} term.", ""]
    lines += [table(table_rows(result), "Sweep (one dimension at a time)").strip(), "",
              "front: on the Pareto front of the error against P = processing CPU time, R = relighting time, "
              "S = model size (no other point both cheaper and more accurate).", "",
              f"![error against processing time, relighting time and model size, Pareto fronts]({figure})", ""]
    if base is not None:
        lines += ["Against the base (mean error, processing CPU time, relighting time, size; + = more):", ""]
        pct = lambda a, b: f"{100.0 * (a / b - 1.0):+.0f} %" if b > 0 else "-"
        lines += [f"- {_name(r)}: error {pct(r['rel_rmse_mean'], base['rel_rmse_mean'])}, processing "
                  f"{pct(r['process_cpu_s'], base['process_cpu_s'])}, relighting "
                  f"{pct(r['relight_ms_per_frame'], base['relight_ms_per_frame'])}, size "
                  f"{pct(r['model_mb'], base['model_mb'])}" for r in result["rows"] if r is not base]
        lines.append("")
    for key, what in zip(FRONTS, ("processing CPU time", "relighting time", "model size")):
        on = [_name(r) for r in result["rows"] if r.get(key)]
        lines.append(f"- Pareto front against {what}: " + (", ".join(on) or "none"))
    lines += ["", "## How the points are made", "",
              "- **vertices**: the capture is simulated once on the full mesh (the object) and processed with "
              "the capture's mesh replaced by a quadric decimation (`fast-simplification`): a decimated-model "
              "workflow; the truth is the same object for every resolution.",
              "- **views**: subsets of the same capture's views, spread over turntable angles and cameras "
              "(hard-linked frames, a rewritten manifest).",
              "- **kernel**: kernel size of the local term (§7); **detail**: the detail texture T_rho (§6.3) "
              "off; **atlas**: texels per side of the texture atlas the local term and T_rho live on; "
              "**f_dtype**: storage precision of F; "
              "**hole_fill**: the paper's explicit iteration (tolerance 0) against the direct solve (§6.2).",
              f"- Times: wall-clock on {s['cpu_count']} CPU cores, load average {_load(s.get('load_avg_start'))} at "
              f"the start and {_load(s['load_avg'])} at the end (a machine shared with other jobs: "
              f"compare points, not absolute times), numpy {s['numpy']}{blas}. Processing = the whole "
              "`process_capture` without checkpoint (CPU s: of all its threads and subprocesses); relighting = "
              "one light per frame (irradiance, the model's terms, the image from the light's camera), warm, "
              f"best of {s['reps']}, mean over the lights (the first, cold render of each point, which builds "
              "the operators and caches, is `relight_first_ms` in the JSON)."]
    lines += [f"- {n}" for n in result["notes"]]
    return "\n".join(lines) + "\n"


__all__ = ["BENCH_RIG", "QUICK_RIG", "SWEEP", "QUICK_SWEEP", "Point", "bench_scene", "decimate", "spread_views",
           "capture_subset", "local_term_available", "sweep_points", "pareto_front", "relight_images",
           "relight_ms_per_frame", "measure_point", "run_accuracy_bench", "write_report", "table_rows", "markdown"]
