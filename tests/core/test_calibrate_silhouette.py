"""Object pose by silhouette registration (paper §4.4, Lensch et al. 2001 in spirit): the demo cow's lit
images from the virtual rig, registered from a pose perturbed by 3 mm and 3 deg, against the true pose."""
from __future__ import annotations

import numpy as np
import pytest

from disco_core.calibrate.bench_calibration import lit_views, perturbation, perturbed
from disco_core.calibrate.common import CalibrationError
from disco_core.calibrate.silhouette import (pose_error, register_views, render_coverage, segment_silhouette)


@pytest.fixture(scope="module")
def cow():
    from disco_core.simulate.scene import default_scene_path, load_scene

    scene = load_scene(default_scene_path())
    return scene, lit_views(scene, [0, 2, 4, 7])


def test_segmentation_and_rendering_agree_with_the_true_silhouette(cow):
    scene, views = cow
    for cam, lit, hit in views:
        mask = segment_silhouette(lit)
        assert np.array_equal(mask, hit)
        cov = render_coverage(scene.mesh, cam)
        assert np.logical_xor(cov > 0.5, hit).sum() < 0.01 * hit.sum()
    # noise, a dim background and specks: still the silhouette up to a few pixels
    cam, lit, hit = views[0]
    rng = np.random.default_rng(0)
    noisy = lit + 0.003 * lit.max() * (1 + rng.random(lit.shape))
    noisy[5, 5] = noisy[20, 100] = lit.max()
    m = segment_silhouette(noisy)
    assert np.logical_xor(m, hit).sum() < 0.01 * hit.sum()


def test_pose_recovered_within_half_a_mm_and_a_fifth_of_a_degree(cow):
    scene, views = cow
    mesh = scene.mesh
    rng = np.random.default_rng(4)
    Rw, tw = perturbation(rng, 3.0, 3.0)
    data = views[:3]  # one camera position, three turntable angles
    centre = 0.5 * (mesh.vertices.min(0) + mesh.vertices.max(0))
    cc = data[0][0].R @ centre + data[0][0].t
    start = [perturbed(cam, Rw, tw, cc) for cam, _, _ in data]
    assert pose_error(start[0], data[0][0], mesh)[1] == pytest.approx(3.0, abs=1e-6)
    r = register_views(mesh, start, [segment_silhouette(lit) for _, lit, _ in data], [0, 2, 4])
    for est, (cam, _, _) in zip(r.cameras, data):
        mm, deg = pose_error(est, cam, mesh)
        assert mm < 0.5 and deg < 0.2
    assert min(r.iou) > 0.98 and r.iou_initial[0] < r.iou[0]


def test_single_view_registration(cow):
    scene, views = cow
    mesh = scene.mesh
    cam, lit, _ = views[3]
    rng = np.random.default_rng(2)
    Rw, tw = perturbation(rng, 3.0, 3.0)
    cc = cam.R @ mesh.vertices.mean(0) + cam.t
    r = register_views(mesh, [perturbed(cam, Rw, tw, cc)], [segment_silhouette(lit)])
    mm, deg = pose_error(r.cameras[0], cam, mesh)
    assert mm < 0.5 and deg < 0.5  # one silhouette resolves out-of-plane rotation worst (docs/calibration.md)


def test_errors(cow):
    scene, views = cow
    with pytest.raises(CalibrationError, match="no object"):
        segment_silhouette(np.zeros((64, 80)))
    cam, lit, _ = views[0]
    far = perturbed(cam, np.eye(3), np.array([200.0, 0.0, 0.0]), np.zeros(3))
    with pytest.raises(CalibrationError, match="initial pose"):
        register_views(scene.mesh, [far], [segment_silhouette(lit)])
