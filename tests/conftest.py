"""Shared fixtures: small meshes, the research meshes from ../shared (read, never copied)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

SHARED_MESHES = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "meshes"


def pytest_addoption(parser):
    """``--device PATH``: real rig devices for tests/core/test_rig_real.py (skipped when none is named)."""
    parser.addoption("--device", action="append", default=[], metavar="[KIND=]PATH",
                     help="a real rig device to test: /dev/ttyUSB0, socket://host:port, or turntable=PATH / "
                          "projector=PATH; repeat for several (a bare PATH is identified by probing)")


def pytest_configure(config):
    config.addinivalue_line("markers", "device: needs a real rig device named with --device")


def grid_plane(size: float = 80.0, n: int = 21, name: str = "plane"):
    """A flat square mesh in z = 0, ``size`` mm wide, ``n`` x ``n`` vertices (two triangles per cell)."""
    from disco_core.geometry.mesh import make_mesh

    g = np.linspace(-size / 2, size / 2, n)
    xx, yy = np.meshgrid(g, g)
    v = np.column_stack([xx.ravel(), yy.ravel(), np.zeros(n * n)])
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    return make_mesh(v, np.r_[np.column_stack([a, b, d]), np.column_stack([a, d, c])], name)


@pytest.fixture
def sphere_mesh():
    """Icosphere of radius 15 mm, 162 vertices."""
    import trimesh

    from disco_core.geometry.mesh import make_mesh

    s = trimesh.creation.icosphere(subdivisions=2, radius=15.0)
    return make_mesh(np.asarray(s.vertices), np.asarray(s.faces), name="sphere")


@pytest.fixture
def shared_mesh_path():
    def get(name: str) -> Path:
        p = SHARED_MESHES / name
        if not p.is_file():
            pytest.skip(f"research mesh {name} not available at {p}")
        return p

    return get


def simulate_pebble(d: Path) -> Path:
    """The test pebble (``tests/data/pebble_scene.toml``, an icosphere of radius 12 mm) simulated into
    ``d/capture``; returns the capture folder."""
    import shutil

    import trimesh

    from disco_core.cli import main

    trimesh.creation.icosphere(subdivisions=3, radius=12.0).export(d / "pebble.ply")
    shutil.copy(Path(__file__).resolve().parent / "data" / "pebble_scene.toml", d / "scene.toml")
    assert main(["--quiet", "simulate", str(d / "scene.toml"), "--out", str(d / "capture")]) == 0
    return d / "capture"
