"""Typed access to a parsed TOML table, with errors that name the file and the key.

Shared by the scene file (:mod:`disco_core.simulate.scene`), light tables and camera tables.
"""
from __future__ import annotations

import numpy as np

from ..errors import SchemaError


#: the largest magnitude of a vector's component (positions in mm, colours): beyond, norms and products
#: leave float64's range
VEC_LIMIT = 1e12


class TableReader:
    """Typed access to a TOML table ``d`` read from ``where``; keys are reported as ``prefix + key``."""

    def __init__(self, d: dict, where: str, prefix: str = ""):
        self.d, self.where, self.prefix = d, where, prefix
        self.used: set = set()  # keys read so far (:meth:`refuse_unread`)

    def _key(self, k):
        return f"{self.prefix}{k}"

    def refuse_unread(self, what: str) -> None:
        """Refuse keys of the table that nothing read (a typo like ``intensityy``, or a key this ``what``
        does not use), suggesting the nearest key that was read."""
        import difflib

        for k in self.d:
            if k not in self.used:
                near = difflib.get_close_matches(str(k), sorted(self.used), n=1)
                raise SchemaError(f"unknown key {self._key(k)!r} for {what}", self.where,
                                  f"did you mean {self._key(near[0])!r}?" if near else
                                  f"{what} reads {', '.join(sorted(self.used)) or 'no keys'}")

    def get(self, k, default=...):
        self.used.add(k)
        if k not in self.d:
            if default is ...:
                raise SchemaError(f"missing key {self._key(k)!r}", self.where)
            return default
        return self.d[k]

    def num(self, k, default=..., lo=None, hi=None, integer: bool = False) -> float:
        v = self.get(k, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise SchemaError(f"{self._key(k)} must be a number, got {v!r}", self.where)
        v = float(v)
        if (lo is not None and v < lo) or (hi is not None and v > hi) or not np.isfinite(v):
            raise SchemaError(f"{self._key(k)} = {v} outside [{lo}, {hi}]", self.where)
        if integer and not v.is_integer():
            raise SchemaError(f"{self._key(k)} = {v} must be a whole number", self.where)
        return v

    def vec(self, k, n=3, default=..., limit: float = VEC_LIMIT) -> np.ndarray:
        """``n`` finite numbers, each of magnitude at most ``limit`` (booleans refused)."""
        v = self.get(k, default)
        try:
            a = None if isinstance(v, bool) or (isinstance(v, list) and any(isinstance(x, bool) for x in v)) \
                else np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            a = None
        if a is None or a.shape != (n,) or not np.all(np.isfinite(a)) or np.any(np.abs(a) > limit):
            raise SchemaError(f"{self._key(k)} must be a list of {n} numbers of magnitude at most {limit:g}, "
                              f"got {v!r}", self.where)
        return a

    def table(self, k, default=...) -> "TableReader":
        v = self.get(k, {} if default is ... else default)
        if not isinstance(v, dict):
            raise SchemaError(f"{self._key(k)} must be a table", self.where)
        return TableReader(v, self.where, f"{self._key(k)}.")

    def tables(self, k) -> list["TableReader"]:
        v = self.get(k, [])
        if not isinstance(v, list) or not all(isinstance(x, dict) for x in v):
            raise SchemaError(f"{self._key(k)} must be an array of tables ([[{self._key(k)}]])", self.where)
        return [TableReader(x, self.where, f"{self._key(k)}[{i}].") for i, x in enumerate(v)]


def unit_vector(v: np.ndarray, where: str, key: str) -> np.ndarray:
    """``v / |v|``; ``SchemaError`` naming ``where`` and ``key`` for the zero vector."""
    n = np.linalg.norm(v)
    if n < 1e-12:
        raise SchemaError(f"{key} must not be the zero vector", where)
    return v / n


__all__ = ["TableReader", "unit_vector"]
