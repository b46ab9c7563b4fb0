"""Capture figures on a tiny simulated capture of a ball: files, sizes, and the coverage counts against
the ball's analytic visibility and the simulator's truth (laser hit faces)."""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from disco_core.capture.dataset import CaptureDataset
from disco_core.report.figures_sim import FIGURE_PX, coverage_figure_px, write_capture_figures
from disco_core.simulate.rig import simulate_capture
from disco_core.simulate.scene import load_scene

SCENE = """
schema_version = 1
name = "ball"
seed = 5
effects = ["fresnel", "read_noise", "dynamic_range"]

[mesh]
path = "ball.ply"
unit = "mm"

[material]
base = "marble"
eta = 1.3

[rig]
turntable_deg = [0.0, 180.0]
frame_storage = "float"
frame_compression = "zip"

[rig.camera]
width = 64
height = 48
fov_x_deg = 30.0

[[rig.cameras]]
position = [115.0, -40.0, 30.0]
target = [0.0, 0.0, 0.0]

[rig.projector]
position = [130.0, 20.0, 30.0]
target = [0.0, 0.0, 0.0]
grid_step_mm = 4.0
beam_radius_mm = 1.0
"""


@pytest.fixture(scope="module")
def figures(tmp_path_factory):
    d = tmp_path_factory.mktemp("figsim")
    trimesh.creation.icosphere(subdivisions=2, radius=15.0).export(d / "ball.ply")
    (d / "ball.toml").write_text(SCENE)
    cap = d / "cap"
    simulate_capture(load_scene(d / "ball.toml"), cap)
    paths = write_capture_figures(cap, d / "figs")
    return cap, d / "figs", paths


def test_pngs_are_valid_images_of_the_declared_size(figures):
    import matplotlib.image as mpimg

    cap, out, paths = figures
    names = ["sim_frame", "sim_lit", "sim_profile", "sim_coverage"]
    assert [p.name for p in paths] == [n + ".png" for n in names]
    n_views = len(CaptureDataset(cap).views)
    for p, n in zip(paths, names):
        assert p.is_file() and p.stat().st_size < 200_000
        img = mpimg.imread(p)
        w, h = coverage_figure_px(n_views) if n == "sim_coverage" else FIGURE_PX[n]
        assert img.shape[:2] == (h, w)
        assert float(np.std(img[..., :3])) > 0.01  # not blank


def test_coverage_counts_match_the_ball_and_the_truth(figures):
    cap, out, _ = figures
    ds = CaptureDataset(cap)
    V = ds.mesh.vertices
    n = V / np.linalg.norm(V, axis=1, keepdims=True)  # the ball's normals; on a convex mesh front-facing = seen
    rows = json.loads((out / "sim_coverage.json").read_text())["views"]
    assert len(rows) == len(ds.views) + 1
    seen_all, lit_all = np.zeros(len(V), bool), np.zeros(len(V), bool)
    for i, v in enumerate(ds.views):
        cam = v.camera
        uv, depth = cam.project(V)
        assert np.all(depth > 0) and np.all((uv >= 0) & (uv < [cam.width, cam.height]))  # whole ball in frame
        cos = np.einsum("ij,ij->i", n, cam.center - V) / np.linalg.norm(cam.center - V, axis=1)
        assert np.abs(cos).min() > 0.01  # no grazing vertex: the analytic answer is unambiguous
        seen = cos > 0
        faces = np.load(f"{cap}.truth/laser_faces_v{i:03d}.npy")
        lit = np.zeros(len(V), bool)
        lit[ds.mesh.faces[faces].ravel()] = True
        assert lit.sum() > 10 and seen.sum() > 10
        expect = {"view": i, "seen": int((seen & ~lit).sum()), "lit": int((lit & ~seen).sum()),
                  "both": int((seen & lit).sum()), "neither": int((~seen & ~lit).sum()), "vertices": len(V)}
        assert rows[i] == expect
        seen_all |= seen
        lit_all |= lit
    assert rows[-1]["view"] == "all"
    assert rows[-1]["both"] == int((seen_all & lit_all).sum())
    assert rows[-1]["neither"] == int((~seen_all & ~lit_all).sum())


def test_unknown_view_is_an_input_error_naming_the_capture(figures, tmp_path):
    from disco_core.errors import InputError

    cap, _, _ = figures
    with pytest.raises(InputError, match=str(cap)):
        write_capture_figures(cap, tmp_path, view=99)
