"""Image formation by light tracing: every real collision connects to the cameras (paper §3 Eq. 1:
what a camera pixel records of the light leaving the object).

A pixel's value is the **mean radiance over its footprint** (the box filter over the pixel's solid
angle, pinhole ``geometry.frames.Camera``): a connection that delivers irradiance ``E`` at the camera
centre from exit point ``y`` lands in the pixel that sees ``y`` and adds ``E / Omega_pix`` there, with
``Omega_pix = cos^3(theta) / (f_x f_y)`` the solid angle of that pixel (theta: angle to the optical
axis). A pixel on the silhouette is partly covered and records less than its object part's radiance:
:func:`coverage` gives the covered fraction, so evaluation can score only fully covered pixels.

:class:`CameraHooks` is the walk's :class:`~.walk.Hooks` for this: connection roulette by depth
(:func:`~.connect.roulette`), one :func:`~.connect.connect` per camera, and a splat into the images of
the photon's source, ``images[src, camera, pixel]`` (mW mm^-2 sr^-1 per unit of the source weights).
"""
from __future__ import annotations

import numpy as np

from ...geometry.frames import Camera
from .connect import connect, roulette
from .constants import CONNECT_DEPTH_MFP
from .walk import Hooks


class CameraHooks(Hooks):
    """Accumulates ``images (n_src, n_cam, H*W) float64`` from the connections of every collision.

    All cameras share one size ``(H, W)``. ``connect_probability`` (<= 1) thins the connections at
    every depth (unbiased, weight 1/q); ``depth_mfp`` is the always-connected depth of the roulette.
    """

    def __init__(self, boundary, medium, cameras: list[Camera], n_src: int, depth_mfp: float = CONNECT_DEPTH_MFP,
                 connect_probability: float = 1.0, neighbours: int = 2):
        if not cameras:
            raise ValueError("CameraHooks needs at least one camera")
        H, W = cameras[0].height, cameras[0].width
        if any((c.height, c.width) != (H, W) for c in cameras):
            raise ValueError("all cameras of one CameraHooks must have the same size")
        self.boundary, self.medium, self.cameras = boundary, medium, list(cameras)
        self.H, self.W, self.n_src = H, W, int(n_src)
        self.images = np.zeros((self.n_src, len(cameras), H * W))
        self.depth_mfp, self.q0, self.neighbours = float(depth_mfp), float(connect_probability), int(neighbours)
        self.n_connections = 0
        self.n_solutions = 0

    def scatter(self, src, x, d_in, w, g, rng):
        keep, q = roulette(self.boundary, self.medium, x, rng, self.depth_mfp, self.q0)
        if not keep.size:
            return
        x, d_in, w, src = x[keep], d_in[keep], w[keep] / q, src[keep]
        for ci, cam in enumerate(self.cameras):
            self.n_connections += len(x)
            con = connect(self.boundary, self.medium, x, d_in, g, cam.center, rng, neighbours=self.neighbours)
            if not con.row.size:
                continue
            self.n_solutions += len(con.row)
            pix, omega = pixel_of(cam, con.y)
            ok = pix >= 0
            val = w[con.row[ok]] * con.value[ok] / omega[ok]
            idx = (src[con.row[ok]] * len(self.cameras) + ci) * (self.H * self.W) + pix[ok]
            np.add.at(self.images.reshape(-1), idx, val)  # O(connections), not O(image size)


def pixel_of(cam: Camera, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(pixel (n,) int64 row-major or -1 outside the image, Omega_pix (n,) sr)`` of points ``y (n, 3)``."""
    uv, depth = cam.project(y)
    u = np.rint(uv[:, 0]).astype(np.int64)
    v = np.rint(uv[:, 1]).astype(np.int64)
    ok = (depth > 0) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
    d = y - cam.center
    cos = np.clip(depth / np.maximum(np.linalg.norm(d, axis=1), 1e-300), 1e-6, 1.0)
    omega = cos ** 3 / (cam.K[0, 0] * cam.K[1, 1])
    return np.where(ok, v * cam.width + u, -1), omega


def coverage(boundary, cam: Camera, samples: int = 4) -> np.ndarray:
    """``(H, W) float64`` fraction of each pixel's footprint that sees the object (``samples^2`` rays
    per pixel on a regular grid)."""
    s = (np.arange(samples) + 0.5) / samples - 0.5
    vv, uu = np.mgrid[0:cam.height, 0:cam.width]
    cov = np.zeros(cam.height * cam.width)
    for dv in s:
        for du in s:  # samples^2 passes over all pixels at once
            uv = np.column_stack([uu.ravel() + du, vv.ravel() + dv]).astype(np.float64)
            o, d = cam.pixel_rays(uv)
            cov += boundary.intersect(o, d).hit
    return (cov / samples ** 2).reshape(cam.height, cam.width)


__all__ = ["CameraHooks", "pixel_of", "coverage"]
