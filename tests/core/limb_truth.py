"""A limb and what the independent Monte Carlo truth engine says it returns, for the shape-factor tests
(test_shape_prior.py, test_shape_mc.py): a capsule 8 mm across (a leg) in a red skin (diffusion length
4.8 mm, η 1.35), pencil beams at ten vertices of its side, each column's total diffuse reflectance
(Fresnel divided out at both ends, as F holds it)."""
from __future__ import annotations

from functools import lru_cache

import numpy as np
import trimesh

from disco_core.geometry.mesh import make_mesh

SS, SA, ETA = np.array([1.09] * 3), np.array([0.013] * 3), 1.35


@lru_cache(maxsize=1)
def limb_truth():
    """``(mesh, sources (10,), truth (10,), walks)``: the walks' statistics of the truth engine included."""
    from disco_core.simulate.montecarlo.column_light import column_light
    from disco_core.simulate.montecarlo.medium import Medium

    cap = trimesh.creation.capsule(height=24.0, radius=4.0, count=[16, 16])
    tm = trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(cap.vertices, cap.faces, max_edge=3.0))
    mesh = make_mesh(np.asarray(tm.vertices), np.asarray(tm.faces))
    normals = np.asarray(tm.vertex_normals)
    side = np.flatnonzero((np.abs(mesh.vertices[:, 2]) < 6.0) & (np.abs(normals[:, 2]) < 0.2))
    src = side[np.linspace(0, side.size - 1, 10).astype(int)]
    walks = []
    truth = column_light(mesh, [Medium(float(SS[0]), float(SA[0]), 0.0, ETA, 0)], mesh.vertices[src], normals[src],
                         photons=3000, seed=3, stats=walks)[:, 0]
    return mesh, src, truth, walks
