"""Child process that runs xatlas for :func:`disco_core.geometry.atlas_build.unwrap` (paper §7's atlas).

Usage: ``python -m disco_core.geometry.atlas_worker FOLDER``. Reads ``positions.npy (V, 3) float32``,
``faces.npy (F, 3) uint32`` and ``options.json`` (size, padding, max_stretch, ladder, split_budget) from
FOLDER; writes ``uv.npy (Va, 2) float32`` in texel units of the square atlas, ``indices.npy (F, 3)
uint32``, ``vmap.npy (Va,) uint32`` and ``result.json``. Exit status 0 also when the stretch bound is
not met (``result.json`` says so, with the best atlas found); anything else is a failure the parent
reports.

For tests only: the environment variable ``DISCO_ATLAS_WORKER_FAULT=abort`` makes the worker call
``os.abort()`` (as a segfaulting xatlas would die), ``=hang`` makes it sleep past any timeout,
``=no_xatlas`` behaves as if xatlas were not installed.

The retry ladder (each step only when the one before missed the L-infinity bound ``max_stretch``):

1. **charting**: ``xatlas.Atlas.generate`` with each rung of ``ladder`` (xatlas ``ChartOptions``; the
   default ladder ``ATLAS_CHART_LADDER`` is xatlas's defaults, then ``max_cost = 1``), measured
   after Sander et al. (2001). The first rung that meets the bound is packed (step 3) and done;
2. **splitting** (when no rung does): of the rung with the fewest faces over the bound, those faces
   leave their chart and become charts of one triangle each, laid out isometrically at the atlas's
   texel scale (a flat triangle's stretch is 1). The charts are packed again with
   ``add_uv_mesh`` (xatlas packs given uv islands without charting again, ~50x faster than
   ``generate``); faces still over the bound after packing (the normalisation moved, or xatlas
   snapped a tiny chart to whole texels) are split too, or, if already alone, laid out larger
   (oversampled). At most ``ATLAS_SPLIT_ROUNDS`` rounds, and only while the split charts' padded
   footprint stays within ``split_budget`` of the atlas; what is left over the bound is reported;
3. **packing**: the largest ``texels_per_unit`` whose single atlas fits ``size`` x ``size``, found by
   a bracketing secant on the packed side (the side grows about linearly with the scale).
   Measured again after packing (packing can snap tiny charts); a miss goes to step 2.

Why the splitting and not more xatlas options: on a scanned horse and the shipped thin-limbed figure
no ``ChartOptions`` setting tried (max_cost 2 ... 0.125, max_iterations 2 and 4, fix_winding, the
normal deviation, roundness, straightness and seam weights, max_chart_area A/16 ... A/64,
max_boundary_length sqrt(A)/2, /4, with up to 917 charts) met a bound of 2: every one leaves faces
at L-infinity 2.2-19 inside otherwise good charts, most settings 2-22 of 16k (docs/atlas.md).
Splitting exactly those faces out fixes them at the cost of a few tiny charts.

Meshes whose smallest triangle is under ``ATLAS_MIN_FACE_AREA`` (a file in metres) are scaled up
for xatlas, which drops faces under FLT_EPSILON of area as degenerate; stretch is scale-free.
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from ..constants import ATLAS_MIN_FACE_AREA, ATLAS_SPLIT_MAX_GROW, ATLAS_SPLIT_ROUNDS, ATLAS_STRETCH_MARGIN
from .atlas_build import EXIT_NO_XATLAS, FAULT_ENV, texture_stretch
from .atlas_raster import isometric_frame

#: the packed side may fall short of the atlas side by this fraction before the search stops (xatlas's
#: random packing makes the side jitter by a few per cent from one scale to the next)
FIT_TOL = 0.03
MAX_PACK_TRIES = 8
#: packing given charts again (``add_uv_mesh``) is cheap: a tighter fit, more tries
REPACK_FIT_TOL, REPACK_TRIES = 0.01, 12
#: the ChartOptions a ladder rung may set
CHART_OPTIONS = ("max_cost", "max_iterations", "normal_deviation_weight", "roundness_weight",
                 "straightness_weight", "normal_seam_weight", "texture_seam_weight", "max_chart_area",
                 "max_boundary_length", "fix_winding")


def _pack_options(xatlas, tpu: float, padding: int):
    po = xatlas.PackOptions()
    po.resolution = 0  # one atlas, its size set by texels_per_unit
    po.texels_per_unit = float(tpu)
    po.padding = int(padding)
    po.bilinear = False  # the padding already covers bilinear taps; see atlas_build's docstring
    po.bruteForce = False
    return po


def _result(at) -> dict:
    vm, idx, uv = at[0]
    side = max(int(at.width), int(at.height))
    uvp = np.asarray(uv, np.float64) * np.array([at.width, at.height], np.float64)
    return {"vmap": np.asarray(vm, np.int64), "idx": np.asarray(idx, np.int64), "uv": uvp, "side": side,
            "charts": int(at.chart_count)}


def _generate(xatlas, pos, faces, tpu: float, padding: int, rung: dict) -> dict:
    """Chart and pack with xatlas's ``ChartOptions`` set from ``rung``; uv in texel units."""
    at = xatlas.Atlas()
    at.add_mesh(pos, faces)
    co = xatlas.ChartOptions()
    for k, v in rung.items():
        setattr(co, k, type(getattr(co, k))(v))
    at.generate(co, _pack_options(xatlas, tpu, padding))
    return {**_result(at), "tpu": float(tpu)}


def _pack_uv(xatlas, uv, idx, tpu: float, padding: int) -> dict:
    """Pack given uv islands (``uv (Va, 2)`` at 1 texel per unit times ``tpu``, ``idx (F, 3)``) without
    charting; ``vmap`` of the result indexes the rows of ``uv``."""
    at = xatlas.Atlas()
    at.add_uv_mesh(np.ascontiguousarray(uv, np.float32), np.ascontiguousarray(idx, np.uint32))
    at.generate(xatlas.ChartOptions(), _pack_options(xatlas, tpu, padding))
    return {**_result(at), "tpu": float(tpu)}


def _fit_scale(pack, t: float, S: int, tol: float = FIT_TOL, tries: int = MAX_PACK_TRIES) -> tuple[dict, int]:
    """``(result, packs)``: the largest scale ``t`` whose ``pack(t)`` fits ``S`` (bracketing secant;
    stops when the side is within ``tol`` of ``S`` or after ``tries`` packs)."""
    lo = hi = best = None
    packs = 0
    for _ in range(tries):
        packs += 1
        r = pack(t)
        if r["side"] <= S:
            lo = (t, r["side"])
            if best is None or t > best["tpu"]:
                best = r
        else:
            hi = (t, r["side"])
        if lo is not None and lo[1] >= S * (1.0 - tol):
            break
        if lo is not None and hi is not None:
            if hi[0] / lo[0] < 1.002:
                break
            tn = lo[0] + (S - lo[1]) * (hi[0] - lo[0]) / max(hi[1] - lo[1], 1)
            span = hi[0] - lo[0]
            t = float(np.clip(tn, lo[0] + 0.1 * span, hi[0] - 0.1 * span))
        elif lo is not None:
            t = lo[0] * S / max(lo[1], 1)
        else:
            t = hi[0] * 0.97 * S / hi[1]
    if best is None:
        raise RuntimeError(f"no texel scale packs the charts into {S} x {S}")
    return best, packs


def _measure(p64, r) -> tuple[np.ndarray, dict]:
    """Sander stretch ``(per_face (F, 2), summary)`` of a result (uv in texel units)."""
    return texture_stretch(p64[r["vmap"]], r["uv"], r["idx"])


def _split_mesh(p64, faces, base, split: np.ndarray, grow: np.ndarray, t: float):
    """The uv mesh of ``base`` (uv in texel units at scale ``t``) with faces ``split`` as charts of their
    own: isometric, ``grow`` times the texel scale, each moved clear of every other chart (xatlas
    welds uv vertices at the same position: overlapping triangles would become one island).
    Returns ``(uv, idx, vmap)``; ``vmap`` maps each uv vertex to its mesh vertex."""
    n = len(split)
    P = isometric_frame(p64, faces, split) * (t * grow)[:, None, None]  # (n, 3, 2) texel units
    P -= P.min(1, keepdims=True)
    step = float(P[..., 0].max(initial=0.0)) + 2.0
    off = base["uv"].max(0) + 2.0 + np.arange(n)[:, None] * np.r_[step, 0.0]
    uv = np.vstack([base["uv"], (P + off[:, None, :]).reshape(-1, 2)])
    idx = base["idx"].copy()
    idx[split] = len(base["uv"]) + np.arange(3 * n).reshape(n, 3)
    vmap = np.r_[base["vmap"], faces[split].ravel()]
    return uv, idx, vmap


def _footprints(p64, faces, split, grow, t: float, padding: int) -> np.ndarray:
    """``(n,)`` texels each split chart takes in the packed atlas at scale ``t``, padding included
    (bounding boxes; xatlas may rotate, so this is an estimate)."""
    P = isometric_frame(p64, faces, split) * (t * grow)[:, None, None]
    return np.prod(P.max(1) - P.min(1) + 2 * padding + 1, axis=1)


def _repair(xatlas, p64, faces, base, per, t_ref: float, S: int, pad: int, bound: float, budget: float):
    """Step 2 of the module docstring: ``(result, per_face, summary, stats)``. ``base`` holds uv in
    texel units at the xatlas scale ``t_ref``, ``per`` its per-face stretch."""
    split, grow = np.zeros(0, np.int64), np.zeros(0)
    r, packs, rounds = dict(base, tpu=t_ref), 0, 0
    st = _measure(p64, r)[1]
    while rounds < ATLAS_SPLIT_ROUNDS:
        over = np.flatnonzero(per[:, 1] > bound)
        if not len(over):
            break
        g = np.ones(len(faces))
        g[split] = grow
        is_split = np.zeros(len(faces), bool)
        is_split[split] = True
        alone = over[is_split[over]]  # already a chart of its own: lay it out larger
        g_new = np.minimum(g[alone] * per[alone, 1] / bound * 1.05, ATLAS_SPLIT_MAX_GROW)
        grown = alone[g_new > g[alone]]
        g[alone] = g_new
        new = over[~is_split[over]]
        new = new[np.argsort(-per[new, 1], kind="stable")]  # worst first, while the budget lasts
        room = budget * S * S - float(_footprints(p64, faces, split, g[split], r["tpu"], pad).sum())
        cost = np.cumsum(_footprints(p64, faces, new, g[new], r["tpu"], pad))
        take = new[: int(np.searchsorted(cost, room, side="right"))]
        if rounds and not len(take) and not len(grown):
            break  # nothing left to change within the budget (the first round packs to size anyway)
        split = np.union1d(split, take)
        grow = g[split]
        uv, idx, vmap = _split_mesh(p64, faces, base, split, grow, t_ref)
        s0 = r["tpu"] / t_ref * S / max(r["side"], 1)
        got, k = _fit_scale(lambda s: _pack_uv(xatlas, uv, idx, s, pad), s0, S, REPACK_FIT_TOL, REPACK_TRIES)
        packs, rounds = packs + k, rounds + 1
        r = {**got, "vmap": vmap[got["vmap"]], "tpu": got["tpu"] * t_ref}
        per, st = _measure(p64, r)
    used = float(_footprints(p64, faces, split, grow, r["tpu"], pad).sum()) / (S * S)
    return r, per, st, {"split_faces": int(len(split)), "split_rounds": rounds, "pack_tries": packs,
                        "split_footprint": used}


def _ladder(xatlas, pos, faces, p64, t, pad, ladder, bound):
    """Step 1: ``(index of the rung meeting the bound or None, results, tries)``."""
    tries, results = [], []
    for i, rung in enumerate(ladder):
        r = _generate(xatlas, pos, faces, t, pad, rung)
        per, st = _measure(p64, r)
        n_over = int(np.count_nonzero(per[:, 1] > bound))
        tries.append({"rung": i, **rung, "charts": r["charts"], "faces_over": n_over, **st})
        results.append(r)
        if n_over == 0:
            return i, results, tries
    return None, results, tries


def _xatlas():
    fault = os.environ.get(FAULT_ENV, "")
    if fault == "abort":
        os.abort()
    if fault == "hang":
        time.sleep(3600)
    if fault == "no_xatlas":
        raise ImportError("simulated")
    import xatlas

    return xatlas


def main(argv: list[str]) -> int:
    try:
        xatlas = _xatlas()
    except ImportError:
        print("the xatlas package is not installed", file=sys.stderr)
        return EXIT_NO_XATLAS
    d = Path(argv[1])
    pos = np.ascontiguousarray(np.load(d / "positions.npy", allow_pickle=False), np.float32)
    faces = np.ascontiguousarray(np.load(d / "faces.npy", allow_pickle=False), np.uint32)
    opt = json.loads((d / "options.json").read_text())
    S, pad, bound = int(opt["size"]), int(opt["padding"]), float(opt["max_stretch"])
    ladder = [{k: v for k, v in rung.items() if k in CHART_OPTIONS} for rung in opt["ladder"]]
    target = bound * (1.0 - ATLAS_STRETCH_MARGIN)  # float32 uv in the parent must not tip a face over
    f64 = faces.astype(np.int64)
    p64 = pos.astype(np.float64)
    tri = p64[f64]
    a3 = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    unit = max(1.0, float(np.sqrt(ATLAS_MIN_FACE_AREA / max(float(a3.min(initial=1.0)), 1e-300))))
    if unit > 1.0:
        p64 = p64 * unit
        pos = p64.astype(np.float32)
    t_probe = np.sqrt(0.4 * S * S / max(float(a3.sum()) * unit * unit, 1e-12))
    clock = time.perf_counter()
    chosen, results, tries = _ladder(xatlas, pos, faces, p64, t_probe, pad, ladder, target)
    info = {"chart_tries": len(tries), "tries": tries, "split_faces": 0, "split_rounds": 0,
            "seconds_charting": time.perf_counter() - clock}
    clock = time.perf_counter()
    if chosen is not None:
        r, packs = _fit_scale(lambda t: _generate(xatlas, pos, faces, t, pad, ladder[chosen]),
                              t_probe * S / max(results[chosen]["side"], 1), S)
        info["pack_tries"] = packs
        per, st = _measure(p64, r)
        base, t_ref = (r, r["tpu"]) if np.any(per[:, 1] > target) else (None, 0.0)  # packing snaps tiny charts
    else:
        chosen = min(range(len(tries)), key=lambda i: (tries[i]["faces_over"], tries[i]["linf_max"]))
        base, t_ref, info["pack_tries"] = results[chosen], t_probe, 0
        per = _measure(p64, base)[0]
    info["seconds_packing"] = time.perf_counter() - clock
    if base is not None:
        clock = time.perf_counter()
        r, per, st, rep = _repair(xatlas, p64, f64, base, per, t_ref, S, pad, target, float(opt["split_budget"]))
        info["pack_tries"] += rep.pop("pack_tries")
        info.update(rep, seconds_splitting=time.perf_counter() - clock)
    ok = not np.any(per[:, 1] > bound)
    np.save(d / "uv.npy", r["uv"].astype(np.float32), allow_pickle=False)
    np.save(d / "indices.npy", r["idx"].astype(np.uint32), allow_pickle=False)
    np.save(d / "vmap.npy", r["vmap"].astype(np.uint32), allow_pickle=False)
    info.update({"stretch_ok": bool(ok), **st, "charts": r["charts"], "rung": chosen,
                 "max_cost": float(ladder[chosen].get("max_cost", 2.0)), "texels_per_mm": r["tpu"] * unit,
                 "packed_side": r["side"], "unit_scale": unit,
                 "faces_over": int(np.count_nonzero(per[:, 1] > bound))})
    (d / "result.json").write_text(json.dumps(info))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
