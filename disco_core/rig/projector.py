"""Laser projector: a 2D galvanometer scanner and three lasers (paper §4.1) on this project's line protocol
``disco-galvo/1`` — the pure encode/decode functions and the driver. The protocol is specified in
``docs/rig.md``; in short::

    request  DEFL 1.250000 -3.500000 #17*5C\\n       reply  OK #17*A3\\r\\n
             LASER g ON #18*..                              ERR 20 interlock open #18*..
             STATE? #19*..                                  STATE x=1.250000 y=-3.500000 laser=g moving=1
                                                              temp=25.4 interlock=0 fault=0 sid=1A2B3C4D #19*..
             ID? / OFF / RESET                              ID disco-galvo fw=1.0 sn=.. limit=20.000 sid=.. #n*..
                                                            READY disco-galvo fw=1.0 sid=..*..   (unsolicited)

Deflections on the wire are OPTICAL angles in degrees (beam deflection, twice the mirror angle) with
6 decimals, limited to +-``limit`` (20 deg by default) per axis; the Python API takes radians, the
convention of :class:`disco_core.geometry.frames.Projector` and ``laser_grid.npy``. Every line carries
a CRC-8 (poly 0x07, init 0, as CRC-8/SMBUS; ``crc8(b"123456789") == 0xF4``) of the bytes before ``*`` as
two upper-case hex digits. The ``#seq`` tag pairs a reply with its request, so a late reply to a
timed-out attempt is recognised and dropped, never taken for the next one.

Departure from the paper: the paper's projector is custom hardware with no published interface; this
protocol is the smallest one that lets the acquisition prove that the galvo had settled and the right
laser was on for every frame it keeps (§4: "we discard all frames during which the laser position was
changed").
"""
from __future__ import annotations

import logging
import math
import re
import time
from dataclasses import dataclass

from ..constants import GALVO_DECIMALS, GALVO_LIMIT_DEG, RIG_POLL_S, RIG_REPLY_TIMEOUT_S, RIG_RETRIES
from ..errors import InputError
from .errors import (ChecksumError, DeviceAlarm, DeviceDisconnected, DeviceError, DeviceRejected, DeviceReset,
                     DeviceTimeout, FrameLengthError, InterlockOpen, LaserFault, MalformedReply, PositionError,
                     ProtocolError)
from .events import DeviceEvent, EventLog
from .transport import SerialDriver, SerialTransport

log = logging.getLogger("disco.rig")

PROTOCOL = "disco-galvo/1"
MODEL = "disco-galvo"
COLORS = ("r", "g", "b")
#: longest line (bytes, without the end of line) either side may send
MAX_LINE = 128
#: error codes of ``ERR <code> <text>``
ERR_UNKNOWN, ERR_CHECKSUM, ERR_SYNTAX, ERR_LENGTH = 1, 2, 3, 4
ERR_RANGE, ERR_COLOR, ERR_INTERLOCK, ERR_LASER_FAULT = 10, 11, 20, 21
ERROR_TEXT = {ERR_UNKNOWN: "unknown command", ERR_CHECKSUM: "bad checksum", ERR_SYNTAX: "bad arguments",
              ERR_LENGTH: "line too long", ERR_RANGE: "deflection out of range", ERR_COLOR: "unknown laser",
              ERR_INTERLOCK: "interlock open", ERR_LASER_FAULT: "laser fault"}
#: a reported deflection equals the commanded one within this (degrees): the wire's rounding
_DEFL_TOL_DEG = 1.5 * 10.0 ** -GALVO_DECIMALS

_FAULT_FIX = ("call reset_and_recover() (RESET clears the latch); if the fault returns, switch the laser "
              "system off and check the laser head temperature")

_TABLE = []
for _b in range(256):
    _c = _b
    for _ in range(8):
        _c = ((_c << 1) ^ 0x07) & 0xFF if _c & 0x80 else (_c << 1) & 0xFF
    _TABLE.append(_c)
_SEQ = re.compile(r"^(.*?)(?: #(\d{1,5}))?$")


def _pe(cls, what: str) -> ProtocolError:
    return cls(what, device=PROTOCOL)


# ---------------------------------------------------------------------------------------- framing

def crc8(data: bytes) -> int:
    """CRC-8, polynomial 0x07, init 0, no reflection (CRC-8/SMBUS): ``crc8(b"123456789") == 0xF4``."""
    c = 0
    for b in data:
        c = _TABLE[c ^ b]
    return c


def frame(body: str, seq: int | None = None, eol: bytes = b"\n") -> bytes:
    """``body [#seq]*HH`` + ``eol``: one line of the protocol (requests end in ``\\n``, replies ``\\r\\n``)."""
    text = body if seq is None else f"{body} #{int(seq)}"
    raw = text.encode("ascii")
    if len(raw) + 3 > MAX_LINE:
        raise _pe(FrameLengthError, f"line of {len(raw) + 3} bytes exceeds {MAX_LINE}: {text[:40]!r}")
    return raw + b"*%02X" % crc8(raw) + eol


def unframe(line: bytes, *, require_checksum: bool = True) -> tuple[str, int | None]:
    """Check one received line (end of line stripped) and split it into ``(body, seq)``.

    Raises :class:`FrameLengthError` (longer than ``MAX_LINE``; no ``*`` trailer; trailer not 2 chars),
    :class:`ChecksumError` (trailer not hex, or CRC mismatch), :class:`MalformedReply` (not printable
    ASCII, empty body, bad ``#seq``). ``require_checksum=False`` accepts a line without ``*HH`` (a person
    typing at a terminal; the device side only).
    """
    line = bytes(line).rstrip(b"\r\n")
    if len(line) > MAX_LINE:
        raise _pe(FrameLengthError, f"line of {len(line)} bytes exceeds {MAX_LINE}")
    star = line.rfind(b"*")
    if star < 0:
        if require_checksum:
            raise _pe(FrameLengthError, f"no '*HH' checksum trailer in {line[:40]!r}")
        raw = line
    else:
        raw, trailer = line[:star], line[star + 1:]
        if len(trailer) != 2:
            raise _pe(FrameLengthError, f"checksum trailer {trailer!r} is not 2 characters")
        try:
            got = int(trailer.decode("ascii"), 16)
        except (UnicodeDecodeError, ValueError):
            raise _pe(ChecksumError, f"checksum trailer {trailer!r} is not hexadecimal") from None
        want = crc8(raw)
        if got != want:
            raise _pe(ChecksumError, f"checksum {got:02X} != computed {want:02X} for {raw[:40]!r}")
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError:
        raise _pe(MalformedReply, f"non-ASCII bytes in {raw[:40]!r}") from None
    if not text.strip() or not all(" " <= ch <= "~" for ch in text):
        raise _pe(MalformedReply, f"empty or non-printable line {raw[:40]!r}")
    m = _SEQ.match(text)
    body, seq = m.group(1).strip(), m.group(2)
    if "#" in body:
        raise _pe(MalformedReply, f"bad sequence tag in {text[:40]!r}")
    return body, (int(seq) if seq is not None else None)


# ---------------------------------------------------------------------------------------- messages

def deflection_body(x_deg: float, y_deg: float, limit_deg: float = GALVO_LIMIT_DEG) -> str:
    """``DEFL x y`` in optical degrees; raises :class:`InputError` when not finite or beyond ``limit_deg``."""
    for name, v in (("x", x_deg), ("y", y_deg)):
        if not (math.isfinite(v) and abs(v) <= limit_deg):
            raise InputError(f"projector deflection {name} = {v} deg is outside +-{limit_deg} deg",
                             fix="the laser grid must stay inside the scanner's field (check the plan)")
    return f"DEFL {x_deg:.{GALVO_DECIMALS}f} {y_deg:.{GALVO_DECIMALS}f}"


def laser_body(color: str, on: bool) -> str:
    """``LASER <r|g|b> <ON|OFF>``."""
    if color not in COLORS:
        raise InputError(f"laser colour {color!r} is not one of {COLORS}")
    return f"LASER {color} {'ON' if on else 'OFF'}"


@dataclass(frozen=True)
class Reply:
    """A decoded reply. ``kind``: OK | ERR | STATE | ID | READY; ``fields``: the ``k=v`` pairs."""

    kind: str
    seq: int | None
    code: int | None = None
    text: str = ""
    fields: dict | None = None


def _kv(words: list[str], raw: str) -> dict[str, str]:
    out = {}
    for w in words:
        k, sep, v = w.partition("=")
        if not sep or not k or not v or k in out:
            raise _pe(MalformedReply, f"bad field {w!r} in {raw[:60]!r}")
        out[k] = v
    return out


def decode_reply(line: bytes) -> Reply:
    """Decode one reply line (checksum required); raises the framing errors of :func:`unframe` and
    :class:`MalformedReply` for an unknown reply kind or a bad ``ERR`` code."""
    body, seq = unframe(line)
    words = body.split()
    kind = words[0]
    if kind == "OK" and len(words) == 1:
        return Reply("OK", seq)
    if kind == "ERR":
        if len(words) < 2 or not words[1].isdigit():
            raise _pe(MalformedReply, f"ERR without a numeric code: {body[:60]!r}")
        return Reply("ERR", seq, int(words[1]), " ".join(words[2:]))
    if kind in ("STATE", "ID", "READY"):
        start = 1 if kind == "STATE" else 2
        if len(words) < start:
            raise _pe(MalformedReply, f"{kind} reply without fields: {body[:60]!r}")
        return Reply(kind, seq, None, words[1] if kind != "STATE" and len(words) > 1 else "",
                     _kv(words[start:], body))
    raise _pe(MalformedReply, f"unknown reply {body[:60]!r}")


@dataclass(frozen=True)
class ProjectorState:
    """The projector as it reports itself. Deflections in radians AND degrees (optical angle)."""

    theta_x: float          # rad
    theta_y: float          # rad
    x_deg: float
    y_deg: float
    laser: str | None       # "r" | "g" | "b" | None (all off)
    moving: bool            # the galvo has not settled since the last deflection change
    temp_c: float           # laser head temperature
    interlock_open: bool
    fault: bool             # laser driver fault latched (cleared by RESET)
    sid: str                # boot session id: changes on every power-up / reset


_STATE_KEYS = ("x", "y", "laser", "moving", "temp", "interlock", "fault", "sid")


def parse_state(reply: Reply) -> ProjectorState:
    """:class:`ProjectorState` from a ``STATE`` reply; :class:`MalformedReply` on a missing or bad field."""
    f = reply.fields or {}
    if reply.kind != "STATE" or sorted(f) != sorted(_STATE_KEYS):
        raise _pe(MalformedReply, f"STATE needs fields {_STATE_KEYS}, got {reply.kind} {sorted(f)}")
    try:
        x, y, t = float(f["x"]), float(f["y"]), float(f["temp"])
        flags = [int(f[k]) for k in ("moving", "interlock", "fault")]
    except ValueError:
        raise _pe(MalformedReply, f"non-numeric STATE field in {f}") from None
    if not all(math.isfinite(v) for v in (x, y, t)) or any(b not in (0, 1) for b in flags):
        raise _pe(MalformedReply, f"STATE field out of domain in {f}")
    if f["laser"] not in COLORS + ("off",) or not re.fullmatch(r"[0-9A-F]{8}", f["sid"]):
        raise _pe(MalformedReply, f"bad laser / sid in STATE {f}")
    return ProjectorState(math.radians(x), math.radians(y), x, y, None if f["laser"] == "off" else f["laser"],
                          bool(flags[0]), t, bool(flags[1]), bool(flags[2]), f["sid"])


# ---------------------------------------------------------------------------------------- driver

class GalvoProjector(SerialDriver):
    """Driver of a ``disco-galvo/1`` projector; implements :class:`disco_core.rig.devices.LaserProjector`.

    Every command is absolute (idempotent), so transient faults (timeout, garbled reply, our request
    garbled on the way, disconnect) are retried ``retries`` times with a fresh ``#seq``. A reset of the
    device (``READY`` line, or a new ``sid``) raises :class:`DeviceReset`; a latched laser fault raises
    :class:`DeviceAlarm`; both are cleared by :meth:`reset_and_recover`. Handled faults go to :attr:`events`.
    """

    def __init__(self, transport: SerialTransport, *, timeout_s: float = RIG_REPLY_TIMEOUT_S,
                 settle_timeout_s: float = 1.0, reset_timeout_s: float = 3.0, retries: int = RIG_RETRIES,
                 reconnect_attempts: int = 5, reconnect_delay_s: float = 0.2, poll_s: float = RIG_POLL_S,
                 limit_deg: float | None = None, name: str = "projector"):
        self.t, self.name = transport, name
        self.t.device = name
        self.timeout_s, self.settle_timeout_s, self.reset_timeout_s = timeout_s, settle_timeout_s, reset_timeout_s
        self.retries, self.reconnect_attempts, self.reconnect_delay_s = int(retries), reconnect_attempts, reconnect_delay_s
        self.poll_s, self._limit_cfg = poll_s, limit_deg
        self.limit_deg = GALVO_LIMIT_DEG if limit_deg is None else float(limit_deg)
        self.events = EventLog()
        self.sid: str | None = None
        self.identity: dict = {}
        self.commanded_deg: tuple[float, float] | None = None   # last DEFL sent (degrees, wire-rounded)
        self.commanded_laser: str | None = None
        self._seq = 0

    # ----------------------------------------------------------------- lifecycle
    def open(self) -> ProjectorState:
        """Open the port, read ``ID?`` (model, limit, session id) and return the state, unchecked: a
        latched fault shows as ``fault=True`` (the first laser command then raises :class:`DeviceAlarm`)."""
        self.t.open()
        self.t.drain(quiet_s=2 * self.poll_s)
        self._identify()
        return self.state(check=False)

    def _identify(self) -> dict:
        r = self._transact("ID?", check_sid=False)
        f = dict(r.fields or {})
        if r.kind != "ID" or r.text != MODEL or "sid" not in f:
            raise self._err(DeviceRejected, f"not a {MODEL} projector: {r.kind} {r.text} {f}", "ID?",
                            fix="check that rig.toml's projector port is the projector's")
        try:
            dev_limit = float(f.get("limit", GALVO_LIMIT_DEG))
        except ValueError:
            raise self._err(MalformedReply, f"bad limit {f.get('limit')!r} in ID", "ID?") from None
        self.limit_deg = min(dev_limit, self._limit_cfg) if self._limit_cfg is not None else dev_limit
        self.sid, self.identity = f["sid"], {"model": r.text, **f}
        return self.identity

    # ----------------------------------------------------------------- transactions
    def _await(self, seq: int, body: str, timeout: float, check_sid: bool) -> Reply:
        deadline = time.monotonic() + timeout
        while True:
            raw = self.t.read_line(max(0.0, deadline - time.monotonic()), command=body)
            try:
                r = decode_reply(raw)
            except ProtocolError as e:
                raise e.at(device=self.name, port=self.t.port, command=body) from None
            if r.kind == "READY" and not check_sid:       # identifying or switching off: a boot is no news
                self.events.add(DeviceEvent(self.name, "boot", body, f"READY sid {(r.fields or {}).get('sid')}",
                                            "ignored"))
                continue
            if r.kind == "READY":
                raise self._err(DeviceReset, f"the projector restarted (sid {(r.fields or {}).get('sid')}): "
                                "lasers off, deflection lost", body)
            if r.seq is None and r.kind == "ERR" and r.code == ERR_CHECKSUM:
                raise self._err(ChecksumError, "the projector received our request garbled (ERR 2)", body)
            if r.seq != seq:
                self.events.add(DeviceEvent(self.name, "stale-reply", body, f"seq {r.seq} != {seq}", "dropped"))
                continue
            if r.kind == "ERR":
                cls = {ERR_INTERLOCK: InterlockOpen, ERR_LASER_FAULT: DeviceAlarm}.get(r.code, DeviceRejected)
                raise self._err(cls, f"ERR {r.code} {r.text}", body, code=r.code,
                                fix=_FAULT_FIX if cls is DeviceAlarm else None)
            sid = (r.fields or {}).get("sid")
            if check_sid and sid is not None and self.sid is not None and sid != self.sid:
                raise self._err(DeviceReset, f"session id changed {self.sid} -> {sid}: the projector restarted",
                                body)
            return r

    def _transact(self, body: str, *, check_sid: bool = True) -> Reply:
        last: DeviceError | None = None
        for attempt in range(self.retries + 1):
            try:
                if attempt and (not self.t.is_open or isinstance(last, DeviceDisconnected)
                                or (isinstance(last, DeviceTimeout) and attempt >= 2)):
                    self.t.reconnect(self.reconnect_attempts, self.reconnect_delay_s)
                self._seq = self._seq % 65535 + 1
                self.t.write(frame(body, self._seq), command=body)
                return self._await(self._seq, body, self.timeout_s, check_sid)
            except (DeviceTimeout, ProtocolError, DeviceDisconnected) as e:
                last = e
                self.events.add(DeviceEvent(self.name, type(e).__name__, body, e.detail,
                                            "retry" if attempt < self.retries else "give up"))
        raise type(last)(f"{last.detail} — still failing after {self.retries + 1} attempts", device=self.name,
                         port=self.t.port, command=body) from last

    # ----------------------------------------------------------------- LaserProjector interface
    def state(self, check: bool = True) -> ProjectorState:
        """``STATE?``. With ``check``: :class:`DeviceReset` on a new session id, :class:`DeviceAlarm`
        on a latched laser fault."""
        st = parse_state(self._transact("STATE?", check_sid=check))
        if check and st.fault:
            raise self._err(DeviceAlarm, "laser fault latched (lasers forced off)", "STATE?", fix=_FAULT_FIX)
        return st

    def set_deflection(self, theta_x: float, theta_y: float) -> None:
        """Command the optical deflection (radians, frames convention); returns on the device's ``OK``.
        The galvo then moves: call :meth:`wait_settled` before taking a frame."""
        x, y = round(math.degrees(theta_x), GALVO_DECIMALS), round(math.degrees(theta_y), GALVO_DECIMALS)
        body = deflection_body(x, y, self.limit_deg)
        self.commanded_deg = (x, y)
        self._transact(body)

    def _matches(self, st: ProjectorState) -> bool:
        c = self.commanded_deg
        return c is None or (abs(st.x_deg - c[0]) <= _DEFL_TOL_DEG and abs(st.y_deg - c[1]) <= _DEFL_TOL_DEG)

    def wait_settled(self, timeout: float | None = None) -> ProjectorState:
        """Poll ``STATE?`` until ``moving=0`` at the commanded deflection; returns that state.
        :class:`DeviceTimeout` when still moving after ``timeout`` (default ``settle_timeout_s``)."""
        tmo = self.settle_timeout_s if timeout is None else float(timeout)
        deadline = time.monotonic() + tmo
        while True:
            st = self.state()
            if not st.moving and self._matches(st):
                return st
            if time.monotonic() > deadline:
                raise self._err(DeviceTimeout, f"galvo not settled after {tmo:.3g} s (at {st.x_deg}, {st.y_deg} "
                                f"deg, commanded {self.commanded_deg})", "STATE?",
                                fix="raise settle_timeout_s in rig.toml or check the galvo driver")
            time.sleep(self.poll_s)

    def laser(self, color: str, on: bool) -> None:
        """Switch laser ``color`` (r, g, b) on or off. Switching one on switches the others off.
        :class:`InterlockOpen` when the interlock is open, :class:`DeviceAlarm` on a laser fault."""
        body = laser_body(color, bool(on))
        if on:
            self.commanded_laser = color
        elif self.commanded_laser == color:
            self.commanded_laser = None
        self._transact(body)

    def all_off(self) -> None:
        """Safe stop: all lasers off (``OFF``), retried; raises only when the device cannot be reached —
        then the lasers may still be on and the operator must switch the laser system off."""
        self.commanded_laser = None
        self._transact("OFF", check_sid=False)

    def verify(self) -> ProjectorState:
        """The state, checked against what was commanded (call it after each frame; if it raises, drop
        the frame). :class:`PositionError` when moving, elsewhere, or another laser is on."""
        st = self.state()
        if st.moving or not self._matches(st) or st.laser != self.commanded_laser:
            raise self._err(PositionError, f"state {st.x_deg}, {st.y_deg} deg laser={st.laser} moving={st.moving} "
                            f"!= commanded {self.commanded_deg} laser={self.commanded_laser}", "STATE?")
        return st

    def reset_and_recover(self) -> ProjectorState:
        """``RESET`` the device (clears a latched laser fault), wait for ``READY``, re-read ``ID?``, then
        restore the commanded deflection (settled) and laser; return the verified state. Tried
        ``retries + 1`` times. Raises :class:`LaserFault` if a laser fault is back after every reset,
        :class:`InterlockOpen` if the interlock is open (a person must close it)."""
        last: DeviceError | None = None
        for attempt in range(self.retries + 1):
            try:
                return self._recover_once()
            except (DeviceTimeout, DeviceDisconnected, ProtocolError, DeviceReset, DeviceAlarm, PositionError) as e:
                last = e
                self.events.add(DeviceEvent(self.name, type(e).__name__, e.command, e.detail,
                                            "retry recovery" if attempt < self.retries else "give up"))
        cls = LaserFault if isinstance(last, DeviceAlarm) else type(last)
        raise cls(f"recovery failed {self.retries + 1} times: {last.detail}", device=self.name,
                  port=self.t.port, command=last.command) from last

    def _recover_once(self) -> ProjectorState:
        if not self.t.is_open:
            self.t.reconnect(self.reconnect_attempts, self.reconnect_delay_s)
        self.t.drain()
        self._seq = self._seq % 65535 + 1
        self.t.write(frame("RESET", self._seq), command="RESET")
        deadline = time.monotonic() + self.reset_timeout_s
        while True:
            try:
                r = decode_reply(self.t.read_line(max(0.0, deadline - time.monotonic()), command="RESET"))
            except ProtocolError as e:
                self.events.add(DeviceEvent(self.name, type(e).__name__, "RESET", e.detail, "ignored"))
                continue
            if r.kind == "READY":
                break
        self._identify()
        self.events.add(DeviceEvent(self.name, "recover", "RESET", f"new sid {self.sid}", "restore"))
        if self.state(check=False).fault:
            raise self._err(DeviceAlarm, "laser fault still latched after RESET", "RESET", fix=_FAULT_FIX)
        if self.commanded_deg is not None:
            self._transact(deflection_body(*self.commanded_deg, self.limit_deg))
            self.wait_settled()
        if self.commanded_laser is not None:
            self._transact(laser_body(self.commanded_laser, True))
        return self.verify()
