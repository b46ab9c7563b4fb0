"""The baselines of ``disco evaluate`` against ground truth: a homogeneous object's dipole baseline is
the truth itself (the fit recovers the material, the render is exact); a painted patch is what no
homogeneous material reproduces."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from disco_core.capture.exr import read_rgb
from disco_core.model.bundle import Model, write_bundle
from disco_core.optics.dipole import Material
from disco_core.render.evaluate import evaluate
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
{patch}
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
name = "spot"
type = "spot"
position = [-60.0, -30.0, 20.0]
target = [0.0, 0.0, 0.0]
intensity = [3000.0, 3000.0, 3000.0]
cone_deg = 12.0
blend = 0.3
"""
PATCH = """
[[material.patches]]
center = [-8.0, -8.0, 3.0]
radius_mm = 6.0
transmission = [0.3, 0.12, 0.05]
edge_mm = 1.0
"""


def true_bundle(tmp_path, patch: str):
    d = tmp_path / ("patch" if patch else "plain")
    d.mkdir()
    trimesh.creation.icosphere(2, radius=12.0).export(d / "ball.ply")  # 162 vertices
    (d / "scene.toml").write_text(SCENE.format(patch=patch))
    scene = load_scene(d / "scene.toml")
    N = scene.mesh.n_vertices
    F = truth_F(scene.mesh, scene.material, np.arange(N))
    obs = np.ones((N, N), bool)
    m = Model(scene.mesh, F.astype(np.float32), obs, obs.any(axis=0), np.ones(N, np.float32), scene.material.eta)
    return scene, write_bundle(d / "ball.disco", m)


def test_homogeneous_object_dipole_baseline_is_the_truth(tmp_path):
    scene, path = true_bundle(tmp_path, "")
    out = tmp_path / "eval"
    met = evaluate(path, scene, out, columns=8, n_samples=6000)
    marble = Material.named("marble")
    got = np.array([[met[f"dipole.sigma_a.{c}"], met[f"dipole.sigma_s_prime.{c}"]] for c in "rgb"])
    # measured: sigma_a and sigma_s' within 0.1 % (noise-free F)
    assert np.allclose(got[:, 0], marble.sigma_a, rtol=0.02)
    assert np.allclose(got[:, 1], marble.sigma_s_prime, rtol=0.02)
    for name, safe in (("smooth", "smooth"), ("spot", "spot")):
        # the dipole render is the truth renderer with (nearly) the true material: measured 0.02 %
        assert met[f"relight.{name}.dipole.rel_rmse"] < 0.02
        assert abs(met[f"relight.{name}.dipole.mean_ratio"] - 1) < 0.02
        # a global-only model: the "global only" baseline is the full model
        assert met[f"relight.{name}.global_only.rel_rmse"] == pytest.approx(met[f"relight.{name}.rel_rmse"])
        assert met[f"relight.{name}.global_only_over_full"] == pytest.approx(1.0)
        assert (out / f"baselines_{safe}.png").read_bytes()[:4] == b"\x89PNG"
        assert read_rgb(out / f"dipole_{safe}.exr").shape == (36, 40, 3)
        assert read_rgb(out / f"global_{safe}.exr").max() > 0
    assert met["seconds_baselines"] > 0
    assert all(np.isfinite(v) for v in met.values() if isinstance(v, float))


def test_painted_patch_defeats_the_dipole(tmp_path):
    scene, path = true_bundle(tmp_path, PATCH)
    met = evaluate(path, scene, tmp_path / "eval", columns=8, n_samples=6000, figures=False)
    for name in ("smooth", "spot"):
        # the true F relights within its discretisation error (the patch's 1 mm edge on 3.6 mm
        # triangles); no homogeneous material shows the dark patch (measured: model 0.19 / 0.24,
        # dipole 0.79 / 1.10, i.e. 4.2x / 4.6x)
        assert met[f"relight.{name}.rel_rmse"] < 0.3
        assert met[f"relight.{name}.dipole.rel_rmse"] > 2 * met[f"relight.{name}.rel_rmse"]
        assert met[f"relight.{name}.dipole_over_full"] > 2
    no = evaluate(path, scene, tmp_path / "eval2", columns=8, n_samples=6000, figures=False, baselines=False)
    assert not any(k.startswith("dipole.") or ".dipole." in k for k in no)


def test_empty_model_reports_why_there_is_no_dipole(tmp_path):
    scene, path = true_bundle(tmp_path, "")
    from disco_core.model.bundle import load_bundle

    m = load_bundle(path, mmap=False)
    N = m.mesh.n_vertices
    empty = Model(m.mesh, np.zeros((N, N, 3), np.float32), np.ones((N, N), bool), np.ones(N, bool),
                  np.ones(N, np.float32), 1.3)
    met = evaluate(write_bundle(tmp_path / "empty.disco", empty), scene, tmp_path / "e", columns=4,
                   n_samples=2000, figures=False)
    assert "channel r" in met["dipole.error"] and "relight.smooth.dipole.rel_rmse" not in met
    assert met["relight.smooth.global_only.rel_rmse"] == pytest.approx(met["relight.smooth.rel_rmse"])
