"""Light and camera files: a key no part of the product reads (a typo, or a key of another light type) is
refused with a "did you mean", and sizes must be whole numbers."""
from __future__ import annotations

import pytest

from disco_core.errors import SchemaError
from disco_core.render.image import load_camera
from disco_core.specs.lights import load_lights

CAMERA = """[camera]
position = [150.0, 0.0, 40.0]
target = [0.0, 0.0, 20.0]
width = 64
height = 48
fov_x_deg = 30.0
"""


def test_a_misspelt_light_key_is_refused_with_a_suggestion(tmp_path):
    p = tmp_path / "l.toml"
    p.write_text('[[lights]]\nname = "key"\ntype = "point"\nposition = [100.0, 0.0, 50.0]\nintensityy = [1, 1, 1]\n')
    with pytest.raises(SchemaError, match="unknown key 'intensityy' for a point light.*did you mean 'intensity'"):
        load_lights(p)
    p.write_text('[[lights]]\nname = "key"\ntype = "point"\nposition = [100.0, 0.0, 50.0]\ncone_deg = 20.0\n')
    with pytest.raises(SchemaError, match="'cone_deg' for a point light"):  # a spot light's key
        load_lights(p)
    p.write_text('[[lights]]\nname = "key"\ntype = "spot"\nposition = [100.0, 0.0, 50.0]\ntarget = [0, 0, 0]\n'
                 'cone_deg = 20.0\n')
    assert load_lights(p)[0].cone_deg == 20.0


def test_camera_files_refuse_unknown_keys_and_fractional_sizes(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text(CAMERA)
    assert load_camera(p).width == 64
    p.write_text(CAMERA + "zoom = 2.0\n")
    with pytest.raises(SchemaError, match="unknown key 'camera.zoom'"):
        load_camera(p)
    p.write_text(CAMERA.replace("width = 64", "width = 64.5"))
    with pytest.raises(SchemaError, match="whole number"):
        load_camera(p)

