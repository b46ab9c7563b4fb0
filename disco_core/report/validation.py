"""Validation on a family of scenes, tuning and held-out (DESIGN.md "Ground truth and honesty").

``disco bench validation`` (``make validate``) simulates each scene of ``disco_core/data/validation``
(listed with its split in ``index.toml``): realistic captures — a scanned mesh, calibrated cameras and
projector, η a few per cent off, spots 2-3 scan edges apart (the ``[realism]`` of each scene) — with the
diffusion or the independent Monte Carlo truth; processes them with the *default* options of ``disco
process``; evaluates the model, its global term alone and the homogeneous dipole under held-out lights
from a held-out camera; and writes ``docs/validation.md`` with a table per scene, the checks the
product promises on held-out Monte Carlo scenes, and a figure per scene (truth | model | dipole | the
model's error). Defaults are chosen on the ``tuning`` scenes only (``--split tuning --sweep``: the
sweep's table is part of the report); the held-out scenes (and the demo, which keeps its own report) are
only ever reported.

Captures are cached in the output folder (a Monte Carlo capture takes long); models are rebuilt every
run. Every step runs in its own process, so its wall time and peak memory are measured.

**Spot-grid contrast** (the metric for "the laser grid shows as dots"): under the uniform light, the
per-pixel ratio model / truth is compared between pixels whose surface point lies within a quarter of
the spot spacing of a laser spot and pixels farther than half a spacing from every spot:
``median(ratio near) / median(ratio far) - 1``. A model that carries the energy of never-lit columns
has none (|contrast| <= 3 % is the check).
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..fsutil import atomic_write_bytes, atomic_write_json

_DATA = __package__.rsplit(".", 1)[0] + ".data"
SPLITS = ("tuning", "held-out", "all")
#: the light under which the spot-grid contrast is measured, and the smooth one (brightness checks)
UNIFORM_LIGHT, SMOOTH_LIGHT = "uniform", "sky"
#: the checks on held-out Monte Carlo scenes
BRIGHTNESS_TOL, DIPOLE_FACTOR, CLOSURE_TOL, GRID_TOL = 0.03, 0.6, 0.03, 0.03
#: processing variants of the tuning sweep: label -> extra `disco process` arguments
SWEEP = {
    "default": [],
    "paper estimator": ["--global-estimator", "paper"],
    "F on the scan's mesh": ["--f-resolution", "mesh"],
    "transport edge 0.5 spacing": ["--transport-edge", "0.5"],
    "exit factor": ["--exit-factor"],
    "residual trust cv": ["--residual-trust", "cv"],
    "prior alone (trust 0)": ["--residual-trust", "0"],
    "half-space prior": ["--shape-prior", "off"],
    "shape factor by photons": ["--shape-prior", "montecarlo"],
    "radial profile inside the hats": ["--radial-profile", "hat"],
    "per-sample prior fit": ["--prior-fit", "log"],
    "no radial profile": ["--radial-profile", "off"],
    "radial profile at the vertex pair": ["--radial-profile", "vertex"],
    "shape factor of the vertex pair": ["--shape-bound", "1"],
    "shape factor bound 4": ["--shape-bound", "4"],
    "shape factor unbounded": ["--shape-bound", "inf"],
    "no local energy cap": ["--local-energy", "off"],
    "detail texture 0.5": ["--detail-strength", "0.5"],
    "transfer reach 1.5": ["--transfer-reach", "1.5"],
    "transfer reach 3": ["--transfer-reach", "3"],
    "silhouette margin 1": ["--silhouette-margin", "1"],
    "silhouette margin 2": ["--silhouette-margin", "2"],
}


def validation_dir() -> Path:
    return Path(str(resources.files(_DATA).joinpath("validation")))


def scene_index() -> list[dict]:
    """``[{"name", "split", "path"}]`` of the validation scenes (``index.toml``)."""
    d = validation_dir()
    raw = tomllib.loads((d / "index.toml").read_text())
    out = []
    for s in raw.get("scene", []):
        if s.get("split") not in ("tuning", "held-out"):
            raise InputError(f"scene {s.get('name')!r} has split {s.get('split')!r}", str(d / "index.toml"),
                             "use 'tuning' or 'held-out'")
        out.append({"name": str(s["name"]), "split": str(s["split"]), "path": d / f"{s['name']}.toml"})
    return out


#: the child: its peak resident memory (the kernel's high-water mark, which counts the pages of memory-mapped
#: files it touched) and its peak anonymous memory (RssAnon, polled every 0.1 s: what it holds itself); it
#: stops when the bench that started it is gone (killed), instead of running on for hours
_CHILD = ("import os, resource, sys, threading, time\n"
          "peak = [0]\n"
          "parent = os.getppid()\n"
          "def poll():\n"
          "    while True:\n"
          "        if os.getppid() != parent:\n"
          "            os._exit(143)\n"
          "        try:\n"
          "            for line in open('/proc/self/status'):\n"
          "                if line.startswith('RssAnon:'):\n"
          "                    peak[0] = max(peak[0], int(line.split()[1]))\n"
          "        except OSError:\n"
          "            return\n"
          "        time.sleep(0.1)\n"
          "threading.Thread(target=poll, daemon=True).start()\n"
          "from disco_core.cli import main\n"
          "rc = main(sys.argv[1:])\n"
          "print('DISCO_PEAK_KB', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)\n"
          "print('DISCO_PEAK_ANON_KB', peak[0], file=sys.stderr)\n"
          "sys.exit(rc)\n")


def _run(args: list[str], log) -> dict:
    """Run ``disco ARGS`` in a child process: ``{"seconds", "peak_mb", "peak_anon_mb", "stdout"}`` (the child
    reports its own peak resident and anonymous memory, :data:`_CHILD`); raises ``InputError`` with its
    stderr when it fails."""
    t = time.perf_counter()
    p = subprocess.run([sys.executable, "-c", _CHILD, "--quiet", *args], capture_output=True, text=True)
    peak = anon = float("nan")
    lines = []
    for line in p.stderr.splitlines():
        if line.startswith("DISCO_PEAK_KB"):
            peak = float(line.split()[1]) / 1024.0
        elif line.startswith("DISCO_PEAK_ANON_KB"):
            anon = float(line.split()[1]) / 1024.0 or float("nan")
        else:
            lines.append(line)
    if p.returncode != 0:
        raise InputError(f"`disco {' '.join(args)}` failed ({p.returncode}): {' / '.join(lines)[-2000:]}",
                         "validation", "see the message above")
    if log:
        for line in lines[-5:]:
            log(f"    {line}")
    return {"seconds": time.perf_counter() - t, "peak_mb": peak, "peak_anon_mb": anon, "stdout": p.stdout}


def _engine_version(scene: dict) -> int | None:
    """The Monte Carlo truth engine's version for a scene whose truth is ``"montecarlo"`` (None otherwise)."""
    from ..simulate.montecarlo.constants import ENGINE_VERSION

    raw = tomllib.loads(Path(scene["path"]).read_text())
    return ENGINE_VERSION if raw.get("truth") == "montecarlo" else None


def simulate_cached(scene: dict, folder: Path, log) -> dict:
    """The scene's capture in ``folder/capture`` (and ``capture.truth``), simulated once — and again when a
    Monte Carlo capture was made by another version of the truth engine (recorded as ``engine``)."""
    cap, done = folder / "capture", folder / "capture.done.json"
    engine = _engine_version(scene)
    if done.is_file() and (cap / "manifest.json").is_file():
        info = json.loads(done.read_text())
        if engine is None or info.get("engine", 1) == engine:
            return info
        if log:
            log(f"  {scene['name']}: the capture is from version {info.get('engine', 1)} of the Monte Carlo truth "
                f"engine, this is version {engine}: simulating it again")
    for p in (cap, Path(str(cap) + ".truth")):
        shutil.rmtree(p, ignore_errors=True)
    folder.mkdir(parents=True, exist_ok=True)
    if log:
        log(f"  simulate {scene['name']} ...")
    r = _run(["simulate", str(scene["path"]), "--out", str(cap), "--resume"], log)
    info = {"seconds": r["seconds"], "peak_mb": r["peak_mb"]}
    if engine is not None:
        info["engine"] = engine
    atomic_write_json(done, info)
    return info


def spot_grid_contrast(model, ratio_img: np.ndarray, mask: np.ndarray, camera, spot_points: np.ndarray,
                       spacing: float) -> float:
    """The module docstring's contrast: ``ratio_img (H, W)`` model / truth (luminance), ``mask (H, W)``."""
    from scipy.spatial import cKDTree

    from ..render.image import pixel_hits

    hit, _, pts, _, _ = pixel_hits(model.mesh, camera)
    sel = mask.ravel() & hit
    if not sel.any() or len(spot_points) == 0 or spacing <= 0:
        return float("nan")
    d, _ = cKDTree(spot_points).query(pts[sel])
    r = ratio_img.ravel()[sel]
    near, far = r[d < 0.25 * spacing], r[d > 0.5 * spacing]
    if near.size < 20 or far.size < 20:
        return float("nan")
    return float(np.median(near) / np.median(far) - 1.0)


def evaluate_scene(scene: dict, folder: Path, bundle: Path, out: Path, log) -> dict:
    """Evaluate ``bundle`` against the scene's truth; add the spot-grid contrast and the closure."""
    from ..capture.dataset import CaptureDataset
    from ..capture.exr import read_rgb
    from ..model.bundle import load_bundle
    from ..process.transport import nearest_spacing_mm, predicted_spot_points
    from ..render.evaluate import evaluate
    from ..render.image import camera_from_spec
    from ..simulate.scene import load_scene

    sc = load_scene(scene["path"])
    cap = folder / "capture"
    truth = Path(str(cap) + ".truth")
    m = evaluate(bundle, sc, out, truth_dir=truth if truth.is_dir() else None, log=log)
    model = load_bundle(bundle)
    names = [l.name for l in sc.eval_lights]
    if UNIFORM_LIGHT in names and (out / f"truth_{UNIFORM_LIGHT}.exr").is_file():
        t = np.asarray(read_rgb(out / f"truth_{UNIFORM_LIGHT}.exr"), float).sum(axis=2)
        mo = np.asarray(read_rgb(out / f"model_{UNIFORM_LIGHT}.exr"), float).sum(axis=2)
        mask = (t > 1e-6 * max(t.max(), 1e-30)) & (mo > 0)
        ratio = np.where(mask, mo / np.maximum(t, 1e-30), 0.0)
        ds = CaptureDataset(cap)
        pts = predicted_spot_points(ds, model.mesh)
        m["spot_grid_contrast"] = spot_grid_contrast(model, ratio, mask, camera_from_spec(sc.camera_for(UNIFORM_LIGHT)),
                                                     pts, nearest_spacing_mm(pts))
    if sc.truth == "montecarlo":
        m.update(column_light_ratio(model, sc))
    return m


#: vertices of the truth mesh whose columns are checked against the Monte Carlo truth, photons per colour
COLUMN_LIGHT_POINTS, COLUMN_LIGHT_PHOTONS = 40, 4000


def column_light_ratio(model, scene, n_points: int = COLUMN_LIGHT_POINTS, photons: int = COLUMN_LIGHT_PHOTONS,
                       seed: int = 0) -> dict:
    """The model's column totals ``sum_r F[r, k] A_r`` over the Monte Carlo truth's at ``n_points``
    vertices of the truth mesh (the model's nearest vertex; :mod:`..simulate.montecarlo.column_light`):
    ``{"columns.light_ratio_median": [r, g, b], "columns.light_ratio_iqr": [[p25 ...], [p75 ...]],
    "columns.truth_total_median": [...], "columns.points": n}``."""
    from scipy.spatial import cKDTree

    from ..simulate.montecarlo.column_light import scene_column_light

    truth = scene_column_light(scene, n_points, photons, seed)
    _, k = cKDTree(model.mesh.vertices).query(truth["points"])
    A = model.mesh.vertex_areas.astype(np.float64)
    mine = np.stack([A @ np.asarray(model.F_column(int(j)), np.float64) for j in k])
    ratio = mine / np.maximum(truth["total"], 1e-12)
    return {"columns.light_ratio_median": np.median(ratio, axis=0).round(4).tolist(),
            "columns.light_ratio_iqr": np.percentile(ratio, [25, 75], axis=0).round(4).tolist(),
            "columns.truth_total_median": np.median(truth["total"], axis=0).round(4).tolist(),
            "columns.points": int(len(k))}


def process_scene(folder: Path, label: str, args: list[str], log) -> tuple[Path, dict]:
    bundle = folder / f"{_slug(label)}.disco"
    shutil.rmtree(bundle, ignore_errors=True)
    if log:
        log(f"  process ({label}) ...")
    r = _run(["process", str(folder / "capture"), "--out", str(bundle), *args], log)
    return bundle, {"seconds": r["seconds"], "peak_mb": r["peak_mb"]}


def _slug(s: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in s.lower()).strip("_") or "model"


@dataclass
class SceneResult:
    name: str
    split: str
    truth: str
    label: str
    metrics: dict
    process: dict
    simulate: dict
    stats: dict


def run_validation(out: Path, split: str = "held-out", scenes: list[str] | None = None, sweep: bool = False,
                   docs: Path | None = None, log=print, variants: list[str] | None = None) -> list[SceneResult]:
    """Simulate (cached), process and evaluate the scenes of ``split``; with ``sweep``, every variant of
    :data:`SWEEP` (tuning scenes only), or those named in ``variants``. Writes ``out/validation.json`` and,
    with ``docs``, ``docs/validation.md`` and its figures."""
    if split not in SPLITS:
        raise InputError(f"split {split!r}", "disco bench validation", f"use one of {SPLITS}")
    out = Path(out)
    chosen = [s for s in scene_index() if (split == "all" or s["split"] == split)
              and (scenes is None or s["name"] in scenes)]
    if not chosen:
        raise InputError("no validation scene chosen", "disco bench validation", "check --split and --scenes")
    if sweep and any(s["split"] != "tuning" for s in chosen):
        raise InputError("the sweep runs on tuning scenes only", "disco bench validation",
                         "use --split tuning with --sweep (defaults are never chosen on held-out scenes)")
    unknown = sorted(set(variants or []) - set(SWEEP))
    if unknown:
        raise InputError(f"unknown sweep variant(s) {unknown}", "disco bench validation --variants",
                         f"use some of {list(SWEEP)}")
    runs = [(k, v) for k, v in SWEEP.items() if variants is None or k in variants] if sweep else [("default", [])]
    results = []
    for s in chosen:
        folder = out / s["name"]
        sim = simulate_cached(s, folder, log)
        raw = tomllib.loads(Path(s["path"]).read_text())
        for label, args in runs:
            bundle, proc = process_scene(folder, label, args, log)
            if log:
                log(f"  evaluate ({label}) ...")
            met = evaluate_scene(s, folder, bundle, folder / f"{_slug(label)}.eval", log)
            stats = json.loads((bundle / "model.json").read_text()).get("statistics", {})
            results.append(SceneResult(s["name"], s["split"], str(raw.get("truth", "diffusion")), label, met, proc, sim,
                                       {k: stats.get(k) for k in ("global", "closure", "n_vertices", "atlas")}))
            if log:
                log("  " + _summary_line(results[-1]))
    atomic_write_json(out / "validation.json", [r.__dict__ for r in results])
    if docs is not None:
        from .validation_report import write_report

        write_report(results, Path(docs), out, sweep=sweep)
    return results


def report_from_results(out: Path, docs: Path, sweep: bool = False) -> Path:
    """Write the report again from ``out/validation.json`` and the evaluations under ``out`` (nothing is run)."""
    from .validation_report import write_report

    path = Path(out) / "validation.json"
    if not path.is_file():
        raise InputError("no validation results", str(path), "run `disco bench validation --out` on this folder first")
    try:
        results = [SceneResult(**r) for r in json.loads(path.read_text())]
    except (TypeError, ValueError) as e:
        raise InputError(f"unreadable validation results ({e})", str(path), "run `disco bench validation` again") from None
    return write_report(results, Path(docs), Path(out), sweep=sweep)


def _summary_line(r: SceneResult) -> str:
    lights = sorted({k.split(".")[1] for k in r.metrics if k.startswith("relight.") and k.endswith(".rel_rmse")
                     and k.count(".") == 2})
    parts = [f"{l} {r.metrics[f'relight.{l}.rel_rmse']:.3f}/{r.metrics.get(f'relight.{l}.dipole.rel_rmse', float('nan')):.3f}"
             for l in lights]
    return f"{r.name} [{r.label}]: full/dipole " + ", ".join(parts)


__all__ = ["run_validation", "scene_index", "spot_grid_contrast", "SceneResult", "SWEEP", "SPLITS"]
