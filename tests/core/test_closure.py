"""Closure of the training data (disco_core/process/closure.py) and the beam light it renders with
(render/lights.py, render/lightmap.py, specs/lights.py): the beam carries its power exactly into the
light map and the vertex flux; a model holding the *true* F re-renders its own capture's accepted
frames to a ratio near 1 (the inversion and the units are right), one with F x 1.2 to 1.2 times that;
the photon gain estimated from frame pairs matches the simulator's; the statistics land in model.json
and in the evaluation's metrics."""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from grid_atlas import grid_plane_atlas
from local_pebble import pebble_local
from disco_core.errors import InputError, SchemaError
from disco_core.geometry.atlas import build_atlas
from disco_core.geometry.mesh import make_mesh
from disco_core.model.bundle import Model, load_bundle
from disco_core.optics.fresnel import fresnel_transmittance
from disco_core.render.lightmap import light_map
from disco_core.render.lights import irradiance_and_entering
from disco_core.render.relight import incident_flux
from disco_core.specs.lights import LightSpec, load_lights

POWER = np.array([10.0, 8.0, 6.0])


def model_of(mesh, atlas=None, F=None, eta=1.3) -> Model:
    N = mesh.n_vertices
    F = np.zeros((N, N, 3), np.float32) if F is None else F
    return Model(mesh, F, np.ones((N, N), bool), np.ones(N, bool), np.ones(N, np.float32), eta, atlas=atlas)


def beam(origin, target, radius=1.0, power=POWER, name="b") -> LightSpec:
    o, t = np.asarray(origin, float), np.asarray(target, float)
    return LightSpec(name, "beam", np.asarray(power, float), position=o, direction=(t - o) / np.linalg.norm(t - o),
                     radius_mm=radius)


# ------------------------------------------------------------------------------------------- the beam light

@pytest.mark.parametrize("angle", [0.0, 45.0, 70.0])
@pytest.mark.parametrize("radius", [1.0, 0.3, 0.0])
def test_beam_flux_on_a_plane_is_power_times_ft(angle, radius):
    mesh, atlas = grid_plane_atlas(40.0, 21, 0.25)  # 2 mm triangles, 0.25 mm texels
    m = model_of(mesh, atlas)
    a = np.radians(angle)
    hit = np.array([0.3, 0.7, 0.0])  # off the vertices and the seam
    b = beam(hit + 100.0 * np.array([np.sin(a), 0.0, np.cos(a)]), hit, radius)
    want = POWER * fresnel_transmittance(np.array([np.cos(a)]), 1.3)[0]
    lm = light_map(m, [b])
    np.testing.assert_allclose(lm.flux[0].sum(0, dtype=np.float64), want, rtol=1e-3)  # into the light map
    np.testing.assert_allclose(lm.vertex_flux[0].sum(0), want, rtol=1e-3)  # its hat projection
    np.testing.assert_allclose(incident_flux(m, [b])[0].sum(0), want, rtol=1e-6)  # the vertex path, exact
    assert np.all(lm.flux >= 0) and np.all(np.isfinite(lm.vertex_flux))
    if radius > 0:  # the closed-form irradiance: the Gaussian profile, foreshortened
        P, N = np.array([[0.3, 0.7, 0.0], [0.3 + radius / np.cos(a), 0.7, 0.0]]), np.tile([0.0, 0.0, 1.0], (2, 1))
        E, _ = irradiance_and_entering(mesh, P, N, [b], 1.3)
        peak = 2.0 / (np.pi * radius**2) / -np.expm1(-18.0) * np.cos(a)
        np.testing.assert_allclose(E[0, :, 0] / POWER[0], [peak, peak * np.exp(-2.0)], rtol=1e-6)


def test_beam_on_a_ball_lights_only_the_first_surface_and_keeps_its_power():
    tm = trimesh.creation.icosphere(3, radius=12.0)
    mesh = make_mesh(tm.vertices, tm.faces, "ball")
    m = model_of(mesh, build_atlas(mesh, 256))  # ~0.25 mm texels
    rng = np.random.default_rng(3)
    targets = mesh.vertices[rng.choice(mesh.n_vertices, 12, replace=False)] * 0.97 + rng.normal(0, 0.3, (12, 3))
    lights = [beam(t * 8.0 + rng.normal(0, 5, 3), t, 1.0, name=f"b{i}") for i, t in enumerate(targets)]
    lm = light_map(m, lights)
    phi = incident_flux(m, lights)
    from disco_core.render.lights import beam_cubature

    li, _, _, _, w = beam_cubature(mesh, lights, 1.3)
    total = np.bincount(li, w, len(lights))[:, None] * POWER[None, :]  # the cubature's entering power
    np.testing.assert_allclose(lm.vertex_flux.sum(1), total, rtol=1e-3)
    np.testing.assert_allclose(phi.sum(1), total, rtol=1e-6)
    for i, l in enumerate(lights):  # entering power = P Ft(cos) of the (locally flat) spot, within 1 %
        cos = -mesh.vertex_normals[np.argmin(np.linalg.norm(mesh.vertices - targets[i], axis=1))] @ l.direction
        np.testing.assert_allclose(total[i], POWER * fresnel_transmittance(np.array([cos]), 1.3)[0], rtol=0.01)
        lit = phi[i, :, 0] > 0  # the far side of the ball is in the beam's cylinder too, but not lit
        assert np.all(mesh.vertex_normals[lit] @ l.direction < 0.3)
        assert np.linalg.norm(mesh.vertices[lit] - targets[i], axis=1).max() < 6.0


def test_beam_light_files(tmp_path):
    p = tmp_path / "pointer.toml"
    p.write_text('[[lights]]\nname = "pointer"\ntype = "beam"\nposition = [100.0, 0.0, 0.0]\ntarget = [0.0, 0.0, 0.0]\n'
                 'radius_mm = 0.5\npower = [5.0, 0.0, 0.0]\n'
                 '[[lights]]\nname = "down"\ntype = "beam"\nposition = [0.0, 0.0, 50.0]\n'
                 'direction = [0.0, 0.0, -2.0]\n')
    a, b = load_lights(p)
    assert a.type == "beam" and a.radius_mm == 0.5 and np.allclose(a.direction, [-1, 0, 0]) and a.color[0] == 5.0
    assert b.radius_mm == 1.0 and np.allclose(b.direction, [0, 0, -1]) and np.allclose(b.color, 1.0)
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\ntype = "beam"\nposition = [1.0, 0.0, 0.0]\ntarget = [0.0, 0.0, 0.0]\n'
                   'direction = [1.0, 0.0, 0.0]\n')
    with pytest.raises(SchemaError, match="exactly one of 'direction' and 'target'"):
        load_lights(bad)
    mesh, _ = grid_plane_atlas(10.0, 5, 0.5)
    with pytest.raises(InputError, match="radius_mm"):
        irradiance_and_entering(mesh, np.zeros((1, 3)), np.array([[0, 0, 1.0]]),
                                [LightSpec("x", "beam", POWER, position=np.array([0, 0, 5.0]),
                                           direction=np.array([0, 0, -1.0]), radius_mm=-1.0)], 1.3)


def test_the_ground_truth_refuses_beams():
    from disco_core.simulate.truth_lights import truth_entering

    mesh, _ = grid_plane_atlas(10.0, 5, 0.5)
    with pytest.raises(InputError, match="beam"):
        truth_entering(mesh, np.zeros((1, 3)), np.array([[0, 0, 1.0]]), [beam([0, 0, 5.0], [0, 0, 0])], 1.3)


# ------------------------------------------------------------------------------------------- closure

@pytest.fixture(scope="module")
def pebble(tmp_path_factory):
    return pebble_local(tmp_path_factory)


@pytest.fixture(scope="module")
def spots(pebble):
    from disco_core.process.resample import resample_capture

    return resample_capture(pebble["capture"]).spots


def test_sample_is_stratified_and_seeded(spots):
    from disco_core.process.closure import sample_frames

    rows = sample_frames(spots, 60, seed=5)
    assert len(rows) == 60 and np.array_equal(rows, sample_frames(spots, 60, seed=5))
    assert not np.array_equal(rows, sample_frames(spots, 60, seed=6))
    views, colors = spots["view"][rows], spots["color"][rows]
    n_views = len(np.unique(spots["view"]))
    assert len(np.unique(views)) == n_views and np.bincount(colors, minlength=3).min() >= 18
    per_view = np.bincount(views, minlength=n_views)
    assert per_view.max() - per_view.min() <= 3  # the spots go round the views
    assert len(sample_frames(spots, 0)) == 0


def test_a_model_with_the_true_F_closes_and_a_mis_scaled_one_is_detected(pebble, spots):
    from disco_core.process.closure import ClosureOptions, closure
    from disco_core.simulate.truth_throughput import truth_F

    from disco_core.capture.dataset import CaptureDataset

    ds = CaptureDataset(pebble["capture"])
    mesh = ds.mesh
    F = truth_F(mesh, pebble["scene"].material, np.arange(mesh.n_vertices)).astype(np.float32)
    opts = ClosureOptions(frames=45, seed=1)
    got = {}
    for scale in (1.0, 1.2):  # the global term alone, with the beam light: no local term, no atlas
        got[scale] = closure(model_of(mesh, F=F * np.float32(scale), eta=ds.manifest.eta), ds, spots, opts)
    st = got[1.0].stats
    assert st["frames"] >= 40 and st["terms"] == ["global"]
    for c in "rgb":
        assert abs(st["ratio"][c]["median"] - 1.0) < 0.04, st["summary"]  # the inversion and the units
        assert st["ratio"][c]["iqr"] < 0.1
        assert abs(st["bands"]["15-inf"][c]["median"] - 1.0) < 0.1  # far from the spot Gouraud is exact enough
        # Gouraud interpolation cannot make the peak: the near band is dark, the next one bright
        assert st["bands"]["0-2"][c]["median"] < 0.9 < 1.2 < st["bands"]["2-6"][c]["median"]
        assert got[1.2].stats["ratio"][c]["median"] == pytest.approx(1.2 * st["ratio"][c]["median"], rel=2e-3)
    T1, T2 = got[1.0].frames, got[1.2].frames
    C = {c: i for i, c in enumerate(got[1.0].columns)}
    v = T1[:, C["valid"]] > 0
    assert np.all(np.isfinite(T1)) and v.sum() == st["frames"]
    np.testing.assert_allclose(T2[v, C["ratio"]] / T1[v, C["ratio"]], 1.2, rtol=3e-3)  # per frame
    # the noise floor: the photon gain from pairs of neighbouring frames against the simulator's
    truth = json.loads((pebble["capture"].parent / "capture.truth" / "truth.json").read_text())["camera_model"]
    g_true = truth["value_at_full_scale"] / truth["photons_at_full_scale"]
    assert st["noise"]["shot_source"] == "pairs" and st["noise"]["shot_noise"]
    for c in "rgb":
        assert st["noise"]["gain"][c] == pytest.approx(g_true, rel=0.25)
        assert 1e-5 < st["noise"]["sigma"][c] < 1e-2
        far = st["bands"]["15-inf"][c]  # far from the spot the split-half estimate is the noise
        assert 0.4 < far["split_half_sigma"] / far["noise_sigma"] < 2.5
    assert st["within_noise"] == {"r": False, "g": False, "b": False}  # Gouraud's misfit is far above the noise


def test_closure_lands_in_model_json_and_the_evaluation(pebble, tmp_path):
    from disco_core.process.closure import flat_metrics
    from disco_core.render.evaluate import closure_metrics

    bundle = pebble["bundle"]
    st = json.loads((bundle / "model.json").read_text())["statistics"]["closure"]
    assert pebble["stats"]["closure"]["summary"] == st["summary"] and st["summary"].startswith("closure (")
    assert st["frames"] >= 140 and st["terms"] == ["local", "global"]
    for c in "rgb":  # the measured model (local + global term) re-renders its frames within 10 %
        assert abs(st["ratio"][c]["median"] - 1.0) < 0.1
        assert set(st["ratio"][c]) >= {"median", "iqr", "q25", "q75", "p05", "p95", "n_frames"}
    assert set(st["bands"]) == {"0-2", "2-6", "6-15", "15-inf"}
    assert (bundle / "diagnostics" / "closure.png").is_file()
    model = load_bundle(bundle)
    T = model.diagnostics["closure_frames"]
    assert T.shape == (st["frames_sampled"], len(st["frame_table"]["columns"]))
    m = closure_metrics(model, tmp_path, bundle)
    assert m["closure.ratio.g.median"] == st["ratio"]["g"]["median"] and (tmp_path / "closure.png").is_file()
    assert m == {**flat_metrics(st), "closure.figure": "closure.png"}
    assert isinstance(m["closure.within_noise.r"], bool) and "closure.bands.0-2.b.iqr" in m
