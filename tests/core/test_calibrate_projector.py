"""Laser projector pose from laser hits and deflections (paper §4.4): hits of a known projector (the demo
rig's, plus noise and outliers) and the spots detected in a virtual capture's frames."""
from __future__ import annotations

import numpy as np
import pytest

from disco_core.calibrate.common import CalibrationError, rotation_angle_deg
from disco_core.calibrate.projector import (calibrate_projector, fit_projector, fit_projector_views,
                                            hits_from_capture, initial_projector, ray_distances)
from disco_core.geometry.frames import Projector, projector_lab_to_world
from disco_core.geometry.raycast import first_hits

from calib_captures import drift_captures


@pytest.fixture(scope="module")
def demo():
    from disco_core.simulate.rig import lab_projector, laser_grid
    from disco_core.simulate.scene import default_scene_path, load_scene

    scene = load_scene(default_scene_path())
    return scene, lab_projector(scene), laser_grid(scene)


def _hits(scene, lab, grid, angles, noise, rng):
    D, P = [], []
    for a in angles:
        pw = projector_lab_to_world(lab, np.radians(a))
        o, d = pw.rays(grid)
        hit, _, pts, _ = first_hits(scene.mesh, o, d)
        D.append(grid[hit])
        P.append(pts[hit] + rng.normal(0.0, noise, pts[hit].shape))
    return D, P


def test_projector_position_within_1_mm_from_noisy_hits_without_a_guess(demo):
    scene, lab, grid = demo
    rng = np.random.default_rng(0)
    angles = [0.0, 120.0, 240.0]
    D, P = _hits(scene, lab, grid, angles, 0.3, rng)
    fit = fit_projector_views(D, P, angles)
    assert np.linalg.norm(fit.projector.position - lab.position) < 1.0
    assert rotation_angle_deg(fit.projector.R, lab.R) < 0.1
    assert 0.2 < fit.rms_mm < 0.6  # the noise's perpendicular part (0.3 * sqrt(2) = 0.42)
    # one view alone, PnP start only
    init = initial_projector(D[0], P[0])
    assert np.linalg.norm(init.position - lab.position) < 5.0


def test_outliers_do_not_pull_the_pose(demo):
    scene, lab, grid = demo
    rng = np.random.default_rng(1)
    D, P = _hits(scene, lab, grid, [0.0], 0.2, rng)
    d, p = D[0], P[0].copy()
    bad = rng.choice(len(p), size=len(p) // 10, replace=False)
    p[bad] += rng.normal(0.0, 6.0, (len(bad), 3))
    fit = fit_projector(d, p, initial=Projector(lab.position + [5.0, -4.0, 3.0], lab.R))
    assert np.linalg.norm(fit.projector.position - lab.position) < 1.0
    assert fit.n_outliers >= 0.8 * len(bad)
    assert np.median(ray_distances(lab, d, P[0])) < 0.3


def test_too_few_hits_is_an_error(demo):
    _, lab, grid = demo
    with pytest.raises(CalibrationError, match="usable hit points"):
        fit_projector(grid[:5], np.zeros((5, 3)))


def test_projector_from_the_spots_of_a_capture(tmp_path_factory, tmp_path):
    import shutil

    from disco_core.capture.dataset import CaptureDataset
    from disco_core.simulate.rig import lab_projector
    from disco_core.simulate.scene import load_scene

    caps = drift_captures(tmp_path_factory)
    true_lab = lab_projector(load_scene(caps["scene_nodrift"]))
    cap = tmp_path / "cap"
    shutil.copytree(caps["nodrift"], cap)
    # the manifest's projector is 5 mm off: calibration must bring it back
    import json

    m = json.loads((cap / "manifest.json").read_text())
    for v in m["views"]:
        v["projector"]["position"] = (np.asarray(v["projector"]["position"]) + [3.0, -4.0, 0.0]).tolist()
    (cap / "manifest.json").write_text(json.dumps(m))
    d, p, a = hits_from_capture(cap)
    assert sum(len(x) for x in d) > 100
    res = calibrate_projector(cap, update=True, stride=1)
    assert res["moved_mm"] > 3.0
    ds = CaptureDataset(cap)
    for v in ds.views:
        want = projector_lab_to_world(true_lab, np.radians(v.turntable_deg))
        assert np.linalg.norm(v.projector.position - want.position) < 1.0
