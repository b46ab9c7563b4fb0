""""Only the listed effects are computed", for the Monte Carlo truth (truth = "montecarlo"): for each
effect every function of the Monte Carlo path (and of the rig code it shares) that implements it is made
to raise; a tiny Monte Carlo capture of a scene listing all *other* effects must complete, and with the
effect listed the patched code must be reached. (tests/core/test_simulate_effects_only.py is the same
proof for the diffusion truth.)"""
from __future__ import annotations

import json

import pytest
import trimesh

from disco_core.simulate import effects as fx
from disco_core.simulate import rig
from disco_core.simulate.montecarlo import capture as mc_capture
from disco_core.simulate.montecarlo import connect as mc_connect
from disco_core.simulate.montecarlo import walk as mc_walk
from disco_core.simulate.rig import simulate_capture
from disco_core.simulate.scene import KNOWN_EFFECTS, load_scene

SCENE = """
schema_version = 1
name = "ball"
seed = 5
truth = "montecarlo"
effects = {effects}
[mesh]
path = "ball.ply"
[material]
base = {{sigma_s_prime = [1.0, 1.2, 1.5], sigma_a = [0.05, 0.08, 0.1]}}
eta = 1.3
[montecarlo]
photons_per_spot = 200
lit_photons = 400
eval_images = false
[rig]
turntable_deg = [0.0]
frame_storage = "float"
frame_compression = "none"
[rig.camera]
width = 24
height = 20
fov_x_deg = 30.0
[[rig.cameras]]
position = [90.0, -30.0, 20.0]
target = [0.0, 0.0, 0.0]
[rig.projector]
position = [100.0, 20.0, 30.0]
target = [0.0, 0.0, 0.0]
grid_step_mm = 8.0
beam_radius_mm = 1.0
[rig.camera_model]
full_scale = 20.0
read_noise = 1.0
[rig.drift]
amplitude = 0.2
period_s = 30.0
"""

#: the code of each effect on the Monte Carlo path: the engine's own and the rig's shared effect code
EFFECT_CODE = {
    "fresnel": [(mc_walk, "fresnel_dielectric"), (mc_walk, "refract"), (mc_connect, "fresnel_dielectric"),
                (mc_connect, "refract"), (fx, "transmittance"), (fx, "fresnel_transmittance")],
    "beam_footprint": [(mc_capture, "beam_offsets"), (fx, "beam_subrays")],
    "specular": [(fx, "specular_glints"), (fx, "fresnel_reflectance")],
    "shot_noise": [(fx, "shot_noise")],
    "read_noise": [(fx, "read_noise")],
    "dynamic_range": [(fx, "quantise_lars")],
    "laser_drift": [(fx, "drift_phases"), (fx, "drift_factor"), (fx.DriftCurve, "__init__"),
                    (fx.DriftCurve, "__call__"), (fx, "reference_slots"), (fx, "place_reference_tile"),
                    (fx, "reference_radiance"), (rig, "_reference_tile"), (rig._ReferenceFrames, "__init__")],
    # light leaving the object enters it again: the Monte Carlo walk's own; the diffusion truth's one-bounce
    # approximation must not run under the Monte Carlo truth even when the effect is listed
    "interreflection": [(mc_walk, "reenter"), (mc_walk, "fresnel_choice")],
}
#: code that must never run under the Monte Carlo truth, whatever the scene lists
NEVER = [(fx.Interreflection, "build"), (fx.Interreflection, "entering_flux"), (fx.Interreflection, "pixel_kernel")]


class EffectReached(Exception):
    pass


def _patch(monkeypatch, pairs, label):
    def boom(*args, **kwargs):
        raise EffectReached(label)

    for owner, name in pairs:
        assert hasattr(owner, name), (owner, name)
        monkeypatch.setattr(owner, name, boom)


@pytest.fixture(scope="module")
def ball_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("mc_effects_only")
    trimesh.creation.icosphere(subdivisions=2, radius=10.0).export(d / "ball.ply")
    return d


def _scene(d, effects, name):
    p = d / f"{name}.toml"
    p.write_text(SCENE.format(effects=json.dumps(list(effects))))
    return load_scene(p)


def test_every_effect_has_its_monte_carlo_code_listed():
    assert set(EFFECT_CODE) == set(KNOWN_EFFECTS)


@pytest.mark.parametrize("effect", KNOWN_EFFECTS)
def test_an_unlisted_effect_is_never_entered(effect, ball_dir, monkeypatch):
    others = [e for e in KNOWN_EFFECTS if e != effect]
    without = _scene(ball_dir, others, f"without_{effect}")
    with_all = _scene(ball_dir, KNOWN_EFFECTS, f"with_{effect}")
    _patch(monkeypatch, NEVER, "diffusion interreflection")
    _patch(monkeypatch, EFFECT_CODE[effect], effect)
    stats = simulate_capture(without, ball_dir / f"cap_without_{effect}")
    assert stats["frames"] > 0 and stats["effects"] == others and stats["truth_engine"] == "montecarlo"
    with pytest.raises(EffectReached, match=effect):
        simulate_capture(with_all, ball_dir / f"cap_with_{effect}")
