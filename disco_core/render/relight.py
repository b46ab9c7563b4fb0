"""Relighting a model with its global term F (paper §3 Eq. 1, §3.1, §6, §8).

Eq. 1 discretised with the Galerkin convention of §6 (hat functions at the vertices):

- per-vertex irradiance ``E_k`` (vertex positions and normals, shadows by ray casting,
  :mod:`disco_core.render.lights`);
- incident flux through vertex k's hat function ``Phi_k = E_k * Ft_i(cos_k, eta) * A_k``
  (``A_k`` = :attr:`Mesh.vertex_areas`, the hat-function integral);
- radiosity at vertex r ``B_r = sum_k F[r, k] Phi_k`` per channel (F estimates the hat-weighted
  average of R_d over vertex k's fan, so the sum integrates ``R_d E Ft_i`` over the surface);
- exitant radiance ``L_r = Ft_o(cos_o, eta) B_r / pi`` towards a viewer (:func:`radiance_towards`;
  per pixel, with Gouraud interpolation, in :mod:`disco_core.render.image`).

Departures: only the global term is evaluated — the local 7x7 kernels of §7 and the detail
texture T_rho of §6.3 are not applied here, so radiosity is exactly linear between vertices.
With ``fresnel=False`` both Fresnel factors are 1 (a scene simulated without the ``fresnel``
effect is relit consistently).

F may be a read-only memory map (float16 or float32, multiplied by ``model.F_scale``): it is read
in blocks of rows, never converted whole.
"""
from __future__ import annotations

import numpy as np

from ..dtypes import MODEL_DTYPE, finite_or_zero
from ..errors import InputError
from ..model.bundle import Model
from ..optics.fresnel import fresnel_transmittance
from .lights import irradiance_and_cosine

#: rows of F read at a time (a float32 block of 256 x N x 3 is 9 MB for N = 3000)
ROW_BLOCK = 256


def transmittance(cos, eta: float, fresnel: bool = True) -> np.ndarray:
    """``Ft(cos, eta)`` of the input's shape, or ones when ``fresnel`` is False. Zero where cos <= 0."""
    cos = np.asarray(cos, dtype=np.float64)
    if not fresnel:
        return (cos > 0).astype(np.float64)
    return np.where(cos > 0, fresnel_transmittance(cos, eta), 0.0)


def incident_flux(model: Model, lights, fresnel: bool = True) -> np.ndarray:
    """``(n_lights, N, 3) float64`` Phi_k = E_k Ft_i(k) A_k in mW through each vertex's hat function."""
    mesh = model.mesh
    E, cos = irradiance_and_cosine(mesh, mesh.vertices, mesh.vertex_normals, lights)
    ft = transmittance(cos, model.eta, fresnel)
    return E * (ft * mesh.vertex_areas[None, :])[..., None]


def apply_F(F, phi, F_scale: float = 1.0, row_block: int = ROW_BLOCK) -> np.ndarray:
    """``B[l, r, c] = F_scale * sum_k F[r, k, c] phi[l, k, c]``.

    ``F (N, N, 3)`` any float dtype, possibly memory-mapped; ``phi (n_lights, N, 3)``.
    Returns ``(n_lights, N, 3) float64``. Reads F in blocks of ``row_block`` rows.
    """
    phi = np.asarray(phi, dtype=np.float64)
    if phi.ndim == 2:
        phi = phi[None]
    N = F.shape[0]
    if F.ndim != 3 or F.shape != (N, N, 3) or phi.shape[1:] != (N, 3):
        raise InputError(f"F has shape {F.shape} and the flux {phi.shape}; expected (N, N, 3) and (n_lights, N, 3)")
    phi_c = [np.ascontiguousarray(phi[:, :, c].T, dtype=np.float32) for c in range(3)]  # (N, n_lights)
    B = np.zeros((phi.shape[0], N, 3))
    for r0 in range(0, N, row_block):  # blocks of rows (memory maps), vectorised inside
        blk = np.asarray(F[r0:r0 + row_block], dtype=np.float32)
        for c in range(3):
            B[:, r0:r0 + len(blk), c] = (np.ascontiguousarray(blk[:, :, c]) @ phi_c[c]).T
    return finite_or_zero(B * float(F_scale))


def relight_vertices(model: Model, lights, fresnel: bool = True) -> np.ndarray:
    """Radiosity at every vertex: ``(n_lights, N, 3) float32`` in mW/mm^2 (= pi x radiance / Ft_o).

    ``lights``: one LightSpec or a list (:func:`~disco_core.render.lights.load_lights`).
    """
    phi = incident_flux(model, lights, fresnel)
    return apply_F(model.F, phi, model.F_scale).astype(MODEL_DTYPE)


def radiance_towards(model: Model, radiosity, viewpoint, fresnel: bool = True) -> np.ndarray:
    """Exitant radiance at the vertices towards a viewer at ``viewpoint (3,)`` mm.

    ``radiosity (N, 3)`` or ``(n_lights, N, 3)`` -> same shape, float32, mW mm^-2 sr^-1:
    ``L = Ft_o(cos_o, eta) B / pi`` with ``cos_o`` between the vertex normal and the direction to
    the viewer; zero for vertices facing away. Visibility is not tested (see render.image for that).
    """
    B = np.asarray(radiosity, dtype=np.float64)
    mesh = model.mesh
    if B.shape[-2:] != (mesh.n_vertices, 3):
        raise InputError(f"radiosity has shape {B.shape}, expected (..., {mesh.n_vertices}, 3)")
    v = np.asarray(viewpoint, float)[None, :] - mesh.vertices
    v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
    cos = np.einsum("ij,ij->i", mesh.vertex_normals, v)
    ft = transmittance(cos, model.eta, fresnel)
    return finite_or_zero((B * ft[:, None] / np.pi).astype(MODEL_DTYPE))


__all__ = ["transmittance", "incident_flux", "apply_F", "relight_vertices", "radiance_towards", "ROW_BLOCK"]
