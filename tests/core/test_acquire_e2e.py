"""End to end on simulated hardware: device simulators over ptys -> `disco acquire` (with faults)
-> `disco calibrate pose --update` -> `disco process` -> relight (`disco evaluate`, against the ground truth
under held-out lights). And the uncalibrated capture (the plan's poses, which are the truth here) against
the virtual rig's direct `disco simulate` of the same plan: the same frames must give the same F."""
from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh

from disco_core.capture.dataset import CaptureDataset
from disco_core.cli import main
from disco_core.model.bundle import load_bundle
from disco_core.rig.cameras import attach_simulators, detach_simulators
from disco_core.rig.simulators import FaultPlan, SimulatedRig

DATA = Path(__file__).resolve().parents[1] / "data"


def _scene(d: Path, effects: str, extra: str = "") -> Path:
    """The test pebble without camera noise (the virtual camera seeds its noise per frame, simulate per
    capture: only noise-free frames can be compared one to one), one camera, a 2.5 mm grid. The pebble is
    a tilted ellipsoid: a sphere's silhouette cannot tell its rotation (calibration needs one)."""
    from disco_core.geometry.frames import rot_z

    m = trimesh.creation.icosphere(subdivisions=3, radius=12.0)
    c, s = np.cos(0.3), np.sin(0.3)
    R = rot_z(0.35) @ np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    trimesh.Trimesh(m.vertices * [1.3, 1.0, 0.75] @ R.T, m.faces, process=False).export(d / "pebble.ply")
    text = (DATA / "pebble_scene.toml").read_text()
    text = re.sub(r"effects = \[[^\]]*\]", f"effects = {effects}", text)
    text = text.replace("grid_step_mm = 2.0", "grid_step_mm = 2.5")
    text = re.sub(r"\[\[rig.cameras\]\]\nposition = \[50.0, 70.0, 70.0\]\ntarget = \[0.0, 0.0, 0.0\]\n", "", text)
    (d / "scene.toml").write_text(text + extra)
    return d / "scene.toml"


def _acquire(d: Path, scene: Path, plan: Path, out: Path, tt_plan=None, pj_plan=None) -> dict:
    with SimulatedRig(d / f"hw_{out.name}", "pty", turntable_plan=tt_plan, projector_plan=pj_plan,
                      time_scale=0.01) as sims:
        attach_simulators(sims)
        try:
            cfg = sims.config()
            cfg.extra["camera"] = {"driver": "virtual", "scene": str(scene)}
            (d / "rig.toml").write_text(cfg.to_toml())
            assert main(["--quiet", "acquire", str(plan), "--rig", str(d / "rig.toml"), "--out", str(out),
                         "--time-scale", "0"]) == 0
        finally:
            detach_simulators(sims)
        return sims.faults_injected()


@pytest.fixture(scope="module")
def e2e(tmp_path_factory):
    d = tmp_path_factory.mktemp("e2e")
    scene = _scene(d, '["fresnel", "beam_footprint", "dynamic_range"]')
    assert main(["--quiet", "plan", str(scene), "--out", str(d / "plan.toml")]) == 0
    faults = _acquire(d, scene, d / "plan.toml", d / "acq", FaultPlan(p=0.05, seed=1, max_faults=2),
                      FaultPlan(p=0.01, seed=2, max_faults=4))
    assert main(["--quiet", "simulate", str(scene), "--out", str(d / "sim")]) == 0
    shutil.copytree(d / "acq", d / "cal")
    assert main(["--quiet", "calibrate", "pose", str(d / "cal"), "--update", "--out", str(d / "pose.json")]) == 0
    for name in ("acq", "sim", "cal"):
        assert main(["--quiet", "process", str(d / name), "--out", str(d / f"{name}.disco"), "--kernel-size", "0",
                     "--no-detail"]) == 0
    assert main(["--quiet", "evaluate", str(d / "cal.disco"), "--scene", str(scene), "--out", str(d / "eval")]) == 0
    return d, faults


@pytest.mark.slow
def test_acquired_frames_equal_the_virtual_rigs(e2e):
    d, faults = e2e
    assert sum(faults.values()) >= 2                                  # the acquisition really met faults
    a, s = CaptureDataset(d / "acq"), CaptureDataset(d / "sim")
    a.verify()
    assert main(["validate", str(d / "acq")]) == 0
    assert len(a.views) == len(s.views) == 3
    for va, vs in zip(a.views, s.views):
        assert np.array_equal(va.lasers, vs.lasers) and va.turntable_deg == vs.turntable_deg
        assert np.allclose(va.camera.R, vs.camera.R, atol=1e-12) and np.allclose(va.projector.position,
                                                                                   vs.projector.position)
        assert np.array_equal(a.lit_image(va.index), s.lit_image(vs.index))
        for c in "rgb":
            fa, fs = a.read_frames(va.index, c, va.lasers), s.read_frames(vs.index, c, vs.lasers)
            diff = np.abs(fa - fs)
            # the galvo gets 6 decimals of a degree: a few pixels land on the next 10-bit HDR step
            assert diff.max() <= 2e-3 * fs.max() and np.mean(diff > 0) < 1e-3
    ma = json.loads((d / "acq" / "manifest.json").read_text())
    ms = json.loads((d / "sim" / "manifest.json").read_text())
    assert {k: v for k, v in ma.items() if k not in ("acquisition", "provenance")} == \
        {k: v for k, v in ms.items() if k != "provenance"}


@pytest.mark.slow
def test_same_frames_give_the_same_F(e2e):
    d, _ = e2e
    a, s = load_bundle(d / "acq.disco"), load_bundle(d / "sim.disco")
    Fa = np.asarray(a.F, np.float64) * a.F_scale
    Fs = np.asarray(s.F, np.float64) * s.F_scale
    assert np.array_equal(np.asarray(a.observed), np.asarray(s.observed))
    assert np.abs(Fa - Fs).max() <= 1e-3 * Fs.max()
    pos = Fs > 0
    assert np.median(np.abs(Fa[pos] - Fs[pos]) / Fs[pos]) < 1e-4


@pytest.mark.slow
def test_calibrated_capture_processes_and_relights_sanely(e2e):
    d, _ = e2e
    a, c = CaptureDataset(d / "acq"), CaptureDataset(d / "cal")
    for va, vc in zip(a.views, c.views):              # registration from the lit images: near the true poses
        assert np.linalg.norm(va.camera.center - vc.camera.center) < 0.5
        cos = (np.trace(va.camera.R.T @ vc.camera.R) - 1.0) / 2.0
        assert np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) < 0.5
    assert main(["validate", str(d / "cal.disco")]) == 0
    cal, sim = load_bundle(d / "cal.disco"), load_bundle(d / "sim.disco")
    Fc = np.asarray(cal.F, np.float64) * cal.F_scale
    Fs = np.asarray(sim.F, np.float64) * sim.F_scale
    pos = Fs > 0
    assert np.median(np.abs(Fc[pos] - Fs[pos]) / Fs[pos]) < 0.05      # poses within ~0.4 mm: F barely moves
    m = json.loads((d / "eval" / "metrics.json").read_text())
    # relit under held-out lights from a held-out camera, scored against the continuous ground truth
    for light in ("smooth", "side"):
        assert np.isfinite(m[f"relight.{light}.rel_rmse"]) and m[f"relight.{light}.rel_rmse"] < 0.2
        assert 0.9 < m[f"relight.{light}.mean_ratio"] < 1.1
    assert (d / "eval" / "relight_smooth.png").stat().st_size > 1000


def test_drift_reference_frames_match_the_virtual_rigs(tmp_path):
    """A scene with laser drift: the plan revisits simulate_capture's grey reference tile at the same
    places in the order, and the frames (laser and reference) equal the direct capture's."""
    scene = _scene(tmp_path, '["fresnel", "dynamic_range", "laser_drift"]',
                   "\n[rig.drift]\namplitude = 0.1\nperiod_s = 60.0\nreference_every = 20\n")
    text = scene.read_text().replace("turntable_deg = [0.0, 120.0, 240.0]", "turntable_deg = [0.0]")
    scene.write_text(text.replace("grid_step_mm = 2.5", "grid_step_mm = 4.0"))
    assert main(["--quiet", "plan", str(scene), "--out", str(tmp_path / "plan.toml")]) == 0
    _acquire(tmp_path, scene, tmp_path / "plan.toml", tmp_path / "acq")
    assert main(["--quiet", "simulate", str(scene), "--out", str(tmp_path / "sim")]) == 0
    ja = [e for e in CaptureDataset(tmp_path / "acq").journal() if "file" in e]
    js = [e for e in CaptureDataset(tmp_path / "sim").journal() if "file" in e]
    strip = lambda e: {k: v for k, v in e.items() if k not in ("crc32", "t_s")}   # noqa: E731
    assert [strip(e) for e in ja] == [strip(e) for e in js]
    assert any(e.get("event") == "ref" for e in ja)
    assert [e.get("t_s") for e in ja] == pytest.approx([e.get("t_s") for e in js], abs=1e-3)   # the plan clock
    from disco_core.capture.exr import read_frame
    for ea, es in zip(ja, js):
        if ea.get("event") == "lit":
            continue
        fa, fs = read_frame(tmp_path / "acq" / ea["file"]), read_frame(tmp_path / "sim" / es["file"])
        assert np.abs(fa - fs).max() <= 2e-3 * max(fs.max(), 1e-9), ea["file"]
