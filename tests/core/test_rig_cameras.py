"""Cameras of the rig (paper §4.2): HDR from exposure brackets against a known radiance image and response,
the folder camera's wait for new complete EXRs, the virtual camera against the simulated devices' state."""
from __future__ import annotations

import ctypes
import threading
import time

import numpy as np
import pytest

from disco_core.capture.exr import write_exr, write_frame
from disco_core.errors import SchemaError
from disco_core.rig.cameras import (CameraDisconnected, CameraTimeout, CaptureRequest, FolderCamera, OpenCVCamera,
                                    open_camera)

cv2 = pytest.importorskip("cv2")


@pytest.fixture(scope="module", autouse=True)
def _one_blas_thread():
    """cv2 ships its own OpenBLAS, whose worker threads spin: on a loaded 2-core machine the response
    recovery (one SVD) then takes minutes instead of a second. One thread gives the same response in a
    bounded time. (Linux: the loaded libraries are found in /proc/self/maps; elsewhere nothing changes.)"""
    try:
        with open("/proc/self/maps") as f:
            paths = sorted({ln.split()[-1] for ln in f if "openblas" in ln.lower() and "/" in ln})
    except OSError:
        paths = []
    restore = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
            get, put = lib.openblas_get_num_threads, lib.openblas_set_num_threads
        except (OSError, AttributeError):       # not an OpenBLAS with the plain API (numpy's is prefixed)
            continue
        restore.append((put, get()))
        put(1)
    yield
    for put, n in restore:
        put(n)


REQ = CaptureRequest("frame", 0, 0, "r", 3)


def _radiance(h=48, w=64):
    """A known radiance image over three decades (0.1 .. 100), textured so every grey level occurs."""
    yy, xx = np.mgrid[0:h, 0:w]
    return np.exp(np.log(0.1) + (xx / (w - 1)) * np.log(1e3)) * (1.0 + 0.3 * np.sin(yy / 4.0))


def _response(x):
    """A known, non-linear, saturating camera response: exposure (radiance x seconds) -> 0..255."""
    return 255.0 * (1.0 - np.exp(-x)) ** 0.6


class FakeCapture:
    """A cv2.VideoCapture stand-in: 8-bit images of ``radiance`` through ``_response`` at the exposure set
    by CAP_PROP_EXPOSURE (seconds), with half a count of noise."""

    def __init__(self, radiance, seed=0, grey=True):
        self.E, self.t, self.grey = radiance, 1.0, grey
        self.rng = np.random.default_rng(seed)
        self.props = []

    def isOpened(self):
        return True

    def set(self, prop, value):
        self.props.append((prop, value))
        if prop == cv2.CAP_PROP_EXPOSURE:
            self.t = float(value)
        return True

    def read(self):
        v = _response(self.E * self.t * 0.5) + self.rng.normal(0.0, 0.5, self.E.shape)
        img = np.clip(np.round(v), 0, 255).astype(np.uint8)
        return True, img if self.grey else np.repeat(img[:, :, None], 3, axis=2)

    def release(self):
        pass


def _rel_err(est, truth):
    r = est / truth
    return np.abs(r / np.median(r) - 1.0)          # radiance is known up to one global factor


def test_bracket_merges_to_linear_radiance_within_a_few_percent():
    E = _radiance()
    exposures = 4.0 ** np.arange(-5, 2)              # 1/1024 .. 4 s, factor 4
    cam = OpenCVCamera(FakeCapture(E), exposures_s=exposures, flush_frames=0)
    cam.open()
    cam.calibrate_response([cam.bracket(), cam.bracket()])
    cap = cam.capture(REQ)
    assert cap.image.shape == E.shape and cap.image.dtype == np.float32 and np.all(np.isfinite(cap.image))
    err = _rel_err(cap.image.astype(np.float64), E)
    assert np.median(err) < 0.02 and np.percentile(err, 95) < 0.06
    # linear: a 10x brighter patch reads 10x brighter (the raw 8-bit values are far from linear)
    lo, hi = (E > 0.9) & (E < 1.1), (E > 9) & (E < 11)
    ratio = np.median(cap.image[hi]) / np.median(cap.image[lo])
    assert 9.0 < ratio < 11.0
    assert set(cap.exposure) >= {"exposures_s", "method", "saturated_fraction"}
    lit = cam.capture_lit(REQ)
    assert lit.image.shape == E.shape + (3,)
    cam.close()


def test_saved_response_is_reused_and_validated(tmp_path):
    E = _radiance(24, 32)
    cam = OpenCVCamera(FakeCapture(E, grey=False), exposures_s=4.0 ** np.arange(-5, 2), flush_frames=0)
    cam.open()
    resp = cam.calibrate_response(save=tmp_path / "response.npy")
    again = OpenCVCamera(FakeCapture(E, seed=1), exposures_s=4.0 ** np.arange(-5, 2), flush_frames=0,
                         response=tmp_path / "response.npy")
    assert np.array_equal(again.response, resp)
    np.save(tmp_path / "bad.npy", np.ones((10, 3)))
    with pytest.raises(Exception, match="256, 1, 3"):
        OpenCVCamera(0, response=tmp_path / "bad.npy")


def test_exposure_units_and_failures():
    fake = FakeCapture(_radiance(8, 8))
    cam = OpenCVCamera(fake, exposures_s=[0.001, 0.01], exposure_units="100us", flush_frames=2)
    cam.open()
    cam.bracket()
    exp = [v for p, v in fake.props if p == cv2.CAP_PROP_EXPOSURE]
    assert exp == pytest.approx([10.0, 100.0])

    class Dead(FakeCapture):
        def read(self):
            return False, None
    cam = OpenCVCamera(Dead(_radiance(8, 8)), exposures_s=[0.001, 0.01])
    cam.open()
    with pytest.raises(CameraTimeout):
        cam.capture(REQ)

    class Closed(FakeCapture):
        def isOpened(self):
            return False
    with pytest.raises(CameraDisconnected):
        OpenCVCamera(Closed(_radiance(8, 8)), exposures_s=[0.001, 0.01]).open()
    with pytest.raises(Exception, match="two or more"):
        OpenCVCamera(0, exposures_s=[0.01])


def test_folder_camera_waits_for_a_new_complete_file(tmp_path):
    drop = tmp_path / "drop"
    drop.mkdir()
    old = np.full((6, 8), 7.0, np.float32)
    write_frame(drop / "f0000.exr", old, "float", "zip")          # there before: never delivered
    cam = FolderCamera(drop, timeout_s=5.0, stable_s=0.02, poll_s=0.005)
    cam.open()
    img = np.arange(48, dtype=np.float32).reshape(6, 8)

    def vendor():                                                # writes a partial file first, then the frame
        time.sleep(0.05)
        (drop / "f0001.exr").write_bytes(b"\x76\x2f\x31\x01partial")
        time.sleep(0.1)
        write_frame(drop / ".f0001.exr", img, "float", "zip")      # hidden while written
        (drop / ".f0001.exr").replace(drop / "f0001.exr")
    th = threading.Thread(target=vendor)
    th.start()
    cap = cam.capture(REQ)
    th.join()
    assert np.array_equal(cap.image, img) and cap.exposure["file"] == "f0001.exr"
    # RGB files: mean of the channels for a frame, RGB for the lit image
    rgb = {"R": img, "G": 2 * img, "B": 3 * img}
    write_exr(drop / "f0002.exr", rgb, "float", "zip")
    assert np.allclose(cam.capture(REQ).image, 2 * img)
    write_exr(drop / "f0003.exr", rgb, "float", "zip")
    lit = cam.capture_lit(REQ).image
    assert lit.shape == (6, 8, 3) and np.allclose(lit[..., 2], 3 * img)
    quick = FolderCamera(drop, timeout_s=0.1, stable_s=0.01, poll_s=0.01)
    quick.open()
    with pytest.raises(CameraTimeout, match="no new complete"):
        quick.capture(REQ)
    with pytest.raises(CameraDisconnected):
        FolderCamera(tmp_path / "nowhere").open()


def test_open_camera_from_rig_toml_tables(tmp_path):
    cam = open_camera({"driver": "folder", "folder": "drop", "timeout_s": 2.0}, base=tmp_path)
    assert isinstance(cam, FolderCamera) and cam.folder == tmp_path / "drop"
    cam = open_camera({"driver": "opencv", "source": 3, "exposures_s": [0.01, 0.04]})
    assert isinstance(cam, OpenCVCamera)
    with pytest.raises(SchemaError, match="unknown keys"):
        open_camera({"driver": "folder", "folder": "x", "exposure": 1})
    with pytest.raises(SchemaError, match="driver"):
        open_camera({"driver": "gopro"})
