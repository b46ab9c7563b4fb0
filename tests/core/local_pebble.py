"""Test helper: the small pebble scene (tests/data/pebble_scene.toml) simulated and processed once per test
session with the local term and T_rho on a 256 x 256 atlas, for test_local_term.py and test_detail.py.

The capture's truth (the scene's MaterialField, the beam rule) is what the tests compare with; processing
never reads it.
"""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[1] / "data"
ATLAS_SIZE = 256
#: the detail texture at the strength it was developed with (the default, 0, makes none)
DETAIL_STRENGTH = 0.5
_CACHE: dict = {}


def pebble_local(tmp_path_factory) -> dict:
    """``{"dir", "capture", "bundle", "scene", "model", "stats"}`` (built on first use, then cached)."""
    if "model" in _CACHE:
        return _CACHE
    import trimesh

    from disco_core.cli import main
    from disco_core.model.bundle import load_bundle
    from disco_core.process.local_term import LocalOptions
    from disco_core.process.pipeline import ProcessOptions, process_capture
    from disco_core.simulate.scene import load_scene

    d = tmp_path_factory.mktemp("pebble_local")
    trimesh.creation.icosphere(subdivisions=3, radius=12.0).export(d / "pebble.ply")
    shutil.copy(DATA / "pebble_scene.toml", d / "scene.toml")
    assert main(["--quiet", "simulate", str(d / "scene.toml"), "--out", str(d / "capture")]) == 0
    opts = ProcessOptions(atlas_size=ATLAS_SIZE, local=LocalOptions(detail_strength=DETAIL_STRENGTH))
    stats = process_capture(d / "capture", d / "pebble.disco", opts)
    _CACHE.update(dir=d, capture=d / "capture", bundle=d / "pebble.disco", scene=load_scene(d / "scene.toml"),
                  model=load_bundle(d / "pebble.disco"), stats=stats)
    return _CACHE


def gouraud(mesh, face, bary, values) -> np.ndarray:
    """Vertex ``values (N, ...)`` interpolated at surface points ``face (m,)``, ``bary (m, 3)``."""
    v = np.asarray(values, np.float64)[mesh.faces[np.asarray(face)]]  # (m, 3, ...)
    return np.einsum("mj,mj...->m...", np.asarray(bary, np.float64), v)


def beam_blurred_truth(field, x, normal, d, n_dirs: int = 24) -> np.ndarray:
    """``(len(d), 3)``: the truth near field of the virtual rig around surface point ``x (3,)``: R_d from the
    laser's footprint (the rig's 7-point rule: half the power at the centre, half on the 1 mm ring; averaged
    over the ring's orientation) to the ring of exit points at each distance ``d`` (mm) in the tangent plane."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    h = np.array([0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    t1 = np.cross(n, h)
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(n, t1)
    ang = np.linspace(0, 2 * np.pi, n_dirs, endpoint=False)
    src = np.vstack([x[None], x + np.cos(ang)[:, None] * t1 + np.sin(ang)[:, None] * t2])
    ws = np.r_[0.5, np.full(n_dirs, 0.5 / n_dirs)]
    out = []
    for r in np.atleast_1d(d):
        pts = x + r * (np.cos(ang + 0.1)[:, None] * t1 + np.sin(ang + 0.1)[:, None] * t2)
        out.append((ws[:, None, None] * field.rd_cross(src, pts)).sum(0).mean(0))
    return np.array(out)
