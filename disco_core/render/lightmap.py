"""The light map: irradiance on the texture atlas (paper §3.1 and §8, after Lensch et al. 2003).

"The irradiance for all surface areas is collected in a texture atlas in the form of a diffuse light
map" (§3.1); rendering "first render[s] an illumination map of the object" (§8). Here:

- ``E (n_lights, S, S, 3)``: irradiance (mW/mm^2) at every CHART texel's surface point with its
  interpolated normal (``atlas.point``, ``atlas.normal``), shadows included — one call of
  :func:`~disco_core.render.lights.irradiance_and_entering` on the chart texels only (gutter texels
  stand for points of other charts and own no area; empty texels are 0);
- ``flux (n_lights, n_chart, 3)``: the flux entering through each chart texel,
  ``Phi_t = E_t * Ft_i(cos_t, eta) * area_t`` (mW; ``atlas.area`` sums to the mesh area; for an
  environment light ``E_t Ft_i`` is summed over its directions);
- ``vertex_flux (n_lights, N, 3)``: its hat projection onto the mesh vertices,
  ``Phi_k = sum_t b_k(t) Phi_t`` with ``b(t)`` the texel's barycentrics in its face — the flux the
  global term F multiplies (CONTRACTS3 §4). The projection matrix ``H (N x n_chart)`` is built once
  per atlas and cached; it conserves flux (``sum_k Phi_k = sum_t Phi_t``) and, for smooth light,
  ``Phi_k -> E_k Ft_i A_k`` of the vertex relight (:func:`~disco_core.render.relight.incident_flux`).

A **beam** light (:mod:`.lights`: a collimated laser beam, ~1 mm, a few texels across) is evaluated at
the texels like every light, then its texel flux is rescaled to the exact entering power of its
cross-section cubature (:func:`~disco_core.render.lights.beam_cubature`), so the light map and its hat
projection carry ``P F_t``; where the two totals differ by more than
:data:`~disco_core.constants.BEAM_TEXEL_TOLERANCE` (texels too coarse for the beam, or a zero radius)
the cubature's rays are splatted onto their nearest chart texels instead (:func:`beam_texel_flux`).

Departure: the paper renders the light map on graphics hardware with shadow maps; here every chart
texel casts one shadow ray (Embree), which is exact per texel but costs most of a frame at 512^2
(~170k texels on the cow; see ``disco bench relight``).
"""
from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..constants import BEAM_TEXEL_TOLERANCE
from ..dtypes import IMAGE_DTYPE, finite_or_zero
from ..errors import InputError
from ..specs.lights import as_light_list, light_names
from .lights import beam_cubature, irradiance_and_entering

_CACHES: dict[int, tuple] = {}


def object_cache(obj) -> dict:
    """A dict that lives as long as ``obj`` (an atlas, a model): derived arrays are built once."""
    key = id(obj)
    ent = _CACHES.get(key)
    if ent is None or ent[0]() is not obj:
        ent = (weakref.ref(obj), {})
        _CACHES[key] = ent
        weakref.finalize(obj, _CACHES.pop, key, None)
    return ent[1]


def check_atlas(model) -> "object":
    """``model.atlas`` after checking it matches ``model.mesh``; raises InputError when missing or bad."""
    atlas = getattr(model, "atlas", None)
    if atlas is None:
        raise InputError("the model has no texture atlas (a v1, global-only bundle)",
                         fix="re-run `disco process` with an atlas, or render --terms global")
    S = int(atlas.size)
    if atlas.face.shape != (S, S) or atlas.point.shape != (S, S, 3) or atlas.link.shape != (S, S):
        raise InputError(f"atlas arrays do not match its size {S}", fix="rebuild the atlas")
    if atlas.face.size and int(atlas.face.max(initial=-1)) >= model.mesh.n_faces:
        raise InputError(f"atlas refers to face {int(atlas.face.max())} of a mesh with {model.mesh.n_faces} faces",
                         fix="the atlas belongs to another mesh: rebuild it")
    return atlas


def chart_texels(atlas) -> np.ndarray:
    """``(n_chart,) int64`` flat indices ``i * S + j`` of the chart texels, ascending (cached)."""
    c = object_cache(atlas)
    if "chart_ids" not in c:
        ids = np.flatnonzero(np.asarray(atlas.chart_texel, bool).ravel() & (np.asarray(atlas.face).ravel() >= 0))
        c["chart_ids"] = ids.astype(np.int64)
    return c["chart_ids"]


def chart_position(atlas) -> np.ndarray:
    """``(S*S,) int64``: row of each texel in the chart-texel arrays (-1 for gutter/empty), cached."""
    c = object_cache(atlas)
    if "chart_pos" not in c:
        ids = chart_texels(atlas)
        pos = np.full(int(atlas.size) ** 2, -1, np.int64)
        pos[ids] = np.arange(len(ids))
        c["chart_pos"] = pos
    return c["chart_pos"]


def texel_geometry(atlas) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(points (n_chart, 3) float64 mm, normals (n_chart, 3) float64 unit, area (n_chart,) float64 mm^2)``."""
    c = object_cache(atlas)
    if "geometry" not in c:
        ids = chart_texels(atlas)
        p = np.ascontiguousarray(np.asarray(atlas.point, np.float64).reshape(-1, 3)[ids])
        n = np.asarray(atlas.normal, np.float64).reshape(-1, 3)[ids]
        n = np.ascontiguousarray(n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12))
        a = np.maximum(np.asarray(atlas.area, np.float64).ravel()[ids], 0.0)
        c["geometry"] = (p, n, a)
    return c["geometry"]


def hat_matrix(mesh, atlas) -> sp.csr_matrix:
    """``H (N, n_chart) float32`` CSR: ``H[k, t] = b_k(t)``, the texel's barycentric weight of vertex k.

    ``H @ phi`` is the hat projection of texel values onto the vertices; ``H.T @ B`` the Gouraud
    interpolation of vertex values at the texels (the same barycentrics). Cached per (mesh, atlas).
    """
    c = object_cache(atlas)
    key = ("hat", id(mesh))
    if key not in c:
        ids = chart_texels(atlas)
        face = np.asarray(atlas.face).ravel()[ids].astype(np.int64)
        b = np.asarray(atlas.bary, np.float64).reshape(-1, 3)[ids]
        b = np.clip(np.where(np.isfinite(b), b, 0.0), 0.0, None)
        b = b / np.maximum(b.sum(axis=1, keepdims=True), 1e-12)
        rows = np.asarray(mesh.faces)[face].ravel()
        cols = np.repeat(np.arange(len(ids)), 3)
        H = sp.csr_matrix((b.ravel().astype(np.float32), (rows, cols)), shape=(mesh.n_vertices, len(ids)))
        H.sum_duplicates()
        c[key] = H
    return c[key]


def fill_index(atlas) -> tuple[np.ndarray, np.ndarray]:
    """``(src, dst)`` int64: ``texture.flat[dst] = chart_values[src]`` fills every chart texel and every
    gutter texel (from its link) of an atlas texture from values on the chart texels (cached)."""
    c = object_cache(atlas)
    if "fill" not in c:
        link = np.asarray(atlas.link).ravel().astype(np.int64)
        pos = chart_position(atlas)
        row = np.where(link >= 0, pos[np.maximum(link, 0)], -1)
        dst = np.flatnonzero(row >= 0)
        c["fill"] = (row[dst], dst)
    return c["fill"]


def texel_tree(atlas):
    """A KD-tree of the chart texels' surface points (rows of :func:`chart_texels`), cached."""
    c = object_cache(atlas)
    if "texel_tree" not in c:
        from scipy.spatial import cKDTree

        c["texel_tree"] = cKDTree(texel_geometry(atlas)[0])
    return c["texel_tree"]


def beam_texel_flux(mesh, atlas, beams, flux: np.ndarray, eta: float, fresnel: bool = True) -> tuple[np.ndarray, dict]:
    """The chart-texel flux of beam lights carrying their exact entering power (module docstring).

    ``beams``: beam LightSpecs; ``flux (len(beams), n_chart, 3)``: their texel evaluation
    ``E_t Ft_i area_t`` (rescaled in place and returned as float32). Returns ``(flux, stats)`` with
    ``stats["rescale"]`` the factors applied and ``stats["splatted"]`` the beams splatted instead.
    """
    beams = list(beams)
    li, face, bary, point, wt = beam_cubature(mesh, beams, eta, fresnel)
    color = np.array([np.asarray(l.color, float) for l in beams]).reshape(len(beams), 3)
    geo = np.bincount(li, wt, len(beams))  # entering power per unit colour, exact
    want = geo[:, None] * color  # (nb, 3) mW
    have = np.asarray(flux, np.float64).sum(axis=1)  # (nb, 3)
    num, den = want.sum(axis=1), have.sum(axis=1)
    ratio = np.where(den > 0, num / np.where(den > 0, den, 1.0), np.inf)
    ok = np.abs(ratio - 1.0) <= BEAM_TEXEL_TOLERANCE
    out = np.asarray(flux, np.float32)
    out[ok] *= np.where(ok, ratio, 1.0)[ok, None, None].astype(np.float32)
    bad = np.flatnonzero(~ok & (num > 0))
    if bad.size:  # texels too coarse for the beam: its rays go to their nearest chart texels
        sel = np.isin(li, bad)
        _, t = texel_tree(atlas).query(point[sel])
        n_chart = out.shape[1]
        pos = np.searchsorted(bad, li[sel])
        acc = np.bincount(pos * n_chart + t, wt[sel], bad.size * n_chart).reshape(bad.size, n_chart)
        out[bad] = (acc[:, :, None] * color[bad][:, None, :]).astype(np.float32)
    out[num <= 0] = 0.0  # the beam misses the object (or is off)
    return out, {"rescale": [float(r) if np.isfinite(r) else None for r in ratio], "splatted": bad.tolist()}


@dataclass(frozen=True, eq=False)
class LightMap:
    """Irradiance on the atlas for ``n_lights`` lights (see the module docstring).

    ``E (n_lights, S, S, 3) float32`` mW/mm^2 (0 off the charts), ``flux (n_lights, n_chart, 3)
    float32`` mW per chart texel (order of :func:`chart_texels`), ``vertex_flux (n_lights, N, 3)
    float64`` mW per vertex hat, ``texels (n_chart,) int64`` flat texel indices, ``names`` of the lights.
    """

    E: np.ndarray
    flux: np.ndarray
    vertex_flux: np.ndarray
    texels: np.ndarray
    names: tuple[str, ...]

    @property
    def n_lights(self) -> int:
        return int(self.flux.shape[0])


def light_map(model, lights, fresnel: bool = True, env_transfer=None, occluders=()) -> LightMap:
    """The light map of ``lights`` (a LightSpec or a list) on ``model.atlas``; shadows by ray casting,
    cast by the object and ``occluders`` (other meshes of the scene, :mod:`disco_core.geometry.occluders`).

    ``env_transfer``: an :class:`~.env_transfer.EnvironmentTransfer` of this model (built with the same
    occluders); environment lights are then its dot products (band-limited, fast) instead of ray-cast
    directions, and their ``E`` holds the entering light (the transfer has no separate irradiance).
    Raises ``InputError`` for a model without an atlas or a bad light (e.g. inside the object).
    """
    atlas = check_atlas(model)
    mesh = model.mesh
    S = int(atlas.size)
    ids = chart_texels(atlas)
    P, Nrm, area = texel_geometry(atlas)
    lights = as_light_list(lights)
    env = [i for i, l in enumerate(lights) if l.type == "environment"] if env_transfer is not None else []
    if env:
        if env_transfer.texel.shape[0] != len(ids):
            raise InputError(f"the environment transfer has {env_transfer.texel.shape[0]} texels, the atlas "
                             f"{len(ids)}", fix="build the transfer from this model")
        if bool(env_transfer.fresnel) != bool(fresnel) or abs(env_transfer.eta - float(model.eta)) > 1e-9:
            raise InputError("the environment transfer was built for another eta or Fresnel setting",
                             fix="build it with this model's eta and the same fresnel flag")
        if env_transfer.occluders != tuple(id(o) for o in occluders or ()):
            raise InputError("the environment transfer was built with other occluders",
                             fix="build it with the occluders of this render")
    rest = [i for i in range(len(lights)) if i not in env]
    E = np.zeros((len(lights), len(ids), 3))
    e_in = np.zeros_like(E)
    if rest:  # (nL, n_chart, 3) each
        E[rest], e_in[rest] = irradiance_and_entering(mesh, P, Nrm, [lights[i] for i in rest], model.eta, fresnel,
                                                      occluders=occluders)
    if env:
        e_in[env] = env_transfer.entering([lights[i] for i in env])
        E[env] = e_in[env]
    nL = E.shape[0]
    flux = finite_or_zero((e_in * area[None, :, None]).astype(np.float32))
    beams = [i for i, l in enumerate(lights) if l.type == "beam"]
    if beams:  # narrow beams: the exact entering power (module docstring)
        flux[beams] = beam_texel_flux(mesh, atlas, [lights[i] for i in beams], flux[beams], model.eta, fresnel)[0]
    H = hat_matrix(mesh, atlas)
    X = np.ascontiguousarray(flux.transpose(1, 0, 2).reshape(len(ids), nL * 3))
    vflux = np.asarray(H @ X, np.float64).reshape(mesh.n_vertices, nL, 3).transpose(1, 0, 2)
    Emap = np.zeros((nL, S * S, 3), IMAGE_DTYPE)
    Emap[:, ids] = E
    return LightMap(finite_or_zero(Emap.reshape(nL, S, S, 3)), flux, finite_or_zero(np.ascontiguousarray(vflux)),
                    ids, tuple(light_names(lights)))


def light_map_figure(path, lm: LightMap, atlas, light: int = 0, title: str | None = None):
    """Write a PNG of light ``light``'s light map: irradiance (channel mean, sRGB-encoded, normalised
    to its 99.5th percentile) on the chart texels, gutter texels dimmed, empty texels dark grey."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .image import srgb_encode

    if not 0 <= light < lm.n_lights:
        raise InputError(f"light {light} out of range: the light map has {lm.n_lights}")
    S = int(atlas.size)
    e = lm.E[light].astype(np.float64).mean(axis=-1)
    chart = np.asarray(atlas.chart_texel, bool)
    ref = np.percentile(e[chart], 99.5) if chart.any() else 0.0
    v = srgb_encode(e / ref if ref > 0 else e)
    link = np.asarray(atlas.link).ravel()
    gut = np.asarray(atlas.gutter_texel, bool).ravel() & (link >= 0)
    flat = v.ravel().copy()
    flat[gut] = 0.5 * flat[link[gut]]
    rgb = np.repeat(flat.reshape(S, S)[..., None], 3, axis=2)
    rgb[(np.asarray(atlas.link) < 0)] = (0.15, 0.15, 0.18)
    fig, ax = plt.subplots(figsize=(6.4, 6.8), dpi=110)
    ax.imshow(rgb, interpolation="nearest")
    ax.set_title(title or f"light map: {lm.names[light]} ({S}x{S}, {len(lm.texels)} chart texels)", fontsize=10)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_xlabel("irradiance at chart texels (shadows by ray casting); gutter texels at half brightness",
                  fontsize=8)
    from ..report.figures import save_figure

    return save_figure(fig, path, dpi=110)


__all__ = ["LightMap", "light_map", "light_map_figure", "chart_texels", "chart_position", "texel_geometry",
           "hat_matrix", "texel_tree", "beam_texel_flux", "check_atlas", "object_cache", "fill_index"]
