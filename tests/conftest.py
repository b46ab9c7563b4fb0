"""Shared fixtures: small meshes, the research meshes from ../shared (read, never copied)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

SHARED_MESHES = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "meshes"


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
