"""``disco validate PATH``: check a scene file, a capture folder or a model bundle and say what it is."""
from __future__ import annotations

from pathlib import Path

from .errors import InputError


def validate_path(path: Path, deep: bool = False) -> str:
    """Validate and return a one-paragraph summary; raises a ``DiscoError`` on the first problem. A capture:
    the manifest, the mesh, the journal's coverage of every frame, every file's checksum and the lit images;
    ``deep`` also decodes every frame. A bundle: model.json and every entry of F (cheap, always)."""
    path = Path(path)
    if path.is_file() and path.suffix == ".toml":
        from .simulate.realism_config import scene_realism
        from .simulate.scene import load_scene

        s = load_scene(path)
        r = scene_realism(s)
        return (f"scene {s.name!r}: mesh {s.mesh.n_vertices} vertices, {len(s.cameras)} cameras x "
                f"{len(s.turntable_deg)} turntable angles, effects {list(s.effects)}, "
                f"{len(s.eval_lights)} evaluation lights" + (", with a realism stage" if r is not None else ""))
    if (path / "manifest.json").is_file():
        from .capture.dataset import CaptureDataset

        ds = CaptureDataset(path)
        mesh = ds.mesh  # loads and checks the mesh
        ds.verify()
        n = ds.check_coverage()
        for v in ds.views:
            ds.lit_image(v.index)  # decodes: size, finiteness
        acq = ds.manifest.raw.get("acquisition")
        if isinstance(acq, dict) and acq.get("frames") == "discarded":
            return (f"capture {path}: {len(ds.views)} views, mesh {mesh.n_vertices} vertices, {n} laser frames "
                    f"processed online and discarded; lit images present with matching checksums")
        if deep:
            for v in ds.views:  # every frame decodes at its size with finite pixels
                for c in ds.manifest.colors:
                    for s in range(0, v.lasers.size, 64):
                        ds.read_frames(v.index, c, v.lasers[s:s + 64])
        return (f"capture {path}: {len(ds.views)} views, mesh {mesh.n_vertices} vertices, {n} frames, all journaled, "
                f"present with matching checksums" + (" and decodable" if deep else " (--deep decodes them)"))
    if (path / "model.json").is_file():
        import numpy as np

        from .model.bundle import load_bundle

        m = load_bundle(path)  # checks model.json's fields, every entry of F (finite, >= 0) and the textures
        return (f"model {path}: {m.mesh.n_vertices} vertices, F {m.meta['F']['dtype']}, "
                f"observed {float(np.mean(m.observed)):.1%}, lit {float(np.mean(m.lit)):.1%}")
    raise InputError("not a scene (.toml), capture folder (manifest.json) or model bundle (model.json)", str(path))
