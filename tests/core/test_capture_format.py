import json

import numpy as np
import pytest

from disco_core.capture.dataset import CaptureDataset, CaptureWriter, View
from disco_core.capture.exr import read_frame, write_frame
from disco_core.errors import FrameError, InputError, SchemaError
from disco_core.geometry.frames import Camera, intrinsics, look_at, projector_looking_at


def _tiny_dataset(root, mesh, w=32, h=24):
    wr = CaptureWriter(root)
    grid = np.array([[0.0, 0.0], [0.01, 0.0]])
    wr.write_static(mesh, grid)
    R, t = look_at([80, 0, 0], [0, 0, 0])
    cam = Camera(intrinsics(w, h, 40), R, t, w, h)
    lit = wr.write_lit(0, np.ones((h, w, 3), np.float32))
    for c in "rgb":
        for l in (0, 1):
            wr.write_frame(0, c, l, np.full((h, w), 0.5, np.float32), t_s=0.0)
    v = View(0, 0, 0.0, cam, projector_looking_at([90, 10, 0], [0, 0, 0]), np.array([0, 1]), lit)
    wr.write_manifest({"units": "mm", "mesh": "mesh.ply", "laser_grid": "laser_grid.npy",
                       "lasers": [{"name": n, "wavelength_nm": wl, "power_mw": 10.0}
                                  for n, wl in zip("rgb", (635, 532, 476))],
                       "views": [v.to_dict()], "eta": 1.3, "value_per_radiance": 50.0,
                       "white_balance": [1, 1, 1], "frame_storage": {"dtype": "half", "compression": "rle"}})
    wr.close()
    return root


def test_round_trip_and_stream(tmp_path, sphere_mesh):
    ds = CaptureDataset(_tiny_dataset(tmp_path / "cap", sphere_mesh))
    assert ds.mesh.n_vertices == sphere_mesh.n_vertices
    batches = list(ds.iter_frames(0, "g", batch=1))
    assert [b[0].tolist() for b in batches] == [[0], [1]]
    assert np.allclose(batches[0][1], 0.5)
    ds.verify()
    j = ds.journal()
    assert [e["color"] for e in j if "color" in e] == list("rrggbb")


def _edit_manifest(root, fn):
    p = root / "manifest.json"
    m = json.loads(p.read_text())
    fn(m)
    p.write_text(json.dumps(m))


def test_bad_manifests_rejected(tmp_path, sphere_mesh):
    root = _tiny_dataset(tmp_path / "cap", sphere_mesh)
    _edit_manifest(root, lambda m: m.update(schema_version=99))
    with pytest.raises(SchemaError, match="schema_version 99"):
        CaptureDataset(root)
    _edit_manifest(root, lambda m: m.update(schema_version=1, mesh="../../etc/passwd"))
    with pytest.raises(InputError, match="escapes"):
        CaptureDataset(root)
    _edit_manifest(root, lambda m: m.update(mesh="/abs/mesh.ply"))
    with pytest.raises(InputError, match="relative"):
        CaptureDataset(root)


def test_bad_frames_rejected(tmp_path, sphere_mesh):
    root = _tiny_dataset(tmp_path / "cap", sphere_mesh)
    ds = CaptureDataset(root)
    p = ds.frame_path(0, "r", 1)
    p.write_bytes(p.read_bytes()[:40])  # truncated
    with pytest.raises(FrameError, match="checksum differs from the journal"):  # the journal's CRC first
        ds.read_frames(0, "r", [1])
    ds.verify_crc = False  # the decoder's own checks
    with pytest.raises(FrameError, match="cannot decode"):
        ds.read_frames(0, "r", [1])
    p.unlink()
    with pytest.raises(FrameError, match="missing"):
        ds.read_frames(0, "r", [1])
    write_frame(p, np.ones((5, 5), np.float32))
    with pytest.raises(FrameError, match="image size"):
        ds.read_frames(0, "r", [1])
    with pytest.raises(FrameError, match="NaN"):
        write_frame(tmp_path / "nan.exr", np.full((4, 4), np.nan, np.float32))
    with pytest.raises(FrameError, match="checksum|missing|decode"):
        ds.verify()


def test_exr_holds_120_db(tmp_path):
    img = np.logspace(-3, 3, 60, dtype=np.float32).reshape(6, 10)  # 120 dB
    write_frame(tmp_path / "a.exr", img, "half", "rle")
    back = read_frame(tmp_path / "a.exr")
    assert np.allclose(back, img, rtol=1e-3)
