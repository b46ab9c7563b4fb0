"""The Monte Carlo truth's files in a capture's truth folder (``CAPTURE.truth/``), and reading them back
for evaluation (DESIGN.md "Ground truth and honesty": rendering truth images takes long, evaluation must
not redo it).

- ``montecarlo.json``: the engine, its settings, the walk's counters, the frames' noise estimates;
- ``truth_images/index.json``: per ``[[evaluate.lights]]`` entry its camera (``Camera.to_dict``), image
  files, seconds and the noise floor (RMS of the standard error / RMS of the truth over the fully covered
  object pixels);
- ``truth_images/truth_<light>.exr`` (float RGB radiance, mW mm^-2 sr^-1, the subsurface part only),
  ``truth_<light>_se.exr`` (its per-pixel standard error from independent batches) and
  ``coverage_<light>.npy`` ``(H, W) float64`` (the fraction of each pixel's footprint on the object).
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ...capture.exr import read_rgb, write_rgb
from ...errors import SchemaError
from ...fsutil import atomic_save_npy, atomic_write_json, load_npy, read_json
from ...geometry.frames import Camera, intrinsics, look_at

IMAGES_DIR = "truth_images"
INDEX = "index.json"
FORMAT = "disco-montecarlo-truth-images"
VERSION = 1


def safe_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name) or "light"


def camera_of(spec) -> Camera:
    R, t = look_at(spec.position, spec.target)
    return Camera(intrinsics(spec.width, spec.height, spec.fov_x_deg), R, t, int(spec.width), int(spec.height))


def noise_floor(img: np.ndarray, se: np.ndarray, mask: np.ndarray) -> float:
    """RMS of the standard error / RMS of the truth over ``mask`` (all channels)."""
    m = np.asarray(mask, bool)
    if not m.any():
        return 0.0
    t = np.asarray(img, float)[m]
    s = np.asarray(se, float)[m]
    rms = float(np.sqrt(np.mean(t * t)))
    return float(np.sqrt(np.mean(s * s)) / rms) if rms > 0 else 0.0


def write_eval_truth(scene, truth_dir: Path, progress=None, parts=None) -> dict:
    """Render and write the truth images of every ``[[evaluate.lights]]`` entry from its camera
    (``scene.camera_for``); returns the index written to ``truth_images/index.json``. ``parts``: a
    :class:`~.checkpoint.PartStore` keeping each camera's colours (``eval_gNNN_cC``)."""
    from .boundary import MeshBoundary
    from .capture import render_eval_truth

    out = Path(truth_dir) / IMAGES_DIR
    out.mkdir(parents=True, exist_ok=True)
    s = scene.montecarlo
    seed = int(scene.seed if s.seed is None else s.seed)
    b = MeshBoundary(scene.mesh)
    entries = {}
    groups: dict[int, list] = {}
    for l in scene.eval_lights:
        spec = scene.camera_for(l.name)
        if spec is not None:
            groups.setdefault(id(spec), []).append(l)
    for gi, ls in enumerate(groups.values()):
        spec = scene.camera_for(ls[0].name)
        cam = camera_of(spec)
        r = render_eval_truth(scene, cam, ls, s, seed + 7919 * gi, b, parts, f"eval_g{gi:03d}")
        full = r["coverage"] >= 1.0 - 1e-9
        for j, l in enumerate(ls):
            name = safe_name(l.name)
            write_rgb(out / f"truth_{name}.exr", r["images"][j], storage="float", compression="zips")
            write_rgb(out / f"truth_{name}_se.exr", r["se"][j], storage="float", compression="zips")
            atomic_save_npy(out / f"coverage_{name}.npy", r["coverage"])
            entries[l.name] = {"camera": cam.to_dict(), "image": f"truth_{name}.exr", "se": f"truth_{name}_se.exr",
                               "coverage": f"coverage_{name}.npy", "seconds": round(r["seconds"] / len(ls), 3),
                               "truth_noise": noise_floor(r["images"][j], r["se"][j], full),
                               "image_spp": int(s.image_spp), "batches": int(s.batches), "walk": r["stats"]}
        if progress is not None:
            progress(gi + 1, len(groups))
    index = {"format": FORMAT, "version": VERSION, "method": "path tracing from the camera (backward), "
             "next-event connections through the refractive boundary", "lights": entries}
    atomic_write_json(out / INDEX, index)
    return index


def read_eval_truth(truth_dir: Path, light_name: str, camera: Camera | None = None):
    """``(image (H, W, 3) float32, se (H, W, 3) float32, coverage (H, W), entry dict)`` of a light from a
    truth folder, or None when the folder has no Monte Carlo truth images. ``camera`` (when given) must
    equal the one the image was rendered from (else ``SchemaError``: re-run ``disco simulate``)."""
    root = Path(truth_dir) / IMAGES_DIR
    if not (root / INDEX).is_file():
        return None
    idx = read_json(root / INDEX)
    if idx.get("format") != FORMAT or idx.get("version") != VERSION:
        raise SchemaError(f"unknown truth image index {idx.get('format')!r} v{idx.get('version')!r}", str(root / INDEX))
    e = idx.get("lights", {}).get(light_name)
    if e is None:
        raise SchemaError(f"no Monte Carlo truth image for light {light_name!r}", str(root / INDEX),
                          "re-run `disco simulate` with this light in [[evaluate.lights]]")
    if camera is not None:
        c = Camera.from_dict(e["camera"])
        if (c.width, c.height) != (camera.width, camera.height) or not (
                np.allclose(c.K, camera.K) and np.allclose(c.R, camera.R) and np.allclose(c.t, camera.t)):
            raise SchemaError(f"the truth image of light {light_name!r} was rendered from another camera",
                              str(root / INDEX), "re-run `disco simulate` after changing [evaluate] cameras")
    img = read_rgb(root / e["image"])
    se = read_rgb(root / e["se"])
    cov = load_npy(root / e["coverage"])
    return img, se, cov, e


__all__ = ["write_eval_truth", "read_eval_truth", "noise_floor", "safe_name", "camera_of", "IMAGES_DIR"]
