"""Shared pieces of the calibration package (paper §4.4): its error type, the atomic manifest update, the
pose helpers (rotation vectors, pose errors) and JSON output.

Every calibration step reads plain data (images, a capture folder, arrays) and returns a dataclass with a
``to_dict()`` for the JSON result files of ``disco calibrate``; the steps that change a capture do it
through :func:`update_manifest`, which re-validates the manifest and replaces it atomically.
"""
from __future__ import annotations

import copy
from pathlib import Path
from typing import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import ProcessingError
from ..fsutil import atomic_write_json, read_json


class CalibrationError(ProcessingError):
    """A calibration step could not produce a trustworthy result (too few detections, no convergence)."""


def rotvec_to_matrix(rvec) -> np.ndarray:
    """``(3,)`` rotation vector (radians, axis * angle) -> ``(3, 3)`` rotation matrix."""
    return Rotation.from_rotvec(np.asarray(rvec, float).reshape(3)).as_matrix()


def matrix_to_rotvec(R) -> np.ndarray:
    """``(3, 3)`` rotation matrix -> ``(3,)`` rotation vector (radians)."""
    return Rotation.from_matrix(np.asarray(R, float)).as_rotvec()


def rotation_angle_deg(Ra, Rb) -> float:
    """Angle (degrees) of the rotation ``Ra Rb^T`` between two ``(3, 3)`` rotations."""
    c = (np.trace(np.asarray(Ra, float) @ np.asarray(Rb, float).T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def update_manifest(root: str | Path, change: Callable[[dict], None], what: str) -> dict:
    """Apply ``change(manifest_dict)`` to ``root/manifest.json``, validate the result with the capture
    reader and replace the file atomically (the old manifest stays untouched if anything fails).

    A ``calibration`` list in the manifest records what was changed (``what``) in order. Returns the new
    manifest dict.
    """
    from ..capture.dataset import read_manifest

    root = Path(root)
    path = root / "manifest.json"
    raw = read_json(path)
    new = copy.deepcopy(raw)
    change(new)
    new.setdefault("calibration", []).append(str(what))
    _validate(root, new, read_manifest)
    atomic_write_json(path, new)
    return new


def _validate(root: Path, raw: dict, read_manifest) -> None:
    """Read ``raw`` with the capture reader in a throw-away folder inside ``root`` (with a copy of the
    laser grid, the one file the reader loads), so that a bad change never reaches ``manifest.json``."""
    import shutil
    import tempfile

    from ..fsutil import safe_join

    with tempfile.TemporaryDirectory(dir=root, prefix=".calibrate_check_") as d:
        d = Path(d)
        atomic_write_json(d / "manifest.json", raw)
        grid = raw.get("laser_grid")
        if isinstance(grid, str):
            dst = safe_join(d, grid, str(root / "manifest.json"))
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(safe_join(root, grid, str(root / "manifest.json")), dst)
        read_manifest(d)


def jsonable(obj):
    """Numpy arrays and scalars in ``obj`` (nested dicts/lists) -> plain Python for ``json``; non-finite
    floats become ``None`` (no NaN leaves a result file)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if np.isfinite(v) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj
