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

from ..errors import InputError
from .mesh import Mesh, make_mesh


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
        combined = make_mesh(np.concatenate(verts), np.concatenate(faces), name=f"{mesh.name}+{len(occ)} occluders")
        ent = (occ, combined)
        mesh._cache[key] = ent
    return ent[1]


__all__ = ["shadow_mesh"]
