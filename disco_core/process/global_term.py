"""The global term F of a capture, by either estimator (paper §6): the driver's first stage.

- ``"residual"`` (default, :mod:`.residual`): on a transport mesh chosen from the spot spacing
  (:mod:`.transport`), the spots' samples are divided by a fitted physical prior at each spot
  (:mod:`.prior`, :mod:`.prior_fit`), moved to the vertices near the spot, hole-filled with the paper's
  filters (§6.2) in the residual, raised to a trust (:mod:`.residual_trust`: 1 by default, or chosen by
  the scan's withheld spots), and F = prior x residual on the user's mesh (optionally ``a(r) F a(k)``
  with ``a`` the per-vertex exit factor measured at the user mesh's vertices, :mod:`.exit_factor`);
- ``"paper"`` (§6.1 and §6.2 as written, with this project's hat sampling, censoring and consistent
  mass): the splat onto the spot's triangle, then :func:`.holefill.fill_holes` of ``ln F`` and
  :func:`.mass.delump_rows`.

Both return :class:`GlobalTerm`: F on the capture's mesh with its observed/lit masks, the row
confidence, the table of accepted spots on that mesh (for the second pass, §7) and statistics.
A checkpoint in the work folder lets an interrupted run resume after resampling.
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..fsutil import atomic_save_npy, atomic_write_json, load_npy, read_json
from ..geometry.mesh import Mesh, make_mesh
from ..geometry.raycast import first_hits
from .holefill import FillOptions, diagnostic_columns, fill_holes
from .mass import delump_rows
from .prior import Prior, RadialProfile, beam_hits
from .prior_fit import OBJECTIVES, fit_prior
from .residual import (LOCAL_ENERGY_FACTOR, LOCAL_ENERGY_RADIUS, ResidualOptions, cap_local_excess,
                       conserve_energy, estimate, form)
from .residual_trust import apply_trust, choose_trust
from .radial_profile import MODES as PROFILE_MODES, apply_profile, measure_profile
from .shape_prior import MAX_VOXELS, MIN_VOXELS, shape_factor
from .resample import SPOT_FIELDS, ResampleOptions, Resampled, effective_optics, resample_capture
from .spot_samples import SpotSamples
from .transport import choose_transport

ESTIMATORS = ("residual", "paper")
SHAPE_METHODS = ("diffusion", "montecarlo")
RESOLUTIONS = ("auto", "mesh")


@dataclass
class GlobalOptions:
    """``estimator``: one of :data:`ESTIMATORS`; ``resolution``: ``"auto"`` (transport mesh from the spot
    spacing) or ``"mesh"`` (the capture's mesh; the paper estimator always uses it); ``edge_per_spacing``:
    the transport mesh's median edge in spot spacings; ``residual``: the transfer of spot residuals;
    ``exit_factor``: estimate the per-vertex exit factor on the user's mesh (residual estimator);
    ``residual_trust``: the exponent of the residual, per colour the same (None: chosen by
    cross-validation over the spots, :mod:`.residual_trust`; 1: the residual as estimated; 0: the fitted
    homogeneous material alone); ``local_energy_factor``: a column's total at most this many times its
    neighbourhood's median (None: off); ``shape_prior``: the dipole times the shape factor of
    :mod:`.shape_prior` (False: the half-space dipole)."""

    estimator: str = "residual"
    resolution: str = "auto"
    edge_per_spacing: float = 1.0
    residual: ResidualOptions = field(default_factory=ResidualOptions)
    exit_factor: bool = False  # the residual estimator's rows at the user mesh's resolution (:mod:`.exit_factor`;
    # off by default: it fixes a painted patch's interior but brightens a few regions several-fold on the
    # tuning cow, docs/processing.md)
    residual_trust: float | None = 1.0  # the residual as estimated; None: cross-validated (:mod:`.residual_trust`;
    # not the default: better on the nearly homogeneous tuning figure, worse on the tuning cow, tuning.md)
    local_energy_factor: float | None = LOCAL_ENERGY_FACTOR  # a column's total at most this many times its
    # neighbours' median (:func:`.residual.cap_local_excess`); None: only the global energy limit
    shape_prior: bool = True  # the prior in the object's own shape (:mod:`.shape_prior`): the dipole times a
    # diffusion solve's shape factor; False: the half-space dipole alone, as before
    prior_fit: str = "energy"  # the prior's fit (:data:`.prior_fit.OBJECTIVES`): the scan's radial profile weighted by
    # light (default) or every sample's log alike ("log", the earlier fit; it lost the far light, docs/processing.md)
    radial_profile: str = "vertex"  # the prior times the scan's own radial profile over it (:mod:`.radial_profile`,
    # :data:`.radial_profile.MODES`): "vertex" a factor of the vertex pair's distance, "hat" a factor of the kernel
    # solved inside the samples' hat averages (docs/tuning.md: not better on the Monte Carlo figure), "off"
    # dipole x shape factor alone
    shape_prior_method: str = "diffusion"  # the shape factor from a diffusion solve (:mod:`.shape_prior`) or from
    # photons traced through the volume ("montecarlo", :mod:`.shape_mc`: no diffusion approximation, slower)
    shape_prior_photons: int | None = None  # "montecarlo": photons per transport vertex and colour (None: default)
    shape_prior_voxels: int = MAX_VOXELS  # the solve's grid: about this many voxels in the volume (the cost
    # grows as its square, the far-light error of the boundary's steps falls; :mod:`.shape_prior`)

    def check(self) -> None:
        if self.estimator not in ESTIMATORS:
            raise InputError(f"global estimator {self.estimator!r}", "ProcessOptions", f"use one of {ESTIMATORS}")
        if self.resolution not in RESOLUTIONS:
            raise InputError(f"F resolution {self.resolution!r}", "ProcessOptions", f"use one of {RESOLUTIONS}")
        if not (self.edge_per_spacing > 0 and np.isfinite(self.edge_per_spacing)):
            raise InputError(f"edge_per_spacing = {self.edge_per_spacing}", "ProcessOptions", "give a number > 0")
        if self.local_energy_factor is not None and not (1.0 <= float(self.local_energy_factor) < np.inf):
            raise InputError(f"local_energy_factor = {self.local_energy_factor}", "ProcessOptions",
                             "give a number >= 1 (a column's total over its neighbours' median) or None")
        if self.residual_trust is not None and not (0.0 <= float(self.residual_trust) <= 1.0):
            raise InputError(f"residual_trust = {self.residual_trust}", "ProcessOptions",
                             "give a number in [0, 1] (1: the residual as estimated) or leave it to the cross-validation")
        if self.shape_prior_method not in SHAPE_METHODS:
            raise InputError(f"shape_prior_method = {self.shape_prior_method!r}", "ProcessOptions",
                             f"use one of {SHAPE_METHODS}")
        if self.shape_prior_photons is not None and not (isinstance(self.shape_prior_photons, (int, np.integer))
                                                         and 10 <= self.shape_prior_photons <= 10**6):
            raise InputError(f"shape_prior_photons = {self.shape_prior_photons}", "ProcessOptions",
                             "give a whole number of photons per vertex in [10, 1000000]")
        if self.radial_profile not in PROFILE_MODES:
            raise InputError(f"radial_profile = {self.radial_profile!r}", "ProcessOptions", f"use one of {PROFILE_MODES}")
        if self.prior_fit not in OBJECTIVES:
            raise InputError(f"prior_fit = {self.prior_fit!r}", "ProcessOptions", f"use one of {OBJECTIVES}")
        if not (isinstance(self.shape_prior_voxels, (int, np.integer)) and MIN_VOXELS <= self.shape_prior_voxels <= 10**6):
            raise InputError(f"shape_prior_voxels = {self.shape_prior_voxels}", "ProcessOptions",
                             f"give a whole number of voxels in [{MIN_VOXELS}, 1000000] (default {MAX_VOXELS})")
        self.residual.check()


@dataclass
class GlobalTerm:
    """F ``(N, N, 3) float32`` on the capture's mesh, ``observed (N, N)``, ``lit (N,)``, ``confidence (N,)``,
    ``spots`` (:data:`~.resample.SPOT_FIELDS`, faces on the capture's mesh), ``stats``, ``diagnostics``
    (the paper's Figure 4 columns before filling, when F was estimated on the capture's mesh)."""

    F: np.ndarray
    observed: np.ndarray
    lit: np.ndarray
    confidence: np.ndarray
    spots: dict
    stats: dict
    diagnostics: dict = field(default_factory=dict)


# ------------------------------------------------------------------------------------------ spots

def spots_on_mesh(dataset, spots: dict, mesh: Mesh) -> dict:
    """The spot table with its hits moved onto ``mesh``: each spot's projector ray cast against it
    (the hit within 2 mm of the spot's point; else the spot keeps its point and takes the nearest
    surface point's face)."""
    out = {k: np.array(v, copy=True) for k, v in spots.items()}
    if len(out["view"]) == 0:
        return out
    views = {v.index: v for v in dataset.views}
    origin = np.array([views[int(v)].projector.position for v in out["view"]])
    P = np.asarray(out["point"], np.float64)
    d = P - origin
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    hit, face, pt, bary = first_hits(mesh, P - 5.0 * d, d)
    good = hit & (np.linalg.norm(pt - P, axis=1) < 2.0)
    if not good.all():
        import trimesh

        bad = np.flatnonzero(~good)
        cp, _, tri = trimesh.proximity.closest_point(mesh.trimesh, P[bad])
        bb = trimesh.triangles.points_to_barycentric(mesh.vertices[mesh.faces[tri]], cp)
        face[bad], pt[bad], bary[bad] = tri, cp, np.clip(np.nan_to_num(bb, nan=1 / 3), 0, 1)
    out["face"], out["point"], out["bary"] = face.astype(np.int32), pt, bary.astype(np.float32)
    return out


# ------------------------------------------------------------------------------------------ checkpoint

#: F larger than this (bytes, float32) is formed into a memory map in the work folder instead of memory, so
#: processing a large mesh holds blocks of F, not all of it (the page cache does the rest)
F_MEMORY_MAX_BYTES = 4 << 30

_RESIDUAL_ARRAYS = ("q", "diag_cols", "diag_before", "diag_known", "known", "reached", "row_confidence", "t_vertices", "t_faces", "P_data", "P_indices",
                    "P_indptr")


def _save(work: Path, fp: str, arrays: dict, spots: dict, meta: dict) -> None:
    g = work / "global"
    g.mkdir(parents=True, exist_ok=True)
    for k, v in arrays.items():
        atomic_save_npy(g / f"{k}.npy", np.asarray(v))
    for k, v in spots.items():
        atomic_save_npy(g / f"spots_{k}.npy", np.asarray(v))
    atomic_write_json(g / "checkpoint.json", {"fingerprint": fp, **meta})


def _load(work: Path, fp: str):
    g = work / "global"
    p = g / "checkpoint.json"
    if not p.is_file():
        return None
    meta = read_json(p)
    if meta.get("fingerprint") != fp:
        return None
    try:
        arrays = {k: load_npy(g / f"{k}.npy") for k in _RESIDUAL_ARRAYS}
        if (g / "exit_factor.npy").is_file():  # optional (GlobalOptions.exit_factor; in the fingerprint)
            arrays["exit_factor"] = load_npy(g / "exit_factor.npy")
        spots = {k: load_npy(g / f"spots_{k}.npy") for k in SPOT_FIELDS}
    except (OSError, ValueError):
        return None
    return arrays, spots, meta


def fingerprint(base: str, options: GlobalOptions) -> str:
    import hashlib

    return hashlib.sha256((base + json.dumps(asdict(options), sort_keys=True, default=str)).encode()).hexdigest()


# ------------------------------------------------------------------------------------------ estimators

def _residual(ds, mesh: Mesh, resample: ResampleOptions, fill: FillOptions, options: GlobalOptions, work, fp,
              resume: bool, progress, stages: dict, engine=None) -> GlobalTerm:
    got = _load(work, fp) if (resume and work is not None) else None
    eta, beam_r = effective_optics(ds.manifest)
    if got is None:
        t = time.perf_counter()
        tr = choose_transport(ds, mesh, options.resolution, options.edge_per_spacing)
        stages["transport"] = time.perf_counter() - t
        tmesh = tr.mesh
        store = SpotSamples()
        t = time.perf_counter()
        res = resample_capture(ds, resample, mesh=tmesh, sink=store, engine=engine,
                               progress=(lambda i, n: progress("resample", i, n)) if progress else None)
        stages["resample"] = time.perf_counter() - t
        spots = res.spots
        if len(spots["view"]) == 0:
            raise InputError("no laser frame was accepted", str(ds.root), "check the capture (spot detection, poses)")
        t = time.perf_counter()
        views = {v.index: v for v in ds.views}
        origins = np.array([views[int(v)].projector.position for v in spots["view"]])
        beams = beam_hits(tmesh, spots["point"], spots["face"], spots["bary"], origins, beam_r)
        pf = fit_prior(tmesh, store, spots, beams, eta, objective=options.prior_fit)
        stages["prior_fit"] = time.perf_counter() - t
        kappa, shape_stats = None, None
        if options.shape_prior:
            t = time.perf_counter()
            if options.shape_prior_method == "montecarlo":
                from .shape_mc import PHOTONS_PER_VERTEX, mc_shape_factor

                sf = mc_shape_factor(tmesh, pf.prior, options.shape_prior_photons or PHOTONS_PER_VERTEX)
            else:
                sf = shape_factor(tmesh, pf.prior.sigma_s_prime, pf.prior.sigma_a, pf.prior.eta,
                                  max_voxels=options.shape_prior_voxels)
            kappa, shape_stats = sf.kappa, sf.stats
            stages["shape_prior"] = time.perf_counter() - t
        radial, prior = None, pf.prior
        if options.radial_profile != "off":
            t = time.perf_counter()
            prof = measure_profile(tmesh, store, spots, beams, pf.prior, kappa, mode=options.radial_profile)
            if options.radial_profile == "hat":  # inside the kernel: every hat average below sees it
                prior = replace(pf.prior, profile=prof)
            else:
                kappa = apply_profile(None if kappa is None else kappa.copy(), tmesh, prof)  # (the solve's cache is read-only)
            radial = {**prof.stats(), "mode": options.radial_profile}
            stages["radial_profile"] = time.perf_counter() - t
        t = time.perf_counter()
        rr = estimate(tmesh, store, spots, beams, prior, options.residual, fill,
                      progress=(lambda i, n: progress("fill", i, n)) if progress else None, kappa=kappa)
        stages["residual"] = time.perf_counter() - t
        t = time.perf_counter()
        if options.residual_trust is None:
            trust = choose_trust(tmesh, store, spots, beams, prior, options.residual, fill, kappa=kappa).stats
        else:
            trust = {"lam": [float(options.residual_trust)] * 3, "fixed": True}
        apply_trust(rr.q, np.asarray(trust["lam"], float))
        if kappa is not None:  # the residual was taken against dipole x kappa (x the radial profile): F carries both
            rr.q *= kappa
            del kappa
        stages["residual_trust"] = time.perf_counter() - t
        P = tr.P.tocsr()
        ef = None
        if options.exit_factor:
            t = time.perf_counter()
            ef = _exit_factor(ds, mesh, resample, tr, store, spots, beams, prior, rr.q, P, beam_r, progress,
                              engine)
            stages["exit_factor"] = time.perf_counter() - t
        del store
        meta = {"prior": pf.stats(), "shape_prior": shape_stats, "radial_profile": radial, "transport": tr.info, "residual": rr.stats, "residual_trust": trust,
                "resample": res.stats,
                "exit_factor": None if ef is None else ef.stats}
        arrays = {"q": rr.q, "diag_cols": rr.columns, "diag_before": rr.columns_before, "diag_known": rr.columns_known, "known": rr.known, "reached": rr.reached, "row_confidence": res.row_confidence,
                  "t_vertices": tmesh.vertices, "t_faces": tmesh.faces, "P_data": P.data, "P_indices": P.indices,
                  "P_indptr": P.indptr}
        if ef is not None:
            arrays["exit_factor"] = ef.a
        if work is not None:
            _save(work, fp, arrays, spots, meta)
    else:
        arrays, spots, meta = got
        meta = {**meta, "resumed": True}
    import scipy.sparse as sp

    tmesh = make_mesh(arrays["t_vertices"], arrays["t_faces"], name=f"{mesh.name} (transport)")
    P = sp.csr_matrix((arrays["P_data"], arrays["P_indices"], arrays["P_indptr"]),
                      shape=(mesh.n_vertices, tmesh.n_vertices))
    same = bool(meta["transport"].get("decimated") is False)
    radial = meta.get("radial_profile") or {}
    prior = Prior(np.asarray(meta["prior"]["sigma_s_prime"]), np.asarray(meta["prior"]["sigma_a"]),
                  float(meta["prior"]["eta"]),
                  RadialProfile.from_stats(radial) if radial.get("mode") == "hat" else None)
    t = time.perf_counter()
    out = None
    if work is not None and 12 * mesh.n_vertices ** 2 > F_MEMORY_MAX_BYTES:  # F on disk: a bounded working set
        (work / "global").mkdir(parents=True, exist_ok=True)
        out = np.lib.format.open_memmap(work / "global" / "F_formed.npy", mode="w+", dtype=np.float32,
                                        shape=(mesh.n_vertices, mesh.n_vertices, 3))
    F = form(prior, mesh, arrays["q"], None if same else P, out=out,
             progress=(lambda i, n: progress("form", i, n)) if progress else None,
             exit_factor=arrays.get("exit_factor"))
    F, energy = conserve_energy(F, mesh.vertex_areas)
    if any(energy["columns_capped"]):
        energy["warning"] = (f"{'/'.join(map(str, energy['columns_capped']))} columns of F (R/G/B) held more light "
                             f"than they received (total diffuse reflectance up to "
                             f"{'/'.join(f'{x:.2f}' for x in energy['worst_total_before'])}); scaled to "
                             f"{energy['limit']:g}")
    local_energy = None
    if options.local_energy_factor is not None:
        spacing = float(meta["transport"].get("spot_spacing_mm") or 0.0)
        radius = LOCAL_ENERGY_RADIUS * (spacing if spacing > 0 else float(np.median(mesh.edge_lengths)) * 3.0)
        F, local_energy = cap_local_excess(F, mesh, radius, float(options.local_energy_factor))
    meta = {**meta, "energy": energy, "local_energy": local_energy}
    stages["form"] = time.perf_counter() - t
    known, reached = np.asarray(arrays["known"], bool), np.asarray(arrays["reached"], bool)
    if same:
        observed, lit, conf = known, reached, np.asarray(arrays["row_confidence"], np.float32)
        spots_u = spots
    else:  # the masks and confidences carried over by the interpolation
        Pb = (P > 0.34).astype(np.float32).tocsr()  # a user vertex's dominant transport vertex
        observed = np.asarray((Pb @ sp.csr_matrix(known.astype(np.float32)) @ Pb.T).todense()) > 0
        lit = np.asarray(P @ reached.astype(np.float64)).ravel() >= 0.5
        conf = np.asarray(P @ np.asarray(arrays["row_confidence"], np.float64)).ravel().astype(np.float32)
        spots_u = spots_on_mesh(ds, spots, mesh)
    diagnostics = _residual_diagnostics(prior, mesh, tmesh, P, same, arrays)
    stats = {"estimator": "residual", **meta,
             "summary": f"F on {meta['transport'].get('transport_vertices')} transport vertices "
                        f"({meta['transport'].get('reason')}), prior diffusion length "
                        + "/".join(f"{x:.2f}" for x in prior.diffusion_length_mm) + " mm"
                        + (f", residual trust " + "/".join(f"{x:.2f}" for x in meta["residual_trust"]["lam"])
                           if meta.get("residual_trust") else "")
                        + ("" if not meta.get("shape_prior") else
                           ", shape factor on the far light " + "/".join(
                               "1" if g is None else f"x{g:.2f}" for g in meta["shape_prior"]["far_light_gain_median"]))
                        + ("" if not meta.get("exit_factor") else
                           f", exit factor on {min(meta['exit_factor']['vertices_measured'])}+ vertices (spread "
                           + "/".join(f"{t:.2f}" for t in meta["exit_factor"]["tau"]) + " in ln a)")}
    return GlobalTerm(F, observed, lit, conf, spots_u, stats, diagnostics)


def _exit_factor(ds, mesh: Mesh, resample: ResampleOptions, tr, store, spots, beams, prior: Prior, q, P, beam_r,
                 progress, engine=None):
    """:func:`.exit_factor.estimate_exit_factor` on the user's mesh: the transport mesh's samples when it is
    that mesh, else the accepted spots' samples read again at the user mesh's vertices (no splatting)."""
    from .exit_factor import estimate_exit_factor

    if tr.info.get("decimated") is False:
        return estimate_exit_factor(mesh, store, spots, beams, prior, q, None,
                                    progress=(lambda i, n: progress("exit_factor", i, n)) if progress else None)
    store_u = SpotSamples()
    res_u = resample_capture(ds, resample, mesh=mesh, sink=store_u, splat=False, engine=engine,
                             progress=(lambda i, n: progress("resample_user", i, n)) if progress else None)
    sp_u = res_u.spots
    views = {v.index: v for v in ds.views}
    origins = np.array([views[int(v)].projector.position for v in sp_u["view"]]).reshape(-1, 3)
    beams_u = beam_hits(mesh, sp_u["point"], sp_u["face"], sp_u["bary"], origins, beam_r)
    return estimate_exit_factor(mesh, store_u, sp_u, beams_u, prior, q, P,
                                progress=(lambda i, n: progress("exit_factor", i, n)) if progress else None)


def _residual_diagnostics(prior: Prior, mesh: Mesh, tmesh: Mesh, P, same: bool, arrays: dict) -> dict:
    """The paper's Figure 4 columns before interpolation: prior x the measured residual (0 where none),
    on the capture's mesh (a decimated transport mesh's columns are carried over by ``P``)."""
    from .prior import vertex_prior

    cols = np.asarray(arrays["diag_cols"], np.int64)
    if cols.size == 0:
        return {}
    before = vertex_prior(prior, tmesh, cols).transpose(1, 0, 2) * np.asarray(arrays["diag_before"], np.float32)
    known = np.asarray(arrays["diag_known"], bool)
    if not same:  # rows through the interpolation, each column to the capture vertex nearest its vertex
        before = np.stack([np.asarray(P @ before[:, :, c]) for c in range(3)], axis=2)
        known = np.asarray(P @ known.astype(np.float64)) >= 0.5
        from scipy.spatial import cKDTree

        cols = cKDTree(mesh.vertices).query(tmesh.vertices[cols])[1].astype(np.int64)
    return {"columns_before": before.astype(np.float32), "columns_observed": known, "columns_index": cols}


def _paper(ds, mesh: Mesh, resample: ResampleOptions, fill: FillOptions, mass_correction: bool, res: Resampled | None,
           progress, stages: dict, engine=None) -> GlobalTerm:
    if res is None:
        t = time.perf_counter()
        res = resample_capture(ds, resample, engine=engine, progress=(lambda i, n: progress("resample", i, n)) if progress else None)
        stages["resample"] = time.perf_counter() - t
    cols = diagnostic_columns(res.lit, res.observed)
    diagnostics = {"columns_before": np.asarray(res.F[:, cols, :], np.float32),
                   "columns_observed": np.asarray(res.observed[:, cols], bool), "columns_index": cols.astype(np.int64)}
    t = time.perf_counter()
    filled = fill_holes(res.F, res.observed, res.lit, mesh, weight=res.weight, options=fill,
                        progress=(lambda i, n: progress("fill", i, n)) if progress else None)
    stages["hole_fill"] = time.perf_counter() - t
    F, mass_stats = filled.F, {}
    if mass_correction and resample.sampling == "hat":
        t = time.perf_counter()
        F, mass_stats = delump_rows(F, mesh)
        stages["mass_correction"] = time.perf_counter() - t
    stats = {"estimator": "paper", "resample": res.stats, "fill": filled.stats, "mass_correction": mass_stats}
    return GlobalTerm(F, res.observed, res.lit, res.row_confidence, res.spots, stats, diagnostics)


__all__ = ["GlobalOptions", "GlobalTerm", "ESTIMATORS", "RESOLUTIONS", "spots_on_mesh", "fingerprint"]
