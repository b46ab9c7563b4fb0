"""The project's TOML files — scenes' lights and cameras, rig.toml, scan plans — read with errors that name the
file, and written with values that read back exactly (floats by ``repr``)."""
from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np

from .errors import InputError, SchemaError


def read_toml(path: str | Path, what: str, fix: str | None = None) -> dict:
    """The TOML file at ``path`` as a dict. A missing file raises :class:`InputError` ``"{what} not found"``
    naming it, with ``fix``; one that is not valid UTF-8 TOML raises :class:`SchemaError` naming it."""
    p = Path(path)
    try:
        if not p.is_file():
            raise FileNotFoundError(p)
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{what} not found", str(p), fix) from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise SchemaError(f"not valid TOML: {exc}", str(p)) from None


def toml_value(v, where: str = "a TOML file") -> str:
    """``v`` (bool, int, float, str, list/tuple/array of them, numpy scalars) as a TOML value; floats by
    ``repr`` (exact round trip). Non-finite floats and other types raise :class:`InputError` naming ``where``."""
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        f = float(v)
        if not math.isfinite(f):
            raise InputError(f"cannot write {f!r} to {where}", fix="TOML has no NaN or Inf for disco to read back")
        return repr(f)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x, where) for x in v) + "]"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    raise InputError(f"cannot write {v!r} ({type(v).__name__}) to {where}")


__all__ = ["read_toml", "toml_value"]
