"""``disco calibrate ...`` and the white balance (paper §4.4): thin wrappers writing JSON and, with --update,
a validated manifest; white balance from synthetic white-target images with a known camera response."""
from __future__ import annotations

import json
import shutil

import numpy as np

from disco_core.calibrate.photometric import white_balance
from disco_core.capture.dataset import CaptureDataset
from disco_core.capture.exr import write_frame
from disco_core.cli import main

from calib_captures import drift_captures


def _target_images(response, power, rng, shape=(64, 80)):
    yy, xx = np.mgrid[0:shape[0], 0:shape[1]]
    spot = np.exp(-((xx - 41.3) ** 2 + (yy - 30.8) ** 2) / (2 * 2.5 ** 2))
    return [(50.0 * r * p * spot + 0.2 + rng.normal(0, 0.01, shape)).astype(np.float32) for r, p in zip(response, power)]


def test_white_balance_from_a_white_target():
    rng = np.random.default_rng(0)
    response, power = np.array([0.7, 1.0, 1.3]), np.array([10.0, 8.0, 12.0])
    wb = white_balance(_target_images(response, power, rng), power)
    # after dividing by power and multiplying by wb, a white target is grey
    assert np.allclose(wb.white_balance, response[1] / response, rtol=2e-3)
    assert wb.white_balance[1] == 1.0


def test_cli_white_balance_drift_and_pose_update_the_manifest(tmp_path_factory, tmp_path, capsys):
    caps = drift_captures(tmp_path_factory)
    cap = tmp_path / "cap"
    shutil.copytree(caps["drift"], cap)
    rng = np.random.default_rng(1)
    paths = []
    for c, im in zip("rgb", _target_images([0.8, 1.0, 1.2], [10.0, 10.0, 10.0], rng)):
        paths.append(str(tmp_path / f"{c}.exr"))
        write_frame(paths[-1], im, "float", "zip")
    assert main(["calibrate", "white-balance", *paths, "--capture", str(cap), "--update",
                 "--out", str(tmp_path / "wb.json")]) == 0
    wb = json.loads((tmp_path / "wb.json").read_text())["white_balance"]
    assert np.allclose(wb, [1.25, 1.0, 1 / 1.2], rtol=3e-3)
    assert np.allclose(CaptureDataset(cap).manifest.white_balance, wb)

    assert main(["calibrate", "drift", str(cap), "--update", "--figure", str(tmp_path / "drift.png")]) == 0
    man = CaptureDataset(cap).manifest
    assert "drift_correction" in man.raw and (tmp_path / "drift.png").stat().st_size > 1000
    assert man.raw["calibration"][0].startswith("white balance")

    capsys.readouterr()
    assert main(["calibrate", "pose", str(cap), "--views", "0", "--update", "--out", str(tmp_path / "pose.json")]) == 0
    res = json.loads((tmp_path / "pose.json").read_text())
    assert res["mode"] == "per camera position" and len(res["groups"]) == 1 and res["groups"][0]["views"] == [0]
    assert all(min(g["iou"]) > 0.97 for g in res["groups"])
    # a sphere's pose: its centre stays where it was (the start was the truth)
    ds, ds0 = CaptureDataset(cap), CaptureDataset(caps["drift"])
    for v, v0 in zip(ds.views, ds0.views):
        assert np.linalg.norm(v.camera.t - v0.camera.t) < 0.5


def test_cli_projector_from_hits_and_errors(tmp_path, capsys):
    from disco_core.geometry.frames import projector_looking_at

    proj = projector_looking_at([150.0, 25.0, 135.0], [0.0, 0.0, 28.0])
    rng = np.random.default_rng(3)
    pts = rng.uniform([-30, -30, 0], [30, 30, 60], (200, 3))
    np.savez(tmp_path / "hits.npz", deflections=proj.deflections_towards(pts), points=pts + rng.normal(0, 0.1, pts.shape))
    assert main(["calibrate", "projector", "--hits", str(tmp_path / "hits.npz"), "--out", str(tmp_path / "p.json")]) == 0
    got = np.asarray(json.loads((tmp_path / "p.json").read_text())["projector_lab"]["position"])
    assert np.linalg.norm(got - proj.position) < 1.0
    assert main(["calibrate", "projector"]) == 2
    assert "give a CAPTURE" in capsys.readouterr().err
    assert main(["calibrate", "white-balance", "a.exr", "b.exr", "c.exr", "--power", "1,1,1"]) == 2
    assert "not found" in capsys.readouterr().err


def test_cli_intrinsics(tmp_path):
    import cv2

    from disco_core.calibrate.intrinsics import BoardSpec
    from disco_core.calibrate.synthetic import board_poses, board_texture, render_board

    spec = BoardSpec(7, 5, 20.0, 15.0)
    K = np.array([[500.0, 0, 199.5], [0, 500.0, 149.5], [0, 0, 1.0]])
    rng = np.random.default_rng(2)
    tex = board_texture(spec)
    paths = []
    for i, (r, t) in enumerate(board_poses(spec, K, (400, 300), 6, rng)):
        paths.append(str(tmp_path / f"b{i}.png"))
        cv2.imwrite(paths[-1], render_board(spec, K, np.zeros(5), r, t, (400, 300), rng, texture=tex))
    assert main(["calibrate", "intrinsics", *paths, "--board", "7x5:20:15", "--out", str(tmp_path / "k.json"),
                 "--figure", str(tmp_path / "corners.png")]) == 0
    res = json.loads((tmp_path / "k.json").read_text())
    assert res["rms_px"] < 0.3 and abs(res["K"][0][0] / 500.0 - 1) < 0.01
    assert (tmp_path / "corners.png").stat().st_size > 1000
