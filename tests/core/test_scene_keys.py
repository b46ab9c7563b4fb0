"""A scene file's unknown keys are refused with the nearest known one (a typo never goes unnoticed), in every
table the scene parser reads; the shipped scenes hold none."""
from __future__ import annotations

from importlib.resources import files

import pytest

from disco_core.errors import SchemaError
from disco_core.simulate.scene import load_scene

DEMO = (files("disco_core.data") / "demo_scene.toml").read_text()


@pytest.mark.parametrize("edit, match", [
    (("[rig.camera]\n", "[rig.camera]\nfov_x_dg = 30.0\n"), r"\[rig.camera\].*fov_x_dg.*did you mean 'fov_x_deg'"),
    (("[material]\n", "[material]\netta = 1.3\n"), r"\[material\].*etta.*did you mean 'eta'"),
    (("[mesh]\n", "[mesh]\nsubdivde = 1\n"), r"\[mesh\].*subdivde.*did you mean 'subdivide'"),
    (("[rig.projector]\n", "[rig.projector]\ngrid_step = 2.0\n"), r"grid_step.*did you mean 'grid_step_mm'"),
    (("schema_version = 1\n", "schema_version = 1\nsed = 3\n"), r"\[top level\].*'sed'.*did you mean 'seed'"),
])
def test_unknown_scene_keys_are_refused_with_the_nearest_one(tmp_path, edit, match):
    text = DEMO.replace(*edit, 1)
    assert text != DEMO
    (tmp_path / "scene.toml").write_text(text)
    with pytest.raises(SchemaError, match=match):
        load_scene(tmp_path / "scene.toml")


def test_the_shipped_scenes_hold_no_unknown_key():
    root = files("disco_core.data")
    names = ["demo_scene.toml"] + [f"validation/{p.name}" for p in (root / "validation").iterdir()
                                   if p.name.endswith(".toml") and p.name != "index.toml"] + \
        [f"bench/{p.name}" for p in (root / "bench").iterdir() if p.name.endswith(".toml")]
    for n in names:
        load_scene(root / n)
