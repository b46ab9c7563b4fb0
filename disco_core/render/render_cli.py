"""``disco render``: relight a model bundle under lights from TOML files and write an image (paper §8).

    disco render cow.disco --light spot.toml [--light more.toml] --camera view.toml --out relit.exr

:func:`render_bundle` loads the bundle with F memory-mapped (float32 or float16; F is read in
blocks of rows, :func:`~disco_core.render.relight.apply_F`), reads every light of every light file
(:func:`~disco_core.render.lights.load_lights`) and the camera file
(:func:`~disco_core.render.image.load_camera`), relights the vertices (``B = F Phi`` per light,
summed: light is additive), Gouraud-shades the image from the camera
(:func:`~disco_core.render.image.render_model_image`) and writes

- ``OUT.exr``: float RGB radiance in mW mm^-2 sr^-1 (lossless, ZIPS), atomically;
- ``OUT.png`` beside it: an sRGB preview with the exposure that maps the 99th percentile of the
  object's brightest channel to white.

Departure from the paper: only the global term (F) is rendered; the local 7x7 kernels of §7 and the
detail texture of §6.3 are not in this model version, so ``terms`` other than ``"global"`` are refused.
The Fresnel factors of Eq. 1 apply (a real surface); ``fresnel=False`` drops them, for a model of a
scene simulated without the ``fresnel`` effect.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..errors import DiscoError, InputError
from ..model.bundle import load_bundle
from .image import load_camera, render_model_image, write_exr_image, write_preview
from .lights import check_lights, load_lights
from .relight import relight_vertices

#: the terms this model version can render
SUPPORTED_TERMS = ("global",)


def _check_terms(terms: str) -> str:
    t = str(terms).strip().lower()
    if t not in SUPPORTED_TERMS:
        raise InputError(f"--terms {terms!r}: local/detail terms (paper §6.3, §7) are not in this model yet",
                         fix="render the global term: --terms global")
    return t


def render_bundle(bundle, light_paths: list[Path], camera_path: Path, out: Path, terms: str = "global",
                  fresnel: bool = True) -> dict:
    """Relight the bundle at ``bundle`` under all lights of ``light_paths`` (summed) from the camera
    in ``camera_path``; write ``out`` (``.exr``, float RGB radiance) and ``out`` with ``.png``.

    Returns stats: ``seconds`` (wall time), ``pixels`` (width x height), ``object_pixels`` (pixels
    on the object), ``width``, ``height``, ``lights`` (count), ``light_names``, ``terms``,
    ``exposure`` (of the preview), ``F_dtype``, ``exr`` and ``png`` (paths as strings).
    Raises ``InputError``/``SchemaError`` naming the file for a missing or bad bundle, light file,
    camera file or output path, a light inside the object, or a camera that sees none of it.
    """
    t0 = time.perf_counter()
    terms = _check_terms(terms)
    out = Path(out)
    if out.suffix.lower() != ".exr":
        raise InputError("the output must be an OpenEXR file", str(out), "name it *.exr (a PNG preview is written beside it)")
    light_paths = [Path(p) for p in light_paths]
    if not light_paths:
        raise InputError("no light files given", fix="pass --light FILE.toml (repeatable)")
    per_file = [(p, load_lights(p)) for p in light_paths]  # file errors name the file
    camera_path = Path(camera_path)
    camera = load_camera(camera_path)
    model = load_bundle(bundle, mmap=True)
    lights = []
    for p, ls in per_file:
        try:
            lights += check_lights(model.mesh, ls)
        except DiscoError as exc:  # a light that does not fit this object: name its file
            raise type(exc)(exc.what, f"{p} ({exc.where})" if exc.where else str(p), exc.fix) from exc

    B = relight_vertices(model, lights, fresnel).astype(np.float64).sum(axis=0)  # (N, 3): light adds up
    image, mask = render_model_image(model, B, camera, fresnel)
    if not mask.any():
        raise InputError("the camera sees none of the object", str(camera_path),
                         "aim the camera's target at the object (mm, world frame)")
    write_exr_image(out, image)
    png = out.with_suffix(".png")
    exposure = write_preview(png, image, mask)
    return {"seconds": time.perf_counter() - t0, "pixels": int(camera.width * camera.height),
            "object_pixels": int(mask.sum()), "width": int(camera.width), "height": int(camera.height),
            "lights": len(lights), "light_names": [l.name for l in lights], "terms": terms,
            "exposure": float(exposure), "F_dtype": str(model.F.dtype), "exr": str(out), "png": str(png)}


__all__ = ["render_bundle", "SUPPORTED_TERMS"]
