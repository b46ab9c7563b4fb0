"""Ray casting against a mesh with Embree (through trimesh + embreex), first hits only.

Occlusion of laser and camera by the object itself is geometry and always holds: every
visibility question in simulate/process/render goes through :func:`first_hits`.
"""
from __future__ import annotations

import numpy as np

from ..constants import RAY_OFFSET_MM
from .mesh import Mesh


def _intersector(mesh: Mesh):
    key = "ray_intersector"
    if key not in mesh._cache:
        try:
            from trimesh.ray.ray_pyembree import RayMeshIntersector
        except Exception:  # embreex missing: trimesh's own (slow) caster
            from trimesh.ray.ray_triangle import RayMeshIntersector
        mesh._cache[key] = RayMeshIntersector(mesh.trimesh)
    return mesh._cache[key]


def first_hits(mesh: Mesh, origins, directions) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """First intersection of each ray.

    ``origins, directions (n, 3)`` -> ``(hit (n,) bool, face (n,) int64 [-1 if none],
    point (n, 3) float64, bary (n, 3) float64)``.
    """
    o = np.ascontiguousarray(origins, dtype=np.float64)
    d = np.ascontiguousarray(directions, dtype=np.float64)
    n = len(o)
    face = np.full(n, -1, np.int64)
    point = np.zeros((n, 3))
    bary = np.zeros((n, 3))
    if n == 0:
        return np.zeros(0, bool), face, point, bary
    loc, ray_idx, tri_idx = _intersector(mesh).intersects_location(o, d, multiple_hits=False)
    if len(ray_idx):
        face[ray_idx] = tri_idx
        point[ray_idx] = loc
        bary[ray_idx] = barycentric(mesh, tri_idx, loc)
    return face >= 0, face, point, bary


def any_hit(mesh: Mesh, origins, directions) -> np.ndarray:
    """``(n,) bool``: does each ray ``origins, directions (n, 3)`` hit the mesh at all? Occlusion only
    (no hit point or distance), several times faster than :func:`first_hits`: for lights at infinity."""
    o = np.ascontiguousarray(origins, dtype=np.float64)
    d = np.ascontiguousarray(directions, dtype=np.float64)
    if len(o) == 0:
        return np.zeros(0, bool)
    return np.asarray(_intersector(mesh).intersects_any(o, d), bool)


def barycentric(mesh: Mesh, faces, points) -> np.ndarray:
    """Barycentric coordinates ``(n, 3)`` of ``points (n,3)`` in ``faces (n,)``, clipped to the triangle."""
    tri = mesh.vertices[mesh.faces[np.asarray(faces)]]
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    v0, v1, v2 = b - a, c - a, np.asarray(points) - a
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    den = np.maximum(d00 * d11 - d01 * d01, 1e-300)
    w1 = (d11 * d20 - d01 * d21) / den
    w2 = (d00 * d21 - d01 * d20) / den
    bc = np.clip(np.column_stack([1 - w1 - w2, w1, w2]), 0.0, 1.0)
    return bc / np.maximum(bc.sum(1, keepdims=True), 1e-300)


def visible_from(mesh: Mesh, points, viewpoint, normals=None, tol_mm: float = 0.05) -> np.ndarray:
    """``(n,) bool``: is each surface point seen from ``viewpoint (3,)`` (unoccluded, front-facing)?"""
    p = np.asarray(points, dtype=np.float64)
    d = p - np.asarray(viewpoint, float)
    dist = np.linalg.norm(d, axis=1)
    d = d / np.maximum(dist, 1e-12)[:, None]
    hit, _, hp, _ = first_hits(mesh, np.broadcast_to(viewpoint, p.shape), d)
    # occluded only by a hit clearly before the point: a ray aimed exactly at a vertex or an edge can slip
    # between the triangles (Embree is not watertight) and must not make the point invisible
    t_hit = np.linalg.norm(hp - np.asarray(viewpoint, float), axis=1)
    vis = ~hit | (t_hit > dist - tol_mm - 1e-6 * dist)
    if normals is not None:
        vis &= np.einsum("ij,ij->i", np.asarray(normals), -d) > 0
    return vis


def unoccluded_towards(mesh: Mesh, points, normals, targets) -> np.ndarray:
    """``(n,) bool``: does the segment from each surface point to its target (or the single (3,) target)
    leave the surface without hitting the mesh? Used for shadows of point and spot lights."""
    p = np.asarray(points, float)
    t = np.broadcast_to(np.asarray(targets, float), p.shape)
    d = t - p
    dist = np.linalg.norm(d, axis=1)
    d = d / np.maximum(dist, 1e-12)[:, None]
    o = p + np.asarray(normals, float) * RAY_OFFSET_MM * 10 + d * RAY_OFFSET_MM
    hit, _, hp, _ = first_hits(mesh, o, d)
    blocked = hit & (np.linalg.norm(hp - o, axis=1) < dist)
    return ~blocked


def unoccluded_along(mesh: Mesh, points, normals, direction) -> np.ndarray:
    """``(n,) bool``: no mesh hit from each point along the unit ``direction (3,)`` (directional shadows)."""
    p = np.asarray(points, float)
    d = np.broadcast_to(np.asarray(direction, float) / np.linalg.norm(direction), p.shape)
    o = p + np.asarray(normals, float) * RAY_OFFSET_MM * 10 + d * RAY_OFFSET_MM
    hit, _, _, _ = first_hits(mesh, o, d)
    return ~hit
