"""Online processing (`disco acquire --process`): the model made while acquiring equals `disco process` of
the same frames, and an acquisition interrupted mid-view and resumed gives the same model again."""
from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from disco_core.cli import main
from disco_core.model.bundle import load_bundle
from disco_core.process.online import OnlineResampler, discard_frames
from disco_core.rig.acquire import AcquireOptions, acquire
from disco_core.rig.cameras import attach_simulators, detach_simulators, open_camera
from disco_core.rig.devices import open_rig
from disco_core.rig.plan import load_plan
from disco_core.rig.simulators import SimulatedRig
from test_acquire_e2e import _scene  # the noise-free pebble: frames are the same in every acquisition


@pytest.fixture(scope="module")
def online(tmp_path_factory):
    d = tmp_path_factory.mktemp("online")
    scene = _scene(d, '["fresnel", "beam_footprint", "dynamic_range"]')
    assert main(["--quiet", "plan", str(scene), "--out", str(d / "plan.toml")]) == 0
    assert main(["--quiet", "acquire", str(d / "plan.toml"), "--simulate", "--out", str(d / "acq"), "--time-scale", "0",
                 "--process", str(d / "online.disco"), "--keep-frames"]) == 0
    assert main(["--quiet", "process", str(d / "acq"), "--out", str(d / "offline.disco")]) == 0
    return d


def _same_model(a: Path, b: Path) -> None:
    ma, mb = load_bundle(a), load_bundle(b)
    assert np.array_equal(np.asarray(ma.F), np.asarray(mb.F)) and ma.F_scale == mb.F_scale
    assert np.array_equal(ma.observed, mb.observed) and np.array_equal(ma.lit, mb.lit)
    assert np.array_equal(ma.kernel_params, mb.kernel_params) and np.array_equal(ma.T_rho, mb.T_rho)


@pytest.mark.slow
def test_online_model_equals_offline_processing(online, capsys):
    _same_model(online / "online.disco", online / "offline.disco")
    assert not (online / "online.disco.work").exists()  # the online checkpoint goes with the work folder
    frames = list((online / "acq" / "frames").glob("v*/*.exr"))
    assert len(frames) == 600  # --keep-frames


@pytest.mark.slow
def test_interrupted_acquisition_resumes_to_the_same_model(online, tmp_path, capsys):
    plan = load_plan(online / "plan.toml")
    out, bundle = tmp_path / "acq", tmp_path / "resumed.disco"
    views = [v.index for v in plan.views]
    stop_at = next(i for i in plan.items() if i.view == views[1] and i.kind == "frame" and i.laser is not None
                   and i.color == "g")  # inside the second view, after its red frames

    def hook(point, item, root):
        if point == "commit" and item.n_item == stop_at.n_item:
            raise KeyboardInterrupt

    proc = OnlineResampler(out, bundle)
    with SimulatedRig(tmp_path / "hw", "pty", time_scale=0.01) as sims:
        attach_simulators(sims)
        try:
            cfg = sims.config()
            cfg.extra["camera"] = {"driver": "virtual"}
            camera = open_camera(cfg.extra["camera"], cfg, plan)
            with pytest.raises(KeyboardInterrupt):
                acquire(plan, open_rig(cfg), camera, out,
                        AcquireOptions(time_scale=0.0, clock="plan", hook=hook, on_commit=proc.committed))
        finally:
            detach_simulators(sims)
    deadline = 60.0
    while proc.stats["views_resampled"] < 1 and deadline > 0:  # the first view finishes in the background
        time.sleep(0.1)
        deadline -= 0.1
    proc.stop()
    meta = json.loads((tmp_path / "resumed.disco.work" / "online" / "state.json").read_text())
    assert meta["views"] == [views[0]]  # the first view is checkpointed, the second was cut off
    capsys.readouterr()
    assert main(["--quiet", "acquire", str(online / "plan.toml"), "--simulate", "--out", str(out), "--time-scale",
                 "0", "--resume", "--process", str(bundle)]) == 0
    st = json.loads(capsys.readouterr().out)["process"]
    assert st["views_resumed"] == 1 and st["views_resampled"] == len(views) - 1
    assert st["frames_discarded"] == 600
    _same_model(bundle, online / "offline.disco")
    assert not list((out / "frames").glob("v*/*.exr"))
    assert main(["validate", str(out)]) == 0
    assert "discarded" in capsys.readouterr().out


@pytest.mark.slow
def test_discarded_frames_are_recorded(online, tmp_path):
    cap = tmp_path / "cap"
    shutil.copytree(online / "acq", cap)
    assert discard_frames(cap) == 600
    assert json.loads((cap / "manifest.json").read_text())["acquisition"]["frames"] == "discarded"
    assert main(["validate", str(cap)]) == 0
    (cap / "lit" / "v000.exr").write_bytes(b"broken")  # lit images are still checked
    assert main(["validate", str(cap)]) != 0
