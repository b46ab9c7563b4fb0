"""End-to-end evaluation of a tiny bundle (no capture): files, metric keys, and metric values for
models whose error against the ground truth is known by construction."""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from disco_core.capture.exr import read_rgb
from disco_core.errors import SchemaError
from disco_core.model.bundle import Model, write_bundle
from disco_core.render.evaluate import FILLED_NEAR_MM, evaluate, image_metrics
from disco_core.simulate.scene import load_scene
from disco_core.simulate.truth_throughput import truth_F

SCENE = """
schema_version = 1
name = "ball"
seed = 3
effects = ["fresnel"]
[mesh]
path = "ball.ply"
unit = "mm"
[material]
base = "marble"
eta = 1.3
[rig]
turntable_deg = [0.0]
[rig.camera]
width = 32
height = 32
fov_x_deg = 30.0
[[rig.cameras]]
position = [80.0, 0.0, 0.0]
[rig.projector]
position = [90.0, 10.0, 0.0]
[evaluate.camera]
position = [-50.0, -55.0, 25.0]
target = [0.0, 0.0, 0.0]
width = 40
height = 36
fov_x_deg = 32.0
[[evaluate.lights]]
name = "smooth"
type = "directional"
direction = [0.4, 0.5, -0.77]
irradiance = [1.0, 1.0, 1.0]
[[evaluate.lights]]
name = "spot flank"
type = "spot"
position = [-60.0, -30.0, 20.0]
target = [0.0, 0.0, 0.0]
intensity = [3000.0, 3000.0, 3000.0]
cone_deg = 12.0
blend = 0.3
"""


@pytest.fixture(scope="module")
def scene_and_F(tmp_path_factory):
    d = tmp_path_factory.mktemp("scene")
    trimesh.creation.icosphere(2, radius=12.0).export(d / "ball.ply")  # 162 vertices
    (d / "scene.toml").write_text(SCENE)
    scene = load_scene(d / "scene.toml")
    N = scene.mesh.n_vertices
    F = truth_F(scene.mesh, scene.material, np.arange(N))
    return scene, F


def bundle(path, scene, F, observed, diagnostics=None):
    N = scene.mesh.n_vertices
    m = Model(scene.mesh, F.astype(np.float32), observed, observed.any(axis=0), np.ones(N, np.float32),
              scene.material.eta, diagnostics=diagnostics or {})
    return write_bundle(path, m)


def test_evaluate_end_to_end(scene_and_F, tmp_path):
    scene, F = scene_and_F
    N = scene.mesh.n_vertices
    rng = np.random.default_rng(0)
    observed = rng.random((N, N)) < 0.6
    X = scene.mesh.vertices
    near = np.linalg.norm(X[:, None] - X[None], axis=2) < FILLED_NEAR_MM
    Fm = np.where(observed[..., None], F, F * np.where(near, 1.2, 1.5)[..., None])  # filled entries off by known factors
    idx = np.array([3, 40])
    before = np.where(observed[:, idx, None], F[:, idx], 0.0)
    path = bundle(tmp_path / "ball.disco", scene, Fm, observed,
                  {"columns_before": before.astype(np.float32), "columns_index": idx})
    calls = []
    met = evaluate(path, scene, tmp_path / "eval", columns=64, progress=lambda s, i, n: calls.append(s), n_samples=6000)
    out = tmp_path / "eval"
    on_disk = json.loads((out / "metrics.json").read_text())
    assert on_disk == json.loads(json.dumps(met))
    for name, safe in (("smooth", "smooth"), ("spot flank", "spot_flank")):
        for k in ("rel_rmse", "psnr_db", "mean_ratio", "n_pixels"):
            assert f"relight.{name}.{k}" in met
        assert (out / f"relight_{safe}.png").read_bytes()[:4] == b"\x89PNG"
        assert read_rgb(out / f"truth_{safe}.exr").shape == (36, 40, 3)
        assert read_rgb(out / f"model_{safe}.exr").max() > 0
    assert (out / "figure4_column.png").is_file() and met["figure4"] == "figure4_column.png"
    assert {"relight", "truth", "images", "F"} <= set(calls)
    # F scores: the observed entries are the truth, the filled ones are off by ln 1.2 (near) / ln 1.5
    assert met["F.n_columns"] == 64
    assert met["F.observed_fraction"] == pytest.approx(observed.mean())
    assert met["F.log_rmse_observed"] < 1e-5
    assert met["F.log_rmse_filled_near"] == pytest.approx(np.log(1.2), abs=1e-4)
    assert np.log(1.2) < met["F.log_rmse_filled"] < np.log(1.5)
    assert met["F.n_observed"] + met["F.n_filled"] == N * 64
    # relighting: filled entries are too bright -> the model is brighter than the truth
    for name in ("smooth", "spot flank"):
        assert 1.0 < met[f"relight.{name}.mean_ratio"] < 1.6
        assert met[f"relight.{name}.n_pixels"] > 300
    assert met["seconds"] > 0 and np.isfinite(list(v for v in met.values() if isinstance(v, float))).all()


def test_true_model_scores_near_perfect(scene_and_F, tmp_path):
    scene, F = scene_and_F
    N = scene.mesh.n_vertices
    path = bundle(tmp_path / "true.disco", scene, F, np.ones((N, N), bool))
    met = evaluate(path, scene, tmp_path / "eval", columns=16, n_samples=6000, figures=False)
    assert met["F.log_rmse_observed"] < 1e-5 and met["F.log_rmse_filled"] is None
    for name in ("smooth", "spot flank"):
        # measured: 5.0 % / 5.0 % rel. RMSE, mean ratio 0.968 / 0.964 — the discretisation of a
        # 162-vertex ball (3.6 mm edges; smooth vertex normals against the flat-faced truth)
        assert met[f"relight.{name}.rel_rmse"] < 0.1
        assert abs(met[f"relight.{name}.mean_ratio"] - 1) < 0.07
        assert met[f"relight.{name}.psnr_db"] > 25
    assert not (tmp_path / "eval" / "relight_smooth.png").exists()


def test_image_metrics_known_values():
    t = np.ones((4, 4, 3))
    m = t * 1.1
    mask = np.ones((4, 4), bool)
    s = image_metrics(m, t, mask)
    assert s["rel_rmse"] == pytest.approx(0.1) and s["mean_ratio"] == pytest.approx(1.1)
    assert s["psnr_db"] == pytest.approx(20.0)
    z = image_metrics(np.zeros_like(t), np.zeros_like(t), mask)
    assert all(np.isfinite(v) for v in z.values())


def test_evaluate_needs_held_out_camera_and_lights(scene_and_F, tmp_path):
    scene, F = scene_and_F
    from dataclasses import replace

    with pytest.raises(SchemaError, match="evaluate.camera"):
        evaluate(tmp_path / "none.disco", replace(scene, eval_camera=None), tmp_path / "e")
    with pytest.raises(SchemaError, match="evaluate.lights"):
        evaluate(tmp_path / "none.disco", replace(scene, eval_lights=[]), tmp_path / "e")


def test_a_black_truth_is_no_score(scene_and_F, tmp_path):
    """A light that leaves the truth black would score rel. RMSE 0 (0/0): refused by name instead."""
    from dataclasses import replace

    from disco_core.errors import InputError

    scene, F = scene_and_F
    N = scene.mesh.n_vertices
    p = bundle(tmp_path / "m.disco", scene, F, np.ones((N, N), bool))
    dark = [replace(scene.eval_lights[0], color=np.zeros(3))]
    with pytest.raises(InputError, match=f"truth under light {dark[0].name!r} is black"):
        evaluate(p, replace(scene, eval_lights=dark), tmp_path / "e")
