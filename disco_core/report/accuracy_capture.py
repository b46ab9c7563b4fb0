"""Capture variants for ``disco bench accuracy`` (:mod:`.accuracy_bench`): the bench rig, decimated
meshes and subsets of a capture's views (the capture format of DESIGN.md "Formats").

- :func:`bench_scene`: the demo scene (cow, material, held-out lights and camera) with a smaller rig
  (:data:`BENCH_RIG`: fewer turntable angles, a coarser laser grid) so one capture simulates in well
  under a minute; :data:`QUICK_RIG` for ``--quick``.
- :func:`decimate`: quadric decimation (the ``fast-simplification`` library through trimesh, a job
  better done by a library) to a vertex count, the genus kept.
- :func:`spread_views`: which views of a capture to keep, spread over turntable angles, then cameras.
- :func:`capture_subset`: a new capture folder with some of the views (renumbered) and, optionally,
  another mesh: frames and lit images are hard links (copies where linking fails), manifest and
  journal rewritten, so it validates and processes as a capture of its own. Processing a fine
  capture on a decimated mesh is the workflow of a user with a lighter model of a scanned object:
  frames, cameras and projector are the capture's, the spots are found on the coarse mesh.
"""
from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path

import numpy as np

from ..errors import InputError, MeshError
from ..fsutil import atomic_write_bytes, atomic_write_json

#: the bench rig: (cameras of the demo scene) x these turntable angles, laser grid step (mm), frame size
BENCH_RIG = {"turntable_deg": (0.0, 90.0, 180.0, 270.0), "grid_step_mm": 1.6, "frame": (160, 128)}
#: ``--quick``: a smoke test of every stage (a few points, one light)
QUICK_RIG = {"turntable_deg": (0.0, 180.0), "grid_step_mm": 2.4, "frame": (128, 104)}


def bench_scene(scene=None, rig: dict | None = None):
    """The demo scene (or ``scene``) with the rig of ``rig`` (default :data:`BENCH_RIG`): the scene's
    cameras at ``frame`` pixels (same field of view), ``turntable_deg`` and ``grid_step_mm``."""
    from ..simulate.scene import default_scene_path, load_scene

    scene = load_scene(default_scene_path()) if scene is None else scene
    rig = BENCH_RIG if rig is None else rig
    w, h = rig["frame"]
    return dataclasses.replace(
        scene, camera=dataclasses.replace(scene.camera, width=int(w), height=int(h)),
        cameras=[dataclasses.replace(c, width=int(w), height=int(h)) for c in scene.cameras],
        turntable_deg=[float(a) for a in rig["turntable_deg"]], grid_step_mm=float(rig["grid_step_mm"]))


def decimate(mesh, n_vertices: int):
    """Quadric decimation of ``mesh`` to about ``n_vertices`` vertices (faces in proportion, so the
    genus is kept) -> a validated :class:`~disco_core.geometry.mesh.Mesh` in mm. The mesh itself
    when ``n_vertices`` is not below its vertex count."""
    from ..geometry.mesh import make_mesh

    if n_vertices >= mesh.n_vertices:
        return mesh
    if n_vertices < 4:
        raise InputError(f"cannot decimate to {n_vertices} vertices", mesh.name, "ask for at least 4")
    faces = int(round(mesh.n_faces * n_vertices / mesh.n_vertices))
    try:
        tm = mesh.trimesh.simplify_quadric_decimation(face_count=faces)
    except ImportError as exc:
        raise InputError(f"mesh decimation needs the fast-simplification package ({exc})", mesh.name,
                         "pip install fast-simplification") from exc
    tm.remove_unreferenced_vertices()
    if len(tm.faces) == 0:
        raise MeshError(f"decimation to {n_vertices} vertices left no faces", mesh.name, "ask for more vertices")
    return make_mesh(np.asarray(tm.vertices, np.float64), np.asarray(tm.faces, np.int64),
                     f"{mesh.name}_{len(tm.vertices)}v")


def spread_views(views, n: int) -> list[int]:
    """``n`` view indices spread over the turntable angles first, then the cameras (angles in
    bisection order 0, 180, 90, 270 ..., cameras alternating), sorted."""
    cams = sorted({v.camera_index for v in views})
    angles = sorted({round(v.turntable_deg, 6) for v in views})
    index = {(v.camera_index, round(v.turntable_deg, 6)): v.index for v in views}
    bis = []
    for k in range(len(angles)):  # bisection order of the angle indices
        frac = int("{:0{w}b}".format(k, w=max(1, len(angles).bit_length()))[::-1], 2)
        bis.append(frac)
    order_a = [a for _, a in sorted(zip(bis, range(len(angles))))]
    out: list[int] = []
    for r in range(len(cams)):
        for j, ai in enumerate(order_a):
            key = (cams[(j + r) % len(cams)], angles[ai])
            if key in index and index[key] not in out:
                out.append(index[key])
    out += [v.index for v in views if v.index not in out]
    return sorted(out[:max(1, int(n))])


def _link(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:  # another file system, or links not allowed: copy
        shutil.copy2(src, dst)


def capture_subset(capture, out, views: list[int] | None = None, mesh=None) -> Path:
    """A capture folder at ``out`` (new) holding the views ``views`` of ``capture`` (indices, renumbered
    0.. in that order; default all) and, if given, ``mesh`` in place of the capture's mesh. Frames and
    lit images are hard links (copies where linking fails); the manifest and the journal are
    rewritten for the new view numbers, so the folder validates as a capture of its own."""
    from ..capture.dataset import CaptureDataset, frame_relpath

    ds = CaptureDataset(capture)
    out = Path(out)
    if out.exists():
        raise InputError("output folder exists", str(out), "choose a new folder or delete it")
    keep = list(range(len(ds.views))) if views is None else [int(v) for v in views]
    bad = [v for v in keep if not 0 <= v < len(ds.views)]
    if bad or not keep:
        raise InputError(f"views {bad or keep} not in the capture's {len(ds.views)} views", str(ds.root))
    out.mkdir(parents=True)
    (out / "lit").mkdir()
    raw = json.loads(json.dumps(ds.manifest.raw))
    new_of = {old: new for new, old in enumerate(keep)}
    raw["views"] = []
    for new, old in enumerate(keep):
        vd = dict(ds.manifest.raw["views"][old])
        vd.update(index=new, lit_image=f"lit/v{new:03d}.exr")
        _link(ds.root / ds.views[old].lit_image, out / vd["lit_image"])
        fdir = out / Path(frame_relpath(new, "r", 0)).parent
        fdir.mkdir(parents=True)
        for f in (ds.root / Path(frame_relpath(old, "r", 0)).parent).iterdir():
            _link(f, fdir / f.name)
        raw["views"].append(vd)
    raw.setdefault("provenance", {})["subset_of"] = {"capture": str(ds.root.resolve()), "views": keep,
                                                     "mesh": None if mesh is None else mesh.name}
    shutil.copy2(ds.root / raw["laser_grid"], out / raw["laser_grid"])
    if mesh is None:
        shutil.copy2(ds.root / raw["mesh"], out / raw["mesh"])
    else:
        mesh.trimesh.export(out / raw["mesh"])
    lines = []
    for e in ds.journal():
        if e.get("view") in new_of:
            e = dict(e, view=new_of[e["view"]])
            if "color" in e:
                e["file"] = frame_relpath(e["view"], e["color"], int(e["laser"]))
            elif "file" in e:
                e["file"] = f"lit/v{e['view']:03d}.exr"
            lines.append(json.dumps(e))
    atomic_write_bytes(out / "journal.jsonl", ("\n".join(lines) + "\n").encode())
    atomic_write_json(out / "manifest.json", raw)
    return out


__all__ = ["BENCH_RIG", "QUICK_RIG", "bench_scene", "decimate", "spread_views", "capture_subset"]
