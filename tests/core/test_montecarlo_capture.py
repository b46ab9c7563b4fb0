"""disco simulate with truth = "montecarlo" (simulate/montecarlo/capture.py, truth_folder.py): one walk
per turntable angle and colour serves every camera of the angle, a seed gives identical frames, the
truth folder records the engine, its settings and noise, the evaluation truth images are cached
with their standard errors for `disco evaluate`, and an interrupted simulation resumes from its finished
parts to the uninterrupted run's files."""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from disco_core.capture.dataset import CaptureDataset
from disco_core.errors import InputError, SchemaError
from disco_core.simulate.montecarlo.checkpoint import partial_dir
from disco_core.simulate.montecarlo.truth_folder import camera_of, read_eval_truth
from disco_core.simulate.rig import simulate_capture
from disco_core.simulate.scene import load_scene

SCENE = """
schema_version = 1
name = "ball"
seed = 3
truth = "montecarlo"
effects = ["fresnel", "beam_footprint"]
[mesh]
path = "ball.ply"
[material]
base = {sigma_s_prime = [1.0, 1.2, 1.5], sigma_a = [0.05, 0.08, 0.1]}
eta = 1.3
g = 0.2
[montecarlo]
photons_per_spot = 150
lit_photons = 400
image_spp = 2
batches = 2
[rig]
turntable_deg = [0.0, 90.0]
frame_storage = "float"
frame_compression = "none"
[rig.camera]
width = 20
height = 16
fov_x_deg = 30.0
[[rig.cameras]]
position = [90.0, -30.0, 20.0]
target = [0.0, 0.0, 0.0]
[[rig.cameras]]
position = [-20.0, -90.0, 30.0]
target = [0.0, 0.0, 0.0]
[rig.projector]
position = [100.0, 20.0, 30.0]
target = [0.0, 0.0, 0.0]
grid_step_mm = 9.0
[evaluate.camera]
position = [-80.0, 40.0, 30.0]
target = [0.0, 0.0, 0.0]
width = 16
height = 12
fov_x_deg = 30.0
[[evaluate.lights]]
name = "key"
type = "point"
position = [-60.0, 60.0, 60.0]
intensity = [1000.0, 1000.0, 1000.0]
"""


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("mc_capture")
    trimesh.creation.icosphere(subdivisions=2, radius=10.0).export(d / "ball.ply")
    (d / "scene.toml").write_text(SCENE)
    scene = load_scene(d / "scene.toml")
    a = simulate_capture(scene, d / "a")
    b = simulate_capture(scene, d / "b")
    return d, scene, a, b


def test_one_walk_per_angle_serves_all_cameras(runs):
    d, scene, a, _ = runs
    info = json.loads((d / "a.truth" / "montecarlo.json").read_text())
    k = a["lasers_per_view"]  # views: camera 0 at both angles, then camera 1
    assert len(k) == 4 and k[0] == k[2] and k[1] == k[3]
    assert info["photons"] == 3 * (k[0] + k[1]) * 150  # not once per camera
    assert info["walk"]["leaked"] == 0 and info["settings"]["g"] == 0.2
    assert 0 < info["frame_noise"]["pixel_rel_se_rms_median"] < 2
    truth = json.loads((d / "a.truth" / "truth.json").read_text())
    assert truth["truth"] == "montecarlo"


def test_seed_gives_identical_frames(runs):
    d, *_ = runs
    ca, cb = CaptureDataset(d / "a"), CaptureDataset(d / "b")
    fa = [f for c in "rgb" for _, f in ca.iter_frames(0, c)]
    fb = [f for c in "rgb" for _, f in cb.iter_frames(0, c)]
    assert len(fa) == len(fb) > 0
    assert all(np.array_equal(x, y) for x, y in zip(fa, fb))
    assert max(float(x.max()) for x in fa) > 0


def test_eval_truth_images_are_cached_with_errors(runs):
    d, scene, *_ = runs
    cam = camera_of(scene.camera_for("key"))
    img, se, cov, entry = read_eval_truth(d / "a.truth", "key", cam)
    assert img.shape == se.shape == (12, 16, 3) and cov.shape == (12, 16)
    assert img.max() > 0 and np.all(se >= 0) and 0 <= entry["truth_noise"] < 5
    other = camera_of(scene.cameras[0].__class__(np.array([80.0, 0, 0]), np.zeros(3), 16, 12, 30.0))
    with pytest.raises(SchemaError, match="another camera"):
        read_eval_truth(d / "a.truth", "key", other)
    assert read_eval_truth(d, "key") is None


def test_evaluate_finds_the_captures_truth_folder(tmp_path):
    """`disco evaluate` without --truth: the truth folder next to the capture the bundle's provenance names."""
    from disco_core.render.evaluate import capture_truth_dir

    (tmp_path / "cap.truth").mkdir()
    bundle = tmp_path / "model"
    bundle.mkdir()
    (bundle / "model.json").write_text(json.dumps({"provenance": {"capture": str(tmp_path / "cap")}}))
    assert capture_truth_dir(bundle) == tmp_path / "cap.truth"
    assert capture_truth_dir(bundle, {"provenance": {"capture": "cap"}}) == tmp_path / "cap.truth"  # as blender_compare
    assert capture_truth_dir(bundle, {"provenance": {"capture": str(tmp_path / "other")}}) is None
    assert capture_truth_dir(tmp_path / "missing") is None


def test_interrupted_simulation_resumes_to_the_same_capture(runs):
    """Stopped after the first view's frames: the first angle's walks and the first lit image are kept
    in OUT.mc-partial/; a plain rerun refuses to discard them, --resume reuses them and writes the same
    frames, lit images and truth images as the uninterrupted run, then removes the folder."""
    d, scene, a, _ = runs
    out = d / "c"

    def stop(done, total):
        if done > 0:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        simulate_capture(scene, out, progress=stop)
    kept = sorted(p.name for p in partial_dir(out).glob("*.npz"))
    assert kept == ["frames_a000.npz", "lit_v000.npz"]
    with pytest.raises(InputError, match="--resume"):
        simulate_capture(scene, out)
    c = simulate_capture(scene, out, resume=True)
    assert not partial_dir(out).exists()
    info = json.loads((d / "c.truth" / "montecarlo.json").read_text())
    assert info["parts_resumed"] == 2
    assert info["photons"] == json.loads((d / "a.truth" / "montecarlo.json").read_text())["photons"]
    assert c["frames"] == a["frames"]
    ca, cc = CaptureDataset(d / "a"), CaptureDataset(out)
    for vi in range(len(a["lasers_per_view"])):
        fa = [f for ch in "rgb" for _, f in ca.iter_frames(vi, ch)]
        fc = [f for ch in "rgb" for _, f in cc.iter_frames(vi, ch)]
        assert len(fa) == len(fc) and all(np.array_equal(x, y) for x, y in zip(fa, fc))
        assert np.array_equal(ca.lit_image(vi), cc.lit_image(vi))
    cam = camera_of(scene.camera_for("key"))
    ta, tc = read_eval_truth(d / "a.truth", "key", cam), read_eval_truth(d / "c.truth", "key", cam)
    assert np.array_equal(ta[0], tc[0]) and np.array_equal(ta[1], tc[1])
