"""The scan plan's TOML side: parsing and validation of ``plan.toml`` (format ``disco-plan``, version 1;
docs/rig.md, "The scan plan"). Errors name the key and the file; unknown keys are refused, so a typo
never falls back to a default. The plan itself (layout in acquisition order, estimate, writing) is
:mod:`.plan` (paper §4, Figure 3).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..constants import (ACQUISITION_FPS, CHANNELS, ETA_DEFAULT, LASER_WAVELENGTHS_NM, SIM_CAMERA_MOVE_S,
                         SIM_LASER_WARMUP_S, SIM_TURNTABLE_MOVE_S)
from ..errors import SchemaError
from ..fsutil import load_npy
from ..tomlio import read_toml
from ..geometry.frames import Camera, Projector, intrinsics, look_at, projector_looking_at
from .plan import COMPRESSIONS, PLAN_FORMAT, PLAN_SCHEMA_VERSION, STORAGES, Pacing, PlanView, ScanPlan

# ------------------------------------------------------------------------------------------- parsing

class _R:
    """A table of the plan with typed, named look-ups (errors name the key and the file)."""

    _KNOWN = {
        "": {"format", "schema_version", "name", "object", "lasers", "photometry", "projector", "grid", "cameras",
             "views", "pacing", "reference", "storage", "lit"},
        "object": {"mesh", "eta", "scene", "effects"},
        "lasers": {"colors", "power_mw", "wavelength_nm", "beam_radius_mm"},
        "photometry": {"value_per_radiance", "white_balance"},
        "projector": {"position", "target", "R"},
        "grid": {"center_rad", "step_rad", "n", "file", "deflections_rad"},
        "cameras": {"width", "height", "K", "fov_x_deg", "R", "t", "position", "target"},
        "views": {"camera", "turntable_deg", "lasers"},
        "pacing": {"fps", "laser_warmup_s", "galvo_settle_s", "turntable_move_s", "camera_move_s"},
        "reference": {"every", "laser", "deflection_rad"},
        "storage": {"dtype", "compression"},
        "lit": {"prompt"},
    }

    def __init__(self, d, where: str, name: str = ""):
        if not isinstance(d, dict):
            raise SchemaError(f"[{name}] must be a table", where)
        self.d, self.where, self.name = d, where, name
        unknown = sorted(set(d) - self._KNOWN[name])
        if unknown:
            raise SchemaError(f"unknown keys {unknown} in [{name or 'top level'}]", where,
                              f"known keys: {sorted(self._KNOWN[name])} (docs/rig.md, scan plan)")

    def _k(self, k):
        return f"{self.name}.{k}" if self.name else k

    def has(self, k) -> bool:
        return k in self.d

    def num(self, k, default=None, lo=None, hi=None) -> float:
        v = self.d.get(k, default)
        if v is None or isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise SchemaError(f"{self._k(k)} = {v!r} must be a number", self.where)
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise SchemaError(f"{self._k(k)} = {v!r} is outside [{lo}, {hi}]", self.where)
        return float(v)

    def int(self, k, default=None, lo=None, hi=None) -> int:
        v = self.d.get(k, default)
        if isinstance(v, bool) or not isinstance(v, int) or (lo is not None and v < lo) or (hi is not None and v > hi):
            raise SchemaError(f"{self._k(k)} = {v!r} must be an integer in [{lo}, {hi}]", self.where)
        return int(v)

    def arr(self, k, shape, default=None) -> np.ndarray:
        v = self.d.get(k, default)
        try:
            a = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            a = np.zeros(0)
        ok = a.ndim == len(shape) and all(s is None or s == n for s, n in zip(shape, a.shape))
        if v is None or not ok or not np.all(np.isfinite(a)) or np.any(np.abs(a) > ARRAY_LIMIT) or _has_bool(v):
            raise SchemaError(f"{self._k(k)} must be a finite array of shape {shape} (numbers of magnitude <= "
                              f"{ARRAY_LIMIT:g}), got {v!r:.80}", self.where)
        return a

    def str(self, k, default=None, choices=None) -> str:
        v = self.d.get(k, default)
        if not isinstance(v, str) or (choices is not None and v not in choices):
            raise SchemaError(f"{self._k(k)} = {v!r} must be " + (f"one of {list(choices)}" if choices else "a string"),
                              self.where)
        return v


#: the largest magnitude a plan's array entry may have (beyond, products of poses leave float64's range)
ARRAY_LIMIT = 1e12
#: the most laser positions a plan's grid may have (a real scan has 10^4 - 10^6; the paper's ~1 mm spacing)
MAX_GRID_POSITIONS = 1 << 24


def _has_bool(v, depth: int = 0) -> bool:
    return isinstance(v, bool) or (isinstance(v, list) and depth < 4 and any(_has_bool(x, depth + 1) for x in v))


def _path(base: Path, p: str) -> Path:
    q = Path(p)
    return q if q.is_absolute() else base / q


def _grid(r: _R, base: Path) -> tuple[np.ndarray, dict]:
    if r.has("file"):
        g = load_npy(_path(base, r.str("file")))
        spec = {"file": r.str("file")}
    elif r.has("deflections_rad"):
        g = r.arr("deflections_rad", (None, 2))
        spec = {"deflections_rad": g}
    elif r.has("center_rad"):
        c, step = r.arr("center_rad", (2,)), r.num("step_rad", lo=1e-9)
        n = r.arr("n", (2,))
        if np.any(n < 1) or np.any(n != np.round(n)) or float(n[0]) * float(n[1]) > MAX_GRID_POSITIONS:
            raise SchemaError(f"grid.n = {n.tolist()} must be two positive integers with at most "
                              f"{MAX_GRID_POSITIONS} positions in all", r.where, "a real scan has 10^4 - 10^6 spots")
        nx, ny = int(n[0]), int(n[1])
        ox = step * (np.arange(nx) - (nx - 1) / 2.0)
        oy = step * (np.arange(ny) - (ny - 1) / 2.0)
        ty, tx = np.meshgrid(c[1] + oy, c[0] + ox, indexing="ij")
        g = np.column_stack([tx.ravel(), ty.ravel()])
        spec = {"center_rad": c, "step_rad": step, "n": [nx, ny]}
    else:
        raise SchemaError("[grid] needs center_rad + step_rad + n, or file, or deflections_rad", r.where)
    g = np.asarray(g, np.float64)
    if g.ndim != 2 or g.shape[1] != 2 or len(g) == 0 or not np.all(np.isfinite(g)):
        raise SchemaError(f"the laser grid has shape {g.shape}; expected finite (L, 2) radians", r.where)
    return g, spec


def _camera(r: _R) -> Camera:
    from .. import schema
    from ..specs.cameras import check_intrinsics

    w, h = r.int("width", lo=1, hi=schema.MAX_IMAGE_SIDE), r.int("height", lo=1, hi=schema.MAX_IMAGE_SIDE)
    K = check_intrinsics(r.arr("K", (3, 3)), f"{r.where} [[cameras]]") if r.has("K") else \
        intrinsics(w, h, r.num("fov_x_deg", lo=1e-3, hi=179.0))
    if r.has("R"):
        R, t = r.arr("R", (3, 3)), r.arr("t", (3,))
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise SchemaError("cameras.R is not a rotation matrix", r.where, "give an orthonormal R with determinant +1")
    else:
        R, t = look_at(r.arr("position", (3,)), r.arr("target", (3,), [0.0, 0.0, 0.0]))
    return Camera(K, R, t, w, h)


def plan_from_dict(d: dict, where: str = "plan.toml", base: Path | None = None) -> ScanPlan:
    """Validate a plan dictionary (the parsed TOML); ``base``: folder that relative paths start from."""
    base = Path(".") if base is None else Path(base)
    _R(d, where)                                  # unknown top-level keys are refused
    if d.get("format") != PLAN_FORMAT or d.get("schema_version") != PLAN_SCHEMA_VERSION:
        raise SchemaError(f"format {d.get('format')!r} version {d.get('schema_version')!r} is not {PLAN_FORMAT!r} "
                          f"version {PLAN_SCHEMA_VERSION}", where,
                          "make a plan with `disco plan SCENE --out plan.toml`")
    ob = _R(d.get("object", {}), where, "object")
    mesh = _path(base, ob.str("mesh"))
    scene = _path(base, ob.str("scene")) if ob.has("scene") else None
    effects = None
    if ob.has("effects"):
        e = ob.d["effects"]
        if not isinstance(e, list) or not all(isinstance(x, str) for x in e):
            raise SchemaError("object.effects must be a list of effect names", where)
        effects = tuple(e)
    lz = _R(d.get("lasers", {}), where, "lasers")
    colors = lz.d.get("colors", list(CHANNELS))
    if not isinstance(colors, list) or not all(isinstance(c, str) for c in colors) or sorted(colors) != sorted(CHANNELS):
        raise SchemaError(f"lasers.colors = {colors!r} must name r, g and b once each", where)
    colors = tuple(colors)
    ph = _R(d.get("photometry", {}), where, "photometry")
    pr = _R(d.get("projector", {}), where, "projector")
    if pr.has("R"):
        proj = Projector(pr.arr("position", (3,)), pr.arr("R", (3, 3)))
    else:
        proj = projector_looking_at(pr.arr("position", (3,)), pr.arr("target", (3,), [0.0, 0.0, 0.0]))
    grid, spec = _grid(_R(d.get("grid", {}), where, "grid"), base)
    cams_raw = d.get("cameras", [])
    if not isinstance(cams_raw, list) or not cams_raw:
        raise SchemaError("the plan has no [[cameras]]", where, "add one [[cameras]] table per camera position")
    cameras = [_camera(_R(c, f"{where} cameras[{i}]", "cameras")) for i, c in enumerate(cams_raw)]
    views_raw = d.get("views", [])
    if not isinstance(views_raw, list) or not views_raw:
        raise SchemaError("the plan has no [[views]]", where, "add [[views]] with camera and turntable_deg")
    views = []
    for i, v in enumerate(views_raw):
        r = _R(v, f"{where} views[{i}]", "views")
        ci = r.int("camera", 0, lo=0)
        if ci >= len(cameras):
            raise SchemaError(f"views[{i}].camera = {ci} but there are {len(cameras)} cameras", where)
        las = r.d.get("lasers", "all")
        if las == "all":
            lasers = np.arange(len(grid), dtype=np.int64)
        else:
            if not isinstance(las, list) or not all(isinstance(x, int) and not isinstance(x, bool) for x in las):
                raise SchemaError(f"views[{i}].lasers must be \"all\" or a list of grid indices", where)
            if any(not 0 <= x < len(grid) for x in las):  # before numpy: an index of 2^70 does not fit int64
                raise SchemaError(f"views[{i}].lasers name positions outside the grid of {len(grid)}", where)
            lasers = np.asarray(las, np.int64)
            if lasers.size and (lasers.min() < 0 or lasers.max() >= len(grid)):
                raise SchemaError(f"views[{i}].lasers name positions outside the grid of {len(grid)}", where)
            if np.unique(lasers).size != lasers.size:
                raise SchemaError(f"views[{i}].lasers repeat a position", where)
        views.append(PlanView(i, ci, r.num("turntable_deg", 0.0), lasers))
    pa = _R(d.get("pacing", {}), where, "pacing")
    pacing = Pacing(pa.num("fps", ACQUISITION_FPS, lo=1e-3), pa.num("laser_warmup_s", SIM_LASER_WARMUP_S, lo=0),
                    pa.num("galvo_settle_s", 0.0, lo=0), pa.num("turntable_move_s", SIM_TURNTABLE_MOVE_S, lo=0),
                    pa.num("camera_move_s", SIM_CAMERA_MOVE_S, lo=0))
    rf = _R(d.get("reference", {}), where, "reference")
    ref_laser = rf.d.get("laser", -1)
    if isinstance(ref_laser, bool) or not isinstance(ref_laser, int) or not -1 <= ref_laser < len(grid):
        raise SchemaError(f"reference.laser = {ref_laser!r} must be a grid index or -1 (automatic)", where)
    st = _R(d.get("storage", {}), where, "storage")
    lit = _R(d.get("lit", {}), where, "lit")
    prompt = lit.d.get("prompt", False)
    if not isinstance(prompt, bool):
        raise SchemaError("lit.prompt must be true or false", where)
    wb = ph.arr("white_balance", (3,), [1.0, 1.0, 1.0])
    if np.any(wb <= 0):
        raise SchemaError("photometry.white_balance must be three positive numbers", where)
    return ScanPlan(
        name=str(d.get("name", "scan")), mesh_path=mesh, eta=ob.num("eta", ETA_DEFAULT, lo=1.0, hi=3.0),
        cameras=cameras, projector=proj, grid=grid, views=views, colors=colors,
        laser_power_mw=lz.arr("power_mw", (3,), [10.0, 10.0, 10.0]),
        laser_wavelength_nm=lz.arr("wavelength_nm", (3,), list(LASER_WAVELENGTHS_NM)),
        beam_radius_mm=lz.num("beam_radius_mm", 1.0, lo=0), value_per_radiance=ph.num("value_per_radiance", 1.0,
                                                                                        lo=1e-30),
        white_balance=wb, pacing=pacing, reference_every=rf.int("every", 0, lo=0), reference_laser=int(ref_laser),
        reference_deflection=rf.arr("deflection_rad", (2,)) if rf.has("deflection_rad") else None,
        storage=st.str("dtype", "half", STORAGES), compression=st.str("compression", "rle", COMPRESSIONS),
        lit_prompt=prompt, scene_path=scene, effects=effects, grid_spec=spec)


def load_plan(path: str | Path) -> ScanPlan:
    """Read and validate a plan TOML (:class:`SchemaError` naming the key on a bad one)."""
    p = Path(path)
    d = read_toml(p, "scan plan", "make one with `disco plan SCENE --out plan.toml`")
    plan = plan_from_dict(d, str(p), p.resolve().parent)
    plan.source = p
    return plan


__all__ = ["load_plan", "plan_from_dict"]
