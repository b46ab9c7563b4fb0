"""From hat projections to Galerkin nodal values: the consistent mass matrix (paper §6, the
"Galerkin method with linear triangular elements").

Hat sampling (:mod:`.sampling`, ``sampling="hat"``) measures each row of F as the lumped L2
projection of the response onto the vertex's hat function, ``b_r = ∫ hat_r B dA / A_r`` — it
conserves the exitant flux, but it is a fan *average*, smoother than the nodal value that Gouraud
interpolation (§3.1) needs. The Galerkin nodal coefficients ``B_n`` of the same response satisfy
``M B_n = A b`` with the consistent P1 mass matrix ``M`` (``M_ij = A_t/12``, ``M_ii = A_t/6`` per
triangle t), so::

    F_nodal = M^-1 diag(A) F_hat            (applied to the rows, then symmetrised, §6.2)

The inverse of the mass matrix is not positivity-preserving (it sharpens): where it rings below
zero — about 8 % of entries on the demo cow, mostly in the far field — the entry keeps
``MASS_FLOOR_REL`` of its lumped value. On the demo cow this step takes the relit error of the
smooth light from 0.052 to 0.046 and of the back light from 0.30 to 0.22 (``docs/processing.md``).
This is not in the paper (it point-samples with bilinear look-ups, for which no correction is due);
``disco process --no-mass-correction`` skips it.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spl

from ..geometry.mesh import Mesh

#: where the consistent-mass inverse rings below this fraction of the lumped value, keep this fraction
MASS_FLOOR_REL = 0.05
#: columns (times channels) solved per block
_BLOCK = 2048


def consistent_mass(mesh: Mesh) -> sp.csc_matrix:
    """(N, N) consistent P1 mass matrix in mm^2; its row sums are ``mesh.vertex_areas``."""
    f = mesh.faces
    rows = np.repeat(f, 3, axis=1).ravel()
    cols = np.tile(f, (1, 3)).ravel()
    pattern = np.array([2.0, 1, 1, 1, 2, 1, 1, 1, 2])
    vals = np.tile(pattern, len(f)) * np.repeat(mesh.face_areas / 12.0, 9)
    return sp.csc_matrix((vals, (rows, cols)), shape=(mesh.n_vertices, mesh.n_vertices))


def delump_rows(F: np.ndarray, mesh: Mesh) -> tuple[np.ndarray, dict]:
    """``F (N, N, 3)`` hat-projected rows -> nodal values ``(N, N, 3) float32``, symmetrised, floored.

    One sparse LU of the mass matrix; the N*3 right-hand sides are solved in blocks.
    """
    n = mesh.n_vertices
    lu = spl.splu(consistent_mass(mesh))
    flat = np.asarray(F, dtype=np.float32).reshape(n, -1)
    out = np.empty((n, flat.shape[1]), np.float32)
    A = mesh.vertex_areas[:, None]
    for s in range(0, flat.shape[1], _BLOCK):
        out[:, s:s + _BLOCK] = lu.solve(A * flat[:, s:s + _BLOCK].astype(np.float64))
    out = out.reshape(n, n, 3)
    out += np.swapaxes(out, 0, 1)
    out *= 0.5
    lumped = np.asarray(F, dtype=np.float32)
    low = out < MASS_FLOOR_REL * lumped
    np.maximum(out, MASS_FLOOR_REL * lumped, out=out)
    out = np.where(np.isfinite(out), out, lumped)
    return out, {"floored_fraction": float(low.mean())}
