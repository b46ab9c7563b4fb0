"""Laser drift (paper §9.1): the virtual rig's reference-tile revisits, the drift estimate against
the true drift curves of the capture's truth folder, the white balance from the same frames, and the
correction in resampling: F's colour against the drift-free capture's F."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from disco_core.calibrate.common import CalibrationError
from disco_core.calibrate.drift import (FrameGains, calibrate_drift, colour_errors, estimate_drift,
                                        reference_signals, truth_drift)
from disco_core.capture.dataset import CaptureDataset
from disco_core.simulate.effects import reference_slots

from calib_captures import drift_captures


@pytest.fixture(scope="module")
def caps(tmp_path_factory):
    return drift_captures(tmp_path_factory)


def test_reference_slots_follow_the_plan_order():
    lasers, refs = reference_slots(7, 3)
    # ref, l0 l1 l2, ref, l3 l4 l5, ref, l6, ref(closing)
    assert refs.tolist() == [0, 4, 8, 10]
    assert lasers.tolist() == [1, 2, 3, 5, 6, 7, 9]
    assert sorted(lasers.tolist() + refs.tolist()) == list(range(11))


def test_virtual_rig_writes_reference_frames_in_the_manifest_and_journal(caps):
    ds = CaptureDataset(caps["drift"])
    ds.verify()  # every reference frame is journaled with its CRC
    ref = ds.manifest.raw["reference"]
    assert ref["target"] == "tile" and ref["every"] == 40
    entries = [e for e in ds.journal() if e.get("event") == "ref"]
    k = len(ds.views[0].lasers)
    per = -(-k // 40) + 1
    assert len(entries) == len(ds.views) * 3 * per
    # times interleave with the laser frames of the same colour: a reference opens and closes each colour
    j = ds.journal()
    frames = [e for e in j if "seq" in e and e["view"] == 0 and e["color"] == "r"]
    refs = [e for e in entries if e["view"] == 0 and e["channel"] == "r"]
    assert refs[0]["t_s"] < frames[0]["t_s"] and refs[-1]["t_s"] > frames[-1]["t_s"]
    assert "reference" not in CaptureDataset(caps["nodrift"]).manifest.raw
    assert "reference_tile" in json.loads((caps["drift"].parent / "cap_drift.truth" / "truth.json").read_text())


def test_drift_estimate_matches_the_true_curves(caps):
    refs = reference_signals(caps["drift"])
    est = estimate_drift(refs)
    truth = truth_drift(str(caps["drift"]) + ".truth")
    assert est.gauge[0] == 1.0 and not est.segments
    for c in range(3):
        t = est.t_s[c]
        true_rel = truth[c](t) / truth[c](t[:1])
        ratio = est.factor[c] / true_rel
        # up to one achromatic factor per camera position (the gauge), the same for all three colours
        for q in np.unique(refs.camera):
            sel = np.isin(t, refs.t_s[(refs.camera == q) & (refs.color == c)])
            assert np.ptp(ratio[sel]) < 2e-3
        assert np.abs(ratio - 1).max() < 0.02
    # the PCHIP curve between revisits
    tt = np.linspace(est.t_s[1][0], est.t_s[1][3], 50)
    assert np.abs(est(1, tt) / (truth[1](tt) / truth[1](est.t_s[1][:1])) - 1).max() < 2e-3


def test_colour_error_of_a_10_percent_drift_falls_below_1_percent(caps, tmp_path):
    truth = truth_drift(str(caps["drift"]) + ".truth")
    before = colour_errors(caps["drift"], truth)
    assert before["rms_pct"] > 3.0  # several percent uncorrected
    cap = tmp_path / "cap"
    shutil.copytree(caps["drift"], cap)
    res = calibrate_drift(cap, update=True)
    man = CaptureDataset(cap).manifest
    wb = np.asarray(man.white_balance)
    assert "drift_correction" in man.raw and wb[1] == 1.0 and "drift correction" in man.raw["calibration"][-1]
    est = estimate_drift(reference_signals(cap))
    after = colour_errors(cap, truth, est, wb)
    assert after["rms_pct"] < 0.2 and after["max_pct"] < 1.0
    assert res["reference_frames"] == len(est.t_s[0]) * 3


def test_resampling_applies_the_correction(caps, tmp_path):
    from disco_core.calibrate.bench_calibration import _f_colour_error
    from disco_core.process.resample import resample_capture

    cap = tmp_path / "cap"
    shutil.copytree(caps["drift"], cap)
    calibrate_drift(cap, update=True)
    g = FrameGains.from_dataset(cap)
    assert g is not None and FrameGains.from_dataset(caps["drift"]) is None
    F0, Fd, Fc = (resample_capture(c) for c in (caps["nodrift"], caps["drift"], cap))
    assert _f_colour_error(F0, Fd) > 3.0
    assert _f_colour_error(F0, Fc) < 1.0


def test_errors_name_the_capture(caps, tmp_path):
    with pytest.raises(CalibrationError, match="reference"):
        reference_signals(caps["nodrift"])
    cap = tmp_path / "cap"
    shutil.copytree(caps["drift"], cap)
    m = json.loads((cap / "manifest.json").read_text())
    m["drift_correction"] = {"colors": {"r": {"t_s": [1.0, 0.5], "factor": [1.0, 1.0]}}}
    (cap / "manifest.json").write_text(json.dumps(m))
    from disco_core.errors import SchemaError

    with pytest.raises(SchemaError, match="drift"):
        FrameGains.from_dataset(cap)


def test_on_object_references_correct_within_each_segment_only():
    from disco_core.calibrate.drift import ReferenceSignals, white_balance_from_reference

    t_seg = {(v, c): 100.0 * v + 30.0 * c + np.arange(4) * 3.0 for v in range(2) for c in range(3)}
    true = [lambda t, c=c: 1.0 + 0.1 * np.sin(2 * np.pi * t / 300.0 + c) for c in range(3)]
    rows = [(v, v, c, n, t, (1.0 + 0.3 * v + 0.2 * c) * true[c](np.array([t]))[0])
            for (v, c), ts in t_seg.items() for n, t in enumerate(ts)]
    a = np.array(rows)
    refs = ReferenceSignals(*(a[:, i].astype(np.int64) for i in range(4)), a[:, 4], a[:, 5], "object")
    est = estimate_drift(refs)
    assert est.segments
    for (v, c), ts in t_seg.items():
        want = true[c](ts) / true[c](ts[:1])
        assert np.allclose(est(c, ts), want, rtol=1e-9)
    with pytest.raises(CalibrationError, match="white target"):
        white_balance_from_reference(refs, [10, 10, 10])


@pytest.mark.slow
def test_the_local_pass_applies_the_correction_too(caps, tmp_path):
    """The spot table carries each frame's drift gain, and the kernels and T_rho (the second pass reads the
    frames again) follow F: the corrected capture's kernel colours are the drift-free capture's."""
    from disco_core.model.bundle import load_bundle
    from disco_core.process.local_term import LocalOptions
    from disco_core.process.pipeline import ProcessOptions, process_capture
    from disco_core.process.resample import resample_capture

    cap = tmp_path / "cap"
    shutil.copytree(caps["drift"], cap)
    calibrate_drift(cap, update=True)
    g = FrameGains.from_dataset(cap)
    sp = resample_capture(cap).spots
    for v in np.unique(sp["view"]):
        for ci in range(3):
            rows = np.flatnonzero((sp["view"] == v) & (sp["color"] == ci))
            np.testing.assert_allclose(sp["gain"][rows], g(int(v), ci, sp["laser"][rows]), rtol=1e-6)
    assert np.all(resample_capture(caps["drift"]).spots["gain"] == 1.0)

    models = {}
    for name, c in (("nodrift", caps["nodrift"]), ("drift", caps["drift"]), ("corrected", cap)):
        opts = ProcessOptions(atlas_size=128, local=LocalOptions(kernel_size=5, detail_strength=0.5))
        process_capture(c, tmp_path / f"{name}.disco", opts)
        models[name] = load_bundle(tmp_path / f"{name}.disco")

    def kernel_colours(m):  # the pooled kernel's c1, c2 (RGB) relative to green
        p = m.kernel_params.reshape(-1, 8)[m.atlas.chart_texel.ravel()][0].astype(float)
        return np.r_[p[2:5] / p[3], p[5:8] / p[6]]

    def log_T(m):
        return np.log(m.T_rho.reshape(-1, 3)[m.atlas.chart_texel.ravel()].astype(float))

    k0 = kernel_colours(models["nodrift"])
    # measured: colour ratios off by 5-6 % uncorrected, within 1 % corrected
    assert np.max(np.abs(kernel_colours(models["drift"]) / k0 - 1)) > 0.03
    np.testing.assert_allclose(kernel_colours(models["corrected"]), k0, rtol=0.02)
    err = {n: np.sqrt(np.mean((log_T(models[n]) - log_T(models["nodrift"])) ** 2, axis=0))
           for n in ("drift", "corrected")}
    # T_rho is a ratio of the frames to F: where the second pass applies the correction as the first does, it
    # stays within 1 % of the drift-free capture's (measured: 0.0026-0.0057 in ln; a 5-6 % gain the second
    # pass missed would show in full). The drifted capture's is as small (0.0036-0.0051), since its frames
    # and its F drift alike: the kernels' colours above are what tells the two apart
    assert np.all(err["corrected"] < 0.01), err
