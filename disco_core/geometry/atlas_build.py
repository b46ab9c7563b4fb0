"""Chart the mesh and pack the charts with xatlas, in a subprocess (paper §7: "a texture atlas with a
border and with a low guaranteed upper limit for texture stretch (on the order of 2)").

- :func:`texture_stretch` — Sander et al. (2001)'s stretch of a texture map, per face and overall;
- :func:`unwrap` — runs :mod:`.atlas_worker` (xatlas) in a child process and returns the atlas-vertex
  uv, the uv faces and the mesh vertex of every atlas vertex.

Why a subprocess: xatlas is C++ and has been seen to segfault (a 41k-vertex icosphere); a crash, an
abort or a hang of the child becomes a :class:`~disco_core.errors.MeshError` and the caller survives.
Arrays cross as ``.npy`` files in a private temporary folder (no pickles).

Departures from the paper, and why:

- xatlas has no stretch bound of its own. The worker charts with a short ladder of xatlas settings
  and, when none meets ``max_stretch`` (measured, L-infinity), splits the faces over it out of their
  charts into charts of one flat triangle each and packs again (:mod:`.atlas_worker`). On scans
  xatlas leaves a few faces of otherwise good charts far over any bound whatever its options; the
  splitting meets the bound for a few tiny charts. Only where the split charts would take more than
  ``split_budget`` of the atlas does the bound stay missed: then ``unwrap`` returns the best atlas
  found with ``info["stretch_ok"] = False`` (the caller warns; the paper's guarantee is weakened at
  those faces only, whose texels are coarser), or raises with ``strict_stretch``.
- The atlas is square with exactly ``size`` texels per side: the worker searches xatlas's
  ``texels_per_unit`` (a bracketing secant on the packed side) for the largest scale whose single
  packed atlas fits; the texel size in mm is an output, not an input.
- Charts are padded so that two charts' texel centres are at least ``2 * gutter - 1`` texels apart
  (chessboard): a kernel of radius ``gutter - 1`` at a chart's edge never reaches texels that are
  nearer to another chart. xatlas's ``padding = p`` gives a gap of ``2 p + 1``: ``p = gutter - 1``.

Stretch (Sander et al. 2001): for a face with uv->3D Jacobian singular values ``Gamma >= gamma``,
``L2 = sqrt((Gamma^2 + gamma^2) / 2)`` and ``Linf = Gamma``, both normalised by
``sqrt(sum A_uv / sum A_3d)`` so that a map that is an isometry up to one global scale gives 1.
The overall L2 is the 3D-area-weighted RMS of the per-face L2; ``linf_max`` the largest per-face
Gamma, ``linf_p99`` its 3D-area-weighted 99th percentile. ``shrink_max`` is the largest ``1 / gamma``
(oversampling; not part of Sander's metric, reported for completeness).
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..constants import ATLAS_CHART_LADDER, ATLAS_SPLIT_BUDGET, EPS_AREA_MM2
from ..errors import MeshError, ProcessingError
from ..fsutil import load_npy, read_json

#: environment variable that makes the worker fail on purpose (tests): "abort" or "hang"
FAULT_ENV = "DISCO_ATLAS_WORKER_FAULT"
#: the worker's exit status when xatlas cannot be imported
EXIT_NO_XATLAS = 3


def texture_stretch(points, uv, faces) -> tuple[np.ndarray, dict]:
    """Sander et al. (2001) texture stretch of the map ``uv -> points`` over ``faces``.

    ``points (V, 3)`` mm and ``uv (V, 2)`` (any unit) of the same vertices, ``faces (F, 3)`` int.
    Returns ``(per_face (F, 2) float64 [L2, Linf], summary)`` with ``summary`` floats ``l2`` (3D-area
    weighted RMS), ``linf_max``, ``linf_p99`` (3D-area weighted), ``shrink_max`` (largest ``1/gamma``).
    Faces whose uv triangle is degenerate get a stretch of ``1e6`` (counted, never NaN).
    """
    p = np.asarray(points, np.float64)[np.asarray(faces)]
    q = np.asarray(uv, np.float64)[np.asarray(faces)]
    a3 = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    d1, d2 = q[:, 1] - q[:, 0], q[:, 2] - q[:, 0]
    auv2 = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]  # twice the signed uv area
    ok = np.abs(auv2) > 1e-14 * max(float(np.abs(auv2).max(initial=0.0)), 1e-300)
    den = np.where(ok, auv2, 1.0)[:, None]
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    Ss = (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) / den  # dP/du
    St = (e2 * d1[:, 0:1] - e1 * d2[:, 0:1]) / den  # dP/dv
    a, b, c = (Ss * Ss).sum(1), (Ss * St).sum(1), (St * St).sum(1)
    root = np.sqrt((a - c) ** 2 + 4.0 * b * b)
    G = np.sqrt(np.maximum(0.5 * (a + c + root), 0.0))
    g = np.sqrt(np.maximum(0.5 * (a + c - root), 0.0))
    A3, Auv = float(a3.sum()), float(0.5 * np.abs(auv2[ok]).sum())
    norm = np.sqrt(Auv / max(A3, EPS_AREA_MM2))
    l2 = np.where(ok, np.sqrt(0.5 * (a + c)) * norm, 1e6)
    linf = np.where(ok, G * norm, 1e6)
    shrink = np.where(ok & (g > 0), 1.0 / np.maximum(g * norm, 1e-6), 1e6)
    w = a3 / max(A3, EPS_AREA_MM2)
    order = np.argsort(linf)
    cw = np.cumsum(w[order])
    p99 = float(linf[order][min(int(np.searchsorted(cw, 0.99 * cw[-1])), len(order) - 1)]) if len(order) else 1.0
    summary = {"l2": float(np.sqrt(np.sum(w * l2 ** 2))), "linf_max": float(linf.max(initial=1.0)),
               "linf_p99": p99, "shrink_max": float(shrink.max(initial=1.0))}
    return np.column_stack([l2, linf]), summary


@dataclass(frozen=True)
class Unwrap:
    """xatlas's result: ``uv (Va, 2) float32`` in [0, 1] of the square atlas, ``uv_faces (F, 3) int32``
    (rows of ``uv``, the mesh's face order), ``vmap (Va,) int32`` mesh vertex of each atlas vertex;
    ``info``: charts, texels_per_mm, the rung of the chart ladder used, split faces, ``stretch_ok``,
    packed side, tries and seconds."""

    uv: np.ndarray
    uv_faces: np.ndarray
    vmap: np.ndarray
    info: dict


def _signal_name(rc: int) -> str:
    try:
        return signal.Signals(-rc).name
    except ValueError:
        return f"signal {-rc}"


def unwrap(mesh, size: int = 512, gutter: int = 5, max_stretch: float = 2.0, timeout_s: float = 300.0,
           ladder: tuple[dict, ...] = ATLAS_CHART_LADDER, strict_stretch: bool = False,
           split_budget: float = ATLAS_SPLIT_BUDGET) -> Unwrap:
    """Chart and pack ``mesh`` into a ``size`` x ``size`` atlas with xatlas in a child process.

    ``ladder``: the xatlas ``ChartOptions`` tried in turn; ``split_budget``: the fraction of the atlas
    that faces split into charts of their own may take (:mod:`.atlas_worker`). When the bound is
    still not met, the best atlas found is returned with ``info["stretch_ok"] = False`` — or, with
    ``strict_stretch``, :class:`MeshError` is raised. Raises :class:`MeshError` if the worker crashes
    or times out; :class:`ProcessingError` if xatlas is not installed.
    """
    where = f"atlas of {getattr(mesh, 'name', 'mesh')}"
    if int(size) < 16:
        raise MeshError(f"atlas size {size} is too small", where, "use at least 16 texels per side")
    if int(gutter) < 1 or 4 * int(gutter) >= int(size):
        raise MeshError(f"gutter {gutter} does not fit an atlas of {size}", where, "use 1 <= gutter < size / 4")
    if not float(max_stretch) >= 1.0:
        raise MeshError(f"max_stretch {max_stretch} is below 1 (an isometry)", where, "use max_stretch >= 1")
    opts = {"size": int(size), "padding": int(gutter) - 1, "max_stretch": float(max_stretch),
            "ladder": [dict(r) for r in ladder], "split_budget": float(split_budget)}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="disco-atlas-") as tmp:
        d = Path(tmp)
        np.save(d / "positions.npy", np.asarray(mesh.vertices, np.float32), allow_pickle=False)
        np.save(d / "faces.npy", np.asarray(mesh.faces, np.uint32), allow_pickle=False)
        (d / "options.json").write_text(json.dumps(opts))
        cmd = [sys.executable, "-m", "disco_core.geometry.atlas_worker", str(d)]
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        try:
            res = subprocess.run(cmd, capture_output=True, text=True, timeout=float(timeout_s), env=env)
        except subprocess.TimeoutExpired as exc:
            raise MeshError(f"xatlas did not finish within {timeout_s:g} s", where,
                            "raise timeout_s, or simplify/repair the mesh") from exc
        tail = (res.stderr or "").strip().splitlines()[-3:]
        if res.returncode < 0:
            raise MeshError(f"xatlas worker crashed ({_signal_name(res.returncode)})", where,
                            "repair or remesh the mesh (xatlas fails on some inputs)"
                            + (": " + " | ".join(tail) if tail else ""))
        if res.returncode == EXIT_NO_XATLAS:
            raise ProcessingError("the xatlas package is not installed", where, "pip install xatlas")
        if res.returncode != 0:
            msg = " | ".join(tail) or f"exit status {res.returncode}"
            raise MeshError(f"xatlas worker failed: {msg}", where, "repair or remesh the mesh")
        info = read_json(d / "result.json")
        if strict_stretch and not info.get("stretch_ok", False):
            raise MeshError(f"texture stretch {info.get('linf_max', float('inf')):.2f} exceeds max_stretch "
                            f"{max_stretch:g} at {info.get('faces_over', 0)} faces after {len(ladder)} chart "
                            f"settings and splitting {info.get('split_faces', 0)} faces into charts of their own",
                            where, "leave strict_stretch off (disco process without --atlas-strict-stretch) "
                            "to go on with a warning, raise max_stretch or the atlas size, or remesh the surface")
        uv = load_npy(d / "uv.npy").astype(np.float64)
        idx = load_npy(d / "indices.npy").astype(np.int64)
        vmap = load_npy(d / "vmap.npy").astype(np.int64)
    nf = mesh.n_faces
    if idx.shape != (nf, 3) or vmap.shape != (len(uv),) or not np.all(np.isfinite(uv)) \
            or (idx.size and (idx.min() < 0 or idx.max() >= len(uv))) or vmap.max(initial=0) >= mesh.n_vertices:
        raise MeshError(f"xatlas returned {idx.shape} faces for {nf}", where, "repair the mesh")
    if not np.array_equal(vmap[idx], np.asarray(mesh.faces)):
        raise MeshError("xatlas reordered the faces", where, "repair the mesh (duplicate faces?)")
    S = float(size)
    if uv.size and (uv.min() < -1e-3 or uv.max() > S + 1e-3):
        raise MeshError(f"xatlas packed the charts into {info.get('packed_side')} texels, not {size}", where,
                        "repair or remesh the mesh")
    info["seconds_xatlas"] = round(time.perf_counter() - t0, 3)
    uvn = np.clip(uv / S, 0.0, 1.0).astype(np.float32)  # the worker returns texel units
    return Unwrap(uvn, idx.astype(np.int32), vmap.astype(np.int32), info)
