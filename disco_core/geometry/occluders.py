"""Other objects in the scene: occluders that cast shadows on the object (paper §8 relights the object
alone; a scene around it is a departure).

An occluder is a mesh in the world frame (mm) that blocks light but is not measured: it neither scatters
nor emits. Shadow rays are cast against the object and its occluders together — one Embree scene,
:func:`shadow_mesh` — so every light type's visibility (:mod:`disco_core.render.lights`), the environment
transfer and the light map see them; camera rays still see the object alone (an occluder between the
camera and the object is not drawn: the relit image is the object's radiance). Occluders may touch or
intersect the object (a stand, a hand). The rig's own laser beams ignore them.
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError, MeshError
from .mesh import UNIT_TO_MM, Mesh, read_triangles_file

#: the largest occluder (triangles): shadow rays against more would cost more than the relight
MAX_OCCLUDER_FACES = 5_000_000


def occluder_mesh(vertices, faces, name: str = "occluder") -> Mesh:
    """An occluder from triangle arrays (mm): it only blocks rays, so it need not be manifold, closed or
    oriented (a plane, a cloth, a scan with holes all cast shadows); faces of zero area and vertices no face
    uses are dropped. Raises ``MeshError`` naming ``name`` for non-finite coordinates, bad face indices or
    no triangle at all."""
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    if not np.all(np.isfinite(v)):
        raise MeshError("occluder vertex coordinates hold NaN or Inf", name, "repair the mesh")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise MeshError(f"an occluder face names a vertex outside 0..{len(v) - 1}", name, "repair the mesh")
    if len(f) > MAX_OCCLUDER_FACES:
        raise MeshError(f"occluder has {len(f)} triangles", name, f"decimate it below {MAX_OCCLUDER_FACES}")
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    f = f[area > 1e-12]
    if not len(f):
        raise MeshError("occluder has no triangle of non-zero area", name, "give it faces")
    used, inverse = np.unique(f, return_inverse=True)
    return Mesh(v[used], inverse.reshape(-1, 3).astype(np.int64), name=name)


def load_occluder(path, unit: str = "mm") -> Mesh:
    """An occluder from a PLY/OBJ/STL file in the world frame (``unit``; default mm), as
    :func:`occluder_mesh`. Raises ``MeshError`` naming the file."""
    tm = read_triangles_file(path, unit, "check the path given to --occluder")
    return occluder_mesh(np.asarray(tm.vertices, np.float64) * UNIT_TO_MM[unit], np.asarray(tm.faces), str(path))


def shadow_mesh(mesh: Mesh, occluders=()) -> Mesh:
    """The mesh shadow rays are cast against: ``mesh`` itself without occluders, else ``mesh`` and every
    occluder concatenated (cached on ``mesh`` per set of occluder objects; the occluders' vertices are
    read when it is first built, so a moved occluder is a new Mesh)."""
    occ = tuple(occluders or ())
    if not occ:
        return mesh
    if not all(isinstance(o, Mesh) for o in occ):
        raise InputError("occluders must be meshes", fix="load them with load_mesh()")
    key = ("shadow_mesh",) + tuple(id(o) for o in occ)
    ent = mesh._cache.get(key)
    if ent is None or any(a is not b for a, b in zip(ent[0], occ)):
        verts = [mesh.vertices] + [o.vertices for o in occ]
        offs = np.cumsum([0] + [len(v) for v in verts[:-1]])
        faces = [f + k for f, k in zip([mesh.faces] + [o.faces for o in occ], offs)]
        combined = Mesh(np.concatenate(verts), np.concatenate(faces), name=f"{mesh.name}+{len(occ)} occluders")
        ent = (occ, combined)
        mesh._cache[key] = ent
    return ent[1]


__all__ = ["shadow_mesh", "occluder_mesh", "load_occluder", "MAX_OCCLUDER_FACES"]
