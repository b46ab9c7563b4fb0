"""Camera intrinsics from ChArUco board images (paper §4.4): photographs rendered with known intrinsics and
distortion (blur, vignette, noise, 8 bits), recovered K against the truth, rejections named."""
from __future__ import annotations

import numpy as np
import pytest

from disco_core.calibrate.common import CalibrationError
from disco_core.calibrate.intrinsics import BoardSpec, Intrinsics, calibrate_intrinsics, detect_board
from disco_core.calibrate.synthetic import (board_poses, board_texture, distort_normalized, render_board,
                                            undistort_normalized)
from disco_core.errors import InputError

SPEC = BoardSpec(9, 6, 20.0, 15.0)
K = np.array([[820.0, 0.0, 327.3], [0.0, 818.0, 236.1], [0.0, 0.0, 1.0]])
DIST = np.array([-0.12, 0.06, 0.0005, -0.0003, 0.0])
SIZE = (640, 480)


@pytest.fixture(scope="module")
def boards():
    rng = np.random.default_rng(7)
    tex = board_texture(SPEC)
    return [render_board(SPEC, K, DIST, r, t, SIZE, rng, texture=tex) for r, t in board_poses(SPEC, K, SIZE, 12, rng)]


def test_lens_model_round_trip():
    xy = np.random.default_rng(0).uniform(-0.45, 0.45, (200, 2))
    d = distort_normalized(xy, DIST)
    uv = d * [K[0, 0], K[1, 1]] + K[:2, 2]
    assert np.abs(undistort_normalized(uv, K, DIST) - xy).max() < 1e-9


def test_intrinsics_recovered_with_sub_pixel_reprojection(boards):
    intr = calibrate_intrinsics(boards, SPEC)
    assert intr.rms_px <= 0.3
    assert np.all(np.abs(np.diag(intr.K)[:2] / np.diag(K)[:2] - 1) < 0.005)
    assert np.all(np.abs(intr.K[:2, 2] - K[:2, 2]) < 3.0)
    assert abs(intr.dist[0] - DIST[0]) < 0.02
    assert len(intr.per_image_rms) == 12 and not intr.rejected
    # the result round-trips and gives a pinhole Camera of this project's convention
    again = Intrinsics.from_dict(intr.to_dict())
    cam = again.camera()
    assert np.allclose(cam.K, intr.K) and (cam.width, cam.height) == SIZE
    und = again.undistort(boards[0])
    assert und.shape == boards[0].shape and und.dtype == np.uint8


def test_images_without_enough_corners_are_rejected_by_name(boards):
    blank = np.full(boards[0].shape, 40, np.uint8)
    half = boards[1].copy()
    half[:, 200:] = 40
    imgs = [blank, half] + boards[2:8]
    names = ["blank.png", "half.png"] + [f"b{i}.png" for i in range(2, 8)]
    intr = calibrate_intrinsics(imgs, SPEC, names=names, min_corners=20)
    assert "blank.png" in intr.rejected and "ChArUco corners" in intr.rejected["blank.png"]
    assert "blank.png" not in intr.per_image_rms
    with pytest.raises(CalibrationError, match="blank.png"):
        calibrate_intrinsics([blank, blank, boards[2]], SPEC, names=["blank.png", "x.png", "y.png"])


def test_detection_and_board_errors(boards):
    d = detect_board(boards[0], SPEC)
    assert len(d.ids) >= 30 and d.object_points.shape == (len(d.ids), 3)
    assert BoardSpec.parse("9x6:20:15:DICT_4X4_50") == SPEC
    with pytest.raises(InputError):
        BoardSpec.parse("nine by six")
    with pytest.raises(InputError):
        BoardSpec(5, 5, 10.0, 12.0)
    with pytest.raises(InputError, match="dictionary"):
        BoardSpec(5, 5, 10.0, 8.0, "DICT_NOPE").board()
