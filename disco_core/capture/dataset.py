"""The capture dataset: a folder read as a stream, view by view (DESIGN.md, "Formats"; paper §4, §5).

Layout (``docs/formats.md`` has the full schema)::

    capture/
      manifest.json          schema, units, mesh, cameras, projector, lasers, views, frame layout
      mesh.ply               the object in mm, turntable frame
      laser_grid.npy         (L, 2) float64 deflections in radians (no pickles)
      lit/v000.exr ...       one fully lit RGB image per view
      frames/v000/r_00017.exr ...   one monochrome frame per (view, laser colour, laser position)
      journal.jsonl          append-only: one line per committed frame, in acquisition order

Acquisition order (paper Figure 3): for each camera position, for each turntable angle (a *view*):
the lit image, then for each laser colour, for each laser position, one frame.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from .. import schema
from ..constants import CHANNELS
from ..errors import FrameError, SchemaError
from ..fsutil import atomic_save_npy, atomic_write_json, crc32, load_npy, read_json, safe_join
from ..geometry.frames import Camera, Projector
from ..geometry.mesh import Mesh, load_mesh
from ..specs.cameras import opencv_camera
from .exr import read_frame, read_rgb, write_frame, write_rgb

FORMAT = "disco-capture"
SCHEMA_VERSION = 1


@dataclass
class View:
    """One view = (camera position, turntable angle). Poses are in the world (turntable) frame."""

    index: int
    camera_index: int
    turntable_deg: float
    camera: Camera
    projector: Projector
    lasers: np.ndarray  # (k,) int64 laser-grid indices captured in this view (sorted)
    lit_image: str  # relative path

    def to_dict(self) -> dict:
        return {"index": self.index, "camera_index": self.camera_index, "turntable_deg": self.turntable_deg,
                "camera": self.camera.to_dict(), "projector": self.projector.to_dict(),
                "lasers": self.lasers.tolist(), "lit_image": self.lit_image}

    @staticmethod
    def from_dict(d: dict) -> "View":
        return View(int(d["index"]), int(d["camera_index"]), float(d["turntable_deg"]),
                    Camera.from_dict(d["camera"]), Projector.from_dict(d["projector"]),
                    np.asarray(d["lasers"], dtype=np.int64), str(d["lit_image"]))


def frame_relpath(view: int, color: str, laser: int) -> str:
    return f"frames/v{view:03d}/{color}_{laser:05d}.exr"


def frame_crc(path: str | Path) -> int:
    return crc32(Path(path).read_bytes())


@dataclass
class Manifest:
    """The parsed, validated ``manifest.json``."""

    root: Path
    raw: dict
    views: list[View]
    laser_grid: np.ndarray  # (L, 2)
    lasers: list[dict]  # [{"name", "wavelength_nm", "power_mw"}] in channel order
    eta: float
    value_per_radiance: float  # frame value = radiance (mW mm^-2 sr^-1) * this
    white_balance: np.ndarray  # (3,) multiply channel values by this after dividing by power
    beam_radius_mm: float

    @property
    def colors(self) -> list[str]:
        return [l["name"] for l in self.lasers]


def _require(d: dict, keys, where: str):
    missing = [k for k in keys if k not in d]
    if missing:
        raise SchemaError(f"missing fields {missing}", where, "re-create the dataset with `disco simulate` or `disco acquire`")


#: the keys of a view and its projector (refused otherwise, with a "did you mean"; the camera's:
#: :data:`~disco_core.specs.cameras.OPENCV_CAMERA_KEYS`)
_VIEW_KEYS = ("index", "camera_index", "turntable_deg", "camera", "projector", "lasers", "lit_image")
_PROJECTOR_KEYS = ("position", "R")
#: the manifest's top-level keys (refused otherwise, with a "did you mean"): what the writers (the virtual
#: rig, the real rig's journal, calibration, drift correction, online processing) put there
MANIFEST_KEYS = ("format", "schema_version", "units", "mesh", "laser_grid", "lasers", "views", "eta",
                 "value_per_radiance", "white_balance", "frame_storage", "beam_radius_mm", "acquisition_order",
                 "frame_pattern", "turntable_axis", "effects", "provenance", "reference", "camera_model",
                 "acquisition", "calibration", "drift_correction")
#: the physical ranges of the manifest's numbers
ETA_RANGE = (1.0, 3.0)
BEAM_RADIUS_MAX_MM = 50.0
LASER_POWER_MAX_MW = 1e4


def _camera(d: dict, where: str) -> Camera:
    return Camera(*opencv_camera(d, where))


def _view(d, i: int, n_grid: int, root: Path, where: str) -> View:
    w = f"{where} view {i}"
    if not isinstance(d, dict):
        raise SchemaError(f"view {i} is {type(d).__name__}, expected a table", where)
    schema.known_keys(d, _VIEW_KEYS, w)
    index = schema.number(d, "index", w, 0, 1e9, integer=True)
    if index != i:
        raise SchemaError(f"view {i} has index {index}", where, "views are listed in index order 0, 1, ...")
    cam = _camera(schema.table(d, "camera", w), f"{w} camera")
    pj = schema.table(d, "projector", w)
    schema.known_keys(pj, _PROJECTOR_KEYS, f"{w} projector")
    projector = Projector(schema.array(pj, "position", f"{w} projector", (3,)), schema.rotation(pj, "R", f"{w} projector"))
    lasers = schema.items(d, "lasers", w)
    if any(isinstance(x, bool) or not isinstance(x, int) or not 0 <= x < n_grid for x in lasers):
        raise SchemaError(f"'lasers' must be laser-grid indices (integers in [0, {n_grid}))", w)
    lasers = np.asarray(lasers, np.int64)
    if lasers.size and (lasers.min() < 0 or lasers.max() >= n_grid):
        raise SchemaError(f"view {i} names laser positions outside the grid of {n_grid}", where)
    if lasers.size and np.any(np.diff(lasers) <= 0):
        raise SchemaError(f"view {i}'s laser positions are not sorted and distinct", where)
    lit = schema.text(d, "lit_image", w)
    safe_join(root, lit, w)
    return View(index, schema.number(d, "camera_index", w, 0, 1e6, integer=True),
                schema.number(d, "turntable_deg", w, -3600.0, 3600.0), cam, projector, lasers, lit)


def read_manifest(root: str | Path) -> Manifest:
    """Parse and validate ``root/manifest.json``: version, fields, types, physical ranges (:mod:`..schema`),
    poses (orthonormal rotations, intrinsic matrices), paths inside ``root``."""
    root = Path(root)
    mpath = root / "manifest.json"
    raw = read_json(mpath, strict=True)
    where = str(mpath)
    if raw.get("format") != FORMAT:
        raise SchemaError(f"format is {raw.get('format')!r}, expected {FORMAT!r}", where)
    ver = raw.get("schema_version")
    if ver != SCHEMA_VERSION or isinstance(ver, bool):
        raise SchemaError(f"unknown schema_version {ver!r} (this disco reads {SCHEMA_VERSION})", where,
                          "upgrade disco or re-export the dataset")
    schema.known_keys(raw, MANIFEST_KEYS, where)
    _require(raw, ["units", "mesh", "laser_grid", "lasers", "views", "eta", "value_per_radiance",
                   "white_balance", "frame_storage"], where)
    if raw["units"] != "mm":
        raise SchemaError(f"units {raw['units']!r}; datasets are stored in 'mm'", where)
    safe_join(root, schema.text(raw, "mesh", where), where)
    grid = load_npy(safe_join(root, schema.text(raw, "laser_grid", where), where))
    if grid.ndim != 2 or grid.shape[1] != 2 or grid.dtype.kind != "f" or not np.all(np.isfinite(grid)):
        raise SchemaError(f"laser grid has shape {grid.shape} {grid.dtype}, expected finite (L, 2) floats", where)
    lasers = schema.items(raw, "lasers", where)
    if [l.get("name") if isinstance(l, dict) else None for l in lasers] != list(CHANNELS):
        raise SchemaError(f"lasers must be {list(CHANNELS)} in that order", where)
    for l in lasers:
        schema.number(l, "power_mw", f"{where} laser {l['name']}", 0.0, LASER_POWER_MAX_MW, open_lo=True)
    views = [_view(vd, i, len(grid), root, where) for i, vd in enumerate(schema.items(raw, "views", where, 1))]
    eta = schema.number(raw, "eta", where, *ETA_RANGE)
    vpr = schema.number(raw, "value_per_radiance", where, 1e-30, 1e30)  # no subnormals: 1/vpr must stay finite
    wb = schema.array(raw, "white_balance", where, (3,))
    if not np.all(wb > 0):
        raise SchemaError("white_balance must be three positive numbers", where)
    beam = schema.number(raw, "beam_radius_mm", where, 0.0, BEAM_RADIUS_MAX_MM, default=0.0)
    fs = schema.table(raw, "frame_storage", where)
    if fs.get("dtype") not in ("half", "float") or fs.get("compression") not in ("none", "rle", "zips", "zip", "piz"):
        raise SchemaError(f"frame_storage {fs!r}", where, "dtype 'half' or 'float', compression none/rle/zips/zip/piz")
    for key in ("effects", "acquisition", "reference", "camera_model", "provenance"):
        if key in raw and not isinstance(raw[key], list if key == "effects" else dict):
            raise SchemaError(f"{key!r} is {type(raw[key]).__name__}, expected a {'list' if key == 'effects' else 'table'}",
                              where)
    return Manifest(root, raw, views, grid.astype(np.float64), lasers, eta, vpr, wb, beam)


class CaptureDataset:
    """Read access to a capture folder; frames are streamed in batches, never all loaded."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        if not self.root.is_dir():
            raise SchemaError("capture folder not found", str(self.root))
        self.manifest = read_manifest(self.root)
        self._mesh: Mesh | None = None
        #: check every frame read against its journaled CRC-32 (processing reads each frame once or twice)
        self.verify_crc = True
        self._crcs: dict | None = None
        self._folders_ok: set[int] = set()  # views whose frame folder was checked to lie inside the capture

    @property
    def views(self) -> list[View]:
        return self.manifest.views

    @property
    def mesh(self) -> Mesh:
        if self._mesh is None:
            self._mesh = load_mesh(safe_join(self.root, self.manifest.raw["mesh"]), unit="mm")
        return self._mesh

    def frame_path(self, view: int, color: str, laser: int) -> Path:
        return self.root / frame_relpath(view, color, laser)

    def _check_view_folder(self, view: int) -> None:
        """The view's frame folder must lie inside the capture (a symlink out of it is refused)."""
        if view not in self._folders_ok:
            safe_join(self.root, f"frames/v{view:03d}", str(self.root / "manifest.json"))
            self._folders_ok.add(view)

    def frame_crcs(self, view: int, color: str) -> np.ndarray:
        """``(L,) int64`` the journaled CRC-32 of each laser position's frame of (view, colour); -1 where
        the journal has none (yet: a capture being acquired)."""
        if self._crcs is None:
            L = len(self.manifest.laser_grid)
            crcs: dict = {}
            # no journal: nothing to check against (`disco validate` reports it); a corrupt one raises
            entries = self.journal() if (self.root / "journal.jsonl").is_file() else []
            for e in entries:
                if "event" not in e and "file" in e:
                    a = crcs.setdefault((e["view"], e["color"]), np.full(L, -1, np.int64))
                    if 0 <= e["laser"] < L:
                        a[e["laser"]] = e["crc32"]
            self._crcs = crcs
        return self._crcs.get((int(view), str(color)), np.full(len(self.manifest.laser_grid), -1, np.int64))

    def read_frames(self, view: int, color: str, lasers) -> np.ndarray:
        """``(len(lasers), H, W) float32`` frames of one view and colour; each checked against its journaled
        CRC-32 (``verify_crc``) and refused when it is a symbolic link (every frame is a file of the
        capture)."""
        cam = self.views[view].camera
        self._check_view_folder(view)
        crcs = self.frame_crcs(view, color) if self.verify_crc else None
        out = np.empty((len(lasers), cam.height, cam.width), np.float32)
        for j, l in enumerate(lasers):
            p = self.frame_path(view, color, int(l))
            if p.is_symlink():
                raise FrameError("frame is a symbolic link", str(p), "copy the frame into the capture folder")
            c = None if crcs is None or crcs[int(l)] < 0 else int(crcs[int(l)])
            a = read_frame(p, (cam.height, cam.width), out[j], c)
            if not np.may_share_memory(a, out):  # decoded elsewhere (not a plain frame): copy it in
                out[j] = a
        return out

    def iter_frames(self, view: int, color: str, batch: int = 256) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """Yield ``(laser indices (b,), frames (b, H, W) float32)`` in acquisition order."""
        lasers = self.views[view].lasers
        for s in range(0, len(lasers), batch):
            idx = lasers[s:s + batch]
            yield idx, self.read_frames(view, color, idx)

    def lit_image(self, view: int) -> np.ndarray:
        v = self.views[view]
        return read_rgb(safe_join(self.root, v.lit_image), (v.camera.height, v.camera.width))

    def journal(self) -> list[dict]:
        """Parsed journal lines; a truncated last line (crash while appending) is ignored."""
        p = self.root / "journal.jsonl"
        if not p.is_file():
            raise SchemaError("journal.jsonl is missing", str(self.root))
        out = []
        try:
            lines = p.read_text(encoding="utf-8").splitlines()
        except UnicodeDecodeError as exc:
            raise SchemaError(f"journal is not UTF-8 text ({exc})", str(p), "restore it from a backup") from exc
        for i, line in enumerate(lines):
            try:
                e = json.loads(line)
            except (json.JSONDecodeError, RecursionError):
                if i == len(lines) - 1:
                    break
                raise SchemaError(f"journal line {i + 1} is not JSON", str(p))
            if not isinstance(e, dict):
                raise SchemaError(f"journal line {i + 1} is {line[:40]!r}, not a JSON object", str(p))
            if "file" in e and (not isinstance(e["file"], str) or not isinstance(e.get("crc32"), int)
                                or isinstance(e.get("crc32"), bool)):
                raise SchemaError(f"journal line {i + 1} has no file name and integer crc32", str(p))
            if "event" not in e and "file" in e and not (isinstance(e.get("view"), int) and isinstance(e.get("laser"), int)
                                                        and isinstance(e.get("color"), str)):
                raise SchemaError(f"journal line {i + 1}: a frame's view, colour and laser are missing or mistyped",
                                  str(p))
            out.append(e)
        return out

    def check_coverage(self) -> int:
        """Every frame the manifest's views list is journaled (a deleted view or frame is named); returns
        the number of laser frames."""
        got = {(int(e["view"]), str(e["color"]), int(e["laser"])) for e in self.journal()
               if "event" not in e and {"view", "color", "laser"} <= set(e)}
        n = 0
        for v in self.views:
            for c in self.manifest.colors:
                for l in v.lasers:
                    n += 1
                    if (v.index, c, int(l)) not in got:
                        raise FrameError(f"view {v.index} colour {c} laser {int(l)} is in the manifest but not in the "
                                         f"journal", str(self.root / "journal.jsonl"),
                                         "resume the acquisition (`disco acquire ... --resume`) or re-simulate")
        return n

    def verify(self) -> None:
        """Check every journaled frame exists with its CRC (``disco validate``). A capture whose laser frames
        were discarded after online processing (``acquisition.frames = "discarded"``) has only its lit images
        checked."""
        acq = self.manifest.raw.get("acquisition")
        discarded = isinstance(acq, dict) and acq.get("frames") == "discarded"
        for e in self.journal():
            if "file" in e:
                if discarded and str(e["file"]).startswith("frames/"):
                    continue
                p = safe_join(self.root, e["file"])
                if not p.is_file():
                    raise FrameError("journaled frame is missing", str(p))
                if frame_crc(p) != e["crc32"]:
                    raise FrameError("frame checksum differs from the journal (corrupt)", str(p))


def ref_relpath(view: int, color: str, n: int) -> str:
    """A reference-spot frame (drift monitoring): the ``n``-th revisit of ``color`` in ``view``."""
    return f"frames/v{view:03d}/ref_{color}_{n:04d}.exr"


def fsync_path(path: str | Path) -> None:
    """Flush a file's data and its folder entry to disk (a committed file survives a power loss)."""
    path = Path(path)
    with open(path, "rb") as f:
        os.fsync(f.fileno())
    try:
        fd = os.open(path.parent, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass                        # some file systems cannot fsync a folder; the data itself is synced
    finally:
        os.close(fd)


@dataclass
class CaptureWriter:
    """Writes a dataset in acquisition order: manifest, mesh, grid, lit images, frames, journal.

    ``durable=True`` (the acquisition runner): every file is fsynced before its journal line, and the
    journal after it — the journal line is the commit record of its file. ``start_seq``: the next frame
    ``seq`` when appending to an existing journal (resume).
    """

    root: Path
    storage: str = "half"
    compression: str = "rle"
    durable: bool = False
    start_seq: int = 0
    _journal: object = field(default=None, repr=False)
    _seq: int = 0

    def __post_init__(self):
        self.root = Path(self.root)
        self.root.mkdir(parents=True, exist_ok=True)
        self._seq = int(self.start_seq)
        self._journal = open(self.root / "journal.jsonl", "a", encoding="utf-8")

    def write_static(self, mesh: Mesh, laser_grid: np.ndarray) -> None:
        mesh.trimesh.export(self.root / "mesh.ply")
        atomic_save_npy(self.root / "laser_grid.npy", np.asarray(laser_grid, np.float64))

    def _commit(self, rel: str, entry: dict) -> None:
        if self.durable:
            fsync_path(self.root / rel)
        self._log({**entry, "file": rel, "crc32": frame_crc(self.root / rel)})
        if self.durable:
            self.sync()

    def write_lit(self, view: int, rgb: np.ndarray) -> str:
        rel = f"lit/v{view:03d}.exr"
        write_rgb(self.root / rel, rgb, "half", "zips")
        self._commit(rel, {"event": "lit", "view": view})
        return rel

    def write_frame(self, view: int, color: str, laser: int, image: np.ndarray, t_s: float) -> None:
        rel = frame_relpath(view, color, laser)
        write_frame(self.root / rel, image, self.storage, self.compression)
        self._commit(rel, {"seq": self._seq, "view": view, "color": color, "laser": int(laser), "t_s": round(t_s, 4)})
        self._seq += 1

    def write_ref(self, view: int, color: str, n: int, laser: int, image: np.ndarray, t_s: float) -> str:
        """A reference-spot frame: journal ``{"event": "ref", "view", "channel", "n", "laser", "t_s", ...}``."""
        rel = ref_relpath(view, color, n)
        write_frame(self.root / rel, image, self.storage, self.compression)
        self._commit(rel, {"event": "ref", "view": view, "channel": color, "n": int(n), "laser": int(laser),
                           "t_s": round(t_s, 4)})
        return rel

    def log_event(self, entry: dict) -> None:
        """An entry without a file (acquisition sessions, device faults); synced when durable."""
        self._log(entry)
        if self.durable:
            self.sync()

    def _log(self, entry: dict) -> None:
        self._journal.write(json.dumps(entry) + "\n")

    def sync(self) -> None:
        self._journal.flush()
        os.fsync(self._journal.fileno())

    def write_manifest(self, manifest: dict) -> None:
        manifest = {"format": FORMAT, "schema_version": SCHEMA_VERSION, **manifest}
        atomic_write_json(self.root / "manifest.json", manifest)

    def close(self) -> None:
        if self._journal is not None:
            self.sync()
            self._journal.close()
            self._journal = None
