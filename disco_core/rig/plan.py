"""The scan plan: what the rig captures, in which order, at which pace (paper §4, Figure 3).

A plan (TOML, ``format = "disco-plan"``, documented in docs/rig.md) names the object (mesh, eta), the
camera positions (intrinsics and pose in the lab frame), the turntable angles of each view, the galvo's
laser grid, the colours, the pacing (frames per second — the paper ran at 15 — laser warm-up after a
colour change, galvo settle time) and the reference-spot revisits used to monitor laser drift. The real
rig and the virtual rig run the same plan: :func:`plan_from_scene` makes one from a scene file with
exactly the views, grid and laser positions :func:`disco_core.simulate.rig.simulate_capture` captures.

:meth:`ScanPlan.items` lays the plan out in the acquisition order of Figure 3 — for each camera
position, for each turntable angle: the lit image, then for each colour, for each laser position, one
frame — with the reference frames inserted, each item with a nominal time (the virtual rig's clock and
the estimate shown before a scan).

Departures from the paper: the reference revisits are this project's addition (the paper names laser
drift as its main colour artefact and assumes constant power, §4.4).
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..constants import (ACQUISITION_FPS, CHANNELS, LASER_WAVELENGTHS_NM, SIM_CAMERA_MOVE_S,
                         SIM_LASER_WARMUP_S, SIM_TURNTABLE_MOVE_S)
from ..errors import InputError
from ..tomlio import toml_value
from ..geometry.frames import Camera, Projector, intrinsics, look_at

PLAN_FORMAT = "disco-plan"
PLAN_SCHEMA_VERSION = 1
STORAGES = ("half", "float")
COMPRESSIONS = ("none", "rle", "zips", "zip", "piz")


@dataclass(frozen=True)
class Pacing:
    """``fps``: laser frames per second; ``laser_warmup_s``: wait after a laser is switched on;
    ``galvo_settle_s``: extra wait after the galvo reports settled; ``turntable_move_s`` /
    ``camera_move_s``: nominal pauses (the estimate and the virtual clock; the real ones are measured)."""

    fps: float = ACQUISITION_FPS
    laser_warmup_s: float = SIM_LASER_WARMUP_S
    galvo_settle_s: float = 0.0
    turntable_move_s: float = SIM_TURNTABLE_MOVE_S
    camera_move_s: float = SIM_CAMERA_MOVE_S


@dataclass(frozen=True)
class PlanView:
    """One view: camera position ``camera_index`` at ``turntable_deg``; ``lasers (k,) int64`` grid indices."""

    index: int
    camera_index: int
    turntable_deg: float
    lasers: np.ndarray


@dataclass(frozen=True)
class Item:
    """One capture of the plan, in acquisition order. ``kind``: ``lit`` | ``frame`` | ``ref``; ``laser``:
    grid index (frame, ref); ``n``: the reference frame's number within (view, colour); ``t_nominal``: s."""

    n_item: int
    kind: str
    view: int
    color: str | None = None
    laser: int | None = None
    n: int | None = None
    t_nominal: float = 0.0

    @property
    def key(self) -> tuple:
        """Identity in the journal: ``("lit", v)``, ``("frame", v, c, laser)``, ``("ref", v, c, n)``."""
        if self.kind == "lit":
            return ("lit", self.view)
        if self.kind == "frame":
            return ("frame", self.view, self.color, self.laser)
        return ("ref", self.view, self.color, self.n)

    def label(self) -> str:
        """A human name, e.g. ``view 2 colour g laser 17``."""
        if self.kind == "lit":
            return f"view {self.view} lit image"
        what = (f"laser {self.laser}" if self.kind == "frame" else f"reference spot {self.n} (laser {self.laser})"
                if self.laser is not None and self.laser >= 0 else f"reference target {self.n}")
        return f"view {self.view} colour {self.color} {what}"

    def seed_key(self) -> tuple[int, ...]:
        """Non-negative integers naming the item (seeds a virtual camera's noise)."""
        c = -1 if self.color is None else CHANNELS.index(self.color)
        return ({"lit": 0, "frame": 1, "ref": 2}[self.kind], self.view, c + 1,
                (self.laser if self.laser is not None else -1) + 1, (self.n if self.n is not None else -1) + 1)


@dataclass
class ScanPlan:
    """A parsed scan plan. Poses are in the lab frame (= world frame at turntable angle 0)."""

    name: str
    mesh_path: Path | None
    eta: float
    cameras: list[Camera]
    projector: Projector
    grid: np.ndarray                      # (L, 2) float64 radians
    views: list[PlanView]
    colors: tuple[str, ...] = CHANNELS
    laser_power_mw: np.ndarray = field(default_factory=lambda: np.full(3, 10.0))
    laser_wavelength_nm: np.ndarray = field(default_factory=lambda: np.array(LASER_WAVELENGTHS_NM))
    beam_radius_mm: float = 1.0
    value_per_radiance: float = 1.0
    white_balance: np.ndarray = field(default_factory=lambda: np.ones(3))
    pacing: Pacing = field(default_factory=Pacing)
    reference_every: int = 0
    reference_laser: int = -1
    reference_deflection: np.ndarray | None = None   # (2,) radians: a reference target off the grid (a tile)
    storage: str = "half"
    compression: str = "rle"
    lit_prompt: bool = False
    scene_path: Path | None = None
    effects: tuple[str, ...] | None = None
    grid_spec: dict | None = None          # how the grid was given (for writing it back)
    source: Path | None = None
    mesh_obj: object = None                # the Mesh, when the plan was made in memory (plan_from_scene)

    def mesh(self):
        """The object's :class:`~disco_core.geometry.mesh.Mesh` (mm, turntable frame)."""
        if self.mesh_obj is None:
            from ..geometry.mesh import load_mesh

            if not Path(self.mesh_path).is_file():
                raise InputError("the plan's mesh file is missing", str(self.mesh_path),
                                 "fix [object] mesh in the plan (a path relative to the plan file)")
            self.mesh_obj = load_mesh(self.mesh_path, unit="mm")
        return self.mesh_obj

    # ----------------------------------------------------------------- layout
    def reference_spot(self, view: PlanView) -> int:
        """Grid index of the view's reference spot: ``reference_laser``, or (-1) the view's captured spot
        nearest the grid's centre; -1 when the reference is a target off the grid (``reference_deflection``)."""
        if self.reference_deflection is not None:
            return -1
        if self.reference_laser >= 0:
            return int(self.reference_laser)
        if len(view.lasers) == 0:
            return 0
        c = 0.5 * (self.grid.min(0) + self.grid.max(0))
        d = np.linalg.norm(self.grid[view.lasers] - c, axis=1)
        return int(view.lasers[int(np.argmin(d))])

    def deflection(self, item: Item) -> np.ndarray:
        """``(2,)`` radians the galvo is set to for ``item`` (a frame or a reference)."""
        if item.kind == "ref" and (item.laser is None or item.laser < 0):
            return np.asarray(self.reference_deflection, np.float64)
        return self.grid[int(item.laser)]

    def items(self) -> list[Item]:
        """Every capture in acquisition order (Figure 3) with its nominal time (s).

        Per view: the lit image (one frame time), then per colour the warm-up, and the colour's frames at
        ``fps``; with ``reference_every = N`` a reference frame opens the colour and follows every N laser
        frames (and the last). Pauses between views: ``turntable_move_s``, or ``camera_move_s`` when the
        camera position changes. Without references the times equal ``simulate_capture``'s.
        """
        p = self.pacing
        dt = 1.0 / p.fps
        t = 0.0
        out: list[Item] = []
        prev_cam = None
        for v in self.views:
            if prev_cam is not None:
                t += p.camera_move_s if v.camera_index != prev_cam else p.turntable_move_s
            prev_cam = v.camera_index
            out.append(Item(len(out), "lit", v.index, t_nominal=t))
            t += dt
            ref = self.reference_spot(v) if self.reference_every > 0 else None
            for color in self.colors:
                t += p.laser_warmup_s
                seq: list[tuple[str, int, int | None]] = []
                nref = 0
                for j, laser in enumerate(v.lasers):
                    if ref is not None and j % self.reference_every == 0:
                        seq.append(("ref", ref, nref))
                        nref += 1
                    seq.append(("frame", int(laser), None))
                if ref is not None:
                    seq.append(("ref", ref, nref))
                times = t + dt * np.arange(len(seq))
                for (kind, laser, n), ti in zip(seq, times):
                    out.append(Item(len(out), kind, v.index, color, laser, n, float(ti)))
                t += dt * len(seq)
        return out

    def duration_s(self) -> float:
        """Nominal duration of the whole scan (s)."""
        it = self.items()
        return (it[-1].t_nominal + 1.0 / self.pacing.fps) if it else 0.0

    def estimate(self) -> dict:
        """What a technician wants to know before starting: frames, time, disk."""
        it = self.items()
        n_frames = sum(1 for i in it if i.kind == "frame")
        n_ref = sum(1 for i in it if i.kind == "ref")
        px = [self.cameras[v.camera_index].width * self.cameras[v.camera_index].height for v in self.views]
        per_px = 2 if self.storage == "half" else 4
        ratio = {"none": 1.0, "rle": 0.8, "zips": 0.45, "zip": 0.35, "piz": 0.4}[self.compression]
        disk = sum(p * per_px * ratio * (len(v.lasers) * len(self.colors)) + p * 6 for p, v in zip(px, self.views))
        disk += sum(px) / max(len(px), 1) * per_px * ratio * n_ref
        return {"views": len(self.views), "laser_positions": int(len(self.grid)), "frames": n_frames,
                "reference_frames": n_ref, "lit_images": len(self.views), "duration_s": round(self.duration_s(), 1),
                "disk_bytes_approx": int(disk)}

    def fingerprint(self) -> str:
        """SHA-256 of everything that decides the captured data (names and pacing excluded), so that a
        resume can refuse another plan."""
        h = hashlib.sha256()
        for a in (self.grid, *(c.K for c in self.cameras), *(c.R for c in self.cameras),
                  *(c.t for c in self.cameras), self.projector.position, self.projector.R):
            h.update(np.ascontiguousarray(a, np.float64).tobytes())
        for v in self.views:
            h.update(f"{v.index},{v.camera_index},{v.turntable_deg!r};".encode())
            h.update(np.ascontiguousarray(v.lasers, np.int64).tobytes())
        if self.reference_deflection is not None:
            h.update(np.ascontiguousarray(self.reference_deflection, np.float64).tobytes())
        h.update(repr((self.colors, self.reference_every, self.reference_laser, self.storage, self.compression,
                       [(c.width, c.height) for c in self.cameras])).encode())
        return h.hexdigest()

    # ----------------------------------------------------------------- TOML
    def to_toml(self) -> str:
        """The plan as TOML text (relative paths stay relative to the plan's folder)."""
        def rel(p: Path | None) -> str | None:
            if p is None:
                return None
            if self.source is not None:
                try:
                    return str(Path(p).resolve().relative_to(self.source.resolve().parent))
                except ValueError:
                    pass
            return str(p)

        L = [f'format = "{PLAN_FORMAT}"', f"schema_version = {PLAN_SCHEMA_VERSION}", f"name = {_t(self.name)}", "",
             "[object]", f"mesh = {_t(rel(self.mesh_path))}", f"eta = {_t(self.eta)}"]
        if self.scene_path is not None:
            L.append(f"scene = {_t(rel(self.scene_path))}")
        if self.effects is not None:
            L.append(f"effects = {_t(list(self.effects))}")
        L += ["", "[lasers]", f"colors = {_t(list(self.colors))}", f"power_mw = {_t(self.laser_power_mw)}",
              f"wavelength_nm = {_t(self.laser_wavelength_nm)}", f"beam_radius_mm = {_t(self.beam_radius_mm)}",
              "", "[photometry]", f"value_per_radiance = {_t(self.value_per_radiance)}",
              f"white_balance = {_t(self.white_balance)}",
              "", "[projector]", f"position = {_t(self.projector.position)}", f"R = {_t(self.projector.R)}",
              "", "[grid]"]
        spec = self.grid_spec or {"deflections_rad": self.grid}
        L += [f"{k} = {_t(v)}" for k, v in spec.items()]
        for c in self.cameras:
            L += ["", "[[cameras]]", f"width = {c.width}", f"height = {c.height}", f"K = {_t(c.K)}",
                  f"R = {_t(c.R)}", f"t = {_t(c.t)}"]
        for v in self.views:
            L += ["", "[[views]]", f"camera = {v.camera_index}", f"turntable_deg = {_t(v.turntable_deg)}",
                  f"lasers = {_t(v.lasers)}"]
        p = self.pacing
        L += ["", "[pacing]", f"fps = {_t(p.fps)}", f"laser_warmup_s = {_t(p.laser_warmup_s)}",
              f"galvo_settle_s = {_t(p.galvo_settle_s)}", f"turntable_move_s = {_t(p.turntable_move_s)}",
              f"camera_move_s = {_t(p.camera_move_s)}",
              "", "[reference]", f"every = {self.reference_every}", f"laser = {self.reference_laser}"]
        if self.reference_deflection is not None:
            L.append(f"deflection_rad = {_t(self.reference_deflection)}")
        L += [
              "", "[storage]", f"dtype = {_t(self.storage)}", f"compression = {_t(self.compression)}",
              "", "[lit]", f"prompt = {_t(self.lit_prompt)}"]
        return "\n".join(L) + "\n"

    def write(self, path: str | Path) -> Path:
        """Write the plan as TOML (atomically); relative paths are made relative to ``path``'s folder. A
        plan made in memory (:func:`plan_from_scene`) first writes its mesh beside it (``STEM_mesh.ply``)."""
        from ..fsutil import atomic_write_bytes

        path = Path(path)
        if self.mesh_obj is not None and (self.mesh_path is None or not Path(self.mesh_path).is_file()):
            self.mesh_path = path.with_name(path.stem + "_mesh.ply")
            self.mesh_obj.trimesh.export(self.mesh_path)
        old, self.source = self.source, path
        try:
            text = self.to_toml()
        finally:
            self.source = old
        atomic_write_bytes(path, text.encode("utf-8"))
        return path


def _t(v) -> str:
    return toml_value(v, "a plan")


# ------------------------------------------------------------------------------------------- from a scene

def plan_from_scene(scene, reference_every: int = 0, pacing: Pacing | None = None) -> ScanPlan:
    """The plan of the virtual rig's capture of ``scene`` (a :class:`disco_core.simulate.scene.Scene`):
    the same views (camera outer, turntable inner), laser grid (bit for bit) and, per view, the laser
    positions whose beam hits the object, as :func:`disco_core.simulate.rig.simulate_capture`. A scene
    with ``laser_drift`` gets simulate_capture's reference revisits of its grey tile (``reference_every``
    from the scene, the tile's deflection); otherwise ``reference_every`` revisits a spot on the object."""
    from ..geometry.frames import projector_lab_to_world
    from ..geometry.raycast import first_hits
    from ..simulate.rig import lab_projector, laser_grid

    grid = laser_grid(scene)
    proj = lab_projector(scene)
    # the grid spec laser_grid() used (same arithmetic), so the plan file stays small and exact
    v = scene.mesh.vertices
    c = np.array([0.0, 0.0, 0.5 * (v[:, 2].min() + v[:, 2].max())])
    r = float(np.linalg.norm(v - c, axis=1).max())
    d = float(np.linalg.norm(c - proj.position))
    step = scene.grid_step_mm / float(np.linalg.norm(scene.projector_target - proj.position))
    n = int(np.ceil(np.arcsin(r / d) / step)) + 1
    spec = {"center_rad": proj.deflections_towards(c[None])[0], "step_rad": step, "n": [2 * n + 1, 2 * n + 1]}
    from .plan_toml import _R, _grid

    g2, _ = _grid(_R(spec, "plan_from_scene", "grid"), Path("."))
    if g2.shape != grid.shape or not np.array_equal(g2, grid):
        spec = {"deflections_rad": grid}
    cameras = [Camera(intrinsics(cs.width, cs.height, cs.fov_x_deg), *look_at(cs.position, cs.target), cs.width,
                      cs.height) for cs in scene.cameras]
    hits = {}
    views = []
    for ci in range(len(cameras)):
        for deg in scene.turntable_deg:
            if deg not in hits:
                p = projector_lab_to_world(proj, np.radians(deg))
                hits[deg] = np.flatnonzero(first_hits(scene.mesh, *p.rays(grid))[0]).astype(np.int64)
            views.append(PlanView(len(views), ci, float(deg), hits[deg]))
    ref_defl = None
    if scene.has("laser_drift"):              # the virtual rig's drift reference tile (simulate.rig, calibrate)
        from ..simulate.rig import _reference_tile, view_poses

        tile, reference_every = _reference_tile(scene, view_poses(scene))
        ref_defl = np.asarray(tile.deflection, np.float64)
    return ScanPlan(
        name=scene.name, mesh_path=None, mesh_obj=scene.mesh, reference_deflection=ref_defl,
        eta=float(scene.material.eta), cameras=cameras, projector=proj,
        grid=grid, views=views, laser_power_mw=np.asarray(scene.laser_power_mw, float),
        laser_wavelength_nm=np.asarray(scene.laser_wavelength_nm, float), beam_radius_mm=float(scene.beam_radius_mm),
        value_per_radiance=float(scene.camera_model.value_per_radiance), pacing=pacing or Pacing(),
        reference_every=int(reference_every), storage=scene.frame_storage, compression=scene.frame_compression,
        scene_path=Path(scene.path), effects=tuple(scene.effects), grid_spec=spec)


from .plan_toml import load_plan, plan_from_dict  # noqa: E402  (the TOML side of the plan)

__all__ = ["Item", "Pacing", "PlanView", "ScanPlan", "load_plan", "plan_from_dict", "plan_from_scene"]
