"""The model bundle ``NAME.disco/`` — what processing produces and relighting consumes.

Layout (schema in ``docs/formats.md``)::

    NAME.disco/
      model.json        schema version, units, eta, provenance, statistics, file table
      mesh.ply          the object in mm (turntable frame)
      F.npy             (N, N, 3) float32 or float16, memory-mappable. F[r, k, c] = R_d from vertex k
                        (light in) to vertex r (light out), channel c, mm^-2 (paper §6: the global term)
                        — or F.compact-<token>/ (``--f-dtype compact``): the same F as an H-matrix (:mod:`.compact`),
                        with observed.bits.npy (the mask packed to bits) for observed.npy
      observed.npy      (N, N) bool — entry measured (before hole filling)
      lit.npy           (N,) bool — column k had laser light on its triangle fan
      confidence.npy    (N,) float32 — summed confidence of the measurements per vertex (row)
      diagnostics/columns_before.npy, columns_index.npy — a few columns before filling (Figure 4)

Schema 2 adds the rest of the hierarchical model of §3.1 (all optional: a bundle without them is the
global term alone, exactly as schema 1, which still loads)::

      atlas/*.npy       the texture atlas (:class:`disco_core.geometry.atlas.Atlas` as plain arrays)
      T_rho.npy         (S, S, 3) float32 detail texture of §6.3 (1 = no modulation, gutters filled)
      kernel_params.npy (S, S, 8) float32 the §7 fall-off per texel (layout: :mod:`.kernels`)
      kernel_flags.npy  (S, S) uint8 why each kernel is what it is (:mod:`.kernels` FLAG_*)
      correction.npy    (S, S, 3) float32 the §7.1 multiplicative correction C (measured = m / C)

A bundle is written whole into a staged sibling folder (``.NAME.disco.writing-<token>``, ``model.json``
last) and then put in place in one step (:func:`disco_core.fsutil.commit_folder`: an atomic exchange on
Linux), so a crash at any point leaves the old bundle or the new one, never a mix of the two — e.g. the old
``model.json`` describing a new, differently scaled ``F.npy``.
"""
from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import __version__, schema
from ..dtypes import F16_PEAK
from ..errors import SchemaError
from ..fsutil import (atomic_save_npy, atomic_save_npy_blocks, atomic_write_json, commit_folder, load_npy, read_json,
                      recover_folder, safe_join, staging_folder)
from ..geometry.mesh import Mesh, load_mesh

FORMAT = "disco-model"
SCHEMA_VERSION = 2
#: schema versions this code reads (1: global term only)
READABLE_VERSIONS = (1, 2)
#: the optional texture files of schema 2: name -> (dtype, trailing shape after (S, S))
TEXTURES = {"T_rho": (np.float32, (3,)), "kernel_params": (np.float32, (8,)),
            "kernel_flags": (np.uint8, ()), "correction": (np.float32, (3,))}
F_DTYPES = {"float32": np.float32, "float16": np.float16}
#: how F may be stored: dense (``F.npy``) in one of F_DTYPES, or ``compact`` (an H-matrix in ``F.compact/``,
#: :mod:`.compact`; ``observed`` then packed to bits in ``observed.bits.npy``)
F_STORAGE = (*F_DTYPES, "compact")
#: a compact F goes to a new folder ``F.compact-<token>/`` at each write; the folders of earlier writes are
#: removed only after ``model.json`` names the new one (a kill in between leaves the old bundle whole)
COMPACT_DIR = "F.compact"


@dataclass
class Model:
    """In-memory (or memory-mapped) model. ``F (N, N, 3)``; ``F_scale`` multiplies stored F."""

    mesh: Mesh
    F: np.ndarray
    observed: np.ndarray
    lit: np.ndarray
    confidence: np.ndarray
    eta: float
    F_scale: float = 1.0
    meta: dict = field(default_factory=dict)
    diagnostics: dict = field(default_factory=dict)
    atlas: object | None = None  # disco_core.geometry.atlas.Atlas
    T_rho: np.ndarray | None = None  # (S, S, 3) float32
    kernel_params: np.ndarray | None = None  # (S, S, 8) float32
    kernel_flags: np.ndarray | None = None  # (S, S) uint8
    correction: np.ndarray | None = None  # (S, S, 3) float32
    kernel_size: int = 0  # odd kernel width in texels; 0 = no local term

    @property
    def has_local(self) -> bool:
        """The model carries the local term (atlas, kernels and correction)."""
        return (self.atlas is not None and self.kernel_size > 0 and self.kernel_params is not None
                and self.correction is not None)

    def F_column(self, k: int) -> np.ndarray:
        """(N, 3) float32 column k in mm^-2."""
        return np.asarray(self.F[:, k, :], dtype=np.float32) * np.float32(self.F_scale)


_WRITE_ROWS = 256  # rows of F converted at once (256 x 8k x 3 float64: 50 MB)


def write_bundle(path: str | Path, model: Model, f_dtype: str = "float32") -> Path:
    """Write ``model`` as a bundle folder; returns the path. ``f_dtype``: ``float32``, ``float16`` or
    ``compact``.

    float16 storage rescales F so its peak maps to a quarter of the half range (the scale is in
    ``model.json``) and flushes values under the half subnormal limit to zero — the loss is the price
    of half the size, measured in ``disco bench``. ``compact`` stores the H-matrix of
    :func:`~.compact.compress_F` (``model.F`` itself when it is one already), 1/26-1/30 of float32 at
    ~0.05 % relative error in F Phi on the tuning scenes (docs/benchmarks.md).
    """
    from .compact import CompactF, compress_F, save_compact

    final = Path(path)
    if f_dtype not in F_STORAGE:
        raise SchemaError(f"unknown F storage {f_dtype!r}", str(final), f"use one of {list(F_STORAGE)}")
    if final.exists() and not final.is_dir():
        raise SchemaError("a file is in the way of the bundle folder", str(final), "remove it or choose another name")
    path = staging_folder(final)  # everything is written here, then put at `final` in one step
    (path / "diagnostics").mkdir(exist_ok=True)
    model.mesh.trimesh.export(path / "mesh.ply")
    F = model.F  # (N, N, 3), any float dtype, maybe a memory map: converted a block of rows at a time
    N = int(np.shape(F)[0])
    rows = [slice(r0, min(N, r0 + _WRITE_ROWS)) for r0 in range(0, N, _WRITE_ROWS)]
    scale = 1.0
    compact = f_dtype == "compact"
    if compact:
        C = F if isinstance(F, CompactF) else compress_F(F, model.F_scale, model.mesh.vertices)
    elif isinstance(F, CompactF):
        raise SchemaError("the model's F is compact", str(final), "write it with f_dtype='compact'")
    if f_dtype == "float16":
        peak = max([float(np.max(np.asarray(F[r], np.float64), initial=0.0)) for r in rows] or [0.0]) * model.F_scale
        scale = peak / F16_PEAK if peak > 0 else 1.0
    obs = np.asarray(model.observed, bool)
    if compact:  # 1 bit per entry: the mask would otherwise outweigh the compact F
        atomic_save_npy(path / "observed.bits.npy", np.packbits(obs.reshape(-1)))
    else:
        atomic_save_npy(path / "observed.npy", obs)
    atomic_save_npy(path / "lit.npy", np.asarray(model.lit, bool))
    atomic_save_npy(path / "confidence.npy", np.asarray(model.confidence, np.float32))
    for k, v in model.diagnostics.items():
        atomic_save_npy(path / "diagnostics" / f"{k}.npy", np.asarray(v))
    local = _write_local(path, model)
    if compact:
        import secrets

        fsec = save_compact(path / f"{COMPACT_DIR}-{secrets.token_hex(4)}", C)
        fsec.update({"dtype": "compact", "scale": 1.0, "shape": [N, N, 3]})
    else:
        atomic_save_npy_blocks(path / "F.npy", np.shape(F), F_DTYPES[f_dtype],
                               ((r, (np.asarray(F[r], np.float64) * (model.F_scale / scale)).astype(F_DTYPES[f_dtype]))
                                for r in rows))
        fsec = {"file": "F.npy", "dtype": f_dtype, "scale": scale, "shape": list(np.shape(model.F))}
    fsec["layout"] = "F[r, k, c]: vertex k (in) -> vertex r (out), channel RGB, mm^-2"
    meta = dict(model.meta)
    meta.update({
        "format": FORMAT, "schema_version": SCHEMA_VERSION, "units": "mm", "eta": model.eta,
        "n_vertices": model.mesh.n_vertices,
        "F": fsec,
        "files": {"mesh": "mesh.ply", ("observed_bits" if compact else "observed"):
                  ("observed.bits.npy" if compact else "observed.npy"), "lit": "lit.npy",
                  "confidence": "confidence.npy",
                  "diagnostics": sorted(f"diagnostics/{k}.npy" for k in model.diagnostics)},
        "local": local,
        "disco_version": __version__,
        "created": meta.get("created", _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")),
    })
    atomic_write_json(path / "model.json", meta)
    commit_folder(path, final)
    return final


def load_bundle(path: str | Path, mmap: bool = True, check_values: bool = True) -> Model:
    """Load and validate a bundle; ``F`` is memory-mapped read-only unless ``mmap=False``.

    ``model.json``'s fields are type- and range-checked (``eta`` in [1, 3], ``F.scale`` finite and > 0,
    the stored dtype the one it names); with ``check_values`` every entry of a dense F is checked finite and
    >= 0 (one pass in blocks of rows: ~0.1-0.3 s per GB) and the textures finite."""
    path = Path(path)
    where = str(path / "model.json")
    if not (path / "model.json").is_file():
        recover_folder(path)  # a crash between the two renames of a write without an atomic exchange
    meta = read_json(path / "model.json")
    if meta.get("format") != FORMAT:
        raise SchemaError(f"format is {meta.get('format')!r}, expected {FORMAT!r}", where)
    if meta.get("schema_version") not in READABLE_VERSIONS:
        raise SchemaError(f"unknown schema_version {meta.get('schema_version')!r} (this disco reads "
                          f"{SCHEMA_VERSION})", where, "upgrade disco or re-run `disco process`")
    files = schema.table(meta, "files", where)
    fmeta = schema.table(meta, "F", where)
    eta = schema.number(meta, "eta", where, 1.0, 3.0)
    scale = schema.number(fmeta, "scale", f"{where} [F]", 0.0, float(np.finfo(np.float64).max), default=1.0,
                          open_lo=True)
    for key in ("mesh", "lit", "confidence"):
        schema.text(files, key, f"{where} [files]")
    mesh = load_mesh(safe_join(path, files["mesh"], where), unit="mm")
    n = mesh.n_vertices
    if isinstance(fmeta, dict) and fmeta.get("dtype") == "compact":
        from .compact import load_compact

        F = load_compact(path, fmeta, n, where)
        bits = load_npy(safe_join(path, schema.text(files, "observed_bits", f"{where} [files]"), where))
        if bits.dtype != np.uint8 or bits.shape != ((n * n + 7) // 8,):
            raise SchemaError(f"{files['observed_bits']} has {bits.shape} {bits.dtype}, expected "
                              f"({(n * n + 7) // 8},) uint8", where)
        observed = np.unpackbits(bits, count=n * n).astype(bool).reshape(n, n)
    else:
        F = load_npy(safe_join(path, schema.text(fmeta, "file", f"{where} [F]"), where), mmap=mmap)
        if F.shape != (n, n, 3):
            raise SchemaError(f"F has shape {F.shape}, expected ({n}, {n}, 3) for a mesh of {n} vertices", where)
        if F.dtype not in (np.float32, np.float16):
            raise SchemaError(f"F has dtype {F.dtype}, expected float32 or float16", where)
        if fmeta.get("dtype", "float32") != F.dtype.name:  # the scale means something else for the other dtype
            raise SchemaError(f"F.npy holds {F.dtype.name} but model.json says F.dtype = {fmeta.get('dtype')!r}",
                              where, "the bundle is from two different writes: re-run `disco process`")
        if check_values:
            _check_F_values(F, str(path / fmeta["file"]))
        observed = load_npy(safe_join(path, schema.text(files, "observed", f"{where} [files]"), where))
    lit = load_npy(safe_join(path, files["lit"], where))
    conf = load_npy(safe_join(path, files["confidence"], where))
    if observed.shape != (n, n) or lit.shape != (n,) or conf.shape != (n,):
        raise SchemaError("mask shapes do not match the mesh", where)
    if observed.dtype != bool or lit.dtype != bool:
        raise SchemaError(f"observed / lit are {observed.dtype} / {lit.dtype}, expected bool", where)
    if conf.dtype.kind != "f" or not np.all(np.isfinite(conf)) or np.any(conf < 0):
        raise SchemaError("confidence.npy must hold finite numbers >= 0", where, "re-run `disco process`")
    diags = {}
    dlist = files.get("diagnostics", [])
    if not isinstance(dlist, list) or not all(isinstance(x, str) for x in dlist):
        raise SchemaError(f"files.diagnostics is {dlist!r}, expected a list of file names", where)
    for rel in dlist:
        p = safe_join(path, rel, where)
        if p.is_file():
            diags[p.stem] = load_npy(p)
    model = Model(mesh, F, observed, lit, conf, eta, scale, meta, diags)
    _read_local(path, meta.get("local"), model, where)
    return model


#: the largest local kernel a bundle may name (texels per side; the paper's is 7)
MAX_KERNEL_SIZE = 31


def _check_F_values(F: np.ndarray, where: str) -> None:
    """Every entry finite and >= 0, a block of rows at a time (F may be a memory map larger than memory)."""
    N = int(F.shape[0])
    step = max(1, (64 << 20) // max(1, F[0].nbytes))
    for r0 in range(0, N, step):
        blk = np.asarray(F[r0:r0 + step])
        if not np.isfinite(blk).all():
            r = r0 + int(np.flatnonzero(~np.isfinite(blk).all(axis=(1, 2)))[0])
            raise SchemaError(f"F holds NaN or Inf (row {r})", where, "re-run `disco process`")
        if blk.min(initial=0) < 0:
            r = r0 + int(np.flatnonzero((blk < 0).any(axis=(1, 2)))[0])
            raise SchemaError(f"F holds negative entries (row {r})", where, "re-run `disco process`")


def _write_local(path: Path, model: Model) -> dict | None:
    """Write the schema-2 atlas and textures; returns the ``local`` section of ``model.json``."""
    if model.atlas is None:
        return None
    arrays = model.atlas.to_arrays()
    (path / "atlas").mkdir(exist_ok=True)
    for k, v in arrays.items():
        atomic_save_npy(path / "atlas" / f"{k}.npy", np.asarray(v))
    S = int(model.atlas.size)
    files = {}
    for name, (dtype, tail) in TEXTURES.items():
        v = getattr(model, name)
        if v is None:
            continue
        v = np.asarray(v)
        if v.shape != (S, S) + tail:
            raise SchemaError(f"{name} has shape {v.shape}, expected {(S, S) + tail}", str(path),
                              "textures must match the atlas size")
        if v.dtype.kind == "f" and not np.all(np.isfinite(v)):
            raise SchemaError(f"{name} holds NaN or Inf", str(path), "mask invalid texels before writing")
        atomic_save_npy(path / f"{name}.npy", v.astype(dtype))
        files[name] = f"{name}.npy"
    return {"atlas_size": S, "atlas_files": sorted(f"atlas/{k}.npy" for k in arrays),
            "kernel_size": int(model.kernel_size), "files": files,
            "kernel_layout": "[alpha1, alpha2, c1_RGB, c2_RGB], m(d) = c1 e^(alpha1 d) + c2 e^(alpha2 d), mm",
            "correction": "measured = m(d) / C"}


def _read_local(path: Path, local: dict | None, model: Model, where: str) -> None:
    """Fill the schema-2 fields of ``model`` from the ``local`` section (nothing for schema 1)."""
    if not local:
        return
    from ..geometry.atlas import Atlas

    try:
        S = int(local["atlas_size"])
        arrays = {Path(rel).stem: load_npy(safe_join(path, rel, where)) for rel in local["atlas_files"]}
        files = local.get("files", {})
        ksize = int(local.get("kernel_size", 0))
    except (KeyError, TypeError, ValueError) as exc:
        raise SchemaError(f"bad 'local' section: {exc}", where, "re-run `disco process`") from exc
    model.atlas = Atlas.from_arrays(arrays)
    if int(model.atlas.size) != S:
        raise SchemaError(f"atlas size {model.atlas.size} but model.json says {S}", where)
    for name, (dtype, tail) in TEXTURES.items():
        if name not in files:
            continue
        v = load_npy(safe_join(path, files[name], where))
        if v.shape != (S, S) + tail or v.dtype != dtype:
            raise SchemaError(f"{name} has shape {v.shape} / {v.dtype}, expected {(S, S) + tail} / "
                              f"{np.dtype(dtype)}", where, "re-run `disco process`")
        if not np.all(np.isfinite(v)):
            raise SchemaError(f"{files[name]} holds NaN or Inf", where, "re-run `disco process`")
        setattr(model, name, v)
    if isinstance(local.get("kernel_size", 0), bool) or not (0 <= ksize <= MAX_KERNEL_SIZE) or (ksize and ksize % 2 == 0):
        raise SchemaError(f"kernel_size {local.get('kernel_size')!r} must be 0 or odd, at most {MAX_KERNEL_SIZE}", where)
    model.kernel_size = ksize
