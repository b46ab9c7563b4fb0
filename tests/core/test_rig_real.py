"""Real-device tests of the rig drivers: they run only when devices are named,

    pytest tests/core/test_rig_real.py --device /dev/ttyUSB0 --device projector=/dev/ttyACM0

and are skipped otherwise. A bare PATH is identified by harmless probes (``ID?``, ``?``). By default
nothing moves and no laser switches on: set ``DISCO_RIG_MOTION=1`` to allow homing and a +-10 degree
turntable move, ``DISCO_RIG_LASER=1`` to allow each laser on for a moment (wear laser goggles)."""
from __future__ import annotations

import math
import os
import time

import pytest

from disco_core.rig import GalvoProjector, GrblTurntable, SerialTransport
from disco_core.rig.devices import identify

pytestmark = pytest.mark.device


@pytest.fixture(scope="module")
def named_devices(request) -> list[tuple[str | None, str]]:
    given = request.config.getoption("--device")
    if not given:
        pytest.skip("no real device named: run pytest --device /dev/ttyUSB0 (or turntable=PATH / projector=PATH)")
    out = []
    for g in given:
        kind, sep, path = g.partition("=")
        out.append((kind, path) if sep and kind in ("turntable", "projector") else (None, g))
    return out


def _port(named, kind: str) -> str:
    for k, p in named:
        if k == kind:
            return p
    for k, p in named:
        if k is None and identify(p) == kind:
            return p
    pytest.skip(f"no {kind} among --device {[p for _, p in named]}")


def test_real_turntable(named_devices):
    tt = GrblTurntable(SerialTransport(_port(named_devices, "turntable")), timeout_s=2.0)
    with tt:
        st = tt.status()
        assert st.state in ("Idle", "Alarm", "Run", "Hold", "Home", "Check", "Door", "Jog", "Sleep")
        tt.command("$I")                          # build info: harmless, must answer ok
        if os.environ.get("DISCO_RIG_MOTION") != "1":
            pytest.skip("set DISCO_RIG_MOTION=1 to allow homing and a 10 degree move")
        if st.state == "Alarm":
            tt.home() if tt.homing else tt.unlock()
        start = tt.angle()
        for target in (start + 10.0, start):
            tt.move_to(target)
            assert tt.wait_idle() == pytest.approx(target, abs=tt.position_tol_deg)


def test_real_projector(named_devices):
    pj = GalvoProjector(SerialTransport(_port(named_devices, "projector")), timeout_s=1.0)
    with pj:
        assert pj.identity["model"] == "disco-galvo" and pj.limit_deg > 1.0
        for x, y in ((0.0, 0.0), (1.0, -1.0), (0.0, 0.0)):
            pj.set_deflection(math.radians(x), math.radians(y))
            st = pj.wait_settled()
            assert (st.x_deg, st.y_deg) == pytest.approx((x, y), abs=1e-5)
        pj.all_off()
        assert pj.state().laser is None
        if os.environ.get("DISCO_RIG_LASER") != "1":
            pytest.skip("set DISCO_RIG_LASER=1 to allow switching each laser on briefly")
        try:
            for c in "rgb":
                pj.laser(c, True)
                time.sleep(0.2)
                assert pj.verify().laser == c
        finally:
            pj.all_off()
        assert pj.state().laser is None
