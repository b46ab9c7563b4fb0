"""Test helper: the calibration bench's small pebble scene captured once per test session with 10 % laser
drift (and its reference-tile revisits) and without, for test_calibrate_drift.py and
test_calibrate_projector.py. The truth folders (drift curves, scene) are what the tests compare with."""
from __future__ import annotations

_CACHE: dict = {}


def drift_captures(tmp_path_factory) -> dict:
    """``{"dir", "drift", "nodrift", "scene_drift", "scene_nodrift"}`` (built on first use, then cached)."""
    if "drift" in _CACHE:
        return _CACHE
    from disco_core.calibrate.bench_calibration import drift_scene
    from disco_core.simulate.rig import simulate_capture
    from disco_core.simulate.scene import load_scene

    d = tmp_path_factory.mktemp("calib_drift")
    out = {"dir": d}
    for name, drift in (("drift", True), ("nodrift", False)):
        sp = drift_scene(d, drift)
        simulate_capture(load_scene(sp), d / f"cap_{name}")
        out[name] = d / f"cap_{name}"
        out[f"scene_{name}"] = sp
    _CACHE.update(out)
    return _CACHE
