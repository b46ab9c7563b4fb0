"""Precomputed environment transfer: a new or rotated sky in one dot product per texel (paper §8 relights
by rendering a light map first; an environment is a departure the paper does not cover).

The light entering the surface at a chart texel ``p`` of the atlas under a distant sky ``L`` is
``Ein(p) = integral L(w) <N . w>_+ F_t(<N . w>) V(p, w) dw`` (:mod:`.lights`; ``V`` the self-shadowing).
Everything but ``L`` depends on the model alone, so it is projected once onto real spherical harmonics
(:mod:`.sh`) up to ``order``:

    T_j(p) = sum_k (4 pi / K) c_k F_t(c_k) V_k(p) Y_j(w_k)      (K Fibonacci directions, shadow rays)

and then ``Ein(p) = sum_j T_j(p) L_j`` with ``L_j`` the sky's coefficients (:func:`environment_coefficients`:
an image's pixels weighted by their solid angles, or a lobe on a fine direction set; rotation about +Z is
exact on the coefficients, :func:`~.sh.rotate_z`). The light map, the local kernels and ``F Phi`` follow as
for any light (:func:`~.lightmap.light_map` with ``env_transfer=``).

The cost of speed is band-limiting: shadows and the cosine's edge are cut at ``order`` (default
:data:`~disco_core.constants.ENV_SH_ORDER`), so a small bright sun is blurred by about ``180 / order``
degrees; ``disco bench environment`` measures the error against the exact per-direction sum. Building the
transfer casts ``n_chart * K / 2`` shadow rays once per model (cached with the model).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..constants import ENV_DIRECTIONS, ENV_RAY_BLOCK, ENV_SH_ORDER, RAY_OFFSET_MM
from ..errors import InputError
from ..geometry.occluders import shadow_mesh
from ..geometry.raycast import any_hit
from ..specs.lights import LightSpec
from .lights import fibonacci_directions, transmittance
from .sh import n_coefficients, rotate_z, sh_basis

#: directions a lobe sky is projected with (its coefficients; exact to ~1e-4 for kappa <= 64)
_LOBE_PROJECTION_DIRECTIONS = 16384
#: an image is box-filtered to at most this width before its projection (order <= 24 needs far less)
_IMAGE_PROJECTION_WIDTH = 512


def environment_coefficients(light: LightSpec, order: int) -> np.ndarray:
    """``((order + 1)^2, 3) float64``: the real-harmonic coefficients of an environment light's radiance
    (mW mm^-2 sr^-1), tint, strength and rotation included. The unrotated image's projection is cached on
    the LightSpec, so a rotated copy of the light costs one :func:`~.sh.rotate_z`."""
    if light.type != "environment":
        raise InputError(f"light {light.name!r} is a {light.type} light, not an environment",
                         fix="environment transfer applies to type = 'environment' only")
    from ..specs.emission import environment_image, environment_radiance

    if light.image is None:
        d = fibonacci_directions(_LOBE_PROJECTION_DIRECTIONS)
        return sh_basis(d, order).T @ environment_radiance(light, d) * (4.0 * np.pi / len(d))
    key = ("env_sh", int(order))
    if key not in light._cache:
        light._cache[key] = _image_projection(environment_image(light), int(order))
    tint = np.asarray(light.color, float).reshape(1, 3) * float(light.strength)
    # L(w) = img(Rz(theta) w): the image's function rotated by -theta
    return rotate_z(light._cache[key], -float(light.rotation_deg)) * tint


#: projections of the last few images, by content: a sky turned in Blender is a new LightSpec of the same image
_PROJECTIONS: dict = {}
_PROJECTIONS_KEPT = 4


def _image_projection(image: np.ndarray, order: int) -> np.ndarray:
    """``((order + 1)^2, 3)``: the unrotated image's coefficients (pixels weighted by their solid angles),
    cached by the image's content (CRC-32 and shape) and order."""
    from ..fsutil import crc32
    from ..specs.environment_map import downsample, pixel_directions

    a = np.ascontiguousarray(image, np.float32)
    key = (crc32(a.data), a.shape, int(order))
    if key not in _PROJECTIONS:
        img = downsample(a, _IMAGE_PROJECTION_WIDTH)
        w, omega = pixel_directions(*img.shape[:2])
        if len(_PROJECTIONS) >= _PROJECTIONS_KEPT:
            _PROJECTIONS.pop(next(iter(_PROJECTIONS)))
        _PROJECTIONS[key] = sh_basis(w, order).T @ (img.reshape(-1, 3) * omega[:, None])
    return _PROJECTIONS[key]


@dataclass(eq=False)
class EnvironmentTransfer:
    """The entering-light transfer of a model's chart texels (module docstring).

    ``texel ((n_chart, (order + 1)^2) float32``, sr per unit radiance coefficient: ``texel @ L_j`` is the
    entering light in mW/mm^2), ``order``, ``n_dirs`` (directions it was integrated with), ``eta``,
    ``fresnel``, ``occluders`` (ids of the occluder meshes it was built with), ``seconds`` (to build)."""

    texel: np.ndarray
    order: int
    n_dirs: int
    eta: float
    fresnel: bool
    occluders: tuple = ()
    seconds: float = 0.0

    @classmethod
    def build(cls, model, order: int = ENV_SH_ORDER, n_dirs: int = ENV_DIRECTIONS, fresnel: bool = True,
              occluders=()) -> "EnvironmentTransfer":
        """The transfer of ``model``'s chart texels, shadows by the object and ``occluders`` (cached with the
        model per order, directions, Fresnel and occluder set; the last one built is kept)."""
        from .lightmap import check_atlas, object_cache, texel_geometry

        occ = tuple(occluders or ())
        key = ("env_transfer", int(order), int(n_dirs), bool(fresnel), float(model.eta), tuple(id(o) for o in occ))
        cache = object_cache(model)
        if key in cache and cache[key][0] == occ:
            return cache[key][1]
        for old in [k for k in cache if isinstance(k, tuple) and k and k[0] == "env_transfer"]:
            del cache[old]  # a moved occluder is a new one: keep one transfer (tens of MB)
        t0 = time.perf_counter()
        atlas = check_atlas(model)
        P, Nrm, _ = texel_geometry(atlas)
        T = transfer_at(shadow_mesh(model.mesh, occ), P, Nrm, float(model.eta), order, n_dirs, fresnel)
        out = cls(T, int(order), int(n_dirs), float(model.eta), bool(fresnel), tuple(id(o) for o in occ),
                  time.perf_counter() - t0)
        cache[key] = (occ, out)
        return out

    @property
    def nbytes(self) -> int:
        return int(self.texel.nbytes)

    def entering(self, lights) -> np.ndarray:
        """``(n_lights, n_chart, 3) float64`` mW/mm^2: the light entering every chart texel under each
        environment light of ``lights``."""
        C = np.stack([environment_coefficients(l, self.order) for l in lights], axis=0)  # (m, J, 3)
        return np.einsum("tj,mjc->mtc", self.texel, C.astype(np.float32), optimize=True).astype(np.float64)


def transfer_at(mesh, points, normals, eta: float, order: int = ENV_SH_ORDER, n_dirs: int = ENV_DIRECTIONS,
                fresnel: bool = True) -> np.ndarray:
    """``(n, (order + 1)^2) float32``: the entering-light transfer at surface ``points (n, 3)`` mm with
    unit ``normals (n, 3)`` (module docstring), shadow rays against ``mesh`` (the object, or
    :func:`~disco_core.geometry.occluders.shadow_mesh` with its occluders) in blocks of
    :data:`~disco_core.constants.ENV_RAY_BLOCK` pairs."""
    p = np.asarray(points, np.float64)
    n = np.asarray(normals, np.float64)
    dirs = fibonacci_directions(int(n_dirs))
    Y = sh_basis(dirs, order) * (4.0 * np.pi / len(dirs))  # (K, J)
    T = np.zeros((len(p), n_coefficients(order)), np.float32)
    step = max(1, int(ENV_RAY_BLOCK) // len(dirs))
    for a0 in range(0, len(p), step):
        sl = slice(a0, a0 + step)
        c = np.clip(n[sl] @ dirs.T, 0.0, 1.0)
        i, k = np.nonzero(c > 0)
        if len(i):
            o = p[sl][i] + n[sl][i] * (RAY_OFFSET_MM * 10) + dirs[k] * RAY_OFFSET_MM
            blocked = any_hit(mesh, o, dirs[k])
            c[i[blocked], k[blocked]] = 0.0
        T[sl] = (c * transmittance(c, eta, fresnel)) @ Y
    return T


__all__ = ["EnvironmentTransfer", "environment_coefficients", "transfer_at"]
