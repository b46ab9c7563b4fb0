"""A real-rig acquisition (paper §4, Figure 3): runs only when devices are named,

    DISCO_RIG_MOTION=1 DISCO_RIG_LASER=1 pytest tests/core/test_acquire_real.py \\
        --device turntable=/dev/ttyUSB0 --device projector=/dev/ttyACM0 [--device camera=/path/to/drop]

and is skipped otherwise. It scans a tiny plan (two turntable angles, 2 x 2 spots, three colours, short
warm-up) with the real turntable and projector, interrupts it once and resumes, and checks the capture
validates. The camera is a folder camera on ``camera=FOLDER`` (vendor HDR software writing EXRs there),
an OpenCV camera on ``camera=opencv:INDEX``, or, without one, a stand-in that returns black frames (the
devices are what is tested). Motion and lasers need the same opt-ins as test_rig_real.py."""
from __future__ import annotations

import os

import numpy as np
import pytest
import trimesh

from disco_core.capture.dataset import CaptureDataset
from disco_core.rig.acquire import AcquireOptions, acquire
from disco_core.rig.cameras import Capture, FolderCamera, OpenCVCamera
from disco_core.rig.devices import ProjectorConfig, RigConfig, TurntableConfig, identify, open_rig
from disco_core.rig.plan import plan_from_dict

pytestmark = pytest.mark.device


class BlackCamera:
    name = "camera"

    def __init__(self, w, h):
        self.w, self.h = w, h

    def open(self):
        return None

    def close(self):
        return None

    def capture(self, request):
        return Capture(np.zeros((self.h, self.w), np.float32), {})

    def capture_lit(self, request):
        return Capture(np.zeros((self.h, self.w, 3), np.float32), {})


def _named(request):
    given = request.config.getoption("--device")
    if not given:
        pytest.skip("no real device named: run pytest --device turntable=PATH --device projector=PATH")
    named = {}
    for g in given:
        kind, sep, path = g.partition("=")
        if sep and kind in ("turntable", "projector", "camera"):
            named[kind] = path
        else:
            k = identify(g)
            if k:
                named[k] = g
    if "turntable" not in named or "projector" not in named:
        pytest.skip(f"need a turntable and a projector among --device {given}")
    if os.environ.get("DISCO_RIG_MOTION") != "1" or os.environ.get("DISCO_RIG_LASER") != "1":
        pytest.skip("set DISCO_RIG_MOTION=1 and DISCO_RIG_LASER=1 to allow a scan (moves, lasers on)")
    return named


def test_real_rig_scan_with_interrupt_and_resume(request, tmp_path):
    named = _named(request)
    trimesh.creation.box(extents=(20, 20, 20)).export(tmp_path / "box.ply")
    cam_kw = {"width": 64, "height": 48, "fov_x_deg": 20.0, "position": [0.0, -300.0, 50.0]}
    cam = named.get("camera")
    if cam and cam.startswith("opencv:"):
        camera = OpenCVCamera(int(cam.split(":", 1)[1]))
        camera.open()
        h, w = camera.capture(None).image.shape
        camera.close()
        cam_kw.update(width=w, height=h)
    elif cam:
        camera = FolderCamera(cam, timeout_s=30.0)
    else:
        camera = BlackCamera(64, 48)
    plan = plan_from_dict({
        "format": "disco-plan", "schema_version": 1, "object": {"mesh": "box.ply"},
        "projector": {"position": [300.0, 0.0, 50.0]},
        "grid": {"center_rad": [0.0, 0.0], "step_rad": 0.005, "n": [2, 2]},
        "cameras": [cam_kw], "views": [{"turntable_deg": 0.0}, {"turntable_deg": 10.0}],
        "pacing": {"fps": 15.0, "laser_warmup_s": 0.5}, "reference": {"every": 2, "laser": 0}}, "plan.toml", tmp_path)
    cfg = RigConfig(TurntableConfig(named["turntable"], timeout_s=2.0),
                    ProjectorConfig(named["projector"], timeout_s=1.0))
    n = {"k": 0}

    def hook(point, item, out):
        if point == "capture" and item.n_item == 5 and n["k"] == 0:
            n["k"] = 1
            raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        acquire(plan, open_rig(cfg), camera, tmp_path / "cap", AcquireOptions(hook=hook))
    st = acquire(plan, open_rig(cfg), camera, tmp_path / "cap", AcquireOptions(resume=True))
    assert st["complete"] and st["captures"] == len(plan.items()) - 5
    ds = CaptureDataset(tmp_path / "cap")
    ds.verify()
    assert sum(1 for e in ds.journal() if "file" in e) == len(plan.items())
