"""``disco bench compact``: what the compact F (:mod:`disco_core.model.compact`) saves and what it costs.

Two parts:

- :func:`bench_compact_synthetic` (part of ``disco bench all``, ~30 s): the demo cow's synthetic dense F
  (:func:`~disco_core.render.relight_bench.synthetic_F`) compressed with the defaults. It reports the sizes
  of F as float32, float16 and compact, the compression time, ``F Phi`` time for dense (compiled kernel)
  and compact, and the compact ``F Phi``'s relative RMS error under each of the demo scene's held-out
  lights (flux with self-shadows, :func:`~disco_core.render.relight.incident_flux`);
- :func:`bench_compact_models` (``--models DIR ...``, minutes per scene): for validation scene folders
  written by ``disco bench validation`` (``DIR/default.disco`` and ``DIR/default.eval``), the processed
  model rewritten compact and evaluated like the dense one (:func:`~disco_core.report.validation.evaluate_scene`).
  It reports per light the dense and compact relit rel. RMSE against the truth, the added error, and the
  compact image's rel. RMS difference from the dense image. The scene is the folder's name in
  ``disco_core/data/validation``.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from ..errors import InputError


def _rel_rms(a, b) -> float:
    """Relative RMS difference of ``a`` from ``b`` (any equal shapes): :func:`~disco_core.render.evaluate.image_metrics`
    over every element."""
    from ..render.evaluate import image_metrics

    return image_metrics(a, b, np.ones(np.shape(b), bool))["rel_rmse"]


def bench_compact_synthetic(scene=None) -> list[dict]:
    """Rows ``{"F storage", "MB", "1/x of float32", "build s", "F Phi ms (1 light)", "<light> B rel err" ...}``."""
    from ..model.bundle import Model
    from ..model.compact import compress_F
    from ..render.fphi import fphi
    from ..render.relight import incident_flux
    from ..render.relight_bench import synthetic_F
    from ..simulate.scene import default_scene_path, load_scene

    scene = load_scene(default_scene_path()) if scene is None else scene
    mesh = scene.mesh
    N = mesh.n_vertices
    F = synthetic_F(mesh)
    model = Model(mesh, F, np.ones((1, 1), bool), np.ones(N, bool), np.ones(N, np.float32), scene.material.eta)
    phis = {l.name: incident_flux(model, [l], scene.has("fresnel"))[0] for l in scene.eval_lights}
    ref = {k: fphi(F, p[None])[0] for k, p in phis.items()}
    t = time.perf_counter()
    C = compress_F(F, 1.0, mesh.vertices)
    build = time.perf_counter() - t

    def timed(Fx):
        phi = next(iter(phis.values()))[None]
        fphi(Fx, phi)
        best = float("inf")
        for _ in range(9):
            t0 = time.perf_counter()
            fphi(Fx, phi)
            best = min(best, time.perf_counter() - t0)
        return 1e3 * best

    F16 = F.astype(np.float16)
    rows = []
    for label, Fx, nbytes, b in (("float32", F, F.nbytes, float("nan")), ("float16", F16, F16.nbytes, float("nan")),
                                 ("compact", C, C.nbytes, build)):
        row = {"F storage": label, "MB": nbytes / 1e6, "1/x of float32": F.nbytes / nbytes, "build s": b,
               "F Phi ms (1 light)": timed(Fx)}
        for k, p in phis.items():
            row[f"{k} B rel err"] = 0.0 if label == "float32" else _rel_rms(fphi(Fx, p[None])[0], ref[k])
        rows.append(row)
    return rows


def bench_compact_models(folders, out: Path, log=None) -> list[dict]:
    """Rows ``{"scene", "light", "dense", "compact", "added", "compact vs dense", "F MB dense", "F MB compact"}``
    for each validation scene folder in ``folders`` (see the module docstring)."""
    from ..capture.exr import read_rgb
    from ..model.bundle import load_bundle, write_bundle
    from .validation import evaluate_scene, scene_index

    scenes = {s["name"]: s for s in scene_index()}
    out = Path(out)
    rows = []
    for folder in map(Path, folders):
        name = folder.name
        dense, dense_eval = folder / "default.disco", folder / "default.eval"
        if name not in scenes or not (dense / "model.json").is_file() or not (dense_eval / "metrics.json").is_file():
            raise InputError("not a validation scene folder with default.disco and default.eval", str(folder),
                             "run `disco bench validation --out DIR` first and pass DIR/<scene>")
        comp = out / f"{name}_compact.disco"
        m = load_bundle(dense)
        t = time.perf_counter()
        write_bundle(comp, m, "compact")
        build = time.perf_counter() - t
        if log:
            log(f"{name}: compact bundle in {build:.0f} s; evaluating ...")
        met = evaluate_scene(scenes[name], folder, comp, out / f"{name}_compact.eval", log)
        ref = json.loads((dense_eval / "metrics.json").read_text())
        f_dense = 12.0 * m.mesh.n_vertices ** 2 / 1e6
        f_comp = json.loads((comp / "model.json").read_text())["F"]["bytes"] / 1e6
        lights = sorted({k.split(".")[1] for k in met if k.startswith("relight.") and k.endswith(".rel_rmse")
                         and k.count(".") == 2})
        for light in lights:
            a, b = float(ref[f"relight.{light}.rel_rmse"]), float(met[f"relight.{light}.rel_rmse"])
            img_d = np.asarray(read_rgb(dense_eval / f"model_{light}.exr"), np.float64)
            img_c = np.asarray(read_rgb(out / f"{name}_compact.eval" / f"model_{light}.exr"), np.float64)
            rows.append({"scene": name, "light": light, "dense": a, "compact": b, "added": b - a,
                         "compact vs dense": _rel_rms(img_c, img_d),
                         "mean ratio dense": float(ref[f"relight.{light}.mean_ratio"]),
                         "mean ratio compact": float(met[f"relight.{light}.mean_ratio"]),
                         "F MB dense": f_dense, "F MB compact": f_comp, "build s": build})
    return rows


SYNTH_TITLE = ("Compact F on the demo cow (2930 vertices, SYNTHETIC dense F; defaults tol 0.003, leaves of 32, "
               "eta 0.5; F Phi best of 9)")
MODELS_TITLE = "Compact F on processed validation models: relit rel. RMSE against the truth, dense and compact"

__all__ = ["bench_compact_synthetic", "bench_compact_models", "SYNTH_TITLE", "MODELS_TITLE"]
