"""The capture folder of an acquisition: its setup, the journal as the commit record, and the repair a
resume starts with (paper §4; DESIGN.md, "long jobs checkpoint and resume").

:func:`prepare` sets up a new capture (mesh, laser grid, then the manifest — the setup's commit record —
from :func:`capture_manifest`) or checks and repairs one to resume (the same plan by its fingerprint, the
journal a prefix of the plan's captures); :func:`finish` marks it complete.

Every captured file is written atomically (temporary file + rename), fsynced, and only then *committed*
by its journal line (``journal.jsonl``, fsynced after each line). So after a crash, a fault or Ctrl-C,
the folder holds (a) committed files, (b) perhaps one complete file whose line never made it, (c) perhaps
temporary files of an interrupted write, (d) perhaps a torn last journal line. :func:`repair` brings it
back to exactly the committed state: the torn line is cut, uncommitted and temporary files are deleted,
and the CRCs of the last committed files are checked (all with ``verify_all``) — a committed file that
fails is rewound: the journal is rewritten (atomically) to end before it, so it is captured again in
order and nothing is duplicated. :func:`entry_key` names each committed capture so the runner can check
that the journal is a prefix of the plan.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import time

import numpy as np

from .. import __version__
from ..capture.dataset import FORMAT as CAPTURE_FORMAT
from ..capture.dataset import SCHEMA_VERSION as CAPTURE_SCHEMA_VERSION
from ..capture.dataset import CaptureWriter, View, frame_crc
from ..constants import ACQUIRE_VERIFY_LAST, CHANNELS
from ..errors import InputError, SchemaError
from ..fsutil import atomic_write_bytes, atomic_write_json, read_json, safe_join
from ..geometry.frames import Camera, lab_to_world, projector_lab_to_world
from .plan import ScanPlan


def entry_key(e: dict) -> tuple | None:
    """The capture a journal entry commits: ``("lit", v)``, ``("frame", v, c, laser)``, ``("ref", v, c, n)``;
    None for entries without a file (sessions, faults)."""
    if "file" not in e:
        return None
    if e.get("event") == "lit":
        return ("lit", int(e["view"]))
    if e.get("event") == "ref":
        return ("ref", int(e["view"]), str(e["channel"]), int(e["n"]))
    if "seq" in e:
        return ("frame", int(e["view"]), str(e["color"]), int(e["laser"]))
    raise SchemaError(f"journal entry {e!r:.120} commits a file of unknown kind", "journal.jsonl")


@dataclass
class RepairReport:
    """What :func:`repair` found and did."""

    entries: list[dict] = field(default_factory=list)      # every kept journal entry, in order
    committed: list[dict] = field(default_factory=list)    # the kept entries that commit a file
    torn_bytes: int = 0                                    # bytes of a torn last line that were cut
    rewound: list[str] = field(default_factory=list)       # committed files that failed their check
    deleted: list[str] = field(default_factory=list)       # uncommitted / temporary files removed
    verified: int = 0                                      # committed files whose CRC was checked

    @property
    def next_seq(self) -> int:
        return sum(1 for e in self.committed if "seq" in e)

    def to_dict(self) -> dict:
        return {"committed": len(self.committed), "torn_bytes": self.torn_bytes, "rewound": self.rewound,
                "deleted": self.deleted, "verified": self.verified}


def _read(path: Path) -> tuple[list[dict], list[int], int]:
    """(entries, byte offset of the end of each entry's line, bytes of a torn tail)."""
    data = path.read_bytes() if path.is_file() else b""
    entries, ends, pos = [], [], 0
    lines = data.split(b"\n")
    for i, line in enumerate(lines[:-1]):
        try:
            e = json.loads(line)
            if not isinstance(e, dict):
                raise ValueError("not an object")
        except (ValueError, UnicodeDecodeError):
            if all(not x.strip() for x in lines[i + 1:]):     # the last line: torn by a crash
                return entries, ends, len(data) - pos
            raise SchemaError(f"journal line {i + 1} is not JSON (and is not the last line)", str(path),
                              "the journal is damaged: restore it from a backup or start a new capture") from None
        pos += len(line) + 1
        entries.append(e)
        ends.append(pos)
    return entries, ends, len(data) - pos


def repair(root: str | Path, verify_last: int = ACQUIRE_VERIFY_LAST, verify_all: bool = False) -> RepairReport:
    """Bring a capture folder back to its committed state (see the module docstring). Returns what was
    done; the journal then ends with a complete line and every file under ``frames/`` and ``lit/`` is
    committed."""
    root = Path(root)
    jpath = root / "journal.jsonl"
    entries, ends, torn = _read(jpath)
    rep = RepairReport(torn_bytes=torn)
    if torn:
        with open(jpath, "r+b") as f:
            f.truncate(ends[-1] if ends else 0)
            f.flush()
            os.fsync(f.fileno())
    committed_idx = [i for i, e in enumerate(entries) if "file" in e]
    check = committed_idx if verify_all else committed_idx[-max(0, int(verify_last)):]
    bad = None
    for i in check:
        e = entries[i]
        p = safe_join(root, e["file"], str(jpath))
        rep.verified += 1
        if not p.is_file() or frame_crc(p) != e.get("crc32"):
            bad = i
            break
    if bad is not None:
        rep.rewound = [entries[i]["file"] for i in committed_idx if i >= bad]
        entries = entries[:bad]
        atomic_write_bytes(jpath, b"".join(json.dumps(e).encode() + b"\n" for e in entries))
    rep.entries = entries
    rep.committed = [e for e in entries if "file" in e]
    keep = {str(Path(e["file"])) for e in rep.committed}
    for sub in ("frames", "lit"):
        d = root / sub
        if not d.is_dir():
            continue
        for p in sorted(d.rglob("*")):
            if p.is_file() and str(p.relative_to(root)) not in keep:
                p.unlink()
                rep.deleted.append(str(p.relative_to(root)))
    return rep


# ------------------------------------------------------------------------------------------- the folder

ACQUISITION_ORDER = "camera > turntable > color > laser"
FRAME_PATTERN = "frames/v{view:03d}/{color}_{laser:05d}.exr"
REF_PATTERN = "frames/v{view:03d}/ref_{color}_{n:04d}.exr"
_REF_JOURNAL = 'entries {"event": "ref", "view", "channel", "n", "laser", "t_s", "file", "crc32"}'
_REF_JOURNAL_TILE = 'entries {"event": "ref", "view", "channel", "n", "laser": -1, "t_s", "file", "crc32"}'


def capture_manifest(plan: ScanPlan) -> dict:
    """The capture manifest (docs/formats.md) for ``plan``: views with world-frame camera and projector."""
    views = []
    for v in plan.views:
        a = np.radians(v.turntable_deg)
        cam = plan.cameras[v.camera_index]
        R, t = lab_to_world(cam.R, cam.t, a)
        views.append(View(v.index, v.camera_index, float(v.turntable_deg),
                          Camera(cam.K, R, t, cam.width, cam.height), projector_lab_to_world(plan.projector, a),
                          v.lasers, f"lit/v{v.index:03d}.exr").to_dict())
    power = dict(zip(CHANNELS, plan.laser_power_mw))
    wl = dict(zip(CHANNELS, plan.laser_wavelength_nm))
    m = {"format": CAPTURE_FORMAT, "schema_version": CAPTURE_SCHEMA_VERSION, "units": "mm", "mesh": "mesh.ply",
         "laser_grid": "laser_grid.npy",
         "lasers": [{"name": c, "wavelength_nm": float(wl[c]), "power_mw": float(power[c])} for c in CHANNELS],
         "views": views, "eta": float(plan.eta), "value_per_radiance": float(plan.value_per_radiance),
         "white_balance": [float(x) for x in plan.white_balance],
         "frame_storage": {"dtype": plan.storage, "compression": plan.compression},
         "beam_radius_mm": float(plan.beam_radius_mm), "acquisition_order": ACQUISITION_ORDER,
         "frame_pattern": FRAME_PATTERN, "turntable_axis": [0.0, 0.0, 1.0]}
    if plan.effects is not None:
        m["effects"] = list(plan.effects)
    if plan.reference_every > 0 and plan.reference_deflection is not None:     # a target off the object
        m["reference"] = {"every": int(plan.reference_every), "target": "tile", "pattern": REF_PATTERN,
                          "deflection": [float(x) for x in plan.reference_deflection],
                          "journal": _REF_JOURNAL_TILE}
    elif plan.reference_every > 0:                                              # a spot of the laser grid
        m["reference"] = {"every": int(plan.reference_every), "target": "object", "pattern": REF_PATTERN,
                          "spots": [plan.reference_spot(v) for v in plan.views],
                          "journal": _REF_JOURNAL}
    m["provenance"] = {"plan": plan.name, "acquired_by": "disco_core.rig.acquire", "disco_version": __version__}
    return m


def prepare(plan: ScanPlan, out: Path, resume: bool, verify_last: int = ACQUIRE_VERIFY_LAST,
            verify_all: bool = False) -> tuple[int, int, dict, float]:
    """New capture: static files and manifest. Resume: repair and check. Returns (first item, next seq,
    repair report, wall time of the first session)."""
    items = plan.items()
    man = out / "manifest.json"
    if man.is_file():
        if not resume:
            raise InputError("the capture folder already holds an acquisition", str(out),
                             "add --resume to continue it, or choose a new --out folder")
        raw = read_json(man)
        acq = raw.get("acquisition", {})
        if acq.get("plan_sha256") != plan.fingerprint():
            raise InputError("this capture was started with another plan (or another version of it)", str(out),
                             "resume with the plan it was started with, or use a new --out folder")
        rep = repair(out, verify_last, verify_all)
        keys = [entry_key(e) for e in rep.committed]
        for i, k in enumerate(keys):
            if i >= len(items) or items[i].key != k:
                raise SchemaError(f"journal entry {i} commits {k}, the plan's capture {i} is "
                                  f"{items[i].key if i < len(items) else 'nothing'}", str(out / "journal.jsonl"),
                                  "the journal does not belong to this plan: use a new --out folder")
        sessions = [e for e in rep.entries if e.get("event") == "session"]
        t0 = float(sessions[0]["t_wall"]) if sessions and "t_wall" in sessions[0] else time.time()
        return len(keys), rep.next_seq, rep.to_dict(), t0
    if out.exists() and any(p.name not in ("mesh.ply", "laser_grid.npy", "journal.jsonl") for p in out.iterdir()):
        raise InputError("output folder exists and is not empty", str(out), "choose a new folder or delete it")
    out.mkdir(parents=True, exist_ok=True)
    (out / "journal.jsonl").write_bytes(b"")
    w = CaptureWriter(out, plan.storage, plan.compression)
    try:
        w.write_static(plan.mesh(), plan.grid)
    finally:
        w.close()
    m = capture_manifest(plan)
    m["acquisition"] = {"status": "running", "plan": plan.name, "plan_sha256": plan.fingerprint(),
                        "captures": len(items)}
    atomic_write_json(man, m)                                  # the setup's commit record
    return 0, 0, {}, time.time()


def finish(out: Path) -> None:
    """Mark the capture complete in its manifest (atomically)."""
    man = out / "manifest.json"
    raw = read_json(man)
    if raw.get("acquisition", {}).get("status") != "complete":
        raw.setdefault("acquisition", {})["status"] = "complete"
        atomic_write_json(man, raw)


def acquisition_status(out: str | Path) -> dict:
    """Where a capture stands: status, committed captures, total (from the manifest and the journal)."""
    out = Path(out)
    raw = read_json(out / "manifest.json")
    n = 0
    p = out / "journal.jsonl"
    if p.is_file():
        for line in p.read_bytes().split(b"\n"):
            try:
                n += "file" in json.loads(line)
            except ValueError:
                continue
    acq = raw.get("acquisition", {})
    return {"status": acq.get("status", "unknown"), "committed": n, "total": acq.get("captures")}


__all__ = ["RepairReport", "acquisition_status", "capture_manifest", "entry_key", "finish", "prepare", "repair"]
