"""Images of a relit model from a camera (paper §3.1: the global response is Gouraud-interpolated
between vertices; §8: rendering), EXR/PNG output and camera files.

One ray per pixel centre (``Camera.all_pixel_rays`` + Embree first hits). At a hit with
barycentric coordinates ``b`` in face ``(i, j, k)``:
``L = Ft_o(|n . v|, eta) * (b . B[face]) / pi`` with ``n`` the normalised interpolation of the
vertex normals (smooth shading, as the model's vertices carry the radiosity) and ``v`` the unit
direction to the camera. Pixels that miss the object are 0 and False in the mask.

A full model's :class:`~disco_core.render.relight.Relit` (paper §3.1, §8) renders per pixel as
``L = Ft_o / pi * ((b . B_global[face]) * T_rho(uv) + local(uv))``: the atlas uv of the hit from
``atlas.uv[atlas.uv_faces[face]]`` and the barycentrics, the textures sampled bilinearly and
gutter-aware (:func:`~disco_core.geometry.atlas.sample_atlas`).

PNG previews are tone-mapped: linear radiance times an exposure (by default the one that maps the
``percentile``-th percentile of the object pixels' brightest channel to 1), clipped, sRGB-encoded.
Pass the same exposure to compare images side by side.

Camera files (TOML)::

    [camera]
    position = [x, y, z]      # mm, world (turntable) frame
    target = [x, y, z]
    width = 128
    height = 112
    fov_x_deg = 36.0

or OpenCV's pinhole, as the capture format and ``disco calibrate`` store it (``x_cam = R x_world + t``;
fx != fy, an off-centre principal point and roll allowed; :mod:`disco_core.specs.cameras`)::

    [camera]
    K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]   # pixels
    R = [[...], [...], [...]]                  # world -> camera rotation
    t = [tx, ty, tz]                           # mm
    width = 960
    height = 540
"""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from ..capture.exr import write_rgb
from ..dtypes import IMAGE_DTYPE, finite_or_zero
from ..errors import InputError, SchemaError
from ..fsutil import atomic_write_bytes
from ..geometry.frames import Camera, intrinsics, look_at
from ..geometry.raycast import first_hits
from ..model.bundle import Model
from .. import schema
from ..specs.cameras import CameraSpec, opencv_camera, parse_camera_table
from ..tomlio import read_toml
from .lights import transmittance
from .relight import Relit

#: default percentile of object pixels mapped to white in previews
PREVIEW_PERCENTILE = 99.0


def camera_from_spec(spec: CameraSpec) -> Camera:
    """A :class:`Camera` at ``spec.position`` looking at ``spec.target`` (world frame, +Z up)."""
    R, t = look_at(spec.position, spec.target)
    return Camera(intrinsics(spec.width, spec.height, spec.fov_x_deg), R, t, int(spec.width), int(spec.height))


def load_camera(path: str | Path) -> Camera:
    """Read a camera TOML file (``[camera]`` table, see the module docstring) -> :class:`Camera`."""
    path = Path(path)
    where = str(path)
    raw = read_toml(path, "camera file", "check the path given to --camera")
    if not isinstance(raw.get("camera"), dict):
        raise SchemaError("missing [camera] table", where,
                          "add [camera] with position, target, width, height, fov_x_deg (or K, R, t, width, height)")
    schema.known_keys(raw, ("camera",), where)
    d = raw["camera"]
    if "K" in d or "R" in d or "t" in d:  # OpenCV's form, as calibration stores it
        return Camera(*opencv_camera(d, f"{where} [camera]", min_side=8))
    return camera_from_spec(parse_camera_table(d, where))


def pixel_hits(mesh, camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Cast one ray per pixel: ``(hit (P,) bool, face (P,), point (P,3), bary (P,3), ray dir (P,3))``,
    ``P = height * width`` in row-major order."""
    o, d = camera.all_pixel_rays()
    hit, face, point, bary = first_hits(mesh, o, d)
    return hit, face, point, bary, d


def render_model_image(model: Model, radiosity, camera: Camera, fresnel: bool = True
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Radiance image of the relit model.

    ``radiosity (N, 3)`` -> ``image (H, W, 3) float32``; ``(n_lights, N, 3)`` or a
    :class:`~disco_core.render.relight.Relit` -> ``(n_lights, H, W, 3)`` (one ray cast for all
    lights). Also returns ``mask (H, W) bool`` (pixels on the object). Units mW mm^-2 sr^-1.
    """
    mesh = model.mesh
    relit = radiosity if isinstance(radiosity, Relit) else None
    if relit is not None:
        radiosity = relit.global_vertex
        if relit.atlas is None:
            relit = None
    B = np.asarray(radiosity, dtype=np.float64)
    single = B.ndim == 2 and relit is None
    if single:
        B = B[None]
    if B.ndim != 3 or B.shape[1:] != (mesh.n_vertices, 3):
        raise InputError(f"radiosity has shape {np.shape(radiosity)}, expected ({mesh.n_vertices}, 3) or "
                         f"(n_lights, {mesh.n_vertices}, 3)")
    H, W = camera.height, camera.width
    hit, face, _, bary, d = pixel_hits(mesh, camera)
    idx = np.flatnonzero(hit)
    fv = mesh.faces[face[idx]]  # (h, 3)
    b = bary[idx]
    n = np.einsum("hj,hjk->hk", b, mesh.vertex_normals[fv])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    cos = np.abs(np.einsum("ij,ij->i", n, d[idx]))
    ft = transmittance(cos, model.eta, fresnel)
    if relit is not None:
        Bp = radiosity_at(model, relit, face[idx], b)
    else:
        Bp = np.einsum("hj,lhjc->lhc", b, B[:, fv, :])  # Gouraud interpolation, (n_lights, h, 3)
    img = np.zeros((B.shape[0], H * W, 3), IMAGE_DTYPE)
    img[:, idx] = Bp * (ft / np.pi)[None, :, None]
    img = finite_or_zero(img.reshape(B.shape[0], H, W, 3))
    mask = hit.reshape(H, W)
    return (img[0] if single else img), mask


def _sampling(atlas, uv: np.ndarray):
    """:func:`~disco_core.geometry.atlas.sampling_matrix` of ``uv`` (bilinear, gutter-aware), kept for
    the last ``uv`` seen with this atlas: a fixed camera relit frame after frame builds it once."""
    from ..geometry.atlas import sampling_matrix
    from .lightmap import object_cache

    cache = object_cache(atlas)
    key = (uv.shape, hash(np.ascontiguousarray(uv).tobytes()))
    if cache.get("sampling_key") != key:
        cache["sampling"] = sampling_matrix(atlas, uv).astype(np.float32)
        cache["sampling_key"] = key
    return cache["sampling"]


def radiosity_at(model: Model, relit: Relit, face, bary) -> np.ndarray:
    """Radiosity (mW/mm^2) of a relit model at surface points ``face (P,)``, ``bary (P, 3)``:
    ``(n_lights, P, 3) float64`` = Gouraud(global) x T_rho(uv) + local(uv) (textures bilinear,
    gutter-aware, :func:`~disco_core.geometry.atlas.sampling_matrix`: the textures' chart texels are
    read, finite by construction); Gouraud(global) alone for a Relit without atlas."""
    face = np.asarray(face, np.int64)
    bary = np.asarray(bary, np.float64)
    fv = model.mesh.faces[face]
    Bp = np.einsum("hj,lhjc->lhc", bary, np.asarray(relit.global_vertex, np.float64)[:, fv, :])
    atlas = relit.atlas
    if atlas is None or len(face) == 0:
        return Bp
    from ..geometry.atlas import surface_to_uv

    S = int(atlas.size)
    M = _sampling(atlas, surface_to_uv(atlas, face, bary))
    if relit.T_rho is not None:
        Bp = Bp * (M @ np.asarray(relit.T_rho, np.float32).reshape(S * S, 3))[None]
    if relit.local_texels is not None:
        nL = relit.local_texels.shape[0]
        tex = np.ascontiguousarray(relit.local_texels.transpose(1, 2, 0, 3)).reshape(S * S, nL * 3)
        Bp = Bp + (M @ tex).reshape(len(face), nL, 3).transpose(1, 0, 2)
    return finite_or_zero(Bp)


def exposure_for(image, mask=None, percentile: float = PREVIEW_PERCENTILE) -> float:
    """Exposure (multiplier) mapping the ``percentile`` of the brightest channel over ``mask`` to 1."""
    img = np.asarray(image, dtype=np.float64)
    m = np.ones(img.shape[:2], bool) if mask is None else np.asarray(mask, bool)
    v = img.max(axis=-1)[m] if m.any() else np.zeros(1)
    ref = float(np.percentile(v, percentile)) if v.size else 0.0
    return 1.0 / ref if ref > 0 and np.isfinite(ref) else 1.0


def srgb_encode(x) -> np.ndarray:
    """Linear [0, 1] -> sRGB-encoded [0, 1] (IEC 61966-2-1 curve)."""
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def tonemap(image, mask=None, exposure: float | None = None, background=(0.0, 0.0, 0.0)
            ) -> tuple[np.ndarray, float]:
    """``image (H, W, 3)`` radiance -> ``(uint8 (H, W, 3) sRGB, exposure used)``."""
    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 3 or img.shape[2] != 3:
        raise InputError(f"image has shape {img.shape}, expected (H, W, 3)")
    ex = exposure_for(img, mask) if exposure is None else float(exposure)
    out = srgb_encode(finite_or_zero(img * ex))
    if mask is not None:
        out[~np.asarray(mask, bool)] = np.asarray(background, float)
    return np.round(out * 255.0).astype(np.uint8), ex


def write_png(path: str | Path, rgb8: np.ndarray) -> Path:
    """Write an ``(H, W, 3) uint8`` image as PNG, atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.image as mpimg

    buf = io.BytesIO()
    mpimg.imsave(buf, np.ascontiguousarray(rgb8), format="png")
    atomic_write_bytes(path, buf.getvalue())
    return Path(path)


def write_preview(path: str | Path, image, mask=None, exposure: float | None = None) -> float:
    """Tone-map ``image`` and write it as PNG; returns the exposure used."""
    rgb8, ex = tonemap(image, mask, exposure)
    write_png(path, rgb8)
    return ex


def write_exr_image(path: str | Path, image) -> Path:
    """Write an ``(H, W, 3)`` radiance image as a float RGB EXR (lossless)."""
    img = np.asarray(image, dtype=np.float32)
    if img.ndim != 3 or img.shape[2] != 3:
        raise InputError(f"image has shape {img.shape}, expected (H, W, 3)", str(path))
    write_rgb(path, finite_or_zero(img), storage="float", compression="zips")
    return Path(path)


__all__ = ["camera_from_spec", "load_camera", "pixel_hits", "render_model_image", "radiosity_at", "exposure_for",
           "srgb_encode", "tonemap", "write_png", "write_preview", "write_exr_image", "PREVIEW_PERCENTILE"]
