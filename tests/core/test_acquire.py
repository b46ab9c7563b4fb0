"""The acquisition runner (paper §4, Figure 3) on the device simulators over ptys: frames against the
rendering of the commanded state, glitches during an exposure discarded, warm-up after every laser
switch-on, Ctrl-C and crash recovery with the journal as the commit record, the fault policy, the CLI.

The tests that count faults or laser switch-ons lose no reply on purpose, so their drivers wait ``SLOW``
seconds for one: a loaded machine's late reply is then never a fault the test did not plan."""
from __future__ import annotations

import json
import logging
import math
import shutil

import numpy as np
import pytest

from disco_core.capture.dataset import CaptureDataset, frame_crc
from disco_core.cli import main
from disco_core.errors import InputError
from disco_core.rig.acquire import AcquireOptions, AcquirePolicy, AcquisitionAborted, _Runner, acquire
from disco_core.rig.cameras import VirtualCamera
from disco_core.rig.devices import open_rig
from disco_core.rig.journal import repair
from disco_core.rig.projector import frame as galvo_frame
from disco_core.rig.simulators import FaultPlan, SimulatedRig
from disco_core.rig.soak import compare, fingerprint, make_soak_plan
from disco_core.simulate.rig_frame import FrameRenderer
from disco_core.simulate.scene import load_scene

FAST = dict(time_scale=0.01, down_s=0.03)
# reply / reset timeouts (s) of runs that inject no timeout: upper bounds, never reached unless the host stalls
SLOW = dict(projector_timeout_s=5.0, turntable_timeout_s=5.0, projector_reset_timeout_s=5.0,
            turntable_reset_timeout_s=5.0)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("acq")
    sp, plan = make_soak_plan(d / "scene", lasers_per_view=4, reference_every=3)
    scene = load_scene(sp)
    with SimulatedRig(d / "sim", "pty", **FAST) as sims:
        acquire(plan, open_rig(sims.config(**SLOW)), VirtualCamera(scene, sims.turntable, sims.projector), d / "ref",
                AcquireOptions(time_scale=0.0, clock="plan"))
    return {"dir": d, "scene_path": sp, "scene": scene, "plan": plan, "ref": fingerprint(d / "ref")}


def _run(setup, out, sims, cam=None, **kw):
    opts = AcquireOptions(time_scale=0.0, clock="plan", **kw)
    cam = cam or VirtualCamera(setup["scene"], sims.turntable, sims.projector)
    return acquire(setup["plan"], open_rig(sims.config(**SLOW)), cam, out, opts)


def test_frames_are_the_rendering_of_the_commanded_state(setup):
    """Every kept frame equals the virtual rig's rendering at the planned angle, deflection and colour (as the
    galvo receives it: 6 decimals of a degree) — the runner took each at the right moment."""
    ds = CaptureDataset(setup["dir"] / "ref")
    ds.verify()
    plan, rend = setup["plan"], FrameRenderer(setup["scene"])
    items = plan.items()
    assert len(ds.journal()) >= len(items) and ds.manifest.raw["acquisition"]["status"] == "complete"
    for it in items:
        v = plan.views[it.view]
        if it.kind == "lit":
            lit = rend.render_lit(v.camera_index, v.turntable_deg).astype(np.float16).astype(np.float32)
            assert np.array_equal(ds.lit_image(it.view), lit)          # lit images are stored as half
            continue
        defl = [math.radians(round(math.degrees(a), 6)) for a in plan.grid[it.laser]]
        want = rend.render(v.camera_index, v.turntable_deg, defl, it.color, it.t_nominal, it.seed_key())
        rel = (f"frames/v{it.view:03d}/{it.color}_{it.laser:05d}.exr" if it.kind == "frame"
               else f"frames/v{it.view:03d}/ref_{it.color}_{it.n:04d}.exr")
        from disco_core.capture.exr import read_frame
        got = read_frame(ds.root / rel)
        assert np.array_equal(got, want), it.label()
        assert got.max() > 0
    # journal: Figure 3 order, each capture once, seq 0..n-1
    keys = setup["ref"]["keys"]
    assert keys == [i.key for i in items] and setup["ref"]["seqs"] == list(range(len(setup["ref"]["seqs"])))
    assert main(["validate", str(ds.root)]) == 0


class GlitchCamera(VirtualCamera):
    """Something happens on the projector during the exposure of capture number ``at``."""

    def __init__(self, setup, sims, at: dict):
        super().__init__(setup["scene"], sims.turntable, sims.projector)
        self.sims, self.at, self.n = sims, dict(at), 0

    def capture(self, request):
        what = self.at.pop(self.n, None)
        self.n += 1
        sim = self.sims.projector
        if what == "reset":                     # power glitch: lasers off, deflection 0, a new session id
            with sim.lock:
                sim.send(sim.power_cycle())
        elif what == "bump":                    # the galvo is knocked to another deflection
            with sim.lock:
                sim.handle(galvo_frame("DEFL 3.0 3.0", None).strip())
        return super().capture(request)


def test_a_glitch_during_the_exposure_discards_the_frame(setup, tmp_path):
    with SimulatedRig(tmp_path / "sim", "pty", **FAST) as sims:
        cam = GlitchCamera(setup, sims, {3: "reset", 9: "bump"})
        _run(setup, tmp_path / "out", sims, cam)
        assert sims.projector.physical_state()["emitting"] is None
    assert compare(setup["ref"], tmp_path / "out") == {"lost": 0, "duplicated": 0, "corrupt": 0}
    faults = [e for e in CaptureDataset(tmp_path / "out").journal() if e.get("event") == "fault"]
    assert [f["kind"] for f in faults] == ["DeviceReset", "PositionError"]
    assert all(f["device"] == "projector" and f["action"] == "recover" for f in faults)


def test_warm_up_after_every_laser_switch_on(setup, tmp_path, monkeypatch):
    """§4: breaks "when the laser color is changed (due to the warmup curve of the lasers)" — also after a
    fault switched the lasers off."""
    calls = []
    real_laser = None

    def sleep(self, s):
        calls.append(("sleep", s))
    monkeypatch.setattr(_Runner, "_sleep", sleep)
    with SimulatedRig(tmp_path / "sim", "pty", **FAST) as sims:
        cam = GlitchCamera(setup, sims, {5: "reset"})
        orig = cam.capture

        def capture(req):
            calls.append(("frame", req.color))
            return orig(req)
        cam.capture = capture
        rig = open_rig(sims.config(**SLOW))
        real_laser = rig.projector.laser

        def laser(color, on):
            calls.append(("laser", color, on))
            return real_laser(color, on)
        rig.projector.laser = laser
        acquire(setup["plan"], rig, cam, tmp_path / "out", AcquireOptions(time_scale=0.0, clock="plan"))
    warm = setup["plan"].pacing.laser_warmup_s
    on = [i for i, c in enumerate(calls) if c[0] == "laser" and c[2]]
    assert len(on) == 2 * 3 + 1                                   # per view and colour, + once after the fault
    for i in on:
        nxt = next(c for c in calls[i + 1:] if c[0] in ("frame", "sleep"))
        assert nxt == ("sleep", warm)
    for i, c in enumerate(calls):                                 # every frame: its laser on, warmed up
        if c[0] == "frame" and c[1] is not None:
            j = max(k for k in on if k < i)
            assert calls[j][1] == c[1] and ("sleep", warm) in calls[j:i]
    assert compare(setup["ref"], tmp_path / "out") == {"lost": 0, "duplicated": 0, "corrupt": 0}


def test_ctrl_c_stops_safely_and_resume_completes_the_same_dataset(setup, tmp_path):
    out = tmp_path / "out"
    n = {"k": 0}

    def hook(point, item, root):
        if point == "capture" and item.n_item == 12 and n["k"] == 0:
            n["k"] += 1
            raise KeyboardInterrupt
    with SimulatedRig(tmp_path / "sim", "pty", **FAST) as sims:
        with pytest.raises(KeyboardInterrupt):
            _run(setup, out, sims, hook=hook)
        assert sims.projector.physical_state()["emitting"] is None   # lasers off
        j = (out / "journal.jsonl").read_bytes()
        assert j.endswith(b"\n") and json.loads(j.splitlines()[-1])["event"] == "interrupted"
        assert len([e for e in CaptureDataset(out).journal() if "file" in e]) == 12
        with pytest.raises(InputError, match="--resume"):
            _run(setup, out, sims)
        st = _run(setup, out, sims, resume=True)
        assert st["captures"] == len(setup["plan"].items()) - 12
    assert compare(setup["ref"], out) == {"lost": 0, "duplicated": 0, "corrupt": 0}


def test_resume_repairs_a_crashed_folder(setup, tmp_path):
    """A torn journal line, an uncommitted frame, a temporary file and a committed frame whose bytes went bad:
    the resume cuts, deletes, rewinds to the bad frame and captures from there — the same dataset."""
    out = tmp_path / "out"
    shutil.copytree(setup["dir"] / "ref", out)
    lines = (out / "journal.jsonl").read_bytes().splitlines(keepends=True)
    files = [json.loads(x) for x in lines if b'"file"' in x]
    keep = len(lines) - 10
    bad = next(json.loads(x) for x in lines[keep - 4:keep] if b'"seq"' in x)      # committed, then damaged
    (out / "journal.jsonl").write_bytes(b"".join(lines[:keep]) + lines[keep][:17])
    p = out / bad["file"]
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0x40
    p.write_bytes(bytes(data))
    (p.parent / ".r_00001.tmp123.exr").write_bytes(b"half")
    rep = repair(out)
    assert rep.torn_bytes == 17 and rep.rewound[0] == bad["file"] and ".r_00001.tmp123.exr" in " ".join(rep.deleted)
    assert all(frame_crc(out / e["file"]) == e["crc32"] for e in rep.committed)
    assert len(rep.committed) < len(files)
    with SimulatedRig(tmp_path / "sim", "pty", **FAST) as sims:
        _run(setup, out, sims, resume=True)
    assert compare(setup["ref"], out) == {"lost": 0, "duplicated": 0, "corrupt": 0}
    # another plan cannot resume this capture
    other = make_soak_plan(tmp_path / "other", lasers_per_view=3)[1]
    with pytest.raises(InputError, match="another plan"):
        acquire(other, None, None, out, AcquireOptions(resume=True))


def test_abort_policy_stops_safely_with_a_message_naming_device_and_frame(setup, tmp_path, caplog):
    out = tmp_path / "out"
    msgs = []
    with SimulatedRig(tmp_path / "sim", "pty", projector_plan=FaultPlan(at={14: "alarm"}), **FAST) as sims:
        with caplog.at_level(logging.CRITICAL, logger="disco.acquire"):
            with pytest.raises(AcquisitionAborted) as ei:
                _run(setup, out, sims, policy=AcquirePolicy(on_recover="abort"), message=msgs.append)
        e = ei.value
        assert e.device == "projector" and e.item is not None and "resume" in str(e)
        assert e.item.label() in str(e) and "projector" in msgs[0] and "lasers off" in msgs[0]
        assert sims.projector.physical_state()["emitting"] is None
        _run(setup, out, sims, resume=True)                     # the latched laser fault is reset on resume
    assert compare(setup["ref"], out) == {"lost": 0, "duplicated": 0, "corrupt": 0}
    assert AcquirePolicy.from_table({"on_recover": "abort", "max_attempts": 2}).max_attempts == 2
    with pytest.raises(Exception, match="unknown keys"):
        AcquirePolicy.from_table({"on_fault": "abort"})


def test_cli_plan_and_acquire_simulated(setup, tmp_path, capsys):
    plan_path = tmp_path / "plan.toml"
    assert main(["--quiet", "plan", str(setup["scene_path"]), "--out", str(plan_path), "--reference-every", "50"]) == 0
    est = json.loads(capsys.readouterr().out)
    assert est["frames"] > 0 and plan_path.is_file() and (tmp_path / "plan_mesh.ply").is_file()
    # keep the CLI run short: a plan file of the tiny soak plan
    setup["plan"].write(plan_path)
    out = tmp_path / "cap"
    args = ["--quiet", "acquire", str(plan_path), "--simulate", "--out", str(out), "--fault-p", "0.02", "--seed", "4"]
    rc = main(args)
    for _ in range(3):                     # a stop after too many faults (a starved machine) is resumed
        if rc != 2:
            break
        assert "resume" in capsys.readouterr().err
        rc = main(args + ["--resume"])
    assert rc == 0
    stats = json.loads(capsys.readouterr().out)
    assert stats["complete"] and stats["done"] == len(setup["plan"].items())
    assert compare(setup["ref"], out) == {"lost": 0, "duplicated": 0, "corrupt": 0}
    assert main(["--quiet", "acquire", str(plan_path), "--simulate", "--out", str(out)]) == 2
    assert "--resume" in capsys.readouterr().err
    assert main(["--quiet", "acquire", str(plan_path), "--simulate", "--out", str(out), "--resume"]) == 0
