"""The processing driver: capture dataset -> model bundle, DESIGN.md "The pipeline".

Stages (each a plain function of its own module; this file only strings them together):
§5 per-view precompute and §6.1 resampling (:mod:`.resample`) -> §6.2 hole filling
(:mod:`.holefill`) -> for hat-sampled rows, nodal values through the consistent mass matrix
(:mod:`.mass`) -> the texture atlas (§7, :func:`disco_core.geometry.atlas.build_atlas`) -> the second
streaming pass over the accepted laser frames: local kernels and the correction C (§7.1, §7.2,
:mod:`.local_term`) and the detail texture T_rho (§6.3, :mod:`.detail`) -> the bundle (schema 2,
:mod:`disco_core.model.bundle`) -> closure: the finished bundle re-renders a sample of its own accepted
frames (:mod:`.closure`; ``statistics.closure`` in ``model.json``, ``closure_frames = 0`` turns it off).
``local.kernel_size = 0`` and ``detail = False`` give the global-only bundle of the backbone (no atlas).

Checkpointing: the resampled matrix (and the table of accepted spots) is written to ``<bundle>.work/``
when resampling ends, the second pass's sums after each of its views, the atlas and the pass's textures
when the pass ends; a rerun with ``resume=True`` whose capture manifest and options are unchanged skips
what is done.
"""
from __future__ import annotations

import hashlib
import json
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .. import __version__
from ..capture.dataset import CaptureDataset
from ..constants import CLOSURE_FRAMES
from ..fsutil import atomic_save_npy, atomic_write_json, load_npy, read_json
from ..model.bundle import Model, write_bundle
from .holefill import FillOptions
from .global_term import GlobalOptions, _paper, _residual, fingerprint
from .local_term import LocalOptions, LocalResult, estimate_local
from .resample import SPOT_FIELDS, ResampleOptions, Resampled, resample_capture

#: the resampled arrays a checkpoint holds (``censored`` is optional)
_CHECKPOINT_ARRAYS = ("F", "weight", "observed", "lit", "row_confidence", "censored")


@dataclass
class ProcessOptions:
    resample: ResampleOptions = field(default_factory=ResampleOptions)
    fill: FillOptions = field(default_factory=FillOptions)
    f_dtype: str = "float32"
    resume: bool = True
    #: turn hat-projected rows into Galerkin nodal values (:mod:`.mass`); only for ``sampling="hat"``
    mass_correction: bool = True
    #: texels per side of the texture atlas (the local term and T_rho live on it)
    atlas_size: int = 512
    #: refuse an atlas whose texture stretch misses the paper's bound (§7, about 2) even after its
    #: charts were split further; by default such an atlas is used and ``stats["atlas"]`` warns
    atlas_strict_stretch: bool = False
    #: the local term (§7); ``local.kernel_size = 0`` turns it off
    local: LocalOptions = field(default_factory=LocalOptions)
    #: the detail texture T_rho (§6.3)
    detail: bool = True
    #: the global term's estimator and resolution (:mod:`.global_term`): the prior-residual F on a transport
    #: mesh by default; ``GlobalOptions(estimator="paper")`` is §6.1-6.2's splat and filter
    global_term: GlobalOptions = field(default_factory=GlobalOptions)
    #: accepted frames the finished model re-renders to check itself (:mod:`.closure`); 0 turns it off
    closure_frames: int = CLOSURE_FRAMES
    #: resample on a Dask cluster (:mod:`.distributed`): the scheduler's address, or ``workers`` > 0 local
    #: worker processes; the model equals a local run's within float rounding
    scheduler: str | None = None
    workers: int = 0

    @property
    def needs_atlas(self) -> bool:
        return int(self.local.kernel_size) > 0 or bool(self.detail)


def _capture_fingerprint(ds: CaptureDataset, resample: ResampleOptions | None = None) -> str:
    """The capture manifest and the resampling options: a checkpoint is reused only for both."""
    h = hashlib.sha256((ds.root / "manifest.json").read_bytes())
    h.update(json.dumps(_jsonable(asdict(resample or ResampleOptions())), sort_keys=True).encode())
    return h.hexdigest()


def _save_checkpoint(work: Path, fp: str, res: Resampled) -> None:
    work.mkdir(parents=True, exist_ok=True)
    for name in _CHECKPOINT_ARRAYS:
        if getattr(res, name) is not None:
            atomic_save_npy(work / f"{name}.npy", getattr(res, name))
    for k, v in (res.spots or {}).items():
        atomic_save_npy(work / f"spots_{k}.npy", np.asarray(v))
    atomic_write_json(work / "checkpoint.json", {"capture": fp, "stage": "resampled", "stats": res.stats})


def _load_checkpoint(work: Path, fp: str) -> Resampled | None:
    meta_p = work / "checkpoint.json"
    if not meta_p.is_file():
        return None
    meta = read_json(meta_p)
    if meta.get("capture") != fp or meta.get("stage") != "resampled":
        return None
    arrs = {n: load_npy(work / f"{n}.npy") for n in _CHECKPOINT_ARRAYS if (work / f"{n}.npy").is_file()}
    if len(arrs) < len(_CHECKPOINT_ARRAYS) - 1:  # only the optional censored mask may be absent
        return None
    spots = None
    if all((work / f"spots_{k}.npy").is_file() for k in SPOT_FIELDS):
        spots = {k: load_npy(work / f"spots_{k}.npy") for k in SPOT_FIELDS}
    return Resampled(stats={**meta.get("stats", {}), "resumed": True}, spots=spots, **arrs)


_LOCAL_TEXTURES = ("kernel_params", "kernel_flags", "correction", "T_rho")


def _local_fingerprint(fp: str, options: "ProcessOptions") -> str:
    """The second pass depends on the capture, the resampling (``fp``), F's processing and its own options."""
    o = {"fill": asdict(options.fill), "mass": options.mass_correction, "atlas_size": options.atlas_size,
         "global": asdict(options.global_term),
         "local": asdict(options.local), "detail": options.detail}
    return hashlib.sha256((fp + json.dumps(_jsonable(o), sort_keys=True)).encode()).hexdigest()


def _save_local(work: Path, lfp: str, atlas, lres: LocalResult) -> None:
    (work / "atlas").mkdir(parents=True, exist_ok=True)
    for k, v in atlas.to_arrays().items():
        atomic_save_npy(work / "atlas" / f"{k}.npy", np.asarray(v))
    for k in _LOCAL_TEXTURES:
        if getattr(lres, k) is not None:
            atomic_save_npy(work / f"local_{k}.npy", getattr(lres, k))
    for k, v in (lres.example or {}).items():
        atomic_save_npy(work / f"local_example_{k}.npy", np.asarray(v))
    atomic_write_json(work / "local.json", {"fingerprint": lfp, "stats": lres.stats})


def _load_local(work: Path, lfp: str):
    """``(atlas, LocalResult)`` of a finished second pass with the same fingerprint, else ``None``."""
    from ..geometry.atlas import Atlas

    meta_p = work / "local.json"
    if not meta_p.is_file() or read_json(meta_p).get("fingerprint") != lfp:
        return None
    atlas = Atlas.from_arrays({p.stem: load_npy(p) for p in (work / "atlas").glob("*.npy")})
    tex = {k: load_npy(work / f"local_{k}.npy") if (work / f"local_{k}.npy").is_file() else None
           for k in _LOCAL_TEXTURES}
    ex = {p.stem[len("local_example_"):]: load_npy(p) for p in work.glob("local_example_*.npy")}
    stats = {**read_json(meta_p).get("stats", {}), "resumed": True}
    return atlas, LocalResult(stats=stats, example=ex or None, **tex)


def process_capture(capture: str | Path, out: str | Path, options: ProcessOptions | None = None,
                    progress: Callable[[str, int, int], None] | None = None, engine=None) -> dict:
    """Turn a capture folder into a model bundle at ``out``; returns statistics (seconds per stage).
    ``engine``: where the resampling was or is done instead of here (:func:`.resample.resample_capture`;
    :class:`~.online.OnlineResampler`); ``options.scheduler`` / ``options.workers``: a Dask cluster."""
    options = options or ProcessOptions()
    if engine is not None or not (options.scheduler or int(options.workers) > 0):
        return _process(capture, out, options, progress, engine)
    from .distributed import connect

    with connect(options.scheduler, int(options.workers)) as cluster:
        stats = _process(capture, out, options, progress, cluster)
        stats["distributed"] = dict(cluster.stats, scheduler=options.scheduler or "local")
    return stats


def _process(capture, out, options: ProcessOptions, progress, engine) -> dict:
    out = Path(out)
    t0 = time.perf_counter()
    ds = CaptureDataset(capture)
    mesh = ds.mesh
    fp = _capture_fingerprint(ds, options.resample)
    work = out.with_name(out.name + ".work")
    stages: dict[str, float] = {}

    options.global_term.check()
    if options.global_term.estimator == "paper":
        res = _load_checkpoint(work, fp) if options.resume else None
        if res is not None and options.needs_atlas and res.spots is None:
            res = None  # a checkpoint without the table of accepted spots: the second pass needs it
        if res is None:
            t = time.perf_counter()
            res = resample_capture(ds, options.resample, engine=engine,
                                   progress=(lambda i, n: progress("resample", i, n)) if progress else None)
            stages["resample"] = time.perf_counter() - t
            _save_checkpoint(work, fp, res)
        gt = _paper(ds, mesh, options.resample, options.fill, options.mass_correction, res, progress, stages, engine)
    else:
        gfp = fingerprint(fp + json.dumps(_jsonable(asdict(options.fill)), sort_keys=True), options.global_term)
        gt = _residual(ds, mesh, options.resample, options.fill, options.global_term, work, gfp, options.resume,
                       progress, stages, engine)
    F = gt.F

    atlas, lres = None, LocalResult(None, None, None, None, {})
    if options.needs_atlas:
        lfp = _local_fingerprint(fp, options)
        got = _load_local(work, lfp) if options.resume else None
        if got is None:
            from ..geometry.atlas import build_atlas

            t = time.perf_counter()
            atlas = build_atlas(mesh, size=int(options.atlas_size),
                                gutter=max(5, int(options.local.kernel_size) // 2 + 1),
                                strict_stretch=bool(options.atlas_strict_stretch))
            stages["atlas"] = time.perf_counter() - t
            t = time.perf_counter()
            lres = estimate_local(ds, atlas, gt.spots, F, options.local,
                                  options.detail and options.local.detail_strength > 0,
                                  progress=(lambda i, n: progress("local", i, n)) if progress else None,
                                  checkpoint=(work / "local_partial.pkl", lfp + _atlas_digest(atlas))
                                  if options.resume else None)
            stages["local_pass"] = time.perf_counter() - t
            _save_local(work, lfp, atlas, lres)
        else:
            atlas, lres = got

    t = time.perf_counter()
    stats = {
        "n_vertices": mesh.n_vertices,
        "observed_fraction": float(np.mean(gt.observed)),
        "lit_fraction": float(np.mean(gt.lit)),
        "resample": gt.stats.get("resample", {}),
        "fill": gt.stats.get("fill", gt.stats.get("residual", {}).get("fill", {})),
        "mass_correction": gt.stats.get("mass_correction", {}),
        "global": {k: v for k, v in gt.stats.items() if k not in ("resample", "fill", "mass_correction")},
    }
    if atlas is not None:
        stats["atlas"] = _atlas_stats(atlas)
        stats["local"] = lres.stats
    diagnostics = dict(gt.diagnostics)
    for k, v in (lres.example or {}).items():
        diagnostics[f"local_example_{k}"] = np.asarray(v)
    meta = {
        "name": out.stem,
        "provenance": {"capture": str(Path(capture).resolve()),
                       "capture_manifest_sha256": hashlib.sha256((ds.root / "manifest.json").read_bytes()).hexdigest(),
                       "disco_version": __version__, "options": _jsonable(asdict(options))},
        "statistics": stats,
    }
    ks = int(options.local.kernel_size) if lres.kernel_params is not None else 0
    model = Model(mesh=mesh, F=F, observed=gt.observed, lit=gt.lit, confidence=gt.confidence,
                  eta=ds.manifest.eta, meta=meta, diagnostics=diagnostics, atlas=atlas, T_rho=lres.T_rho,
                  kernel_params=lres.kernel_params, kernel_flags=lres.kernel_flags, correction=lres.correction,
                  kernel_size=ks)
    write_bundle(out, model, options.f_dtype)
    stages["write"] = time.perf_counter() - t
    if atlas is not None:
        t = time.perf_counter()
        _local_figures(out / "diagnostics", atlas, lres, options.local)
        stages["figures"] = time.perf_counter() - t
    if int(options.closure_frames) > 0 and gt.spots is not None and len(gt.spots["view"]):
        from .closure import ClosureOptions, run_closure

        t = time.perf_counter()
        stats["closure"] = run_closure(out, ds, gt.spots, ClosureOptions(frames=int(options.closure_frames)),
                                       progress=(lambda i, n: progress("closure", i, n)) if progress else None)
        stages["closure"] = time.perf_counter() - t
    stages["total"] = time.perf_counter() - t0
    shutil.rmtree(work, ignore_errors=True)
    return {"stages": stages, **stats}


def _atlas_digest(atlas) -> str:
    """A digest of the atlas's arrays: the second pass's partial sums are per texel of this atlas."""
    h = hashlib.sha256()
    for k, v in sorted(atlas.to_arrays().items()):
        if k.startswith("info_"):  # build statistics (timings), not the atlas
            continue
        h.update(k.encode())
        h.update(np.ascontiguousarray(np.asarray(v)).tobytes())
    return h.hexdigest()


def _atlas_stats(atlas) -> dict:
    """``stats["atlas"]``: size, texels, charts, stretch, and ``stretch_warning`` when the bound was missed."""
    i = atlas.info
    d = {"size": int(atlas.size), "gutter": int(atlas.gutter), "chart_texels": int(atlas.n_chart),
         "texel_mm": float(atlas.texel_mm), "stretch": dict(atlas.stretch), "charts": int(i.get("charts", 0)),
         "used_fraction": float(i.get("used_fraction", 0.0)), "split_faces": int(i.get("split_faces", 0)),
         "stretch_ok": bool(i.get("stretch_ok", 1.0))}
    if i.get("stretch_warning"):
        d["stretch_warning"] = str(i["stretch_warning"])
    return d


def _local_figures(folder: Path, atlas, lres: LocalResult, local: LocalOptions) -> None:
    """Figure 8 (one well-observed spot of this capture, §7.1) and the detail texture (Figure 7 right)."""
    from ..report.figures_detail import detail_figure
    from ..report.figures_local import figure8

    ex = lres.example
    if ex is not None and np.any(ex["valid"]):
        v = np.asarray(ex["valid"], bool)
        figure8(folder / "figure8.png", ex["d_texel"][v], ex["d"][v], ex["values"][v], ex["params"],
                title=f"view {int(ex['view'])}, laser {int(ex['laser'])}: {int(v.sum())} samples",
                xi=(local.xi1_mm, local.xi2_mm))
    if lres.T_rho is not None:
        detail_figure(folder / "T_rho.png", atlas, lres.T_rho)


def _jsonable(obj):
    return json.loads(json.dumps(obj, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))
