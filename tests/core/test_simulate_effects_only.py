""""Only the listed effects are computed" (DESIGN.md, docs/scene.md), proved: for each effect of
``KNOWN_EFFECTS`` every function or method that implements it is made to raise; a tiny capture (and
single frames of the simulated hardware's camera) of a scene listing all *other* effects must then
complete, and with the effect listed the patched code must be reached."""
from __future__ import annotations

import inspect
import json

import pytest
import trimesh

from disco_core.simulate import effects as fx
from disco_core.simulate import rig
from disco_core.simulate.rig import simulate_capture
from disco_core.simulate.rig_frame import FrameRenderer
from disco_core.simulate.scene import KNOWN_EFFECTS, load_scene

SCENE = """
schema_version = 1
name = "ball"
seed = 5
effects = {effects}
[mesh]
path = "ball.ply"
[material]
base = "marble"
eta = 1.3
[rig]
turntable_deg = [0.0]
frame_storage = "float"
frame_compression = "none"
[rig.camera]
width = 40
height = 32
fov_x_deg = 30.0
[[rig.cameras]]
position = [120.0, -30.0, 20.0]
target = [0.0, 0.0, 0.0]
[rig.projector]
position = [130.0, 20.0, 30.0]
target = [0.0, 0.0, 0.0]
grid_step_mm = 6.0
beam_radius_mm = 1.0
[rig.camera_model]
full_scale = 20.0
read_noise = 1.0
[rig.drift]
amplitude = 0.2
period_s = 30.0
"""

#: every function or method that implements each effect: (owner, attribute name)
EFFECT_CODE = {
    "fresnel": [(fx, "transmittance"), (fx, "fresnel_transmittance")],
    "beam_footprint": [(fx, "beam_subrays")],
    "specular": [(fx, "specular_glints"), (fx, "fresnel_reflectance")],
    "shot_noise": [(fx, "shot_noise")],
    "read_noise": [(fx, "read_noise")],
    "dynamic_range": [(fx, "quantise_lars")],
    "laser_drift": [(fx, "drift_phases"), (fx, "drift_factor"), (fx.DriftCurve, "__init__"),
                    (fx.DriftCurve, "__call__"), (fx, "reference_slots"), (fx, "place_reference_tile"),
                    (fx, "reference_radiance"), (fx.ReferenceTile, "__init__"), (rig, "_reference_tile"),
                    (rig._ReferenceFrames, "__init__"), (rig._ReferenceFrames, "write_due")],
    "interreflection": [(fx.Interreflection, "__init__"), (fx.Interreflection, "build"),
                        (fx.Interreflection, "entering_flux"), (fx.Interreflection, "pixel_kernel")],
}
#: what effects.py defines besides the effects themselves: the camera effects' driver, the single ray
#: the driver casts without beam_footprint
NOT_AN_EFFECT = {"apply_camera", "central_ray"}


class EffectReached(Exception):
    pass


def _patch(monkeypatch, effect):
    def boom(*args, **kwargs):
        raise EffectReached(effect)

    for owner, name in EFFECT_CODE[effect]:
        assert hasattr(owner, name), (owner, name)
        monkeypatch.setattr(owner, name, boom)


@pytest.fixture(scope="module")
def ball_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("effects_only")
    trimesh.creation.icosphere(subdivisions=2, radius=15.0).export(d / "ball.ply")
    return d


def _scene(d, effects, name):
    p = d / f"{name}.toml"
    p.write_text(SCENE.format(effects=json.dumps(list(effects))))
    return load_scene(p)


def _capture_and_frames(scene, out):
    stats = simulate_capture(scene, out)
    fr = FrameRenderer(scene)
    frame = fr.render(0, 0.0, (0.0, 0.0), "g", t_s=3.0, key=(0, 1))
    fr.render_lit(0, 0.0)
    return stats, frame


def test_every_effect_has_its_code_listed():
    assert set(EFFECT_CODE) == set(KNOWN_EFFECTS)
    defined = {n for n, v in vars(fx).items() if (inspect.isfunction(v) or inspect.isclass(v))
               and v.__module__ == fx.__name__ and not n.startswith("_")}
    listed = {name for code in EFFECT_CODE.values() for owner, name in code if owner is fx}
    listed |= {owner.__name__ for code in EFFECT_CODE.values() for owner, _ in code if inspect.isclass(owner)}
    assert defined - listed - NOT_AN_EFFECT == set(), "classify the new code of effects.py in EFFECT_CODE"


@pytest.mark.parametrize("effect", KNOWN_EFFECTS)
def test_an_unlisted_effect_is_never_entered(effect, ball_dir, monkeypatch):
    others = [e for e in KNOWN_EFFECTS if e != effect]
    without = _scene(ball_dir, others, f"without_{effect}")
    with_all = _scene(ball_dir, KNOWN_EFFECTS, f"with_{effect}")
    _patch(monkeypatch, effect)
    stats, frame = _capture_and_frames(without, ball_dir / f"cap_without_{effect}")
    assert stats["frames"] > 0 and stats["effects"] == others and frame.max() > 0
    with pytest.raises(EffectReached, match=effect):
        simulate_capture(with_all, ball_dir / f"cap_with_{effect}")
    with pytest.raises(EffectReached, match=effect):
        fr = FrameRenderer(with_all)
        fr.render(0, 0.0, (0.0, 0.0), "g", t_s=3.0, key=(0, 1))
