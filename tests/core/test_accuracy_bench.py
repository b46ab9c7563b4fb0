"""``disco bench accuracy`` on the pebble: every piece against known answers (the sphere's radius, the
capture's own frames, the ground-truth render, hand-made Pareto fronts); no timing assertions."""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh

from disco_core.report.accuracy_bench import (Point, capture_subset, decimate, pareto_front, run_accuracy_bench,
                                              spread_views, sweep_points)

DATA = Path(__file__).resolve().parents[1] / "data"
RADIUS = 12.0
SIDE_CAMERA = """
[evaluate.lights.camera]
position = [-30.0, -50.0, 45.0]
target = [0.0, 0.0, 0.0]
width = 48
height = 40
fov_x_deg = 30.0
"""
#: a small atlas keeps the local pass short; one point per dimension
SWEEP = {"base_atlas": 128, "vertices": (320,), "views": (2,), "kernel": (0,), "f_dtype": ("float16",)}


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    from disco_core.simulate.scene import load_scene

    d = tmp_path_factory.mktemp("accuracy")
    trimesh.creation.icosphere(subdivisions=3, radius=RADIUS).export(d / "pebble.ply")
    # the last held-out light ("side") is scored from a camera of its own
    (d / "scene.toml").write_text((DATA / "pebble_scene.toml").read_text() + SIDE_CAMERA)
    scene = load_scene(d / "scene.toml")
    res = run_accuracy_bench(d / "out", scene=scene, sweep=SWEEP, n_samples=4000, reps=1, docs=d / "docs")
    return d, scene, res


def test_pareto_front_of_hand_made_points():
    cost = [1.0, 2.0, 3.0, 4.0, 2.0, np.nan, 0.5, 5.0]
    err = [5.0, 3.0, 4.0, 1.0, 3.0, 0.0, 9.0, 1.0]
    # (3, 4) is beaten by (2, 3); (2, 3) twice: neither beats the other; NaN never counts;
    # (5, 1) is beaten by (4, 1) (same error, cheaper)
    assert pareto_front(cost, err).tolist() == [True, True, False, True, True, False, True, False]
    assert pareto_front([], []).tolist() == []
    assert pareto_front([1.0], [1.0]).tolist() == [True]


def test_decimated_sphere_stays_on_the_sphere():
    from disco_core.geometry.mesh import make_mesh

    s = trimesh.creation.icosphere(subdivisions=3, radius=RADIUS)
    fine = make_mesh(s.vertices, s.faces, "sphere")
    coarse = decimate(fine, 160)
    assert abs(coarse.n_vertices - 160) <= 8
    assert coarse.trimesh.is_watertight
    r = np.linalg.norm(coarse.vertices, axis=1)
    assert np.all(np.abs(r - RADIUS) < 0.05 * RADIUS)
    assert math.isclose(coarse.trimesh.area, fine.trimesh.area, rel_tol=0.06)
    assert decimate(fine, 10_000) is fine


def test_spread_views_covers_angles_then_cameras():
    from types import SimpleNamespace as NS

    views = [NS(index=4 * c + a, camera_index=c, turntable_deg=90.0 * a) for c in range(2) for a in range(4)]
    four = spread_views(views, 4)
    assert sorted({views[i].turntable_deg for i in four}) == [0.0, 90.0, 180.0, 270.0]
    assert {views[i].camera_index for i in four} == {0, 1}
    two = spread_views(views, 2)
    assert sorted(views[i].turntable_deg for i in two) == [0.0, 180.0]
    assert spread_views(views, 99) == list(range(8))


@pytest.mark.slow
def test_capture_subset_reads_the_same_frames(bench, tmp_path):
    from disco_core.capture.dataset import CaptureDataset
    from disco_core.validate import validate_path

    d, _, _ = bench
    cap = d / "out" / "capture"
    full = CaptureDataset(cap)
    coarse = decimate(full.mesh, 200)
    sub = CaptureDataset(capture_subset(cap, tmp_path / "sub", [3, 1], coarse))
    assert [v.turntable_deg for v in sub.views] == [full.views[3].turntable_deg, full.views[1].turntable_deg]
    assert sub.mesh.n_vertices == coarse.n_vertices
    for new, old in enumerate((3, 1)):
        np.testing.assert_array_equal(sub.views[new].lasers, full.views[old].lasers)
        las = full.views[old].lasers[::7]
        np.testing.assert_array_equal(sub.read_frames(new, "g", las), full.read_frames(old, "g", las))
    sub.verify()  # journal rewritten: every frame present with its checksum
    assert "frames" in validate_path(tmp_path / "sub")


def test_sweep_varies_one_dimension_at_a_time():
    pts, notes = sweep_points(8, kernels=False)
    base = pts[0]
    assert base.dimension == "base" and base.kernel_size in (None, 0) and not base.detail
    for p in pts[1:-1]:
        changed = [f for f in ("n_vertices", "n_views", "kernel_size", "detail", "f_dtype", "solver")
                   if getattr(p, f) != getattr(base, f)]
        assert len(changed) == 1, p
    assert [p.value for p in pts if p.dimension == "views"] == ["2", "4"]
    assert not any(p.dimension == "kernel" for p in pts) and any("kernel" in n for n in notes)
    pts, notes = sweep_points(8, kernels=True)
    assert pts[0].kernel_size == 7 and [p.value for p in pts if p.dimension == "kernel"] == ["none", "5x5", "9x9"]
    assert [p.detail for p in pts if p.dimension == "detail"] == [False]
    assert isinstance(pts[0], Point) and not notes
    assert pts[-1] == dataclasses.replace(pts[0], value="again")  # the base measured again, last


@pytest.mark.slow
def test_bench_writes_table_plot_and_json_with_finite_numbers(bench):
    d, scene, res = bench
    rows = res["rows"]
    assert [r["dimension"] for r in rows][:2] == ["base", "vertices"]
    for r in rows:
        for k in ("process_s", "model_mb", "relight_ms_per_frame", "rel_rmse_mean"):
            assert math.isfinite(r[k]) and r[k] > 0, (r["dimension"], k)
        assert set(r["rel_rmse"]) == {l.name for l in scene.eval_lights}
    for folder, fig in ((d / "out", d / "out"), (d / "docs", d / "docs" / "figures")):
        md = (folder / "accuracy-vs-time.md").read_text()
        assert md.count("\n| ") == len(rows) + 1  # header + one line per point
        assert "rel_rmse smooth" in md
        # the kernel dimension is measured, or the table says why not
        assert any(r["dimension"] == "kernel" for r in rows) or "skipped" in md
        assert (fig / "accuracy_pareto.png").stat().st_size > 5000
        back = json.loads((fig / "accuracy_bench.json").read_text())
        assert len(back["rows"]) == len(rows)
    # the fronts written are the fronts of the written numbers
    err = [r["rel_rmse_mean"] for r in rows]
    assert [r["pareto_size"] for r in rows] == pareto_front([r["model_mb"] for r in rows], err).tolist()
    assert any(r["pareto_process"] for r in rows)


@pytest.mark.slow
def test_bench_scores_against_ground_truth(bench):
    _, _, res = bench
    by = {r["dimension"]: r for r in res["rows"]}
    base = by["base"]
    assert base["n_vertices"] == 642 and base["n_views"] == 6
    assert res["setup"]["cameras_by_light"] == {"smooth": [64, 64], "side": [48, 40]}
    # the pebble's global term relights within 10 % of the truth (test_pipeline), here from the held-out
    # cameras of the bench (the local term's own accuracy is tested in its modules)
    glob = by.get("kernel", base)
    assert glob["kernel_size"] == 0 or "kernel" not in by
    assert all(v < 0.10 for v in glob["rel_rmse"].values())
    assert all(0 < v < 0.5 for v in base["rel_rmse"].values())
    assert by["vertices"]["n_vertices"] < 340
    assert by["views"]["n_views"] == 2
    assert by["views"]["rel_rmse_mean"] > base["rel_rmse_mean"]  # two views leave most of F unmeasured
    # float16 halves F on disk and costs almost nothing in accuracy
    assert by["f_dtype"]["model_mb"] < 0.7 * base["model_mb"]
    assert abs(by["f_dtype"]["rel_rmse_mean"] - base["rel_rmse_mean"]) < 0.005
