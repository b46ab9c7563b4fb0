"""Scoring a model against the ground truth under held-out lighting (DESIGN.md "Ground truth and
honesty"; paper §8 rendering, §6 Figure 4).

:func:`evaluate` relights the model (:mod:`disco_core.render.relight`, Gouraud images from
:mod:`disco_core.render.image`) and the ground truth (:mod:`disco_core.simulate.truth_render`) under
the scene's ``[[evaluate.lights]]`` from ``[evaluate.camera]`` — neither is used by the capture —
and scores the global term F against the true hat-averaged throughput on a seeded random subset of
columns. Writes into ``out_dir``:

- ``metrics.json`` (flat, dotted keys, see :func:`evaluate`), atomically;
- per light ``truth_<light>.exr``, ``model_<light>.exr`` (float RGB radiance, mW mm^-2 sr^-1) and
  ``relight_<light>.png`` (truth | model | relative error);
- ``figure4_column.png``: one F column before and after hole filling, when the bundle holds
  ``diagnostics/columns_before`` and ``columns_index``.

Departure: only the global term is scored (the model's local kernels and detail texture are not
rendered here, see render/relight). Pixels count when both renders hit the object.
"""
from __future__ import annotations

import re
import time
from pathlib import Path
from typing import Callable

import numpy as np

from ..constants import EPS_DIV
from ..errors import SchemaError
from ..fsutil import atomic_write_json
from ..model.bundle import Model, load_bundle
from ..simulate.scene import Scene
from ..simulate.truth_render import TRUTH_SAMPLES, truth_image
from ..simulate.truth_throughput import truth_F
from .image import camera_from_spec, render_model_image, write_exr_image
from .relight import relight_vertices

#: "near" filled entries of F: within this distance (mm) of the column's vertex
FILLED_NEAR_MM = 10.0
#: floor of F before the log, relative to each column's true peak: the camera's 120 dB. Entries
#: below it are below what a DISCO rig can measure (they are censored, then floored, in processing)
#: and carry no relit energy (< 0.1 % on the demo cow); where truth and model are both under it,
#: they agree
F_LOG_FLOOR_REL = 1e-6


def image_metrics(model, truth, mask) -> dict:
    """Scores of one render against the truth over ``mask``: ``rel_rmse`` (RMSE / RMS of the truth,
    all channels), ``psnr_db`` (peak = truth's maximum), ``mean_ratio`` (model mean / truth mean),
    ``n_pixels``. Zero-valued truths give 0 ratios instead of NaN."""
    mask = np.asarray(mask, bool)
    m = np.asarray(model, np.float64)[mask]
    t = np.asarray(truth, np.float64)[mask]
    if m.size == 0:
        return {"rel_rmse": 0.0, "psnr_db": 0.0, "mean_ratio": 0.0, "n_pixels": 0}
    rmse = float(np.sqrt(np.mean((m - t) ** 2)))
    rms = float(np.sqrt(np.mean(t**2)))
    peak = float(t.max())
    return {"rel_rmse": rmse / max(rms, EPS_DIV),
            "psnr_db": float(20.0 * np.log10(max(peak, EPS_DIV) / max(rmse, EPS_DIV))) if peak > 0 else 0.0,
            "mean_ratio": float(m.mean() / max(t.mean(), EPS_DIV)) if t.mean() > 0 else 0.0,
            "n_pixels": int(mask.sum())}


def _log_rmse(d: np.ndarray, sel: np.ndarray):
    """RMSE of log differences ``d (N, m, 3)`` over ``sel (N, m)``; None when nothing is selected."""
    if not sel.any():
        return None
    return float(np.sqrt(np.mean(d[sel] ** 2)))


def score_F(model: Model, material_field, columns: int = 256, seed: int = 0) -> dict:
    """Score F against :func:`~disco_core.simulate.truth_throughput.truth_F` on ``columns`` random columns.

    Keys: ``F.observed_fraction`` (all of F), ``F.lit_fraction``, ``F.n_columns``,
    ``F.log_rmse_observed``, ``F.log_rmse_filled``, ``F.log_rmse_filled_near`` (filled entries
    within ``FILLED_NEAR_MM`` of the column vertex), ``F.log_rmse_all`` (natural log, both sides
    floored at ``F_LOG_FLOOR_REL`` of the column's true peak; None where a set is empty) and the
    entry counts ``F.n_observed``, ``F.n_filled``, ``F.n_filled_near``.
    """
    N = model.mesh.n_vertices
    rng = np.random.default_rng(seed)
    cols = np.sort(rng.choice(N, size=min(int(columns), N), replace=False))
    Ft = truth_F(model.mesh, material_field, cols)
    Fm = np.asarray(model.F[:, cols, :], dtype=np.float64) * float(model.F_scale)
    floor = np.maximum(F_LOG_FLOOR_REL * Ft.max(axis=(0, 2)), EPS_DIV)[None, :, None]
    d = np.log(np.maximum(np.where(np.isfinite(Fm), Fm, 0.0), floor)) - np.log(np.maximum(Ft, floor))
    obs = np.asarray(model.observed, bool)[:, cols]
    X = model.mesh.vertices
    near = np.linalg.norm(X[:, None, :] - X[cols][None, :, :], axis=2) < FILLED_NEAR_MM
    sel = {"observed": obs, "filled": ~obs, "filled_near": ~obs & near, "all": np.ones_like(obs)}
    out = {"F.observed_fraction": float(np.mean(model.observed)), "F.lit_fraction": float(np.mean(model.lit)),
           "F.n_columns": int(len(cols))}
    for k, s in sel.items():
        out[f"F.log_rmse_{k}"] = _log_rmse(d, s)
    out.update({"F.n_observed": int(obs.sum()), "F.n_filled": int((~obs).sum()),
                "F.n_filled_near": int((~obs & near).sum())})
    return out


def _safe_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name) or "light"


def _figure4(model: Model, out_dir: Path, where: str) -> Path | None:
    """Figure 4 from the bundle's diagnostics, or None when it has none."""
    from ..report.figures import figure_column

    before = model.diagnostics.get("columns_before")
    index = model.diagnostics.get("columns_index")
    if before is None or index is None:
        return None
    before = np.asarray(before, np.float64)
    index = np.asarray(index, np.int64).reshape(-1)
    N = model.mesh.n_vertices
    if before.ndim != 3 or before.shape[0] != N or before.shape[1] != len(index) or len(index) == 0:
        raise SchemaError(f"diagnostics columns_before has shape {before.shape} for {len(index)} columns of "
                          f"{N} vertices", where, "re-run `disco process`")
    miss = ~np.asarray(model.observed, bool)[:, index] | ~(np.isfinite(before).all(axis=2)) | (before.max(axis=2) <= 0)
    # processing puts the most instructive column first (lit, its diagonal measured, about half
    # of its rows missing); fall back to the lit one with the most missing entries
    lit = np.asarray(model.lit, bool)[index]
    j = 0 if lit[0] and miss[:, 0].mean() < 1.0 else int(np.argmax(np.where(lit, miss.sum(axis=0), -1)))
    k = int(index[j])
    return figure_column(out_dir / "figure4_column.png", model.mesh, np.where(np.isfinite(before[:, j]), before[:, j], 0),
                         model.F_column(k), miss[:, j], k)


def evaluate(model_path, scene: Scene, out_dir, columns: int = 256,
             progress: Callable[[str, int, int], None] | None = None, n_samples: int = TRUTH_SAMPLES,
             figures: bool = True) -> dict:
    """Relight the model at ``model_path`` and the truth under ``scene.eval_lights`` from
    ``scene.eval_camera``; score F on ``columns`` random columns (seeded by ``scene.seed``).

    Returns (and writes as ``out_dir/metrics.json``) a flat dict: ``relight.<light>.rel_rmse``,
    ``.psnr_db``, ``.mean_ratio``, ``.n_pixels`` per light; the ``F.*`` keys of :func:`score_F`;
    ``seconds`` (wall time), ``seconds_truth``, ``figures_dir``, ``n_samples`` and ``figure4`` (the
    Figure 4 file name, None without diagnostics). ``n_samples`` sets the truth renderer's surface
    samples; ``figures=False`` writes only the EXRs and metrics. ``progress(stage, i, n)`` is called
    after each step (stages ``relight``, ``truth``, ``images``, ``F``).
    """
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    where = str(scene.path)
    if not scene.eval_lights:
        raise SchemaError("the scene has no [[evaluate.lights]]", where, "add held-out lights to evaluate with")
    if scene.eval_camera is None:
        raise SchemaError("the scene has no [evaluate.camera]", where, "add a held-out camera to evaluate from")
    step = (lambda s, i, n: progress(s, i, n)) if progress else (lambda s, i, n: None)
    model = load_bundle(model_path)
    lights = scene.eval_lights
    fresnel = scene.has("fresnel")
    cam = camera_from_spec(scene.eval_camera)

    B = relight_vertices(model, lights, fresnel)
    img_m, mask_m = render_model_image(model, B, cam, fresnel)
    step("relight", 1, 1)
    t1 = time.perf_counter()
    img_t, mask_t = truth_image(scene.mesh, scene.material, lights, cam, eta=scene.material.eta, fresnel=fresnel,
                                n_samples=n_samples, progress=lambda i, n: step("truth", i, n))
    t_truth = time.perf_counter() - t1
    mask = mask_m & mask_t

    metrics: dict = {}
    for i, l in enumerate(lights):
        for k, v in image_metrics(img_m[i], img_t[i], mask).items():
            metrics[f"relight.{l.name}.{k}"] = v
        name = _safe_name(l.name)
        write_exr_image(out_dir / f"truth_{name}.exr", img_t[i])
        write_exr_image(out_dir / f"model_{name}.exr", img_m[i])
        if figures:
            from ..report.figures import figure_relight

            figure_relight(out_dir / f"relight_{name}.png", img_t[i], img_m[i], mask,
                           title=f"{scene.name}: light '{l.name}' ({l.type}), held-out camera")
        step("images", i + 1, len(lights))
    metrics.update(score_F(model, scene.material, columns, seed=scene.seed))
    step("F", 1, 1)
    if figures:
        f4 = _figure4(model, out_dir, str(Path(model_path) / "diagnostics"))
        metrics["figure4"] = f4.name if f4 is not None else None
    metrics.update({"seconds": time.perf_counter() - t0, "seconds_truth": t_truth, "n_samples": int(n_samples),
                    "figures_dir": str(out_dir)})
    atomic_write_json(out_dir / "metrics.json", metrics)
    return metrics


__all__ = ["evaluate", "image_metrics", "score_F", "FILLED_NEAR_MM", "F_LOG_FLOOR_REL"]
