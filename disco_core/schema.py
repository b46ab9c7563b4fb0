"""Checked reading of the product's JSON files: types, shapes, finiteness and physical ranges, one place
for every loader (capture manifests, model bundles).

Every accessor takes the table, the key and ``where`` (the file, and the item inside it) and raises a
``SchemaError`` naming all three on a wrong type, a missing key, NaN or Inf, or a value out of its range.
Booleans are never taken as numbers (JSON ``true`` is not 1). :func:`loads` refuses what Python's JSON
reader accepts silently: duplicate keys (the last one would win), the non-standard ``NaN`` / ``Infinity``
literals and nesting deep enough to exhaust the stack.
"""
from __future__ import annotations

import difflib
import json
import math

import numpy as np

from .errors import SchemaError

#: the largest image side a camera may declare (pixels; the paper's camera is 768x496)
MAX_IMAGE_SIDE = 16384
#: how far from orthonormal a stored rotation may be (max |R^T R - I|; float64 round trips are ~1e-15)
ROTATION_TOLERANCE = 1e-6
_MISSING = object()


def loads(text: str, where: str) -> object:
    """JSON text -> Python, refusing duplicate keys, NaN/Infinity literals and runaway nesting."""
    def pairs(items):
        d = {}
        for k, v in items:
            if k in d:
                raise SchemaError(f"duplicate key {k!r}", where, "keep one of them")
            d[k] = v
        return d

    def constant(name):
        raise SchemaError(f"{name} is not a JSON number", where, "write a finite number")

    try:
        return json.loads(text, object_pairs_hook=pairs, parse_constant=constant)
    except RecursionError as exc:
        raise SchemaError("nested too deeply", where) from exc


def _get(d: dict, key: str, where: str, default=_MISSING):
    if not isinstance(d, dict):
        raise SchemaError(f"expected a table, found {type(d).__name__}", where)
    if key not in d:
        if default is _MISSING:
            raise SchemaError(f"missing field {key!r}", where)
        return default
    return d[key]


def table(d: dict, key: str, where: str) -> dict:
    v = _get(d, key, where)
    if not isinstance(v, dict):
        raise SchemaError(f"{key!r} is {type(v).__name__}, expected a table", where)
    return v


def items(d: dict, key: str, where: str, min_len: int = 0) -> list:
    v = _get(d, key, where)
    if not isinstance(v, list):
        raise SchemaError(f"{key!r} is {type(v).__name__}, expected a list", where)
    if len(v) < min_len:
        raise SchemaError(f"{key!r} has {len(v)} entries, needs at least {min_len}", where)
    return v


def text(d: dict, key: str, where: str, default=_MISSING) -> str:
    v = _get(d, key, where, default)
    if not isinstance(v, str) or not v or "\0" in v or len(v) > 255:
        raise SchemaError(f"{key!r} is {v!r}, expected a non-empty name (at most 255 characters, no NUL)", where)
    return v


def number(d: dict, key: str, where: str, lo: float = -math.inf, hi: float = math.inf, *, default=_MISSING,
           open_lo: bool = False, integer: bool = False) -> float:
    """``d[key]`` as a finite number in ``[lo, hi]`` (``(lo, hi]`` with ``open_lo``); ``integer``: a whole
    number (returned as int)."""
    v = _get(d, key, where, default)
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    ok = ok and (v > lo if open_lo else v >= lo) and v <= hi and (not integer or float(v).is_integer())
    if not ok:
        rng = f"{'(' if open_lo else '['}{lo:g}, {hi:g}]"
        raise SchemaError(f"{key} = {v!r}, expected a finite {'whole ' if integer else ''}number in {rng}", where)
    return int(v) if integer else float(v)


def _has_bool(v, depth: int = 0) -> bool:
    if isinstance(v, bool):
        return True
    return isinstance(v, list) and depth < 4 and any(_has_bool(x, depth + 1) for x in v)


def array(d: dict, key: str, where: str, shape: tuple, limit: float = 1e12) -> np.ndarray:
    """``d[key]`` as a finite float64 array of ``shape``, every entry of magnitude at most ``limit`` (beyond,
    products and norms of poses leave float64's range)."""
    v = _get(d, key, where)
    if _has_bool(v):
        raise SchemaError(f"{key!r} holds booleans, expected numbers", where)
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise SchemaError(f"{key!r} is not an array of numbers: {exc}", where) from exc
    if a.shape != tuple(shape):
        raise SchemaError(f"{key!r} has shape {a.shape}, expected {tuple(shape)}", where)
    if not np.all(np.isfinite(a)):
        raise SchemaError(f"{key!r} holds NaN or Inf", where)
    if np.any(np.abs(a) > limit):
        raise SchemaError(f"{key!r} holds numbers of magnitude above {limit:g}", where)
    return a


def rotation(d: dict, key: str, where: str) -> np.ndarray:
    """A proper rotation matrix ``(3, 3)``: orthonormal within :data:`ROTATION_TOLERANCE`, determinant +1."""
    R = array(d, key, where, (3, 3))
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > ROTATION_TOLERANCE or np.linalg.det(R) < 0:
        raise SchemaError(f"{key!r} is not a rotation (|R^T R - I| = {err:.2g}, det {np.linalg.det(R):.3g})", where,
                          "store an orthonormal rotation with determinant +1")
    return R


def known_keys(d: dict, known, where: str) -> None:
    """Refuse keys not in ``known``, suggesting the nearest known one."""
    for k in d:
        if k not in known:
            near = difflib.get_close_matches(str(k), list(known), n=1)
            raise SchemaError(f"unknown key {k!r}", where,
                              f"did you mean {near[0]!r}?" if near else f"known keys: {sorted(known)}")


__all__ = ["loads", "table", "items", "text", "number", "array", "rotation", "known_keys", "MAX_IMAGE_SIDE"]
