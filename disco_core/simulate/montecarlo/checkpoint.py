"""The finished parts of an interrupted Monte Carlo simulation, kept for ``disco simulate --resume``
(DESIGN.md: long jobs checkpoint and resume).

A Monte Carlo capture takes minutes to hours (docs/montecarlo.md). Its random streams are keyed by the
part they serve (turntable angle, colour and spot block of a walk; view of a lit image; camera group and
colour of a truth image), so each part can be computed alone, kept, and reused by a later run that gives
the same result bit for bit. The parts are kept in ``OUT.mc-partial/`` next to the capture folder:

- ``fingerprint.json``: the scene (its parsed TOML and its mesh), the views kept and the truth engine's
  version; a folder with another fingerprint is emptied before use;
- ``<part>.npz``: the part's arrays and its statistics (walk counters, noise estimates, seconds) as
  JSON, written atomically — a part is either complete or absent.

The folder is removed when the capture and its truth folder are complete.
"""
from __future__ import annotations

import hashlib
import io
import json
import shutil
from pathlib import Path

import numpy as np

from ...errors import InputError
from ...fsutil import atomic_write_bytes, atomic_write_json
from .constants import ENGINE_VERSION

SUFFIX = ".mc-partial"
_META = "__stats__"


def partial_dir(out: Path) -> Path:
    """The checkpoint folder of capture folder ``out``: ``OUT.mc-partial`` beside it."""
    return Path(str(out) + SUFFIX)


def fingerprint(scene, max_views: int | None) -> str:
    """SHA-256 of what the parts depend on: the scene's TOML, its mesh, the views kept, the engine version."""
    h = hashlib.sha256()
    h.update(json.dumps(scene.raw, sort_keys=True, default=str).encode())
    h.update(np.ascontiguousarray(scene.mesh.vertices, np.float64).tobytes())
    h.update(np.ascontiguousarray(scene.mesh.faces, np.int64).tobytes())
    h.update(f"views={max_views};engine={ENGINE_VERSION}".encode())
    return h.hexdigest()


class PartStore:
    """Finished parts in ``folder`` (see the module docstring); ``folder=None`` keeps nothing."""

    def __init__(self, folder: Path | None, fp: str = ""):
        self.folder = None if folder is None else Path(folder)
        self.loaded = 0
        if self.folder is None:
            return
        meta = self.folder / "fingerprint.json"
        try:
            same = json.loads(meta.read_text()).get("fingerprint") == fp
        except (OSError, ValueError):
            same = False
        if not same:
            shutil.rmtree(self.folder, ignore_errors=True)
            self.folder.mkdir(parents=True, exist_ok=True)
            atomic_write_json(meta, {"format": "disco-montecarlo-partial", "fingerprint": fp})

    def load(self, name: str) -> tuple[dict, dict] | None:
        """``(arrays, stats)`` of a finished part, or None (not kept, or unreadable: computed again)."""
        if self.folder is None:
            return None
        p = self.folder / f"{name}.npz"
        if not p.is_file():
            return None
        try:
            with np.load(p, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files if k != _META}
                stats = json.loads(str(z[_META]))
        except (OSError, ValueError, KeyError):
            return None
        self.loaded += 1
        return arrays, stats

    def save(self, name: str, arrays: dict, stats: dict) -> None:
        """Keep a finished part (atomically)."""
        if self.folder is None:
            return
        buf = io.BytesIO()
        np.savez(buf, **arrays, **{_META: np.array(json.dumps(stats, default=_plain))})
        atomic_write_bytes(self.folder / f"{name}.npz", buf.getvalue())

    def remove(self) -> None:
        """The simulation is complete: its parts are no longer needed."""
        if self.folder is not None:
            shutil.rmtree(self.folder, ignore_errors=True)


def _plain(x):
    if isinstance(x, set):
        return sorted(x)
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"{type(x).__name__} is not JSON serialisable")


def prepare(out: Path, truth_out: Path, resume: bool) -> Path:
    """Check the checkpoint folder of a Monte Carlo simulation into ``out`` and return it. Without
    ``resume`` a folder left by an interrupted run is an error (its work would be lost unasked); with it,
    ``out`` and ``truth_out`` (written again from the kept parts) are emptied first."""
    part = partial_dir(out)
    if not part.is_dir():
        return part
    if not resume:
        raise InputError("an interrupted Monte Carlo simulation left its finished work here", str(part),
                         "add --resume to continue it, or delete this folder to start again")
    for p in (Path(out), Path(truth_out)):
        if p.is_dir():
            shutil.rmtree(p)
    return part


__all__ = ["PartStore", "fingerprint", "partial_dir", "prepare", "SUFFIX"]
