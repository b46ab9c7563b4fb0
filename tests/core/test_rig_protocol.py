"""Pure protocol functions of the rig (disco_core.rig.grbl, .projector, .sim_base.FaultPlan): one test
per failure, against the protocols' specifications (GRBL 1.1 message grammar, docs/rig.md, CRC-8/SMBUS)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from disco_core.errors import InputError
from disco_core.rig.errors import (ChecksumError, DeviceError, DeviceTimeout, FrameLengthError, MalformedReply,
                                   ProtocolError)
from disco_core.rig.grbl import GRBL_ALARMS, GRBL_ERRORS, classify_line, format_move, parse_status
from disco_core.rig.projector import (MAX_LINE, crc8, decode_reply, deflection_body, frame, laser_body, parse_state,
                                      unframe)
from disco_core.rig.sim_base import FAULT_KINDS, DeviceClock, FaultPlan


# ------------------------------------------------------------------------------------- CRC and framing

def test_crc8_catalogue_check_value():
    # CRC-8/SMBUS (poly 0x07, init 0, no reflection, xorout 0): catalogue check value
    assert crc8(b"123456789") == 0xF4
    assert crc8(b"") == 0


def test_frame_roundtrip_with_and_without_seq():
    line = frame("DEFL 1.250000 -3.500000", 17)
    assert line.endswith(b"\n") and line.count(b"*") == 1
    body = b"DEFL 1.250000 -3.500000 #17"
    assert line == body + b"*%02X\n" % crc8(body)
    assert unframe(line.rstrip(b"\n")) == ("DEFL 1.250000 -3.500000", 17)
    assert unframe(frame("OK", None, eol=b"\r\n")) == ("OK", None)


def test_unframe_without_checksum_only_when_allowed():
    assert unframe(b"STATE?", require_checksum=False) == ("STATE?", None)
    with pytest.raises(FrameLengthError, match="no '\\*HH'"):
        unframe(b"STATE?")


def test_unframe_too_long():
    with pytest.raises(FrameLengthError, match="exceeds"):
        unframe(b"A" * (MAX_LINE + 1))


def test_frame_too_long():
    with pytest.raises(FrameLengthError):
        frame("X" * MAX_LINE, 1)


def test_unframe_trailer_of_wrong_length():
    with pytest.raises(FrameLengthError, match="not 2 characters"):
        unframe(b"OK #1*ABC")


def test_unframe_trailer_not_hex():
    with pytest.raises(ChecksumError, match="not hexadecimal"):
        unframe(b"OK #1*ZZ")


def test_unframe_checksum_mismatch():
    good = frame("OK", 3).rstrip(b"\n")
    bad = good[:-2] + b"%02X" % ((int(good[-2:], 16) + 1) % 256)
    with pytest.raises(ChecksumError, match="computed"):
        unframe(bad)


def test_unframe_non_ascii():
    raw = "OK é".encode("latin-1")
    with pytest.raises(MalformedReply, match="non-ASCII"):
        unframe(raw + b"*%02X" % crc8(raw))


def test_unframe_bad_sequence_tag():
    raw = b"OK #1#2"
    with pytest.raises(MalformedReply, match="sequence"):
        unframe(raw + b"*%02X" % crc8(raw))


def test_every_single_byte_corruption_is_detected():
    """CRC-8 with a non-zero constant term detects every error burst up to 8 bits: every corruption of one
    byte of a real reply (every position, every XOR mask) must raise a ProtocolError, never decode."""
    line = frame("STATE x=1.250000 y=-3.500000 laser=g moving=0 temp=25.8 interlock=0 fault=0 sid=1A2B3C4D", 42,
                 eol=b"")
    arr = np.frombuffer(line, np.uint8)
    undetected = 0
    for pos in range(len(arr)):                       # 102 positions x 255 masks, tiny
        for mask in range(1, 256):
            b = arr.copy()
            b[pos] ^= mask
            try:
                decode_reply(b.tobytes())
                undetected += 1
            except ProtocolError:
                pass
            except UnicodeDecodeError:                # must never escape as a non-DiscoError
                undetected += 1
    assert undetected == 0


# ------------------------------------------------------------------------------------- projector messages

def _state_line(**over) -> bytes:
    f = dict(x="1.250000", y="-3.500000", laser="g", moving="0", temp="25.8", interlock="0", fault="0", sid="1A2B3C4D")
    f.update(over)
    return frame("STATE " + " ".join(f"{k}={v}" for k, v in f.items()), 9, eol=b"")


def test_decode_ok_err_id_ready():
    assert decode_reply(frame("OK", 5)).kind == "OK"
    r = decode_reply(frame("ERR 20 interlock open", 6))
    assert (r.kind, r.code, r.text, r.seq) == ("ERR", 20, "interlock open", 6)
    r = decode_reply(frame("ID disco-galvo fw=1.0 sn=X1 limit=20.000 sid=00FF00FF", 7))
    assert r.text == "disco-galvo" and r.fields["limit"] == "20.000" and r.fields["sid"] == "00FF00FF"
    r = decode_reply(frame("READY disco-galvo fw=1.0 sid=0000ABCD", None))
    assert r.kind == "READY" and r.seq is None


def test_parse_state_values_and_units():
    st = parse_state(decode_reply(_state_line()))
    assert st.x_deg == 1.25 and st.y_deg == -3.5
    assert st.theta_x == pytest.approx(math.radians(1.25)) and st.theta_y == pytest.approx(math.radians(-3.5))
    assert (st.laser, st.moving, st.interlock_open, st.fault, st.sid) == ("g", False, False, False, "1A2B3C4D")
    assert parse_state(decode_reply(_state_line(laser="off", moving="1"))).laser is None


def test_decode_unknown_reply():
    with pytest.raises(MalformedReply, match="unknown reply"):
        decode_reply(frame("HELLO there", 1))


def test_decode_err_without_code():
    with pytest.raises(MalformedReply, match="numeric code"):
        decode_reply(frame("ERR oops", 1))


def test_decode_bad_field():
    with pytest.raises(MalformedReply, match="bad field"):
        decode_reply(frame("STATE x=1 x=2", 1))


def test_parse_state_missing_field():
    with pytest.raises(MalformedReply, match="needs fields"):
        parse_state(decode_reply(frame("STATE x=1 y=2", 1)))


def test_parse_state_non_numeric():
    with pytest.raises(MalformedReply, match="non-numeric"):
        parse_state(decode_reply(_state_line(x="one")))


def test_parse_state_out_of_domain():
    with pytest.raises(MalformedReply, match="domain"):
        parse_state(decode_reply(_state_line(moving="2")))
    with pytest.raises(MalformedReply, match="domain"):
        parse_state(decode_reply(_state_line(temp="nan")))


def test_parse_state_bad_laser():
    with pytest.raises(MalformedReply, match="laser"):
        parse_state(decode_reply(_state_line(laser="uv")))


def test_deflection_body_format_and_limits():
    assert deflection_body(1.25, -3.5) == "DEFL 1.250000 -3.500000"
    with pytest.raises(InputError, match="outside"):
        deflection_body(20.5, 0.0)
    with pytest.raises(InputError, match="outside"):
        deflection_body(0.0, float("nan"))
    assert deflection_body(25.0, 0.0, limit_deg=30.0).startswith("DEFL 25.0")


def test_laser_body():
    assert laser_body("b", True) == "LASER b ON" and laser_body("r", False) == "LASER r OFF"
    with pytest.raises(InputError, match="colour"):
        laser_body("w", True)


# ------------------------------------------------------------------------------------- GRBL

def test_parse_status_idle_mpos_wco():
    st = parse_status("<Idle|MPos:90.000,0.000,0.000|FS:0,0|WCO:10.000,0.000,0.000>")
    assert st.state == "Idle" and st.mpos == (90.0, 0.0, 0.0) and st.wco == (10.0, 0.0, 0.0) and st.feed == 0.0
    assert st.work_position() == (80.0, 0.0, 0.0)


def test_parse_status_wpos_substate_extra_fields():
    st = parse_status("<Hold:0|WPos:-12.500,1.000,2.000,45.250|Bf:15,128|FS:1800,0|Ov:100,100,100>")
    assert st.state == "Hold" and st.substate == 0 and st.wpos[3] == 45.25 and st.feed == 1800.0
    assert st.fields == {"Bf": "15,128", "Ov": "100,100,100"}
    # a cached WCO (GRBL sends it every 10-30 reports) is applied to MPos-only reports
    st = parse_status("<Run|MPos:30.000,0.000,0.000|F:500>")
    assert st.work_position(wco=(5.0, 0.0, 0.0)) == (25.0, 0.0, 0.0) and st.feed == 500.0
    for s in ("Alarm", "Home", "Door:1", "Jog", "Check", "Sleep"):
        assert parse_status(f"<{s}|MPos:0.000,0.000,0.000>").state == s.split(":")[0]


def test_parse_status_not_enclosed():
    with pytest.raises(MalformedReply, match="enclosed"):
        parse_status("<Idle|MPos:0.000,0.000,0.000")


def test_parse_status_unknown_state():
    with pytest.raises(MalformedReply, match="unknown machine state"):
        parse_status("<Dancing|MPos:0.000,0.000,0.000>")


def test_parse_status_bad_field():
    with pytest.raises(MalformedReply, match="bad status field"):
        parse_status("<Idle|MPos:0.000,0.000,0.000|garbage>")


def test_parse_status_bad_numbers():
    with pytest.raises(MalformedReply, match="numbers"):
        parse_status("<Idle|MPos:0.0.0,1,2>")


def test_parse_status_needs_one_position():
    with pytest.raises(MalformedReply, match="exactly one"):
        parse_status("<Idle|FS:0,0>")
    with pytest.raises(MalformedReply, match="exactly one"):
        parse_status("<Idle|MPos:0,0,0|WPos:0,0,0>")


def test_classify_replies():
    assert classify_line(b"ok").kind == "ok"
    e = classify_line(b"error:9")
    assert (e.kind, e.code, e.text) == ("error", 9, GRBL_ERRORS[9])
    a = classify_line(b"ALARM:1")
    assert (a.kind, a.code, a.text) == ("alarm", 1, GRBL_ALARMS[1]) and "hard limit" in a.text
    assert classify_line(b"ALARM:3").text == GRBL_ALARMS[3]
    assert "GRBL documentation" in classify_line(b"error:99").text
    assert classify_line(b"Grbl 1.1h ['$' for help]").kind == "banner"
    assert classify_line(b"GrblHAL 1.1f ['$' or '$HELP' for help]").kind == "banner"
    assert classify_line(b"[MSG:'$H'|'$X' to unlock]").text == "MSG:'$H'|'$X' to unlock"
    assert classify_line(b"$110=1800.000").kind == "message"
    st = classify_line(b"<Idle|MPos:1.000,0.000,0.000|FS:0,0>")
    assert st.kind == "status" and st.status.mpos[0] == 1.0


def test_classify_non_ascii():
    with pytest.raises(MalformedReply, match="non-ASCII"):
        classify_line(b"o\xeb")


def test_classify_control_characters():
    with pytest.raises(MalformedReply, match="control"):
        classify_line(b"o\x01k")


def test_classify_unknown_line():
    with pytest.raises(MalformedReply, match="not a GRBL reply"):
        classify_line(b"okay")


def test_format_move():
    assert format_move("X", 90.0) == b"G90 G0 X90.0000\n"
    assert format_move("A", -12.34567, 360.0) == b"G90 G1 A-12.3457 F360.0\n"
    with pytest.raises(InputError, match="axis"):
        format_move("Q", 1.0)
    with pytest.raises(InputError, match="finite"):
        format_move("X", float("inf"))
    with pytest.raises(InputError, match="feed"):
        format_move("X", 1.0, -5.0)


# ------------------------------------------------------------------------------------- errors, fault plans

def test_device_error_names_device_port_command_and_fix():
    e = DeviceTimeout("no reply within 1 s", device="turntable", port="/dev/ttyUSB0", command="G90 G0 X30")
    s = str(e)
    assert "turntable on /dev/ttyUSB0" in s and "'G90 G0 X30'" in s and "reconnect" in s
    assert isinstance(e, DeviceError) and e.recovery == "reconnect"
    p = ChecksumError("bad", device="disco-galvo/1").at(device="projector", port="socket://h:1", command="STATE?")
    assert type(p) is ChecksumError and p.port == "socket://h:1" and p.command == "STATE?" and p.recovery == "retry"


def test_fault_plan_at_and_seeded_random():
    plan = FaultPlan(at={2: "reset"})
    got = [plan.draw(f"cmd{i}", False) for i in range(4)]
    assert got == [None, "reset", None, None] and plan.injected == [(2, "reset", "cmd1")]

    def run(seed):
        p = FaultPlan(p=0.3, seed=seed)
        return [p.draw("x", False) for _ in range(200)]
    a, b, c = run(5), run(5), run(6)
    assert a == b and a != c
    assert set(a) - {None} <= set(FAULT_KINDS) and 30 < sum(k is not None for k in a) < 90


def test_fault_plan_polls_and_limits():
    p = FaultPlan(at={1: "timeout"})
    assert p.draw("?", True) is None and p.count == 0          # polls not counted by default
    assert p.draw("G0", False) == "timeout"
    q = FaultPlan(at={1: "garble"}, count_polls=True)
    assert q.draw("?", True) == "garble"
    m = FaultPlan(p=1.0, max_faults=2)
    assert sum(m.draw("x", False) is not None for _ in range(10)) == 2
    with pytest.raises(ValueError, match="unknown fault"):
        FaultPlan(at={1: "fire"})
    with pytest.raises(ValueError, match="probability"):
        FaultPlan(p=1.5)


def test_device_clock_holds_steps_and_never_runs_back():
    """The simulators' device time: frozen while held (whatever the wall clock does), stepped exactly by
    advance(), running on from where it stood after release."""
    c = DeviceClock()
    with c.held():
        t0 = c()
        assert c.is_held and c() == t0
        c.advance(2.5)
        assert c() == t0 + 2.5
    assert not c.is_held and c() >= t0 + 2.5              # no jump back to the wall clock
    t1 = c()
    c.advance(1.0)                                         # running: a step forward too
    assert c() >= t1 + 1.0
    with pytest.raises(ValueError, match="forward"):
        c.advance(-0.1)


def test_docs_example_session_checksums():
    """Every framed line of docs/rig.md's example session carries the right CRC and decodes."""
    from pathlib import Path
    text = (Path(__file__).resolve().parents[2] / "docs" / "rig.md").read_text()
    block = text.split("Example session", 1)[1].split("```")[1]
    lines = [ln[2:].split("   ")[0].strip() for ln in block.splitlines() if ln[:2] in ("> ", "< ")]
    assert len(lines) >= 10
    for ln in lines:
        body, seq = unframe(ln.encode())
        assert frame(body, seq, eol=b"").decode() == ln
    assert decode_reply(lines[-1].encode()).kind == "READY"
