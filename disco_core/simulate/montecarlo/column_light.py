"""The light one column of F carries, from the Monte Carlo truth (paper §3.2 Eq. 1; §6: F[r, k] is the
light in at vertex k, out at vertex r).

A column's *total diffuse reflectance* ``sum_r F[r, k] A_r`` is the light a point of entry returns through
the whole surface, with the boundary's transmission divided out at both ends, as F holds it. Under a
broad light every column counts by its total, so a model whose totals fall short is too dark — whatever
the lit frames said. The truth of it is one pencil beam per point at normal incidence, walked until it
leaves or is absorbed (:func:`.walk.walk`):

    total = escaped / (F_t(0) (1 - F_dr,ext))

``F_t(0)`` the transmittance at normal incidence (the walk enters the beam weighted by it) and
``F_dr,ext`` the cosine-weighted hemispherical reflectance of the boundary seen from outside (the
exitance a radiance ``F_t(θ_o) R_d / π`` carries). Checked on an index-matched half-space against the
published 0.41495 and on a refractive one against the dipole (``tests/core/test_montecarlo_column_light.py``).
It shares no code with ``disco_core.render`` or ``disco_core.optics`` (Fresnel is this package's own).
"""
from __future__ import annotations

import numpy as np

from .boundary import MeshBoundary
from .medium import Medium
from .optics import fresnel_dielectric
from .sources import RaySource
from .walk import Hooks, walk

#: the pencil beams start this far outside the surface (mm)
START_OFFSET_MM = 2.0


def boundary_factor(eta: float) -> float:
    """``F_t(0) (1 - F_dr,ext)`` of a smooth boundary of relative index ``eta`` (1 when index-matched)."""
    th = np.linspace(0.0, 0.5 * np.pi, 4001)
    f_dr = float(np.sum(fresnel_dielectric(np.cos(th), eta) * np.sin(2.0 * th)) * (th[1] - th[0]))
    return float(1.0 - fresnel_dielectric(np.array([1.0]), eta)[0]) * (1.0 - f_dr)


def column_light(mesh, media: list[Medium], points: np.ndarray, normals: np.ndarray, photons: int = 4000,
                 seed: int = 0, boundary=None, stats: list | None = None) -> np.ndarray:
    """``(n, 3)`` total diffuse reflectance of pencil beams entering at ``points (n, 3)`` along
    ``-normals (n, 3)`` (unit, outward), one medium per colour it walks (``media``: :class:`.medium.Medium`
    of channels 0, 1 or 2, one relative index; a colour without a medium stays 0), ``photons`` per point and
    colour. ``stats``: a list that receives each walk's :class:`.walk.WalkStats` (leaks, steps)."""
    pts = np.asarray(points, float)
    nrm = np.asarray(normals, float)
    nrm = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    n, per = len(pts), int(photons)
    b = boundary if boundary is not None else MeshBoundary(mesh)
    origin, direction = pts + START_OFFSET_MM * nrm, -nrm
    out = np.zeros((n, 3))
    for med in media:
        state = {"i": 0}

        def sample(k, rng, state=state):
            i = np.arange(state["i"], min(state["i"] + k, n * per))
            state["i"] += i.size
            s = i // per
            return origin[s], direction[s], np.full(i.size, 1.0 / per), s

        st = walk(RaySource(sample, n * per, b, med), med, b, np.random.default_rng([seed, med.channel]), Hooks(), n)
        out[:, med.channel] = st.escaped
        if stats is not None:
            stats.append(st)
    return out / boundary_factor(float(media[0].eta))


def scene_column_light(scene, n_points: int = 40, photons: int = 4000, seed: int = 0) -> dict:
    """The truth's column totals at ``n_points`` vertices of the scene's mesh (drawn with ``seed``):
    ``{"points": (n, 3), "normals": (n, 3), "total": (n, 3)}``; the scene's material, g and η (1 without
    ``fresnel``)."""
    mesh = scene.mesh
    eta = scene.material.eta if scene.has("fresnel") else 1.0
    media = [Medium.from_field(scene.material, c, scene.montecarlo.g, eta) for c in range(3)]
    rng = np.random.default_rng(seed)
    vi = np.sort(rng.choice(mesh.n_vertices, min(int(n_points), mesh.n_vertices), replace=False))
    normals = np.asarray(mesh.trimesh.vertex_normals)[vi]
    pts = mesh.vertices[vi]
    return {"points": pts, "normals": normals, "total": column_light(mesh, media, pts, normals, photons, seed)}


__all__ = ["column_light", "scene_column_light", "boundary_factor"]
