"""The rig drivers against the device simulators through the real pyserial stack (a pty and socket://),
with every fault kind and the recovery path. Ground truth is the simulators' PHYSICAL state (where the
stage really stands, which beam really leaves the projector), never what the drivers believe.

No assertion races the wall clock (a loaded CI machine may stall any thread for a long moment):
- "still moving" is observed with the simulators' device clock held (``sim.clock``): the stage or the
  galvo stands half way until the test releases it;
- replies, resets and settling are awaited for ``SLOW`` seconds, a bound only a stalled machine reaches,
  so no retry the test did not plan shifts a fault plan's request numbering; only the tests that lose a
  reply on purpose wait the short ``LOST`` for it, set after the driver opened (and they stay correct if
  a slow reply costs a retry more)."""
from __future__ import annotations

import itertools
import math
import os
import socket
import time

import pytest
import serial

from disco_core.errors import DiscoError, InputError
from disco_core.rig import (DeviceAlarm, DeviceDisconnected, DeviceError, DeviceRejected, DeviceReset, DeviceTimeout,
                            GalvoProjector, GrblTurntable, InterlockOpen, LaserFault, PositionError, SerialTransport,
                            load_rig, open_rig)
from disco_core.rig.errors import FrameLengthError
from disco_core.rig.projector import frame
from disco_core.rig.simulators import FaultPlan, GrblSimulator, ProjectorSimulator, SimulatedRig

FAST = dict(time_scale=0.01, down_s=0.05)
SLOW = 5.0      # s: reply / reset / settle timeout where nothing is lost on purpose (an upper bound only)
LOST = 0.3      # s: reply timeout of the tests that swallow a reply on purpose (what each lost reply costs)
_ids = itertools.count()


def _close(pairs):
    for sim, drv in pairs:
        drv.close()
        sim.stop()
        assert sim.error is None, f"simulator thread died: {sim.error!r}"


@pytest.fixture
def grbl(tmp_path):
    made = []

    def make(transport="pty", plan=None, drv_kw=None, **sim_kw):
        d = tmp_path / f"g{next(_ids)}"
        d.mkdir()
        sim = GrblSimulator(transport, directory=d, plan=plan, **{**FAST, **sim_kw}).start()
        kw = dict(timeout_s=SLOW, move_timeout_s=30.0, home_timeout_s=30.0, reset_timeout_s=SLOW, retries=3,
                  reconnect_attempts=100, reconnect_delay_s=0.03, poll_s=0.005, axis=sim.axis)
        drv = GrblTurntable(SerialTransport(sim.url), **{**kw, **(drv_kw or {})})
        made.append((sim, drv))
        drv.open()
        return sim, drv
    yield make
    _close(made)


@pytest.fixture
def galvo(tmp_path):
    made = []

    def make(transport="pty", plan=None, drv_kw=None, transport_cls=SerialTransport, **sim_kw):
        d = tmp_path / f"p{next(_ids)}"
        d.mkdir()
        sim = ProjectorSimulator(transport, directory=d, plan=plan, **{**FAST, **sim_kw}).start()
        kw = dict(timeout_s=SLOW, settle_timeout_s=SLOW, reset_timeout_s=SLOW, retries=3, reconnect_attempts=100,
                  reconnect_delay_s=0.03, poll_s=0.002)
        drv = GalvoProjector(transport_cls(sim.url), **{**kw, **(drv_kw or {})})
        made.append((sim, drv))
        drv.open()
        return sim, drv
    yield make
    _close(made)


def _kinds(drv):
    return [e.kind for e in drv.events]


# ------------------------------------------------------------------------------------------ transport

def test_transport_loop_query_and_partial_lines():
    t = SerialTransport("loop://", device="echo")
    t.open()
    assert t.query("hello", timeout=SLOW) == b"hello"
    t.write(b"par")
    with pytest.raises(DeviceTimeout, match="partial") as e:
        t.read_line(0.05, command="X?")
    assert e.value.port == "loop://" and e.value.command == "X?" and "echo on loop://" in str(e.value)
    t.write(b"tial\r\n\n")
    assert t.read_line(SLOW) == b"partial"                 # the partial line was kept, the empty one skipped
    t.write(b"x" * 300)
    with pytest.raises(FrameLengthError, match="without an end of line"):
        t.read_line(SLOW)
    t.close()
    with pytest.raises(DeviceDisconnected, match="not open"):
        t.write(b"a\n")


def test_transport_injected_serial_base_and_reconnect():
    port = serial.serial_for_url("loop://", do_not_open=True)
    t = SerialTransport(serial_port=port, device="injected")
    t.open()
    assert t.query(b"ping\n", SLOW) == b"ping"
    t.reconnect(attempts=2, delay_s=0.0)
    assert t.is_open and t.query("again", SLOW) == b"again"
    t.close()
    with pytest.raises(ValueError):
        SerialTransport()


def test_transport_open_failures(tmp_path):
    with pytest.raises(DeviceDisconnected, match="cannot open"):
        SerialTransport(str(tmp_path / "ttyNOPE")).open()
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    free = s.getsockname()[1]
    s.close()
    t = SerialTransport(f"socket://127.0.0.1:{free}")
    with pytest.raises(DeviceDisconnected, match="could not reconnect after 2 attempts"):
        t.reconnect(attempts=2, delay_s=0.0)
    with pytest.raises(DeviceDisconnected, match="cannot open") as e:
        SerialTransport(f"rfc2217://127.0.0.1:{free}", device="bridge").open()
    assert e.value.port == f"rfc2217://127.0.0.1:{free}" and "bridge on rfc2217://" in str(e.value)


# ------------------------------------------------------------------------------------------ GRBL turntable

@pytest.mark.parametrize("transport", ["pty", "tcp"])
def test_grbl_home_and_moves(grbl, transport):
    sim, tt = grbl(transport)
    assert tt.status().state == "Alarm"                      # power-up with homing enabled
    with pytest.raises(DeviceAlarm, match="error:9"):
        tt.move_to(10.0)
    assert tt.home() == 0.0 and sim.homed
    for target in (90.0, -45.5, 359.25):
        tt.move_to(target)
        assert tt.wait_idle() == pytest.approx(target, abs=1e-3)
        assert sim.physical_angle_deg() == pytest.approx(target, abs=1e-4)
    assert tt.angle() == pytest.approx(359.25, abs=1e-3)


def test_grbl_reports_motion_and_move_timeout(grbl):
    sim, tt = grbl(homed=True)                                # 90 deg at 30 deg/s: 3 device s
    with sim.clock.held():                                    # device time stands still: the move is caught
        tt.move_to(90.0)
        sim.clock.advance(sim.scaled(1.5))                    # half way, however long the host took
        st = tt.status()
        assert st.state == "Run" and st.mpos[0] == pytest.approx(45.0, abs=1e-3)
        with pytest.raises(DeviceTimeout, match="state Run"):
            tt.wait_idle(timeout=0.02)
        assert sim.physical_angle_deg() == pytest.approx(45.0, abs=1e-6)
    assert tt.wait_idle() == pytest.approx(90.0, abs=1e-3)


def test_grbl_axis_invert_and_feed(grbl):
    sim, tt = grbl(axis="A", homed=True, drv_kw=dict(invert=True, feed_deg_min=600.0))
    tt.move_to(30.0)
    assert tt.wait_idle() == pytest.approx(30.0, abs=1e-3)
    assert sim.physical_angle_deg() == pytest.approx(-30.0, abs=1e-4)   # the stage turned the wired way
    assert sim.feed == 600.0 and sim.n_axes == 4


def test_grbl_travel_and_rejection(grbl):
    sim, tt = grbl(homed=True)
    before = sim.requests
    with pytest.raises(InputError, match="outside the travel"):
        tt.move_to(1000.0)
    assert sim.requests == before                             # refused before anything was sent
    with pytest.raises(DeviceRejected, match="error:20") as e:
        tt.command("G5")
    assert e.value.code == 20 and e.value.recovery == "none"


@pytest.mark.parametrize("transport,kind", [("pty", "timeout"), ("pty", "garble"), ("pty", "disconnect"),
                                            ("tcp", "disconnect"), ("tcp", "garble")])
def test_grbl_transient_fault_on_move_is_retried(grbl, transport, kind):
    # counted requests: 1 = $H, 2 = the move (status polls are not counted)
    sim, tt = grbl(transport, plan=FaultPlan(at={2: kind}))
    tt.timeout_s = LOST if kind == "timeout" else SLOW          # opened with SLOW: a late reply shifts nothing
    tt.home()
    tt.move_to(90.0)
    assert tt.wait_idle() == pytest.approx(90.0, abs=1e-3)
    assert sim.physical_angle_deg() == pytest.approx(90.0, abs=1e-4)
    want = {"timeout": "DeviceTimeout", "garble": "MalformedReply", "disconnect": "DeviceDisconnected"}[kind]
    assert want in _kinds(tt) and sim.plan.injected[0][1] == kind


def test_grbl_lost_homing_ok_costs_a_reply_timeout_not_the_homing_timeout(grbl):
    sim, tt = grbl(plan=FaultPlan(at={1: "timeout"}), drv_kw=dict(home_timeout_s=60.0))   # 1 = $H
    tt.timeout_s = LOST
    assert tt.home() == 0.0 and sim.homed
    # the cycle's end was seen in the status reports (two Idle), not waited out for 60 s
    assert [e.action for e in tt.events if e.command == "$H"] == ["accepted"]


def test_grbl_reset_fault_loses_position_and_recovers(grbl):
    sim, tt = grbl(plan=FaultPlan(at={3: "reset"}))
    tt.home()
    tt.move_to(45.0)
    tt.wait_idle()
    with pytest.raises(DeviceReset, match="restarted") as e:
        tt.move_to(90.0)
    assert e.value.recovery == "recover"
    assert sim.physical_angle_deg() == 0.0 and sim.state == "Alarm" and not sim.homed and sim.boots == 2
    assert tt.reset_and_recover() == pytest.approx(90.0, abs=1e-3)
    assert sim.physical_angle_deg() == pytest.approx(90.0, abs=1e-4) and sim.homed


def test_grbl_alarm_fault_mid_move_and_recovery(grbl):
    # polls counted: 1 = open's ?, 2 = $H, 3 = home's ?, 4 = move, 5.. = wait_idle's polls
    sim, tt = grbl(plan=FaultPlan(at={6: "alarm"}, count_polls=True))
    tt.home()
    with sim.clock.held():                                    # the limit switch trips a third of the way
        tt.move_to(90.0)
        sim.clock.advance(sim.scaled(1.0))                    # 90 deg at 30 deg/s: 1 of 3 device s
        with pytest.raises(DeviceAlarm, match="ALARM:1: hard limit") as e:
            tt.wait_idle()
    assert e.value.code == 1
    stopped = sim.physical_angle_deg()
    assert stopped == pytest.approx(30.0, abs=1e-6) and sim.critical
    with pytest.raises(DeviceAlarm, match="error:9"):
        tt.move_to(90.0)
    assert tt.reset_and_recover() == pytest.approx(90.0, abs=1e-3)
    assert sim.physical_angle_deg() == pytest.approx(90.0, abs=1e-4)
    assert "recover" in _kinds(tt)


def test_grbl_soft_reset_during_motion(grbl):
    sim, tt = grbl(homed=True)                                # 120 deg at 30 deg/s: 4 device s
    with sim.clock.held():
        tt.move_to(120.0)
        sim.clock.advance(sim.scaled(2.0))                    # half way when Ctrl-X arrives
        after = tt.soft_reset()
    assert "[MSG:'$H'|'$X' to unlock]" in after and sim.state == "Alarm" and not sim.homed
    assert sim.physical_angle_deg() == pytest.approx(60.0, abs=1e-6)      # stopped where it was
    assert tt.reset_and_recover() == pytest.approx(120.0, abs=1e-3)


def test_grbl_persistent_timeout_gives_up(grbl):
    sim, tt = grbl(homed=True, plan=FaultPlan(p=1.0, kinds=("timeout",)), drv_kw=dict(retries=1))
    tt.timeout_s = 0.1                                       # after open: every reply is lost from here on
    with pytest.raises(DeviceTimeout, match="still failing after 2 attempts") as e:
        tt.move_to(10.0)
    assert e.value.command == "G90 G0 X10.0000" and e.value.port == sim.url
    assert _kinds(tt).count("DeviceTimeout") == 2


def test_grbl_position_error_and_door(grbl):
    sim, tt = grbl(homed=True)
    tt.move_to(90.0)
    tt.wait_idle()
    with sim.lock:
        sim.pos = 80.0                       # the stage is not where it was sent (slipped, pushed)
    with pytest.raises(PositionError, match="idle at 80.000 deg, commanded 90.000"):
        tt.wait_idle()
    assert tt.reset_and_recover() == pytest.approx(90.0, abs=1e-3)
    with sim.lock:
        sim.state = "Door"
    with pytest.raises(InterlockOpen) as e:
        tt.wait_idle()
    assert e.value.recovery == "operator"


# ------------------------------------------------------------------------------------------ projector

@pytest.mark.parametrize("transport", ["pty", "tcp"])
def test_projector_deflect_settle_lasers(galvo, transport):
    sim, pj = galvo(transport)
    assert pj.identity["model"] == "disco-galvo" and pj.limit_deg == 20.0 and pj.sid == sim.sid
    pj.set_deflection(math.radians(3.0), math.radians(-2.0))
    st = pj.wait_settled()
    assert (st.x_deg, st.y_deg, st.moving) == (3.0, -2.0, False)
    ph = sim.physical_state()
    assert (ph["x_deg"], ph["y_deg"], ph["emitting"]) == (3.0, -2.0, None)
    pj.laser("g", True)
    assert pj.verify().laser == "g" and sim.physical_state()["emitting"] == "g"
    pj.laser("b", True)                                   # one laser at a time
    assert sim.physical_state()["emitting"] == "b" and pj.verify().laser == "b"
    pj.laser("b", False)
    assert sim.physical_state()["emitting"] is None
    pj.laser("r", True)
    pj.all_off()
    assert sim.physical_state()["emitting"] is None and pj.state().laser is None


def test_projector_moving_state(galvo):
    sim, pj = galvo(settle_s=1.0)                          # a 10 deg step: 1.005 device s to settle
    with sim.clock.held():                                 # device time stands still: the galvo is caught moving
        pj.set_deflection(math.radians(10.0), 0.0)
        sim.clock.advance(sim.scaled(1.005) / 2)
        st = pj.state()
        assert st.moving and st.x_deg == pytest.approx(5.0, abs=1e-5) and sim.physical_state()["moving"]
        with pytest.raises(PositionError, match="moving=True"):
            pj.verify()                                   # a frame now would be discarded
    st = pj.wait_settled()
    assert not st.moving and st.x_deg == 10.0 and not sim.physical_state()["moving"]
    with sim.clock.held(), pytest.raises(DeviceTimeout, match="not settled"):
        pj.set_deflection(0.0, 0.0)
        pj.wait_settled(timeout=0.01)
    assert pj.wait_settled().x_deg == 0.0


def test_projector_limits_and_rejections(galvo):
    sim, pj = galvo(drv_kw=dict(limit_deg=10.0))
    assert pj.limit_deg == 10.0
    before = sim.requests
    with pytest.raises(InputError, match="outside"):
        pj.set_deflection(math.radians(12.0), 0.0)
    assert sim.requests == before
    for body, code in (("DEFL 25.000000 0.000000", 10), ("LASER w ON", 11), ("FIRE", 1), ("DEFL 1", 3)):
        with pytest.raises(DeviceRejected) as e:
            pj._transact(body)
        assert e.value.code == code and e.value.recovery == "none"


def test_projector_interlock(galvo):
    sim, pj = galvo()
    pj.laser("r", True)
    sim.set_interlock(True)
    assert sim.physical_state()["emitting"] is None and pj.state().interlock_open
    with pytest.raises(InterlockOpen, match="ERR 20") as e:
        pj.laser("r", True)
    assert e.value.recovery == "operator"
    sim.set_interlock(False)
    pj.laser("r", True)
    assert sim.physical_state()["emitting"] == "r"


@pytest.mark.parametrize("transport,kind,seed", [("pty", "timeout", 0), ("pty", "garble", 0), ("pty", "garble", 1),
                                                 ("pty", "garble", 4), ("pty", "disconnect", 0),
                                                 ("tcp", "disconnect", 0)])
def test_projector_transient_fault_is_retried(galvo, transport, kind, seed):
    # counted requests: 1 = ID?, 2 = DEFL (STATE? polls are not counted); garble seeds 0, 1, 4 truncate the
    # reply, flip a byte, corrupt the checksum
    sim, pj = galvo(transport, plan=FaultPlan(at={2: kind}), seed=seed)
    pj.timeout_s = LOST if kind == "timeout" else SLOW          # opened with SLOW: a late reply shifts nothing
    pj.set_deflection(math.radians(-4.0), math.radians(7.5))
    st = pj.wait_settled()
    assert (st.x_deg, st.y_deg) == (-4.0, 7.5)
    assert (sim.physical_state()["x_deg"], sim.physical_state()["y_deg"]) == (-4.0, 7.5)
    ok = {"timeout": {"DeviceTimeout"}, "disconnect": {"DeviceDisconnected"},
          "garble": {"ChecksumError", "FrameLengthError", "MalformedReply"}}[kind]
    assert ok & set(_kinds(pj))


def test_projector_reset_fault_and_recovery(galvo):
    sim, pj = galvo(plan=FaultPlan(at={3: "reset"}))     # 1 ID?, 2 DEFL, 3 LASER g ON
    pj.set_deflection(math.radians(5.0), math.radians(1.0))
    pj.wait_settled()
    with pytest.raises(DeviceReset, match="restarted"):
        pj.laser("g", True)
    ph = sim.physical_state()
    assert ph["emitting"] is None and ph["x_deg"] == 0.0 and sim.boots == 2
    st = pj.reset_and_recover()
    assert (st.x_deg, st.laser) == (5.0, "g") and pj.sid == sim.sid
    ph = sim.physical_state()
    assert (ph["x_deg"], ph["y_deg"], ph["emitting"]) == (5.0, 1.0, "g")


def test_projector_reset_seen_by_session_id_when_ready_is_lost(galvo):
    sim, pj = galvo()
    with sim.lock:
        sim.power_cycle()                 # reset whose READY line never reaches the host
    with pytest.raises(DeviceReset, match="session id changed"):
        pj.state()


def test_projector_laser_fault_and_recovery(galvo):
    sim, pj = galvo(plan=FaultPlan(at={3: "alarm"}))     # 1 ID?, 2 LASER g ON, 3 DEFL
    pj.laser("g", True)
    pj.set_deflection(math.radians(2.0), 0.0)
    assert sim.physical_state()["emitting"] is None      # the fault switched the beam off
    with pytest.raises(DeviceAlarm, match="laser fault"):
        pj.wait_settled()
    with pytest.raises(DeviceAlarm, match="ERR 21"):
        pj.laser("g", True)
    st = pj.reset_and_recover()
    assert st.laser == "g" and not st.fault and sim.physical_state()["emitting"] == "g"


def test_projector_persistent_laser_fault_needs_operator(galvo):
    sim, pj = galvo(drv_kw=dict(retries=1))
    pj.laser("b", True)
    sim.plan = FaultPlan(p=1.0, kinds=("alarm",))         # from now on the fault comes back at once
    with pytest.raises(DeviceAlarm):
        pj.laser("b", True)
    with pytest.raises(LaserFault) as e:
        pj.reset_and_recover()
    assert e.value.recovery == "operator" and sim.physical_state()["emitting"] is None


def test_projector_stale_reply_is_dropped(galvo):
    sim, pj = galvo()
    pj.t.write(frame("STATE?", 60000))                     # a reply nobody waits for any more
    st = pj.state()
    assert st.sid == sim.sid and "stale-reply" in _kinds(pj)


class _GarbleFirstWrite(SerialTransport):
    """Corrupts one byte of the next DEFL request on its way to the device."""

    armed = True

    def write(self, data, *, command=None):
        if self.armed and data.startswith(b"DEFL"):
            self.armed = False
            data = data[:5] + bytes([data[5] ^ 0x01]) + data[6:]
        super().write(data, command=command)


def test_projector_garbled_request_is_refused_then_resent(galvo):
    sim, pj = galvo(transport_cls=_GarbleFirstWrite)
    pj.set_deflection(math.radians(1.0), math.radians(1.0))
    assert pj.wait_settled().x_deg == 1.0 and sim.physical_state()["x_deg"] == 1.0
    assert any(e.kind == "ChecksumError" and "request garbled" in e.detail for e in pj.events)


def test_projector_persistent_timeout_gives_up(galvo):
    sim, pj = galvo(drv_kw=dict(retries=1))
    sim.plan, pj.timeout_s = FaultPlan(p=1.0, kinds=("timeout",)), 0.05     # every reply lost from here on
    with pytest.raises(DeviceTimeout, match="still failing after 2 attempts") as e:
        pj.laser("r", True)
    assert e.value.command == "LASER r ON"


# ------------------------------------------------------------------------------------------ the rig

def test_rig_toml_to_simulators_and_safe_stop(tmp_path):
    with SimulatedRig(tmp_path / "sim", "pty", **FAST) as sims:
        rig = open_rig(load_rig(sims.write_rig_toml(tmp_path / "rig.toml", projector_retries=1,
                                                    projector_reconnect_attempts=2, projector_timeout_s=SLOW,
                                                    turntable_timeout_s=SLOW)))
        with rig:
            rig.turntable.home()
            rig.turntable.move_to(30.0)
            rig.turntable.wait_idle()
            rig.projector.laser("r", True)
            assert sims.projector.physical_state()["emitting"] == "r"
        assert sims.projector.physical_state()["emitting"] is None      # closing switched the lasers off
        assert sims.turntable.physical_angle_deg() == pytest.approx(30.0, abs=1e-4)
        rig.open()
        rig.projector.laser("g", True)
        sims.projector.stop()                                          # the projector is gone
        problems = rig.safe_stop()
        assert problems and "projector" in problems[0]
        rig.close()


def test_random_faults_scan_never_keeps_a_bad_frame(tmp_path):
    """A small Figure-3 scan (angles > colours > spots) with random faults of every kind on both devices:
    the runner pattern of devices.py (set, settle, grab, verify; recover on a state fault) must finish
    every frame, and every frame it keeps must have been taken with the stage at its angle, the galvo
    settled at its deflection and the right beam on — per the simulators' physical state."""
    plans = FaultPlan(p=0.04, seed=11), FaultPlan(p=0.04, seed=12)
    with SimulatedRig(tmp_path, "pty", turntable_plan=plans[0], projector_plan=plans[1], seed=3, **FAST) as sims:
        rig = open_rig(sims.config())
        tt, pj = rig.turntable, rig.projector
        kept, recoveries = 0, 0

        def guarded(dev, fn):
            nonlocal recoveries
            for _ in range(6):
                try:
                    return fn()
                except (DeviceReset, DeviceAlarm, PositionError):
                    recoveries += 1
                    dev.reset_and_recover()
            raise AssertionError("too many faults in a row")

        with rig:
            guarded(tt, tt.home)
            for angle in (0.0, 40.0, 80.0):
                guarded(tt, lambda: (tt.move_to(angle), tt.wait_idle()))
                for color in "rgb":
                    guarded(pj, lambda: pj.laser(color, True))
                    for i in range(20):
                        x, y = math.radians(-5.0 + 0.5 * i), math.radians(2.0)

                        def frame_once():
                            pj.set_deflection(x, y)
                            pj.wait_settled()
                            seen = sims.projector.physical_state(), sims.turntable.physical_angle_deg()
                            pj.verify()
                            return seen
                        ph, table = guarded(pj, frame_once)
                        assert ph["emitting"] == color and not ph["moving"]
                        assert ph["x_deg"] == pytest.approx(math.degrees(x), abs=1e-5)
                        assert table == pytest.approx(angle, abs=1e-4)
                        kept += 1
        assert kept == 180
        injected = sims.faults_injected()
        assert sum(injected.values()) >= 5 and len(injected) >= 3
        assert sims.projector.physical_state()["emitting"] is None
        assert all(isinstance(e.detail, str) for e in rig.events())
        assert sims.turntable.error is None and sims.projector.error is None
        assert recoveries >= 1 or not ({"reset", "alarm"} & set(injected))


def test_device_errors_are_disco_errors():
    assert issubclass(DeviceError, DiscoError)


def test_identify_probes_without_side_effects(grbl, galvo):
    from disco_core.rig.devices import identify
    gsim, tt = grbl()
    psim, pj = galvo()
    tt.close()
    pj.close()
    assert identify(gsim.url, timeout_s=SLOW, boot_s=0.05) == "turntable"
    assert identify(psim.url, timeout_s=SLOW, boot_s=0.05) == "projector"
    assert identify("loop://", timeout_s=0.1, boot_s=0.05) is None      # an echo (synchronous) is neither
    assert gsim.physical_angle_deg() == 0.0 and gsim.state == "Alarm"   # nothing moved, nothing unlocked
    assert psim.physical_state()["emitting"] is None


def test_grbl_reset_while_idle_is_noticed_by_the_next_command(grbl):
    sim, tt = grbl(homed=True)
    tt.move_to(20.0)
    tt.wait_idle()
    with sim.lock:
        sim.send(sim.power_cycle())       # glitch between two commands: only the banner tells
    with pytest.raises(DeviceReset):      # seen before the next command or ahead of its reply: in order either way
        tt.angle()
    assert tt.reset_and_recover() == pytest.approx(20.0, abs=1e-3)
    assert sim.physical_angle_deg() == pytest.approx(20.0, abs=1e-4)


def _settled_x(sim, timeout_s: float = 5.0) -> float:
    """The simulated galvo's x deflection (deg) once it has stopped moving (no timing assumption)."""
    deadline = time.monotonic() + timeout_s
    st = sim.physical_state()
    while st["moving"] and time.monotonic() < deadline:
        time.sleep(0.005)
        st = sim.physical_state()
    return st["x_deg"]


def test_projector_device_side_checksum_rules(galvo):
    """Raw lines to the simulated device: an untagged line without CRC is a person's and is obeyed; a
    tagged line must carry its CRC (ERR 2 without a SEQ otherwise)."""
    from disco_core.rig.projector import decode_reply
    sim, pj = galvo()
    pj.t.write(b"DEFL 1.5 0\n")
    assert decode_reply(pj.t.read_line(SLOW)).kind == "OK"
    assert _settled_x(sim) == 1.5  # the galvo moves for a while after OK: compare where it comes to rest
    pj.t.write(b"DEFL 2.5 0 #7\n")                            # trailer lost on the way
    r = decode_reply(pj.t.read_line(SLOW))
    assert (r.kind, r.code, r.seq) == ("ERR", 2, None) and _settled_x(sim) == 1.5


def test_pty_disconnect_leaves_no_link_into_another_device(tmp_path):
    """A dropped pty's number goes to the next pty opened anywhere (here: right away, by the test): while
    the device is gone its symlink must be gone too, or a reconnecting driver would open a stranger's port."""
    sim = GrblSimulator("pty", directory=tmp_path, homed=True, plan=FaultPlan(at={1: "disconnect"}),
                        time_scale=0.01, down_s=60.0).start()           # down for the whole test
    t = SerialTransport(sim.url, device="turntable")
    other = None
    try:
        t.open()
        t.write(b"G90 G0 X10\n")                                       # request 1: the adapter vanishes
        deadline = time.monotonic() + SLOW
        while sim.link.master is not None and time.monotonic() < deadline:
            time.sleep(0.005)
        assert sim.link.master is None
        other = os.openpty()                                           # takes the freed number if it is free
        assert not os.path.lexists(sim.url)
        with pytest.raises(DeviceDisconnected, match="cannot open"):
            SerialTransport(sim.url).open()
    finally:
        t.close()
        sim.stop()
        for fd in other or ():
            os.close(fd)
    assert sim.error is None and sim.physical_angle_deg() == 0.0      # the lost command never ran
