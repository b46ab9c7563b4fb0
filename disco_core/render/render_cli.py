"""``disco render``: relight a model bundle under lights from TOML files and write an image (paper §8).

    disco render cow.disco --light spot.toml [--light more.toml] --camera view.toml --out relit.exr
                           [--terms local,global | global | local] [--occluder vase.ply]
                           [--environment exact | sh]

:func:`render_bundle` loads the bundle with F memory-mapped (float32 or float16; F is read in
blocks of rows), reads every light of every light file (:func:`~disco_core.specs.lights.load_lights`)
and the camera file (:func:`~disco_core.render.image.load_camera`), relights the model
(:func:`~disco_core.render.relight.relight_full`: the light map on the atlas, the local kernels, the
global term ``F Phi`` with T_rho — the terms asked for; a schema-1 bundle without atlas relights its
vertices with F alone), sums the lights (light is additive), shades the image from the camera
(:func:`~disco_core.render.image.render_model_image`: Gouraud global x T_rho + local, per pixel) and
writes

- ``OUT.exr``: float RGB radiance in mW mm^-2 sr^-1 (lossless, ZIPS), atomically;
- ``OUT.png`` beside it: an sRGB preview with the exposure that maps the 99th percentile of the
  object's brightest channel to white.

``terms``: ``"local,global"`` (default; the paper's Figure 10/11 full model), ``"global"`` (the global
term alone, with T_rho) or ``"local"`` (the kernels alone). Asking for the local term from a bundle
without one is refused; the default then renders the global term. The Fresnel factors of Eq. 1
apply (a real surface); ``fresnel=False`` drops them, for a model of a scene simulated without the
``fresnel`` effect.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..errors import DiscoError, InputError
from ..geometry.occluders import load_occluder
from ..model.bundle import load_bundle
from .image import load_camera, render_model_image, write_exr_image, write_preview
from ..specs.check import check_lights
from ..specs.lights import load_lights
from .relight import has_local_term, parse_terms, relight_full

#: the values of ``--terms``
SUPPORTED_TERMS = ("local,global", "global", "local")
#: the values of ``--environment``
ENVIRONMENT_MODES = ("exact", "sh")


def _check_terms(terms) -> tuple[str, ...]:
    """``--terms`` -> a tuple of ``("local", "global")``; InputError naming the flag for anything else."""
    try:
        return parse_terms(terms)
    except InputError as exc:
        raise InputError(f"--terms {terms!r}: {exc.what}", fix="use local,global, global or local") from exc


def render_bundle(bundle, light_paths: list[Path], camera_path: Path, out: Path, terms: str = "local,global",
                  fresnel: bool = True, occluder_paths=(), environment: str = "exact") -> dict:
    """Relight the bundle at ``bundle`` under all lights of ``light_paths`` (summed) from the camera
    in ``camera_path``; write ``out`` (``.exr``, float RGB radiance) and ``out`` with ``.png``.
    ``occluder_paths``: meshes (mm, world frame) that cast shadows on the object
    (:mod:`disco_core.geometry.occluders`); ``environment``: ``"exact"`` or ``"sh"`` (the precomputed
    transfer, :mod:`~disco_core.render.env_transfer`).

    Returns stats: ``seconds`` (wall time), ``pixels`` (width x height), ``object_pixels`` (pixels
    on the object), ``width``, ``height``, ``lights`` (count), ``light_names``, ``terms`` (rendered,
    e.g. ``"local,global"``), ``seconds_relight`` (light map, local and global terms), ``exposure``
    (of the preview), ``F_dtype``, ``exr`` and ``png`` (paths as strings).
    Raises ``InputError``/``SchemaError`` naming the file for a missing or bad bundle, light file,
    camera file or output path, a light or the camera inside the object, or a camera that sees none of it.
    """
    t0 = time.perf_counter()
    terms = _check_terms(terms)
    out = Path(out)
    if out.suffix.lower() != ".exr":
        raise InputError("the output must be an OpenEXR file", str(out), "name it *.exr (a PNG preview is written beside it)")
    light_paths = [Path(p) for p in light_paths]
    if not light_paths:
        raise InputError("no light files given", fix="pass --light FILE.toml (repeatable)")
    if environment not in ENVIRONMENT_MODES:
        raise InputError(f"--environment {environment!r}", fix=f"use one of {', '.join(ENVIRONMENT_MODES)}")
    per_file = [(p, load_lights(p)) for p in light_paths]  # file errors name the file
    occluders = [load_occluder(p) for p in occluder_paths]
    camera_path = Path(camera_path)
    camera = load_camera(camera_path)
    model = load_bundle(bundle, mmap=True)
    from ..specs.check import inside_mesh

    if inside_mesh(model.mesh, np.asarray(camera.center, np.float64)[None])[0]:
        raise InputError(f"the camera at {np.round(camera.center, 2).tolist()} mm is inside the object", str(camera_path),
                         "move its position outside the mesh")
    lights = []
    for p, ls in per_file:
        try:
            lights += check_lights(model.mesh, ls)
        except DiscoError as exc:  # a light that does not fit this object: name its file
            raise type(exc)(exc.what, f"{p} ({exc.where})" if exc.where else str(p), exc.fix) from exc

    if terms == ("local",) and not has_local_term(model):
        raise InputError(f"--terms local: the local term is not in this model (schema "
                         f"{model.meta.get('schema_version')}, kernel size {model.kernel_size})", str(bundle),
                         "render --terms global, or process with a kernel size (--kernel-size 7)")
    t1 = time.perf_counter()
    transfer = None
    has_atlas = getattr(model, "atlas", None) is not None
    if environment == "sh" and any(l.type == "environment" for l in lights) and has_atlas:
        from .env_transfer import EnvironmentTransfer

        transfer = EnvironmentTransfer.build(model, fresnel=fresnel, occluders=occluders)
    relit = relight_full(model, lights, terms, fresnel, env_transfer=transfer, occluders=occluders).summed()
    t_relight = time.perf_counter() - t1
    image, mask = render_model_image(model, relit, camera, fresnel)
    image = image[0]
    mask = np.asarray(mask)
    if not mask.any():
        raise InputError("the camera sees none of the object", str(camera_path),
                         "aim the camera's target at the object (mm, world frame)")
    write_exr_image(out, image)
    png = out.with_suffix(".png")
    exposure = write_preview(png, image, mask)
    return {"seconds": time.perf_counter() - t0, "pixels": int(camera.width * camera.height),
            "object_pixels": int(mask.sum()), "width": int(camera.width), "height": int(camera.height),
            "lights": len(lights), "light_names": [l.name for l in lights], "terms": ",".join(relit.terms),
            "seconds_relight": t_relight, "occluders": len(occluders), "environment": environment,
            "exposure": float(exposure), "F_dtype": str(model.F.dtype), "exr": str(out), "png": str(png)}


__all__ = ["render_bundle", "SUPPORTED_TERMS", "ENVIRONMENT_MODES"]
