"""Environment images: an equirectangular sky (an HDRI), as Blender's world uses it (paper §8: relighting
under new illumination; environment lighting is a departure the paper does not cover).

An ``environment`` light with an ``image`` key (``docs/scene.md``) emits, towards the object, the radiance
``L(w) = strength * tint * img(Rz(rotation) w)`` for a unit direction ``w`` from the surface towards the
sky. The mapping is Cycles' equirectangular one (measured against a Cycles render, and held by a test):

- ``u = 0.5 - atan2(w_y, w_x) / (2 pi)``: the image's centre column looks along +X, ``u = 0.25`` along
  +Y, ``u = 0.75`` along -Y, the left and right edges along -X;
- ``v = 0.5 + asin(w_z) / pi`` counted from the image's *bottom* row: the top row is the zenith (+Z).
  Files store their top row first, so file row ``i`` has ``v = 1 - (i + 0.5) / H``;
- ``rotation_deg`` is the Z rotation of a Mapping node (type *Point*) between the Texture Coordinate
  node's *Generated* vector and the Environment Texture: the image is looked up at ``Rz(rotation) w``.

Images are linear RGB: OpenEXR (``.exr``, channels R, G, B) or Radiance (``.hdr``/``.pic``, read by
OpenCV). Non-finite or negative pixels are refused (an HDRI never has them), as is an image with more than
:data:`MAX_ENV_PIXELS` pixels. Units: the image's values times ``strength`` are mW mm^-2 sr^-1.

Two ways to read the sky, both exact for what they compute:

- :func:`image_radiance` — the radiance in given directions (bilinear, wrapping in ``u``);
- :func:`cell_integrals` — the radiance integrated over the Voronoi cells of a direction set (every image
  pixel, weighted by its solid angle, goes to the direction nearest to it), with each cell's
  radiance-weighted mean direction: a renderer that treats each cell as one directional light then
  conserves the sky's energy exactly and puts a small bright sun where it is, not at the cell's centre.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError

#: file suffixes of environment images
ENV_IMAGE_SUFFIXES = (".exr", ".hdr", ".pic")
#: the largest environment image (pixels; 16k x 8k)
MAX_ENV_PIXELS = 16384 * 8192
#: images are box-filtered down to at most this width before they are integrated over cells
#: (a 1024-direction cell then still holds ~250 pixels)
CELL_IMAGE_WIDTH = 1024


def rotation_z(deg: float) -> np.ndarray:
    """``(3, 3)`` rotation by ``deg`` degrees about +Z (right-handed)."""
    a = np.radians(float(deg))
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def load_environment_image(path: str | Path, name: str = "") -> np.ndarray:
    """``(H, W, 3) float32`` linear radiance of an equirectangular EXR or HDR file, top row first.
    Raises ``InputError`` naming the file for a missing, unreadable, non-RGB, too large, non-finite or
    negative image."""
    path = Path(path)
    what = f"environment image of light {name!r}" if name else "environment image"
    if path.suffix.lower() not in ENV_IMAGE_SUFFIXES:
        raise InputError(f"{what} is neither EXR nor HDR", str(path), "use an equirectangular .exr or .hdr file")
    if not path.is_file():
        raise InputError(f"{what} not found", str(path), "image paths are relative to the file that names them")
    if path.suffix.lower() == ".exr":
        import OpenEXR

        try:  # not capture.exr's frame reader: its errors speak of frames and it refuses NaN before we can locate it
            with OpenEXR.File(str(path), separate_channels=True) as f:
                ch = {k: np.asarray(v.pixels) for k, v in f.channels().items()}
        except Exception as exc:  # OpenEXR raises RuntimeError/OSError variants
            raise InputError(f"{what} unreadable (truncated or not an EXR): {exc}", str(path),
                             "re-export it as a linear RGB EXR") from exc
        if not all(c in ch and ch[c].ndim == 2 for c in "RGB"):
            raise InputError(f"{what} has channels {sorted(ch)}, not R, G, B", str(path),
                             "write a linear RGB EXR (channels R, G, B)")
        img = np.stack([ch[c].astype(np.float32) for c in "RGB"], axis=-1)
    else:
        import cv2

        img = cv2.imread(str(path), cv2.IMREAD_ANYDEPTH | cv2.IMREAD_COLOR)
        if img is None:
            raise InputError(f"{what} is not a readable Radiance HDR file", str(path), "re-export it as .hdr or .exr")
        img = np.ascontiguousarray(img[..., ::-1], np.float32)  # OpenCV reads BGR
    if img.ndim != 3 or img.shape[2] != 3 or min(img.shape[:2]) < 2:
        raise InputError(f"{what} has shape {img.shape}", str(path), "use an RGB image at least 2 x 2 pixels")
    if img.shape[0] * img.shape[1] > MAX_ENV_PIXELS:
        raise InputError(f"{what} has {img.shape[1]} x {img.shape[0]} pixels", str(path),
                         "scale it down to at most 16384 x 8192")
    bad = ~np.isfinite(img) | (img < 0)
    if bad.any():
        i, j = np.argwhere(bad.any(axis=2))[0]
        raise InputError(f"{what} has {int(bad.any(axis=2).sum())} pixels that are negative, NaN or Inf "
                         f"(first at row {i}, column {j})", str(path), "fix or clamp them in the image editor")
    return img


def pixel_directions(H: int, W: int) -> tuple[np.ndarray, np.ndarray]:
    """Directions and solid angles of an ``H x W`` equirectangular image's pixels (file order, top row
    first): ``(w (H*W, 3) float64 unit, omega (H*W,) float64 sr)``; ``omega`` sums to 4 pi exactly."""
    v = 1.0 - (np.arange(H) + 0.5) / H  # from the bottom
    u = (np.arange(W) + 0.5) / W
    lat = (v - 0.5) * np.pi
    lon = (0.5 - u) * 2.0 * np.pi  # atan2(w_y, w_x)
    cl = np.cos(lat)
    w = np.stack(np.broadcast_arrays(cl[:, None] * np.cos(lon)[None, :], cl[:, None] * np.sin(lon)[None, :],
                                     np.sin(lat)[:, None]), axis=-1).reshape(-1, 3)
    edges = np.sin(np.pi / 2 - np.arange(H + 1) * np.pi / H)  # sin(latitude) of the row borders, top first
    band = (edges[:-1] - edges[1:]) * 2.0 * np.pi / W
    omega = np.repeat(band, W)
    return w, omega


def equirect_uv(directions) -> tuple[np.ndarray, np.ndarray]:
    """``(u, v)`` in [0, 1] of unit ``directions (n, 3)`` (module docstring; ``v`` from the bottom)."""
    w = np.asarray(directions, np.float64)
    u = 0.5 - np.arctan2(w[:, 1], w[:, 0]) / (2.0 * np.pi)
    v = 0.5 + np.arcsin(np.clip(w[:, 2], -1.0, 1.0)) / np.pi
    return np.mod(u, 1.0), v


def image_radiance(img: np.ndarray, directions, rotation_deg: float = 0.0) -> np.ndarray:
    """``(n, 3) float64``: the image's value looked up at ``Rz(rotation) w`` for unit ``directions (n, 3)``,
    bilinear (wrapping in ``u``, clamped at the poles)."""
    H, W = img.shape[:2]
    w = np.asarray(directions, np.float64) @ rotation_z(rotation_deg).T
    u, v = equirect_uv(w)
    x = u * W - 0.5
    y = (1.0 - v) * H - 0.5  # file rows, top first
    x0 = np.floor(x).astype(np.int64)
    y0 = np.clip(np.floor(y).astype(np.int64), 0, H - 1)
    y1 = np.clip(y0 + 1, 0, H - 1)
    fx = (x - x0)[:, None]
    fy = np.clip(y - y0, 0.0, 1.0)[:, None]
    xa, xb = np.mod(x0, W), np.mod(x0 + 1, W)
    im = np.asarray(img, np.float64)
    top = im[y0, xa] * (1 - fx) + im[y0, xb] * fx
    bot = im[y1, xa] * (1 - fx) + im[y1, xb] * fx
    return top * (1 - fy) + bot * fy


def downsample(img: np.ndarray, max_width: int = CELL_IMAGE_WIDTH) -> np.ndarray:
    """Box-filter an equirectangular image by an integer factor until it is at most ``max_width`` wide
    (the mean of each block: the integral over the sky is kept up to the rows' solid-angle weights)."""
    img = np.asarray(img, np.float64)
    f = 1
    while img.shape[1] // f > max_width and img.shape[0] // (2 * f) >= 2:
        f *= 2
    if f == 1:
        return img
    H, W = (img.shape[0] // f) * f, (img.shape[1] // f) * f
    return img[:H, :W].reshape(H // f, f, W // f, f, 3).mean(axis=(1, 3))


def cell_integrals(img: np.ndarray, directions, rotation_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """The image integrated over the Voronoi cells of unit ``directions (K, 3)`` (module docstring).

    Returns ``(power (K, 3) float64, centroid (K, 3) float64)``: ``power[k] = sum over the cell's pixels of
    img * omega`` (mW/mm^2 per unit image value; sums to the image's integral over the sphere) and the
    cell's mean direction weighted by the pixels' luminance times solid angle (unit; the cell's own
    direction where the cell is black)."""
    from scipy.spatial import cKDTree

    dirs = np.asarray(directions, np.float64)
    small = downsample(img)
    H, W = small.shape[:2]
    w, omega = pixel_directions(H, W)
    w_world = w @ rotation_z(rotation_deg)  # the pixel seen at world direction d has w = Rz d
    _, k = cKDTree(dirs).query(w_world)
    rad = small.reshape(-1, 3) * omega[:, None]
    K = len(dirs)
    power = np.stack([np.bincount(k, rad[:, c], K) for c in range(3)], axis=1)
    lum = rad.mean(axis=1)
    cen = np.stack([np.bincount(k, lum * w_world[:, c], K) for c in range(3)], axis=1)
    n = np.linalg.norm(cen, axis=1, keepdims=True)
    centroid = np.where(n > 1e-300, cen / np.where(n > 1e-300, n, 1.0), dirs)
    return power, centroid


__all__ = ["load_environment_image", "pixel_directions", "equirect_uv", "image_radiance", "cell_integrals",
           "downsample", "rotation_z", "ENV_IMAGE_SUFFIXES", "MAX_ENV_PIXELS", "CELL_IMAGE_WIDTH"]
