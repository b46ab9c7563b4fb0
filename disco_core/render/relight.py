"""Relighting a model with its global term F (paper §3 Eq. 1, §3.1, §6, §8).

Eq. 1 discretised with the Galerkin convention of §6 (hat functions at the vertices):

- per-vertex entering light ``E_k Ft_i`` (vertex positions and normals, shadows by ray casting,
  :func:`disco_core.render.lights.entering_light`: ``E_k * Ft_i(cos_k, eta)`` for a light with one
  direction, the sum over directions for an environment);
- incident flux through vertex k's hat function ``Phi_k = E_k * Ft_i(cos_k, eta) * A_k``
  (``A_k`` = :attr:`Mesh.vertex_areas`, the hat-function integral);
- radiosity at vertex r ``B_r = sum_k F[r, k] Phi_k`` per channel (F estimates the hat-weighted
  average of R_d over vertex k's fan, so the sum integrates ``R_d E Ft_i`` over the surface);
- exitant radiance ``L_r = Ft_o(cos_o, eta) B_r / pi`` towards a viewer (:func:`radiance_towards`;
  per pixel, with Gouraud interpolation, in :mod:`disco_core.render.image`).

:func:`relight_vertices` evaluates the global term alone from per-vertex irradiance (the backbone;
radiosity exactly linear between vertices). :func:`relight_full` is the hierarchical model of §3.1
and §8 (Lensch et al. 2003): the light map on the atlas (:mod:`.lightmap`), the local term — the
light map convolved with the spatially varying kernels (:mod:`.local`) — and the global term
``F Phi`` of the light map's hat-projected vertex flux, Gouraud-interpolated and modulated by the
detail texture T_rho when an image is made (:mod:`.image`). Where both terms are rendered the
near part the kernels carry is taken out of F (``F - dF``, with the far part's column balance,
:class:`~.local.LocalOperator`), so no energy is counted twice; ``terms=("global",)`` is the global
term alone with the full F.
With ``fresnel=False`` both Fresnel factors are 1 (a scene simulated without the ``fresnel``
effect is relit consistently).

F may be a read-only memory map (float16 or float32, multiplied by ``model.F_scale``): it is read
as stored, never converted whole (:mod:`.fphi`: ``F Phi`` at the memory limit).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..dtypes import MODEL_DTYPE, finite_or_zero
from ..errors import InputError
from ..model.bundle import Model
from ..specs.lights import as_light_list, light_names
from .fphi import ROW_BLOCK, fphi, kernel_reads
from .lights import beam_vertex_flux, entering_light, transmittance

#: :func:`relight_full` keeps a channel-major float32 copy of F in memory up to this size (bytes)
F_COPY_MAX_BYTES = 1 << 30
#: the terms a full model renders
TERMS = ("local", "global")
#: how the global term gets its per-vertex flux: "lightmap" (default) — the hat projection of the light map,
#: as Lensch et al. 2003 do; with the exact F and kernels a sharp edge relights 2.7x closer to the truth than
#: with "point" (tests/core/test_relight_full.py), and on the demo cow the full model matches the backbone
#: under smooth light (0.0455 against 0.0453) — "point": the backbone's E_k Ft A_k at the vertices, which
#: the demo's mass-corrected F favours under the back light (0.197 against 0.233; docs/rendering.md)
GLOBAL_FLUX = ("lightmap", "point")


def incident_flux(model: Model, lights, fresnel: bool = True, occluders=()) -> np.ndarray:
    """``(n_lights, N, 3) float64`` Phi_k = E_k Ft_i(k) A_k in mW through each vertex's hat function; for a
    beam light (narrower than a vertex fan) the exact hat projection of its entering flux instead
    (:func:`~disco_core.render.lights.beam_vertex_flux`). ``occluders``: meshes casting shadows too."""
    mesh = model.mesh
    lights = as_light_list(lights)
    phi = entering_light(mesh, mesh.vertices, mesh.vertex_normals, lights, model.eta, fresnel, occluders=occluders)
    phi *= mesh.vertex_areas[None, :, None]
    beams = [i for i, l in enumerate(lights) if l.type == "beam"]
    if beams:
        phi[beams] = beam_vertex_flux(mesh, [lights[i] for i in beams], model.eta, fresnel)
    return phi


def column_sums(model: Model, cols=None, observed_only: bool = False) -> np.ndarray:
    """``(len(cols), 3)`` (all N columns for ``cols=None``): ``E_k = sum_r A_r F[r, k]`` x F_scale, the
    exitant power per unit flux entering in vertex k's hat, over all rows or (``observed_only``) the
    measured ones. Reads F in blocks of ``ROW_BLOCK`` rows (it may be memory-mapped); non-finite entries
    count as 0. A compact F gives all columns with one transposed product."""
    A = model.mesh.vertex_areas
    N = model.mesh.n_vertices
    if hasattr(model.F, "rmatvec") and not observed_only:  # a compact F: one transposed product
        E = model.F.rmatvec(np.repeat(np.asarray(A, np.float64)[:, None], 3, axis=1))[0] * float(model.F_scale)
        return E if cols is None else E[np.asarray(cols)]
    out = np.zeros((N if cols is None else len(cols), 3))
    for r0 in range(0, N, ROW_BLOCK):  # blocks of rows of the (possibly mapped) F
        blk = np.asarray(model.F[r0:r0 + ROW_BLOCK] if cols is None else model.F[r0:r0 + ROW_BLOCK][:, cols],
                         np.float64)
        blk = np.where(np.isfinite(blk), blk, 0.0)
        if observed_only:
            obs = model.observed[r0:r0 + ROW_BLOCK]
            blk = blk * np.asarray(obs if cols is None else obs[:, cols], bool)[..., None]
        out += np.einsum("r,rkc->kc", A[r0:r0 + ROW_BLOCK], blk)
    return out * float(model.F_scale)


def apply_F(F, phi, F_scale: float = 1.0) -> np.ndarray:
    """``B[l, r, c] = F_scale * sum_k F[r, k, c] phi[l, k, c]`` (:func:`~.fphi.fphi`: at the memory
    limit with the compiled kernel, else by blocks of rows and BLAS).

    ``F (N, N, 3)`` any float dtype, possibly memory-mapped; ``phi (n_lights, N, 3)`` or ``(N, 3)``.
    Returns ``(n_lights, N, 3) float64``.
    """
    return fphi(F, phi, F_scale)


def relight_vertices(model: Model, lights, fresnel: bool = True, occluders=()) -> np.ndarray:
    """Radiosity at every vertex: ``(n_lights, N, 3) float32`` in mW/mm^2 (= pi x radiance / Ft_o).

    ``lights``: one LightSpec or a list (:func:`~disco_core.specs.lights.load_lights`); ``occluders``:
    meshes that cast shadows on the object too.
    """
    phi = incident_flux(model, lights, fresnel, occluders)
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


def parse_terms(terms) -> tuple[str, ...]:
    """``"local,global"``, ``("global",)``, ... -> a tuple in the order ``("local", "global")``.

    Raises InputError for an unknown or empty term list."""
    items = terms.split(",") if isinstance(terms, str) else list(terms)
    got = {str(t).strip().lower() for t in items if str(t).strip()}
    bad = sorted(got - set(TERMS))
    if bad or not got:
        raise InputError(f"terms {terms!r}: unknown {bad}" if bad else "no terms given",
                         fix="use local, global or local,global")
    return tuple(t for t in TERMS if t in got)


def apply_F_fast(model: Model, phi) -> np.ndarray:
    """``F Phi`` like :func:`apply_F`. Where the compiled kernel reads F as it is stored
    (:func:`~.fphi.kernel_reads`: up to a few lights) that is the fastest way; for more lights (the product is
    then compute-bound) from a channel-major float32 copy of F kept with the model (made on first use when it
    needs at most ``F_COPY_MAX_BYTES``; otherwise :func:`apply_F` reads the map).
    ``phi (n_lights, N, 3)`` -> ``(n_lights, N, 3) float64``."""
    from .lightmap import object_cache

    phi = np.asarray(phi, np.float64)
    N = model.mesh.n_vertices
    if (N * N * 12 > F_COPY_MAX_BYTES or not isinstance(model.F, np.ndarray) or np.shape(model.F) != (N, N, 3)
            or phi.ndim != 3 or phi.shape[1:] != (N, 3) or kernel_reads(model.F, phi.shape[0])):
        return apply_F(model.F, phi, model.F_scale)
    cache = object_cache(model)
    key = ("F_channels", id(model.F), float(model.F_scale))
    if key not in cache:
        for old in [k for k in cache if isinstance(k, tuple) and k and k[0] == "F_channels"]:
            del cache[old]
        Fc = np.empty((3, N, N), np.float32)
        for r0 in range(0, N, ROW_BLOCK):  # blocks of rows of the memory map
            blk = np.asarray(model.F[r0:r0 + ROW_BLOCK], np.float32) * np.float32(model.F_scale)
            Fc[:, r0:r0 + len(blk)] = blk.transpose(2, 0, 1)
        cache[key] = (model.F, finite_or_zero(Fc))  # F stays referenced: its id cannot be reused
    Fc = cache[key][1]
    B = np.empty(phi.shape)
    for c in range(3):  # one BLAS product per channel, all lights at once
        B[:, :, c] = (Fc[c] @ np.ascontiguousarray(phi[:, :, c].T, dtype=np.float32)).T
    return finite_or_zero(B)


@dataclass(eq=False)
class Relit:
    """A relit full model (:func:`relight_full`).

    ``global_vertex (n_lights, N, 3) float32``: radiosity of the global term at the vertices (mW/mm^2),
    before T_rho (zeros when ``"global"`` is not in ``terms``) — ``(F - dF) Phi`` when the local term
    is rendered too (the kernels carry the near part), ``F Phi`` otherwise; ``local_texels (n_lights, S, S, 3)
    float32 | None``: the local term's radiosity on the atlas, gutter texels filled from their links;
    ``T_rho (S, S, 3) float32 | None`` (None: no modulation); ``terms``: what was rendered; ``atlas``
    (None for a global-only model); ``names`` of the lights; ``seconds``: time per stage.
    """

    global_vertex: np.ndarray
    local_texels: np.ndarray | None
    T_rho: np.ndarray | None
    terms: tuple[str, ...]
    atlas: object | None = None
    names: tuple[str, ...] = ()
    seconds: dict = field(default_factory=dict)

    @property
    def n_lights(self) -> int:
        return int(self.global_vertex.shape[0])

    def summed(self) -> "Relit":
        """All lights added up (light is additive): a Relit with one light."""
        g = self.global_vertex.astype(np.float64).sum(axis=0, keepdims=True).astype(MODEL_DTYPE)
        loc = None if self.local_texels is None else \
            self.local_texels.astype(np.float64).sum(axis=0, keepdims=True).astype(MODEL_DTYPE)
        return Relit(g, loc, self.T_rho, self.terms, self.atlas, ("+".join(self.names),), dict(self.seconds))


def has_local_term(model: Model) -> bool:
    """Does ``model`` carry an atlas and kernels (bundle v2 with kernel_size > 0)?"""
    return (getattr(model, "atlas", None) is not None and getattr(model, "kernel_params", None) is not None
            and int(getattr(model, "kernel_size", 0) or 0) > 0)


def relight_full(model: Model, lights, terms=TERMS, fresnel: bool = True, split: str = "window",
                 operator=None, global_flux: str = "lightmap", env_transfer=None, occluders=()) -> Relit:
    """Relight ``model`` under ``lights`` with the hierarchical model (see the module docstring).

    ``terms``: ``("local", "global")`` (default), ``("global",)`` (the global term alone, full F, light-map
    flux, T_rho) or ``("local",)``. A model without an atlas falls back to :func:`relight_vertices`
    (``terms`` then reads ``("global",)``); one with an atlas but no kernels renders the global term
    with T_rho. Asking for ``("local",)`` alone from a model without kernels raises InputError, as
    does a bad light (e.g. one inside the object). ``split``: see :class:`~.local.LocalOperator`;
    ``operator``: a prebuilt :class:`~.local.LocalOperator` of this model to use instead (e.g. with
    closed-form kernels). ``global_flux``: the global term's vertex flux, ``"lightmap"`` (default, the
    light map's hat projection) or ``"point"`` (the backbone's); see :data:`GLOBAL_FLUX`.
    ``env_transfer``: a precomputed :class:`~.env_transfer.EnvironmentTransfer` of this model for its
    environment lights (fast, band-limited; :func:`~.lightmap.light_map`). ``occluders``: other meshes of
    the scene that cast shadows on the object (:mod:`disco_core.geometry.occluders`).
    """
    from .lightmap import fill_index, light_map

    if global_flux not in GLOBAL_FLUX:
        raise InputError(f"global_flux {global_flux!r}", "relight_full", f"use one of {GLOBAL_FLUX}")
    from .local import LocalOperator

    want = parse_terms(terms)
    t0 = time.perf_counter()
    no_local = operator is None and not has_local_term(model)
    if getattr(model, "atlas", None) is None or ("local" in want and no_local):
        if want == ("local",):
            raise InputError("the model has no local term (no atlas or no kernels)",
                             fix="render --terms global, or process with an atlas and a kernel size")
        if getattr(model, "atlas", None) is None:
            B = relight_vertices(model, lights, fresnel, occluders)
            return Relit(B, None, None, ("global",), None, tuple(light_names(lights)),
                         {"global": time.perf_counter() - t0})
        want = ("global",)
    atlas = model.atlas
    sec = {}
    lm = light_map(model, lights, fresnel, env_transfer=env_transfer, occluders=occluders)
    sec["light_map"] = time.perf_counter() - t0
    nL, N, S = lm.n_lights, model.mesh.n_vertices, int(atlas.size)
    op = None
    if "local" in want:
        t = time.perf_counter()
        op = operator if operator is not None else LocalOperator.build(model, split=split)
        if op.n_chart != len(lm.texels):
            raise InputError(f"the local operator has {op.n_chart} texels, the atlas {len(lm.texels)}",
                             fix="build the operator from this model")
        sec["local_build"] = time.perf_counter() - t
    local = None
    if op is not None:
        t = time.perf_counter()
        loc = op.apply(lm.flux)  # (nL, n_chart, 3)
        src, dst = fill_index(atlas)
        local = np.zeros((nL, S * S, 3), MODEL_DTYPE)
        local[:, dst] = loc[:, src]
        local = finite_or_zero(local.reshape(nL, S, S, 3))
        sec["local"] = time.perf_counter() - t
    B = np.zeros((nL, N, 3))
    if "global" in want:
        t = time.perf_counter()
        phi = lm.vertex_flux if global_flux == "lightmap" else \
            np.asarray(incident_flux(model, lights, fresnel, occluders), np.float64).reshape(nL, N, 3)
        if op is not None:  # the far part, column-balanced (LocalOperator.far_flux)
            phi = op.far_flux(phi)
            B = apply_F_fast(model, phi) - op.near_apply(phi)
        else:
            B = apply_F_fast(model, phi)
        sec["global"] = time.perf_counter() - t
    T = getattr(model, "T_rho", None)
    T = None if T is None or "global" not in want else finite_or_zero(np.asarray(T, MODEL_DTYPE))
    return Relit(finite_or_zero(B.astype(MODEL_DTYPE)), local, T, want, atlas, lm.names, sec)


__all__ = ["transmittance", "incident_flux", "column_sums", "apply_F", "apply_F_fast", "relight_vertices", "radiance_towards",
           "relight_full", "Relit", "parse_terms", "has_local_term", "TERMS", "GLOBAL_FLUX", "ROW_BLOCK", "F_COPY_MAX_BYTES"]
