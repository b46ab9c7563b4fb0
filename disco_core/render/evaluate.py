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

The model is rendered with :func:`~disco_core.render.relight.relight_full` (local + global term,
T_rho; a global-only model renders as the backbone did) — :data:`USE_RELIGHT_FULL` switches back to
the backbone's per-vertex relight. **Baselines** (:func:`baseline_images`), scored on
the same pixels: the model's global term alone (``relight.<light>.global_only.*``) and the best
homogeneous dipole material fitted to the model's F (:mod:`disco_core.render.dipole_fit`, rendered
exactly by the truth renderer: ``relight.<light>.dipole.*``, parameters under ``dipole.*``), with
``global_<light>.exr``, ``dipole_<light>.exr`` and ``baselines_<light>.png`` (truth | full | global
only | dipole, and their error maps). Pixels count when every render hits the object — and, for a
model with a mesh of its own (a scan), where its mesh and the scene's are hit at the same surface
point (:func:`same_surface_mask`).

The bundle's own **closure** (``statistics.closure``: its accepted frames re-rendered by processing,
:mod:`disco_core.process.closure`) is copied into the metrics as ``closure.*`` keys and its figure into
``out_dir/closure.png`` (:func:`closure_metrics`).
"""
from __future__ import annotations

import re
import time
from pathlib import Path
from typing import Callable

import numpy as np

from ..constants import EPS_DIV
from ..errors import InputError, ProcessingError, SchemaError
from ..fsutil import atomic_write_json, read_json
from ..model.bundle import Model, load_bundle
from ..simulate.scene import Scene
from ..simulate.truth_render import TRUTH_SAMPLES, truth_image
from ..simulate.truth_throughput import truth_F
from . import relight as _relight
from .image import camera_from_spec, render_model_image, write_exr_image
from .relight import relight_vertices

#: "near" filled entries of F: within this distance (mm) of the column's vertex
FILLED_NEAR_MM = 10.0
#: floor of F before the log, relative to each column's true peak: the camera's 120 dB. Entries
#: below it are below what a DISCO rig can measure (they are censored, then floored, in processing)
#: and carry no relit energy (< 0.1 % on the demo cow); where truth and model are both under it,
#: they agree
F_LOG_FLOOR_REL = 1e-6
#: a model whose mesh is not the scene's (a scanned mesh, docs/simulation.md "The realism stage") is
#: scored only where both meshes' first hits along a pixel's ray lie within this many pixel footprints
#: of each other: at a contour the two surfaces part, and a ray that grazes one meets the other far
#: behind — such a pixel compares two different surface points
SAME_SURFACE_PX = 1.0
#: meshes whose vertices agree to this (mm) are the same mesh (float32 files round a 60 mm object by ~4e-6)
_SAME_MESH_MM = 1e-4
#: render the model with relight_full (local + global term) when the relight module has it; False:
#: the backbone's per-vertex global term for the full model and the global-only baseline alike
USE_RELIGHT_FULL = True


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


def same_surface_mask(model_mesh, truth_mesh, camera, tol_px: float = SAME_SURFACE_PX):
    """``(H, W) bool``: pixels where ``model_mesh`` and ``truth_mesh`` are hit within ``tol_px`` pixel
    footprints (depth / focal length) of each other; None when the two are the same mesh (then every
    pixel both hit is scored, as always)."""
    if model_mesh is truth_mesh or (np.array_equal(model_mesh.faces, truth_mesh.faces) and np.allclose(
            model_mesh.vertices, truth_mesh.vertices, rtol=0, atol=_SAME_MESH_MM)):
        return None
    from .image import pixel_hits

    hm, _, pm, _, _ = pixel_hits(model_mesh, camera)
    ht, _, pt, _, _ = pixel_hits(truth_mesh, camera)
    tol = float(tol_px) * np.abs(pt @ camera.R[2] + camera.t[2]) / float(camera.K[0, 0])
    return (hm & ht & (np.linalg.norm(pm - pt, axis=1) <= tol)).reshape(camera.height, camera.width)
def closure_metrics(model: Model, out_dir: Path | None = None, bundle: Path | None = None) -> dict:
    """The bundle's own closure (``statistics.closure``, :mod:`disco_core.process.closure`: its accepted
    laser frames re-rendered, no truth needed) as flat ``closure.*`` keys; with ``out_dir``, its figure
    ``diagnostics/closure.png`` is copied there as ``closure.png``. Empty for a bundle without closure."""
    st = (model.meta.get("statistics") or {}).get("closure")
    if not isinstance(st, dict):
        return {}
    from ..process.closure import flat_metrics

    out = flat_metrics(st)
    fig = None if bundle is None else bundle / "diagnostics" / "closure.png"
    if out_dir is not None and fig is not None and fig.is_file():
        from ..fsutil import atomic_write_bytes

        atomic_write_bytes(out_dir / "closure.png", fig.read_bytes())
        out["closure.figure"] = "closure.png"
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


def model_images(model: Model, lights, camera, fresnel: bool = True, terms=None) -> tuple[np.ndarray, np.ndarray]:
    """``(images (n_lights, H, W, 3) float32, mask (H, W) bool)`` of the relit model.

    ``terms``: None for the full model, ``("global",)`` for its global term alone (full F, T_rho), via
    :func:`~disco_core.render.relight.relight_full`; with :data:`USE_RELIGHT_FULL` False (or a relight
    module without it) both are the backbone's per-vertex global term."""
    full = getattr(_relight, "relight_full", None) if USE_RELIGHT_FULL else None
    if full is None:
        return render_model_image(model, relight_vertices(model, lights, fresnel), camera, fresnel)
    relit = full(model, lights, terms=_relight.TERMS if terms is None else terms, fresnel=fresnel)
    return render_model_image(model, relit, camera, fresnel)


def _has_local(model: Model) -> bool:
    has = getattr(_relight, "has_local_term", None)
    return bool(USE_RELIGHT_FULL and has is not None and has(model))


def baseline_images(model: Model, lights, camera, fresnel: bool = True, n_samples: int = TRUTH_SAMPLES,
                    seed: int = 0, full=None, fit=None):
    """The baselines under ``lights`` from ``camera``: ``(images, masks, fit, seconds)``.

    ``images["global_only"]``: the model's global term alone (the full render ``full = (images, mask)``
    is reused when the model has no local term: then they are the same); ``images["dipole"]``: the
    homogeneous dipole fitted to the model's F (:func:`~disco_core.render.dipole_fit.fit_dipole`),
    rendered exactly (:func:`~disco_core.render.dipole_fit.relight_dipole`) — missing, with ``fit``
    the ProcessingError's message, when F has nothing to fit. Pass the ``fit`` of an earlier call
    (another camera) to reuse it. ``masks`` likewise; ``seconds`` per baseline (the dipole's
    includes the fit)."""
    from .dipole_fit import fit_dipole, relight_dipole

    images, masks, sec = {}, {}, {}
    t = time.perf_counter()
    if full is not None and not _has_local(model):
        images["global_only"], masks["global_only"] = full
    else:
        images["global_only"], masks["global_only"] = model_images(model, lights, camera, fresnel, ("global",))
    sec["global_only"] = time.perf_counter() - t
    t = time.perf_counter()
    if fit is None:
        try:
            fit = fit_dipole(model, seed=seed)
        except ProcessingError as exc:  # an empty F: report why instead of a baseline
            fit = str(exc)
    if isinstance(fit, str):
        return images, masks, fit, sec
    images["dipole"], masks["dipole"] = relight_dipole(fit, model.mesh, lights, camera, fresnel, n_samples=n_samples)
    sec["dipole"] = time.perf_counter() - t
    return images, masks, fit, sec


def baseline_metrics(name: str, truth, images: dict, mask, full_rel_rmse: float) -> dict:
    """``relight.<name>.<baseline>.{rel_rmse, psnr_db, mean_ratio}`` and
    ``relight.<name>.<baseline>_over_full`` (its rel. RMSE / the full model's) for one light."""
    out = {}
    for b, img in images.items():
        m = image_metrics(img, truth, mask)
        for k in ("rel_rmse", "psnr_db", "mean_ratio"):
            out[f"relight.{name}.{b}.{k}"] = m[k]
        out[f"relight.{name}.{b}_over_full"] = m["rel_rmse"] / max(full_rel_rmse, EPS_DIV)
    return out


def figure_baselines(path, truth, full, baselines: dict, mask, title: str = "") -> Path:
    """Truth | full model | global only | dipole (one exposure, set by the truth) over their signed
    relative error maps (one colour scale) and rel. RMSE; ``baselines``: name -> image."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..report.figures import relative_error_map, save_figure
    from .image import exposure_for, tonemap

    mask = np.asarray(mask, bool)
    panels = [("full model", full)] + [(n.replace("_", " "), im) for n, im in baselines.items()]
    ex = exposure_for(truth, mask)
    errs = [relative_error_map(im, truth, mask) for _, im in panels]
    v = float(np.clip(max((np.percentile(np.abs(e[mask]), 99) for e in errs), default=0.05) if mask.any() else 0.05,
                      0.05, 1.0))
    n = len(panels) + 1
    fig, ax = plt.subplots(2, n, figsize=(3.1 * n, 6.0))
    ax[0, 0].imshow(tonemap(truth, mask, ex)[0])
    ax[0, 0].set_title("ground truth")
    ax[1, 0].axis("off")
    im = None
    for i, ((label, img), err) in enumerate(zip(panels, errs), start=1):
        rel = image_metrics(img, truth, mask)["rel_rmse"]
        ax[0, i].imshow(tonemap(img, mask, ex)[0])
        ax[0, i].set_title(f"{label}\nrel. RMSE {rel:.3f}", fontsize=9)
        im = ax[1, i].imshow(np.ma.masked_array(err, ~mask), cmap="RdBu_r", vmin=-v, vmax=v)
        ax[1, i].set_title("(render - truth) / truth", fontsize=8)
    for a in ax.ravel():
        a.set_xticks([])
        a.set_yticks([])
    if im is not None:
        fig.colorbar(im, ax=ax[1, 1:].tolist(), fraction=0.03, pad=0.02)
    if title:
        fig.suptitle(title)
    return save_figure(fig, path)


def _diffusion_truth(scene: Scene, truth_dir, ls, cam, fresnel: bool, n_samples: int, progress):
    """The diffusion truth's images of lights ``ls`` from ``cam``: rendered, and cached in the capture's truth
    folder ``truth_dir`` when one is given (keyed by the scene file, the lights, the camera and the samples),
    so that evaluating several models of one capture renders the truth once."""
    import hashlib
    import json

    from ..fsutil import atomic_save_npy, load_npy

    path = None
    if truth_dir is not None and Path(truth_dir).is_dir() and Path(scene.path).is_file():
        key = hashlib.sha256(Path(scene.path).read_bytes() + json.dumps(
            [[l.name for l in ls], cam.to_dict(), int(n_samples), bool(fresnel)], sort_keys=True,
            default=lambda o: np.asarray(o).tolist()).encode()).hexdigest()[:16]
        path = Path(truth_dir) / "diffusion_truth" / f"{key}"
        if (path / "images.npy").is_file() and (path / "mask.npy").is_file():
            return load_npy(path / "images.npy"), load_npy(path / "mask.npy")
    im, mask = truth_image(scene.mesh, scene.material, ls, cam, eta=scene.material.eta, fresnel=fresnel,
                           n_samples=n_samples, progress=progress)
    if path is not None:
        path.mkdir(parents=True, exist_ok=True)
        atomic_save_npy(path / "images.npy", np.asarray(im, np.float32))
        atomic_save_npy(path / "mask.npy", np.asarray(mask, bool))
    return im, mask


def capture_truth_dir(model_path, meta: dict | None = None) -> Path | None:
    """The truth folder next to the capture a bundle was processed from (``provenance.capture`` +
    ``.truth``, relative paths against the bundle's folder), or None when it is not there."""
    try:
        meta = meta if meta is not None else read_json(Path(model_path) / "model.json")
    except (OSError, ValueError, InputError):
        return None
    cap = (meta.get("provenance") or {}).get("capture")
    if not cap:
        return None
    cap = Path(cap)
    if not cap.is_absolute():
        cap = Path(model_path).parent / cap
    d = Path(str(cap) + ".truth")
    return d if d.is_dir() else None


def _mc_truth(scene: Scene, truth_dir, ls, cam):
    """The cached Monte Carlo truth images of lights ``ls`` from ``cam`` (rendered by ``disco simulate``
    into ``truth_dir``): ``(images (n, H, W, 3), mask (H, W) fully covered pixels, se (n, H, W, 3))``."""
    from ..simulate.montecarlo.truth_folder import read_eval_truth

    where = str(scene.path)
    if truth_dir is None:
        raise SchemaError("the scene's truth is Monte Carlo: its truth images are rendered by `disco simulate`",
                          where, "pass the capture's truth folder (disco evaluate --truth CAPTURE.truth)")
    imgs, ses, mask = [], [], None
    for l in ls:
        got = read_eval_truth(Path(truth_dir), l.name, cam)
        if got is None:
            raise SchemaError("no Monte Carlo truth images in the truth folder", str(truth_dir),
                              "run `disco simulate` on the scene (truth = \"montecarlo\", [montecarlo] eval_images)")
        img, se, cov, _ = got
        imgs.append(img)
        ses.append(se)
        full = np.asarray(cov) >= 1.0 - 1e-9  # partly covered silhouette pixels are not scored
        mask = full if mask is None else mask & full
    return np.stack(imgs), mask, np.stack(ses)


def evaluate(model_path, scene: Scene, out_dir, columns: int = 256,
             progress: Callable[[str, int, int], None] | None = None, n_samples: int = TRUTH_SAMPLES,
             figures: bool = True, baselines: bool = True, log: Callable[[str], None] | None = None,
             truth_dir=None) -> dict:
    """Relight the model at ``model_path`` and the truth under ``scene.eval_lights`` from
    ``scene.eval_camera`` (a light with its own ``[evaluate.lights.camera]`` from that camera:
    ``scene.camera_for(name)``); score F on ``columns`` random columns (seeded by ``scene.seed``).

    Returns (and writes as ``out_dir/metrics.json``) a flat dict: ``relight.<light>.rel_rmse``,
    ``.psnr_db``, ``.mean_ratio``, ``.n_pixels`` per light; the ``F.*`` keys of :func:`score_F`;
    ``seconds`` (wall time), ``seconds_truth``, ``figures_dir``, ``n_samples`` and ``figure4`` (the
    Figure 4 file name, None without diagnostics). ``n_samples`` sets the truth renderer's surface
    samples; ``figures=False`` writes only the EXRs and metrics. ``progress(stage, i, n)`` is called
    after each step (stages ``relight``, ``truth``, ``baselines``, ``images``, ``F``).
    ``baselines`` (default True) adds, per light, ``relight.<light>.global_only.*`` and
    ``relight.<light>.dipole.*`` (``rel_rmse``, ``psnr_db``, ``mean_ratio``) and their ratios to the
    full model's rel. RMSE (``..._over_full``), the fit's ``dipole.*`` keys and ``seconds_baselines``
    (see :func:`baseline_images`; ``dipole.error`` instead when F has nothing to fit). ``log(line)``
    receives one line per warning of the dipole fit (:attr:`~disco_core.render.dipole_fit.DipoleFit.warnings`:
    a parameter at its bound, a large energy or shape residual), which ``dipole.warnings`` also holds.
    A bundle that checked itself in processing adds its ``closure.*`` keys (:func:`closure_metrics`).

    A scene whose ``truth = "montecarlo"`` is scored against the truth images ``disco simulate``
    rendered into the capture's truth folder ``truth_dir`` (default: ``CAPTURE.truth`` next to the capture
    the bundle's provenance names, when it exists; never re-rendered here), on the pixels the
    object fully covers; ``relight.<light>.truth_noise`` is the truth's noise floor over the scored
    pixels (RMS of its standard error / RMS of the truth), and F is not scored against the diffusion
    truth (``F.skipped`` says why).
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
    # a light with its own [evaluate.lights.camera] is scored from it (scene.camera_for): one pass per camera
    groups: dict[int, list[int]] = {}
    for i, l in enumerate(lights):
        groups.setdefault(id(scene.camera_for(l.name)), []).append(i)
    img_m, img_t, masks = [None] * len(lights), [None] * len(lights), [None] * len(lights)
    mc = scene.truth == "montecarlo"
    if mc and truth_dir is None:  # default: the capture's own truth folder, named by the bundle's provenance
        truth_dir = capture_truth_dir(model_path, getattr(model, "meta", None))
    noise = [None] * len(lights)
    base, fit, t_base, t_truth = {}, None, {}, 0.0
    for ids in groups.values():  # loop over cameras (one or two)
        ls = [lights[i] for i in ids]
        cam = camera_from_spec(scene.camera_for(ls[0].name))
        im_m, mask_m = model_images(model, ls, cam, fresnel)
        step("relight", 1, 1)
        t1 = time.perf_counter()
        if mc:
            im_t, mask_t, se_t = _mc_truth(scene, truth_dir, ls, cam)
        else:
            im_t, mask_t = _diffusion_truth(scene, truth_dir, ls, cam, fresnel, n_samples,
                                            lambda i, n: step("truth", i, n))
        t_truth += time.perf_counter() - t1
        mask = mask_m & mask_t
        same = same_surface_mask(model.mesh, scene.mesh, cam)  # None unless the model has a mesh of its own
        if same is not None:
            mask = mask & same
        if baselines:
            b_img, masks_b, fit, tb = baseline_images(model, ls, cam, fresnel, n_samples, scene.seed,
                                                      full=(im_m, mask_m), fit=fit)  # one fit, all cameras
            for mb in masks_b.values():
                mask = mask & mb
            for b, im in b_img.items():
                base.setdefault(b, [None] * len(lights))
                for j, i in enumerate(ids):
                    base[b][i] = im[j]
            for k, v in tb.items():
                t_base[k] = t_base.get(k, 0.0) + v
            step("baselines", 1, 1)
        for j, i in enumerate(ids):
            img_m[i], img_t[i], masks[i] = im_m[j], im_t[j], mask
            if mc:
                from ..simulate.montecarlo.truth_folder import noise_floor

                noise[i] = noise_floor(im_t[j], se_t[j], mask)

    metrics: dict = {}
    for i, l in enumerate(lights):
        mask = masks[i]
        if not np.any(np.asarray(img_t[i])[np.asarray(mask, bool)] > 0):  # 0/0 is no score, least of all a perfect one
            raise InputError(f"the truth under light {l.name!r} is black on every compared pixel", str(scene.path),
                             "give the evaluation light an intensity and aim it at the part the camera sees")
        for k, v in image_metrics(img_m[i], img_t[i], mask).items():
            metrics[f"relight.{l.name}.{k}"] = v
        if noise[i] is not None:
            metrics[f"relight.{l.name}.truth_noise"] = noise[i]
        name = _safe_name(l.name)
        write_exr_image(out_dir / f"truth_{name}.exr", img_t[i])
        write_exr_image(out_dir / f"model_{name}.exr", img_m[i])
        bi = {b: im[i] for b, im in base.items()}
        metrics.update(baseline_metrics(l.name, img_t[i], bi, mask, metrics[f"relight.{l.name}.rel_rmse"]))
        for b, prefix in (("global_only", "global"), ("dipole", "dipole")):
            if b in bi:
                write_exr_image(out_dir / f"{prefix}_{name}.exr", bi[b])
        if figures:
            from ..report.figures import figure_relight

            figure_relight(out_dir / f"relight_{name}.png", img_t[i], img_m[i], mask,
                           title=f"{scene.name}: light '{l.name}' ({l.type}), held-out camera")
            if bi:
                figure_baselines(out_dir / f"baselines_{name}.png", img_t[i], img_m[i], bi, mask,
                                 title=f"{scene.name}: light '{l.name}' — full model and baselines")
        step("images", i + 1, len(lights))
    if baselines:
        metrics.update(fit.metrics() if not isinstance(fit, str) else {"dipole.error": fit})
        for w in ([] if isinstance(fit, str) or log is None else fit.warnings):
            log(f"dipole baseline ({fit.mode} fit): warning: {w}")
        metrics["seconds_baselines"] = float(sum(t_base.values()))
    if mc:
        metrics["F.skipped"] = ("the truth is Monte Carlo: F has no diffusion truth_F to be scored against "
                                "(the relit images are the score)")
    else:
        metrics.update(score_F(model, scene.material, columns, seed=scene.seed))
    step("F", 1, 1)
    metrics.update(closure_metrics(model, out_dir if figures else None, Path(model_path)))
    if figures:
        f4 = _figure4(model, out_dir, str(Path(model_path) / "diagnostics"))
        metrics["figure4"] = f4.name if f4 is not None else None
    metrics.update({"truth": scene.truth, "seconds": time.perf_counter() - t0, "seconds_truth": t_truth,
                    "n_samples": int(n_samples),
                    "figures_dir": str(out_dir)})
    atomic_write_json(out_dir / "metrics.json", metrics)
    return metrics


__all__ = ["evaluate", "image_metrics", "score_F", "closure_metrics", "model_images", "baseline_images",
           "baseline_metrics", "figure_baselines", "same_surface_mask", "FILLED_NEAR_MM", "F_LOG_FLOOR_REL",
           "SAME_SURFACE_PX", "USE_RELIGHT_FULL"]
