"""The model renderer's light integration: irradiance with shadows and the light entering the surface
(paper §3, Eq. 1; §8).

Eq. 1 needs, at every surface point ``x_i``, the light that *enters* it,
``∫ L(x_i, w) F_t(eta, w) <N_i . w> dw``. What each light emits is defined in :mod:`disco_core.specs`
(types, keys, units, a spot's cone, a projector's slide, an environment's sky); this module
integrates it for the model (the ground truth has its own integration,
:mod:`disco_core.simulate.truth_lights`, so that a bug here cannot cancel in a comparison).

- **point, spot, projector, directional**: one direction of incidence per light and point, so the
  irradiance is a closed form (``E = I cos / d^2`` times the spot falloff or the slide's value;
  ``E = irradiance * cos`` for a directional light) and the entering light is ``E * F_t(cos)``.
- **soft lights** (an ``area`` light; a point or spot light with ``radius_mm``; a sun with ``angle_deg``):
  about :data:`~disco_core.constants.LIGHT_SAMPLES` fixed samples of the light (:func:`light_samples`), each
  with its shadow ray (:func:`_soft`); the entering light is ``E * F_t`` of the irradiance-weighted mean
  incidence cosine.
- **environment**: a fixed set of :data:`~disco_core.constants.ENV_DIRECTIONS` directions
  ``w_k`` on a Fibonacci sphere, each a directional light of solid angle ``4 pi / K`` and radiance
  :func:`~disco_core.specs.emission.environment_radiance`: ``E = sum_k L(w_k) <N . w_k>_+ V_k 4 pi / K``
  and the entering light ``sum_k L(w_k) <N . w_k>_+ F_t(<N . w_k>) V_k 4 pi / K``, with ``V_k``
  the self-shadowing (a ray from the point along ``w_k`` that hits the object). An image sky gives each
  direction its cell's integrated radiance, from the cell's mean direction
  (:func:`~disco_core.specs.emission.environment_cells`: energy exact, a small sun where it is), over at
  least :data:`~disco_core.constants.ENV_IMAGE_DIRECTIONS` cells. Vectorised over
  points x directions, one Embree call per block of :data:`~disco_core.constants.ENV_RAY_BLOCK`
  pairs. An environment has no single incidence cosine: use :func:`entering_light` (not
  ``E * F_t(cos)``) wherever the Fresnel factor matters.
- **beam** (a collimated Gaussian laser beam, :func:`~disco_core.specs.emission.beam_profile`): at a
  point, ``E = P G(r) cos`` with ``r`` its distance to the axis; the point is lit when it lies ahead of
  the origin, faces the beam and nothing lies between it and the origin's plane along the axis (only
  the first surface the beam meets). The beam is narrower (~1 mm) than a vertex fan (2-3 mm), so point
  values at the vertices say nothing about its flux: :func:`beam_cubature` integrates it over its
  cross-section instead — :data:`~disco_core.constants.BEAM_RAYS` parallel rays on a Fibonacci disc of
  :data:`~disco_core.constants.BEAM_TRUNCATION_RADII` radii with Gaussian weights summing to 1, one
  Embree call for all beams — and :func:`beam_vertex_flux` is the exact hat projection of its entering
  flux, ``Phi_k = P sum_s w_s b_k(s) F_t(cos_s)`` (``b(s)`` the ray's barycentrics in the face it hits):
  the total is ``P F_t`` wherever the whole beam lands. The light map
  (:func:`~disco_core.render.lightmap.light_map`) uses the cubature's totals too.

Shadows are cast by the object itself (:mod:`disco_core.geometry.raycast`) and by any ``occluders``
(other meshes of the scene, :mod:`disco_core.geometry.occluders`; not for beams). Lights are validated
first (:func:`disco_core.specs.check.check_lights`: a point, spot or projector light inside a closed
object is rejected).
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from ..constants import (BEAM_RAYS, BEAM_TRUNCATION_RADII, ENV_DIRECTIONS, ENV_IMAGE_DIRECTIONS, ENV_RAY_BLOCK,
                         EPS_LENGTH_MM, LIGHT_SAMPLES, RAY_OFFSET_MM)
from ..dtypes import as_float_array
from ..errors import InputError
from ..geometry.mesh import Mesh, interpolated_normals
from ..geometry.occluders import shadow_mesh
from ..geometry.raycast import any_hit, first_hits, unoccluded_along, unoccluded_towards
from ..optics.fresnel import fresnel_transmittance
from ..specs.check import check_lights
from ..specs.emission import beam_axis, beam_profile, environment_cells, spot_falloff
from ..specs.lights import LightSpec, is_soft
from ..specs.projector import projector_transmission


def transmittance(cos, eta: float, fresnel: bool = True) -> np.ndarray:
    """``Ft(cos, eta)`` of the input's shape, or ones when ``fresnel`` is False. Zero where cos <= 0."""
    cos = np.asarray(cos, dtype=np.float64)
    if not fresnel:
        return (cos > 0).astype(np.float64)
    return np.where(cos > 0, fresnel_transmittance(cos, eta), 0.0)


@lru_cache(maxsize=8)
def fibonacci_directions(n: int) -> np.ndarray:
    """``(n, 3) float64`` unit directions of the Fibonacci sphere (equal areas ``4 pi / n``, read-only):
    ``z_k = 1 - (2k + 1) / n``, azimuth ``k`` times the golden angle."""
    k = np.arange(int(n), dtype=np.float64)
    z = 1.0 - (2.0 * k + 1.0) / n
    r = np.sqrt(np.maximum(1.0 - z * z, 0.0))
    phi = k * np.pi * (3.0 - np.sqrt(5.0))
    d = np.column_stack([r * np.cos(phi), r * np.sin(phi), z])
    d.setflags(write=False)
    return d


#: points per block of the beams' candidate search (points x beams matrices)
_BEAM_BLOCK = 1 << 16


def _beams(mesh: Mesh, p: np.ndarray, n: np.ndarray, beams: list[LightSpec]) -> tuple[np.ndarray, np.ndarray]:
    """``(E (m, n, 3), cos (m, n))`` of ``m`` beam lights at points ``p`` with normals ``n`` (module
    docstring). Sparse: each beam lights the few points within its cut radius of its axis, found for all
    beams at once (blocks of points x beams), then evaluated and shadow-tested there, one ray cast."""
    m = len(beams)
    E = np.zeros((m, len(p), 3))
    cos = np.zeros((m, len(p)))
    axes = [beam_axis(l) for l in beams]
    O = np.array([a[0] for a in axes]).reshape(m, 3)
    D = np.array([a[1] for a in axes]).reshape(m, 3)
    reach2 = (BEAM_TRUNCATION_RADII * np.array([float(l.radius_mm) for l in beams])) ** 2
    od, oo = np.einsum("ij,ij->i", O, D), np.einsum("ij,ij->i", O, O)
    DO = np.ascontiguousarray(np.vstack([D, O]).T)  # (3, 2m)
    pts, bms = [], []
    for a0 in range(0, len(p), _BEAM_BLOCK):  # candidates: ahead of the origin, within the cut radius
        pb = p[a0:a0 + _BEAM_BLOCK]
        pd_po = pb @ DO  # one product: (b, 2m), p . d and p . o of every beam
        along = pd_po[:, :m] - od[None, :]
        r2 = np.einsum("ij,ij->i", pb, pb)[:, None] - 2.0 * pd_po[:, m:] + oo[None, :] - along * along
        i, j = np.nonzero((along > 0) & (r2 <= reach2[None, :] * (1.0 + 1e-9) + 1e-12) & (reach2[None, :] > 0))
        pts.append(i + a0)
        bms.append(j)
    i, j = np.concatenate(pts), np.concatenate(bms)
    if i.size == 0:
        return E, cos
    rel = p[i] - O[j]
    along = np.einsum("ij,ij->i", rel, D[j])
    r2 = np.maximum(np.einsum("ij,ij->i", rel, rel) - along * along, 0.0)
    prof = np.zeros(i.size)
    for b in np.unique(j):  # the profile per beam (its radius), vectorised over its candidates
        sel = j == b
        prof[sel] = beam_profile(beams[b], r2[sel])
    c = np.clip(-np.einsum("ij,ij->i", n[i], D[j]), 0.0, 1.0)
    lit = (c > 0) & (prof > 0)
    if lit.any():  # shadowed unless nothing lies between the point and the origin's plane along the axis
        k = np.flatnonzero(lit)
        lit[k] = unoccluded_towards(mesh, p[i[k]], n[i[k]], p[i[k]] - along[k, None] * D[j[k]])
    c = np.where(lit, c, 0.0)
    color = np.array([np.asarray(l.color, float) for l in beams]).reshape(m, 3)
    E[j, i] = (prof * c)[:, None] * color[j]
    cos[j, i] = c
    return E, cos


@lru_cache(maxsize=4)
def beam_disc(n_rays: int = BEAM_RAYS) -> tuple[np.ndarray, np.ndarray]:
    """The cross-section cubature of a unit beam (1/e^2 radius 1), read-only: ``(offsets (n, 2),
    weights (n,))`` — a Fibonacci disc of radius :data:`~disco_core.constants.BEAM_TRUNCATION_RADII`
    (``r_i = T sqrt((i + 1/2) / n)``, azimuth ``i`` golden angles: equal areas) with weights
    ``exp(-2 r_i^2)`` normalised to sum 1; scale the offsets by the beam's radius."""
    i = np.arange(int(n_rays), dtype=np.float64)
    r = BEAM_TRUNCATION_RADII * np.sqrt((i + 0.5) / n_rays)
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    off = np.column_stack([r * np.cos(phi), r * np.sin(phi)])
    w = np.exp(-2.0 * r * r)
    w /= w.sum()
    off.setflags(write=False)
    w.setflags(write=False)
    return off, w


def beam_cubature(mesh: Mesh, lights, eta: float, fresnel: bool = True, n_rays: int = BEAM_RAYS):
    """The entering light of beam lights, integrated over their cross-sections (module docstring).

    ``lights``: beam LightSpecs. Returns ``(light (m,) int64, face (m,) int64, bary (m, 3), point (m, 3),
    weight (m,) float64)`` over the ``m`` rays that hit the mesh: ray ``s`` of light ``i`` brings
    ``color_i * weight_s`` mW into the surface (``weight = w_s F_t(cos_s)``, the cosine against the
    interpolated normal; 0 where that normal faces away). A zero radius is one ray of weight
    ``F_t``; all rays of a beam start in the plane through its origin normal to its axis, so only the
    first surface the beam meets is lit. One ray cast for all beams.
    """
    lights = list(lights)
    off, w = beam_disc(int(n_rays))
    O, D, W, L = [], [], [], []
    for i, l in enumerate(lights):  # few beams; vectorised over their rays
        o, d = beam_axis(l)
        rad = float(l.radius_mm)
        if rad > 0.0:
            helper = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
            u = np.cross(d, helper)
            u /= np.linalg.norm(u)
            v = np.cross(d, u)
            O.append(o[None, :] + rad * (off[:, :1] * u[None, :] + off[:, 1:] * v[None, :]))
            W.append(w)
        else:  # an infinitely thin ray
            O.append(o[None, :])
            W.append(np.ones(1))
        D.append(np.broadcast_to(d, (len(W[-1]), 3)))
        L.append(np.full(len(W[-1]), i))
    if not lights:
        z = np.zeros(0, np.int64)
        return z, z, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)
    O, D, W, L = np.concatenate(O), np.concatenate(D), np.concatenate(W), np.concatenate(L)
    hit, face, point, bary = first_hits(mesh, O, D)
    face, bary, point, W, L, D = face[hit], bary[hit], point[hit], W[hit], L[hit], D[hit]
    nrm = interpolated_normals(mesh, face, bary)
    cos = np.clip(-np.einsum("ij,ij->i", nrm, D), 0.0, 1.0)
    return L.astype(np.int64), face, bary, point, W * transmittance(cos, eta, fresnel)


def beam_vertex_flux(mesh: Mesh, lights, eta: float, fresnel: bool = True, n_rays: int = BEAM_RAYS) -> np.ndarray:
    """``(n_lights, N, 3) float64`` mW: the exact hat projection of beam lights' entering flux onto the
    vertices, ``Phi_k = color * sum_s w_s F_t(cos_s) b_k(s)`` over the cubature's rays (:func:`beam_cubature`)."""
    lights = list(lights)
    li, face, bary, _, wt = beam_cubature(mesh, lights, eta, fresnel, n_rays)
    N = mesh.n_vertices
    acc = np.bincount((li[:, None] * N + mesh.faces[face]).ravel(), (wt[:, None] * bary).ravel(),
                      len(lights) * N).reshape(len(lights), N)
    color = np.array([np.asarray(l.color, float) for l in lights]).reshape(len(lights), 3)
    return acc[:, :, None] * color[:, None, :]


def _single(mesh: Mesh, p: np.ndarray, n: np.ndarray, l: LightSpec, shadows: bool = True
            ) -> tuple[np.ndarray, np.ndarray]:
    """``(E (n, 3), cos (n,))`` of a light with one direction of incidence (point/spot/projector/directional);
    ``mesh`` is what casts shadows (the object and its occluders); ``shadows=False``: unshadowed."""
    color = np.asarray(l.color, float)
    if l.type == "directional":
        d = np.asarray(l.direction, float)
        d = d / np.linalg.norm(d)
        c = np.clip(n @ -d, 0.0, 1.0)
        lit = c > 0
        if lit.any() and shadows:
            lit[lit] = unoccluded_along(mesh, p[lit], n[lit], -d)
        c = np.where(lit, c, 0.0)
        return c[:, None] * color[None, :], c
    to_l = np.asarray(l.position, float)[None, :] - p
    dist = np.maximum(np.linalg.norm(to_l, axis=1), EPS_LENGTH_MM)
    w = to_l / dist[:, None]
    c = np.clip(np.einsum("ij,ij->i", n, w), 0.0, 1.0)
    if l.type == "spot":
        fall = spot_falloff(l, -w)[:, None]
    elif l.type == "projector":
        fall = projector_transmission(l, p)
    else:
        fall = np.ones((len(p), 1))
    lit = (c > 0) & np.any(fall > 0, axis=1)
    if lit.any() and shadows:
        lit[lit] = unoccluded_towards(mesh, p[lit], n[lit], l.position)
    c = np.where(lit, c, 0.0)
    return (c / dist**2)[:, None] * fall * color[None, :], c


def light_samples(shape: str, n: int = LIGHT_SAMPLES, aspect: float = 1.0) -> np.ndarray:
    """``(m, 2)`` fixed, evenly spread sample offsets, each standing for an equal part of the shape: the
    unit disk (``"disk"``, the Fibonacci spiral, ``m = n``) or the square [-1/2, 1/2]^2 (``"rectangle"``:
    the midpoints of a grid of about ``n`` cells shaped by ``aspect`` = width / height, so the sum is the
    midpoint rule). Shadows from them are reproducible."""
    if shape == "disk":
        i = np.arange(int(n), dtype=np.float64)
        r = np.sqrt((i + 0.5) / n)
        phi = i * np.pi * (3.0 - np.sqrt(5.0))
        return np.column_stack([r * np.cos(phi), r * np.sin(phi)])
    nx = int(max(1, round(np.sqrt(n * max(float(aspect), 1e-6)))))
    ny = int(max(1, round(n / nx)))
    gx, gy = np.meshgrid((np.arange(nx) + 0.5) / nx - 0.5, (np.arange(ny) + 0.5) / ny - 0.5)
    return np.column_stack([gx.ravel(), gy.ravel()])


def _perpendicular(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors ``(u, v) (n, 3)`` perpendicular to unit ``w (n, 3)`` and to each other."""
    a = np.where(np.abs(w[:, [2]]) < 0.9, np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]]))
    u = np.cross(w, a)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u, np.cross(w, u)


def _soft(mesh: Mesh, p: np.ndarray, n: np.ndarray, l: LightSpec) -> tuple[np.ndarray, np.ndarray]:
    """``(E (n, 3), cos (n,))`` of a light with soft shadows (:func:`is_soft`), :data:`LIGHT_SAMPLES` samples:

    - a sphere light (point or spot with ``radius_mm``): the ideal light's irradiance times the fraction of
      samples on the sphere's disk facing the point that the point sees;
    - a sun with ``angle_deg``: the ideal irradiance times the fraction of directions within its angular
      radius that leave unblocked;
    - an area light: ``sum_s (I / S) cos_e cos_r / d^2 V_s`` over samples on its shape (Lambertian:
      ``cos_e`` against its normal), ``cos`` the irradiance-weighted mean incidence cosine.
    """
    color = np.asarray(l.color, float)
    S = LIGHT_SAMPLES
    if l.type != "area":
        E, c = _single(mesh, p, n, l, shadows=False)
        lit = np.flatnonzero(c > 0)
        if not len(lit):
            return E, c
        off = light_samples("disk", S)
        pl, nl = p[lit], n[lit]
        if l.type == "directional":
            d = -np.asarray(l.direction, float) / np.linalg.norm(l.direction)
            u, v = _perpendicular(d[None])
            t = np.tan(np.radians(0.5 * float(l.angle_deg)))
            dirs = d[None] + t * (off[:, [0]] * u + off[:, [1]] * v)
            dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
            seen = np.zeros(len(lit))
            for k in range(S):
                seen += unoccluded_along(mesh, pl, nl, dirs[k])
        else:
            w = np.asarray(l.position, float)[None] - pl
            w /= np.maximum(np.linalg.norm(w, axis=1, keepdims=True), EPS_LENGTH_MM)
            u, v = _perpendicular(w)
            r = float(l.radius_mm)
            seen = np.zeros(len(lit))
            for k in range(S):  # a loop over light samples; every point at once
                q = np.asarray(l.position, float)[None] + r * (off[k, 0] * u + off[k, 1] * v)
                seen += unoccluded_towards(mesh, pl, nl, q)
        frac = np.zeros(len(p))
        frac[lit] = seen / S
        return E * frac[:, None], np.where(frac > 0, c, 0.0)
    d = np.asarray(l.direction, float) / np.linalg.norm(l.direction)
    right = np.cross(d, np.asarray(l.up, float))
    right /= np.linalg.norm(right)
    up = np.cross(right, d)
    off = light_samples(l.shape, S, float(l.size_mm) / float(l.size_y_mm))
    S = len(off)
    half = 0.5 if l.shape == "disk" else 1.0  # disk offsets are in the unit disk: size is a diameter
    q = np.asarray(l.position, float)[None] + (off[:, [0]] * half * float(l.size_mm)) * right \
        + (off[:, [1]] * half * float(l.size_y_mm)) * up
    E = np.zeros(len(p))
    cw = np.zeros(len(p))
    for k in range(S):
        w = q[k][None] - p
        dist = np.maximum(np.linalg.norm(w, axis=1), EPS_LENGTH_MM)
        w /= dist[:, None]
        cr = np.clip(np.einsum("ij,ij->i", n, w), 0.0, 1.0)
        ce = np.clip(-(w @ d), 0.0, 1.0)
        g = ce * cr / dist**2
        on = np.flatnonzero(g > 0)
        if len(on):
            vis = unoccluded_towards(mesh, p[on], n[on], q[k])
            E[on] += g[on] * vis
            cw[on] += g[on] * vis * cr[on]
    E /= S
    cos = np.where(E > 0, cw / S / np.where(E > 0, E, 1.0), 0.0)
    return E[:, None] * color[None, :], np.clip(cos, 0.0, 1.0)


def _environments(mesh: Mesh, p: np.ndarray, n: np.ndarray, lights: list[LightSpec], eta: float | None,
                  fresnel: bool, n_dirs: int) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """``(E (m, n, 3), entering (m, n, 3) or None without eta, mean cosine (m, n))`` of ``m``
    environment lights (module docstring). Lobe skies share one set of shadow rays; an image sky has its
    own directions (its cells' mean directions, :func:`~disco_core.specs.emission.environment_cells`).
    The mean cosine is irradiance-weighted, ``sum L c^2 V / sum L c V`` (channel mean of L; 0 where unlit)."""
    if int(n_dirs) < 1:
        raise InputError(f"env_directions = {n_dirs}", fix=f"use at least 1 direction (default {ENV_DIRECTIONS})")
    fib = fibonacci_directions(int(n_dirs))
    E = np.zeros((len(lights), len(p), 3))
    Ein = None if eta is None else np.zeros_like(E)
    num, den = np.zeros((len(lights), len(p))), np.zeros((len(lights), len(p)))
    lobes = [i for i, l in enumerate(lights) if l.image is None]
    fib_image = fibonacci_directions(max(int(n_dirs), ENV_IMAGE_DIRECTIONS))
    groups = ([(lobes, fib)] if lobes else []) + [([i], fib_image) for i, l in enumerate(lights) if l.image is not None]
    for idx, base in groups:
        cells = [environment_cells(lights[i], base) for i in idx]
        dirs = fib if base is fib else cells[0][1]
        L = np.stack([c[0] for c in cells])  # (m, K, 3) mW/mm^2 per direction
        lum = L.mean(axis=2)
        step = max(1, int(ENV_RAY_BLOCK) // len(dirs))
        for a0 in range(0, len(p), step):  # blocks of points; all directions of a block in one Embree call
            sl = slice(a0, a0 + step)
            c = np.clip(n[sl] @ dirs.T, 0.0, 1.0)  # (b, K)
            c[:, ~np.any(L > 0, axis=(0, 2))] = 0.0  # black cells need no rays
            i, k = np.nonzero(c > 0)
            if len(i):
                o = p[sl][i] + n[sl][i] * (RAY_OFFSET_MM * 10) + dirs[k] * RAY_OFFSET_MM
                blocked = any_hit(mesh, o, dirs[k])
                c[i[blocked], k[blocked]] = 0.0
            E[idx, sl] = np.einsum("bk,mkc->mbc", c, L)
            num[idx, sl], den[idx, sl] = lum @ (c * c).T, lum @ c.T
            if Ein is not None:
                Ein[idx, sl] = np.einsum("bk,mkc->mbc", c * transmittance(c, eta, fresnel), L)
    mean_cos = np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)
    return E, Ein, np.clip(mean_cos, 0.0, 1.0)


def _integrate(mesh: Mesh, points, normals, lights, eta: float | None, fresnel: bool, n_dirs: int, occluders=()):
    p = as_float_array(points, shape=(None, 3), name="points")
    n = as_float_array(normals, shape=(len(p), 3), name="normals")
    lights = check_lights(mesh, lights)
    vis = shadow_mesh(mesh, occluders)
    E = np.zeros((len(lights), len(p), 3))
    Ein = None if eta is None else np.zeros((len(lights), len(p), 3))
    cos = np.zeros((len(lights), len(p)))
    on = [i for i, l in enumerate(lights) if np.any(np.asarray(l.color, float) > 0) and len(p)]
    env = [i for i in on if lights[i].type == "environment"]
    beams = [i for i in on if lights[i].type == "beam"]
    if beams:  # all beams at once, sparse
        E[beams], cos[beams] = _beams(mesh, p, n, [lights[i] for i in beams])
    for i in on:  # loop over lights (few), vectorised over points
        if lights[i].type != "environment":
            if lights[i].type != "beam":
                E[i], cos[i] = (_soft if is_soft(lights[i]) else _single)(vis, p, n, lights[i])
            if Ein is not None:
                nz = np.flatnonzero(cos[i] > 0)  # E is 0 elsewhere
                Ein[i, nz] = E[i, nz] * transmittance(cos[i, nz], eta, fresnel)[:, None]
    if env:  # all environments at once: one set of shadow rays
        E[env], e_in, cos[env] = _environments(vis, p, n, [lights[i] for i in env], eta, fresnel, n_dirs)
        if Ein is not None:
            Ein[env] = e_in
    return E, Ein, cos


def irradiance_and_cosine(mesh: Mesh, points, normals, lights, env_directions: int = ENV_DIRECTIONS,
                          occluders=()) -> tuple[np.ndarray, np.ndarray]:
    """Irradiance and incidence cosines of each light at each surface point.

    ``points (n, 3)`` mm, ``normals (n, 3)`` unit outward, ``lights``: a LightSpec or a list.
    Returns ``(E (n_lights, n, 3) float64 mW/mm^2, cos (n_lights, n) float64 in [0, 1])``;
    ``cos`` is 0 where the point faces away from the light or is shadowed. For an environment light
    ``cos`` is the irradiance-weighted mean cosine of its directions: ``E * F_t(cos)`` is *not* its
    entering light (use :func:`entering_light`). ``env_directions``: directions of an environment.
    ``occluders``: meshes that cast shadows too (:mod:`disco_core.geometry.occluders`).
    """
    E, _, cos = _integrate(mesh, points, normals, lights, None, True, env_directions, occluders)
    return E, cos


def irradiance_and_entering(mesh: Mesh, points, normals, lights, eta: float, fresnel: bool = True,
                            env_directions: int = ENV_DIRECTIONS, occluders=()) -> tuple[np.ndarray, np.ndarray]:
    """``(E, entering)``, both ``(n_lights, n, 3) float64`` mW/mm^2: the irradiance (as
    :func:`irradiance`) and the light entering the surface, ``E * F_t(cos, eta)`` for a light with one
    direction (exactly), summed over directions for an environment (module docstring). With
    ``fresnel=False`` the Fresnel factor is 1 where lit."""
    E, Ein, _ = _integrate(mesh, points, normals, lights, float(eta), fresnel, env_directions, occluders)
    return E, Ein


def entering_light(mesh: Mesh, points, normals, lights, eta: float, fresnel: bool = True,
                   env_directions: int = ENV_DIRECTIONS, occluders=()) -> np.ndarray:
    """``(n_lights, n, 3) float64`` mW/mm^2: the light entering the surface at each point,
    ``sum over directions of E_w F_t(eta, w)`` (see :func:`irradiance_and_entering`)."""
    return irradiance_and_entering(mesh, points, normals, lights, eta, fresnel, env_directions, occluders)[1]


def irradiance(mesh: Mesh, points, normals, lights, env_directions: int = ENV_DIRECTIONS, occluders=()) -> np.ndarray:
    """``(n_lights, n, 3) float64`` irradiance (mW/mm^2) with shadows; see :func:`irradiance_and_cosine`."""
    return irradiance_and_cosine(mesh, points, normals, lights, env_directions, occluders)[0]


__all__ = ["transmittance", "fibonacci_directions", "light_samples", "beam_disc", "beam_cubature", "beam_vertex_flux",
           "irradiance_and_cosine", "irradiance_and_entering",
           "entering_light", "irradiance"]
