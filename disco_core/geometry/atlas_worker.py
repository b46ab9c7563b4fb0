"""Child process that runs xatlas for :func:`disco_core.geometry.atlas_build.unwrap` (paper §7's atlas).

Usage: ``python -m disco_core.geometry.atlas_worker FOLDER``. Reads ``positions.npy (V, 3) float32``,
``faces.npy (F, 3) uint32`` and ``options.json`` (size, padding, max_stretch, max_costs) from FOLDER;
writes ``uv.npy (Va, 2) float32`` in texel units of the square atlas, ``indices.npy (F, 3) uint32``,
``vmap.npy (Va,) uint32`` and ``result.json``. Exit status 0 also when the stretch bound cannot be met
(``result.json`` says so); anything else is a failure the parent reports.

For tests only: the environment variable ``DISCO_ATLAS_WORKER_FAULT=abort`` makes the worker call
``os.abort()`` (as a segfaulting xatlas would die), ``=hang`` makes it sleep past any timeout,
``=no_xatlas`` behaves as if xatlas were not installed.

Two steps, each a few ``xatlas.Atlas.generate`` calls (charting is repeated by every call; the
binding exposes no separate packing):

1. charting: xatlas's default ``max_cost`` first, then lower ones while the L-infinity stretch of the
   result exceeds ``max_stretch``;
2. packing: the largest ``texels_per_unit`` whose single atlas fits ``size`` x ``size``, found by a
   bracketing secant on the packed side (the side grows about linearly with the scale).
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from .atlas_build import EXIT_NO_XATLAS, FAULT_ENV, texture_stretch

#: the packed side may fall short of the atlas side by this fraction before the search stops (xatlas's
#: random packing makes the side jitter by a few per cent from one scale to the next)
FIT_TOL = 0.03
MAX_PACK_TRIES = 8


def _generate(xatlas, pos, faces, tpu: float, padding: int, max_cost: float):
    at = xatlas.Atlas()
    at.add_mesh(pos, faces)
    co = xatlas.ChartOptions()
    co.max_cost = float(max_cost)
    po = xatlas.PackOptions()
    po.resolution = 0  # one atlas, its size set by texels_per_unit
    po.texels_per_unit = float(tpu)
    po.padding = int(padding)
    po.bilinear = False  # the padding already covers bilinear taps; see atlas_build's docstring
    po.bruteForce = False
    at.generate(co, po)
    vm, idx, uv = at[0]
    side = max(int(at.width), int(at.height))
    uvp = np.asarray(uv, np.float64) * np.array([at.width, at.height], np.float64)
    return {"vmap": np.asarray(vm), "idx": np.asarray(idx), "uv": uvp, "side": side,
            "charts": int(at.chart_count), "tpu": float(tpu)}


def main(argv: list[str]) -> int:
    fault = os.environ.get(FAULT_ENV, "")
    if fault == "abort":
        os.abort()
    if fault == "hang":
        time.sleep(3600)
    try:
        if fault == "no_xatlas":
            raise ImportError("simulated")
        import xatlas
    except ImportError:
        print("the xatlas package is not installed", file=sys.stderr)
        return EXIT_NO_XATLAS

    d = Path(argv[1])
    pos = np.ascontiguousarray(np.load(d / "positions.npy", allow_pickle=False), np.float32)
    faces = np.ascontiguousarray(np.load(d / "faces.npy", allow_pickle=False), np.uint32)
    opt = json.loads((d / "options.json").read_text())
    S, pad, bound = int(opt["size"]), int(opt["padding"]), float(opt["max_stretch"])
    p64 = pos.astype(np.float64)
    tri = p64[faces.astype(np.int64)]
    area = float(0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum())
    t_probe = np.sqrt(0.4 * S * S / max(area, 1e-12))
    tries, chosen, st = [], None, {}
    for mc in opt["max_costs"]:
        r = _generate(xatlas, pos, faces, t_probe, pad, mc)
        _, st = texture_stretch(p64[r["vmap"].astype(np.int64)], r["uv"], r["idx"].astype(np.int64))
        tries.append({"max_cost": mc, "charts": r["charts"], **st})
        if st["linf_max"] <= bound:
            chosen = mc
            break
    result = {"stretch_ok": chosen is not None, "tries": tries, **st}
    if chosen is None:
        (d / "result.json").write_text(json.dumps(result))
        return 0
    lo = hi = best = None
    t = t_probe * S / max(r["side"], 1)
    packs = 0
    for _ in range(MAX_PACK_TRIES):
        packs += 1
        r = _generate(xatlas, pos, faces, t, pad, chosen)
        if r["side"] <= S:
            lo = (t, r["side"])
            if best is None or t > best["tpu"]:
                best = r
        else:
            hi = (t, r["side"])
        if lo is not None and lo[1] >= S * (1.0 - FIT_TOL):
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
    np.save(d / "uv.npy", best["uv"].astype(np.float32), allow_pickle=False)
    np.save(d / "indices.npy", best["idx"].astype(np.uint32), allow_pickle=False)
    np.save(d / "vmap.npy", best["vmap"].astype(np.uint32), allow_pickle=False)
    result.update({"charts": best["charts"], "max_cost": chosen, "texels_per_mm": best["tpu"],
                   "packed_side": best["side"], "pack_tries": packs, "chart_tries": len(tries)})
    (d / "result.json").write_text(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
