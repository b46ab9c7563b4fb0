"""The processing driver: capture dataset -> model bundle (global term), DESIGN.md "The pipeline".

Stages (each a plain function of its own module; this file only strings them together):
§5 per-view precompute and §6.1 resampling (:mod:`.resample`) -> §6.2 hole filling
(:mod:`.holefill`) -> for hat-sampled rows, nodal values through the consistent mass matrix
(:mod:`.mass`) -> the bundle (:mod:`disco_core.model.bundle`).

Checkpointing: the resampled matrix is written to ``<bundle>.work/`` when resampling ends; a rerun
with ``resume=True`` whose capture manifest is unchanged skips straight to hole filling.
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
from ..fsutil import atomic_save_npy, atomic_write_json, load_npy, read_json
from ..model.bundle import Model, write_bundle
from .holefill import FillOptions, fill_holes
from .mass import delump_rows
from .resample import ResampleOptions, Resampled, resample_capture

#: how many columns of F before filling are kept in the bundle for the paper's Figure 4
N_DIAGNOSTIC_COLUMNS = 8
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


def _capture_fingerprint(ds: CaptureDataset, resample: ResampleOptions | None = None) -> str:
    """The capture manifest and the resampling options: a checkpoint is reused only for both."""
    h = hashlib.sha256((ds.root / "manifest.json").read_bytes())
    h.update(json.dumps(_jsonable(asdict(resample or ResampleOptions())), sort_keys=True).encode())
    return h.hexdigest()


def _diagnostic_columns(res: Resampled) -> np.ndarray:
    """Lit columns whose diagonal was measured, spread over the share of missing rows, the one
    closest to half missing first (the paper's Figure 4 shows such a column)."""
    n = len(res.lit)
    cand = np.flatnonzero(res.lit & res.observed[np.arange(n), np.arange(n)])
    if cand.size == 0:
        cand = np.flatnonzero(res.lit)
    if cand.size == 0:
        return np.zeros(0, np.int64)
    missing = (~res.observed[:, cand]).mean(axis=0)
    order = cand[np.argsort(missing, kind="stable")]
    pick = np.unique(np.linspace(0, len(order) - 1, min(N_DIAGNOSTIC_COLUMNS, len(order))).astype(int))
    cols = order[pick]
    half = np.argmin(np.abs((~res.observed[:, cols]).mean(axis=0) - 0.5))
    return np.r_[cols[half], np.delete(cols, half)]


def _save_checkpoint(work: Path, fp: str, res: Resampled) -> None:
    work.mkdir(parents=True, exist_ok=True)
    for name in _CHECKPOINT_ARRAYS:
        if getattr(res, name) is not None:
            atomic_save_npy(work / f"{name}.npy", getattr(res, name))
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
    return Resampled(stats={**meta.get("stats", {}), "resumed": True}, **arrs)


def process_capture(capture: str | Path, out: str | Path, options: ProcessOptions | None = None,
                    progress: Callable[[str, int, int], None] | None = None) -> dict:
    """Turn a capture folder into a model bundle at ``out``; returns statistics (seconds per stage)."""
    options = options or ProcessOptions()
    out = Path(out)
    t0 = time.perf_counter()
    ds = CaptureDataset(capture)
    mesh = ds.mesh
    fp = _capture_fingerprint(ds, options.resample)
    work = out.with_name(out.name + ".work")
    stages: dict[str, float] = {}

    res = _load_checkpoint(work, fp) if options.resume else None
    if res is None:
        t = time.perf_counter()
        res = resample_capture(ds, options.resample,
                               progress=(lambda i, n: progress("resample", i, n)) if progress else None)
        stages["resample"] = time.perf_counter() - t
        _save_checkpoint(work, fp, res)

    cols = _diagnostic_columns(res)
    columns_before = np.asarray(res.F[:, cols, :], np.float32)
    observed_before = np.asarray(res.observed[:, cols], bool)

    t = time.perf_counter()
    filled = fill_holes(res.F, res.observed, res.lit, mesh, weight=res.weight, options=options.fill,
                        progress=(lambda i, n: progress("fill", i, n)) if progress else None)
    stages["hole_fill"] = time.perf_counter() - t
    F = filled.F
    mass_stats = {}
    if options.mass_correction and options.resample.sampling == "hat":
        t = time.perf_counter()
        F, mass_stats = delump_rows(F, mesh)
        stages["mass_correction"] = time.perf_counter() - t

    t = time.perf_counter()
    stats = {
        "n_vertices": mesh.n_vertices,
        "observed_fraction": float(np.mean(res.observed)),
        "lit_fraction": float(np.mean(res.lit)),
        "resample": res.stats,
        "fill": filled.stats,
        "mass_correction": mass_stats,
    }
    meta = {
        "name": out.stem,
        "provenance": {"capture": str(Path(capture).resolve()),
                       "capture_manifest_sha256": hashlib.sha256((ds.root / "manifest.json").read_bytes()).hexdigest(),
                       "disco_version": __version__, "options": _jsonable(asdict(options))},
        "statistics": stats,
    }
    model = Model(mesh=mesh, F=F, observed=res.observed, lit=res.lit, confidence=res.row_confidence,
                  eta=ds.manifest.eta, meta=meta,
                  diagnostics={"columns_before": columns_before, "columns_observed": observed_before,
                               "columns_index": cols.astype(np.int64)})
    write_bundle(out, model, options.f_dtype)
    stages["write"] = time.perf_counter() - t
    stages["total"] = time.perf_counter() - t0
    shutil.rmtree(work, ignore_errors=True)
    return {"stages": stages, **stats}


def _jsonable(obj):
    return json.loads(json.dumps(obj, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))
