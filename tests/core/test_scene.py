import numpy as np
import pytest

from disco_core.errors import DiscoError, SchemaError
from disco_core.simulate.scene import default_scene_path, load_scene


def test_demo_scene_parses():
    s = load_scene(default_scene_path())
    assert s.name == "cow" and s.mesh.n_vertices == 2930
    assert 55 < s.mesh.extents.max() < 65  # ~60 mm
    assert set(s.effects) <= {"fresnel", "beam_footprint", "specular", "shot_noise", "read_noise",
                              "dynamic_range", "laser_drift", "interreflection"}
    assert "smooth" in [l.name for l in s.eval_lights]
    assert s.material.veins and s.material.patches and s.material.cracks


def _write(tmp_path, text):
    base = default_scene_path().read_text()
    p = tmp_path / "s.toml"
    p.write_text(text(base))
    # the package mesh path keeps working from any folder
    return p


@pytest.mark.parametrize("edit, match", [
    (lambda s: s.replace("schema_version = 1", "schema_version = 3"), "schema_version"),
    (lambda s: s.replace('"dynamic_range"]', '"dynamic_range", "lens_flare"]'), "unknown effects"),
    (lambda s: s.replace('base = "marble"', 'base = "cheese"'), "unknown material"),
    (lambda s: s.replace("width = 160", "width = -3"), "rig.camera.width"),
    (lambda s: s.replace('path = "package:spot.ply"', 'path = "nope.ply"'), "not found"),
    (lambda s: s.replace("[rig.camera]", "[rig.camera]\nbogus = [").replace("[[rig.cameras]]", "[[rig.cameras]]", 1),
     "TOML"),
    (lambda s: s.replace("normal = [0.0, 1.0, 0.3]", "normal = [0.0, 0.0, 0.0]"), "zero vector"),
])
def test_bad_scenes_name_the_file_and_key(tmp_path, edit, match):
    p = _write(tmp_path, edit)
    with pytest.raises(DiscoError, match=match) as ei:
        load_scene(p)
    assert str(p) in str(ei.value) or "nope.ply" in str(ei.value)


def test_missing_scene_file(tmp_path):
    with pytest.raises(SchemaError, match="not found"):
        load_scene(tmp_path / "none.toml")
