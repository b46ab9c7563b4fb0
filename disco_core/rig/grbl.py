"""GRBL turntable: the protocol (pure functions) and the driver (paper §4: "the object is placed on a
turntable"; we rely on its repeatability, so every angle is reached by homing then absolute moves).

GRBL 1.1 is the common firmware of hobby rotary stages. The stage is one axis (``X`` by default, ``A`` on
4-axis builds) whose "millimetres" are configured as degrees (``$100`` = steps per degree). We use:

- ``G90 G0 X<deg>`` (rapid) or ``G90 G1 X<deg> F<deg/min>``: absolute, hence idempotent moves — a command
  whose reply was lost can be re-sent safely;
- ``?`` real-time status ``<Idle|MPos:x,y,z|FS:f,s|WCO:...>``; states Idle, Run, Hold:n, Jog, Alarm,
  Door:n, Check, Home, Sleep;
- ``ok`` / ``error:N`` replies to every line, ``ALARM:N`` messages, ``[MSG:...]`` feedback;
- ``$H`` homing, ``$X`` unlock, soft reset ``0x18`` answered by the banner ``Grbl 1.1h ['$' for help]``.

GRBL has no checksum. The driver validates every line strictly (printable ASCII, exact grammar) and
confirms an idle position against the commanded one with repeated status reports, so a corrupted digit
is caught instead of trusted. Departure from GRBL's own host tools: no streaming (one line in flight),
because a turntable step per view is all the acquisition needs and it keeps the retry logic exact.
"""
from __future__ import annotations

import logging
import math
import re
import time
from dataclasses import dataclass, field

from ..constants import RIG_POLL_S, RIG_REPLY_TIMEOUT_S, RIG_RETRIES, TURNTABLE_POSITION_TOL_DEG
from ..errors import InputError
from .errors import (DeviceAlarm, DeviceDisconnected, DeviceError, DeviceRejected, DeviceReset, DeviceTimeout,
                     InterlockOpen, MalformedReply, PositionError, ProtocolError)
from .events import DeviceEvent, EventLog
from .transport import SerialDriver, SerialTransport

log = logging.getLogger("disco.rig")

PROTOCOL = "GRBL"
SOFT_RESET = b"\x18"
STATUS_QUERY = b"?"
AXES = "XYZABC"
STATES = ("Idle", "Run", "Hold", "Jog", "Alarm", "Door", "Check", "Home", "Sleep")

#: GRBL 1.1 error codes (``error:N``), the ones a turntable can meet
GRBL_ERRORS = {
    1: "expected command letter (a G-code word has no letter)",
    2: "bad number format",
    3: "invalid '$' statement",
    4: "negative value",
    5: "homing is not enabled ($22=0)",
    8: "'$' command only valid when Idle",
    9: "G-code locked out during alarm or jog state",
    11: "line too long",
    15: "jog target exceeds machine travel",
    20: "unsupported or invalid G-code command",
    21: "more than one command of one modal group in the block",
    22: "feed rate has not been set",
    24: "two G-code commands in the block need the axis words",
    25: "repeated G-code word in the block",
    26: "no axis words in a block that needs them",
    33: "invalid motion target",
}
#: GRBL 1.1 alarm codes (``ALARM:N``)
GRBL_ALARMS = {
    1: "hard limit triggered: position lost, re-homing required",
    2: "motion target exceeds machine travel (soft limit)",
    3: "reset while in motion: position lost, re-homing required",
    4: "probe fail: probe not in the expected initial state",
    5: "probe fail: probe did not contact",
    6: "homing fail: reset during the homing cycle",
    7: "homing fail: safety door opened during homing",
    8: "homing fail: could not clear the limit switch when pulling off",
    9: "homing fail: limit switch not found within the search distance",
    10: "homing fail: second switch of a dual axis not found",
}

_BANNER = re.compile(r"^Grbl(HAL)? (\S+) \[.*help\]$")
_PRINTABLE = re.compile(r"^[\x20-\x7e]*$")
_NUM = r"[-+]?\d+(?:\.\d*)?"


# ---------------------------------------------------------------------------------------- protocol

@dataclass(frozen=True)
class GrblStatus:
    """One ``?`` status report. Positions are in GRBL units (degrees for the stage), one per axis."""

    state: str                           # one of STATES
    substate: int | None                 # Hold:0 / Door:1 ...
    mpos: tuple[float, ...] | None       # machine position (``$10`` includes MPos)
    wpos: tuple[float, ...] | None       # work position (``$10`` includes WPos)
    wco: tuple[float, ...] | None        # work coordinate offset, sent every 10-30 reports
    feed: float | None
    fields: dict = field(default_factory=dict)   # the other fields, raw (Bf, Ln, Pn, Ov, A ...)
    raw: str = ""

    def work_position(self, wco: tuple[float, ...] | None = None) -> tuple[float, ...]:
        """Work coordinates (what ``G90 G0`` targets): WPos, or MPos - WCO (``wco`` from an earlier report)."""
        if self.wpos is not None:
            return self.wpos
        off = self.wco or wco
        if off is None or len(off) != len(self.mpos):
            return self.mpos
        return tuple(m - o for m, o in zip(self.mpos, off))


@dataclass(frozen=True)
class GrblLine:
    """One classified line from the controller. ``kind``: ok | error | alarm | status | banner | message."""

    kind: str
    code: int | None = None
    text: str = ""
    status: GrblStatus | None = None


def _malformed(what: str) -> MalformedReply:
    return MalformedReply(what, device=PROTOCOL)


def _floats(text: str, key: str, raw: str) -> tuple[float, ...]:
    parts = text.split(",")
    if not 1 <= len(parts) <= 6 or not all(re.fullmatch(_NUM, p) for p in parts):
        raise _malformed(f"status field {key}:{text!r} is not 1-6 comma separated numbers in {raw!r}")
    return tuple(float(p) for p in parts)


def parse_status(line: str) -> GrblStatus:
    """Parse ``<State|MPos:..|FS:..|...>`` (GRBL 1.1). Raises :class:`MalformedReply` on anything else."""
    if not (line.startswith("<") and line.endswith(">")) or len(line) < 3:
        raise _malformed(f"status report not enclosed in <...>: {line!r}")
    parts = line[1:-1].split("|")
    head = parts[0].split(":")
    if head[0] not in STATES or len(head) > 2 or (len(head) == 2 and not head[1].isdigit()):
        raise _malformed(f"unknown machine state {parts[0]!r} in {line!r}")
    sub = int(head[1]) if len(head) == 2 else None
    vals: dict[str, str] = {}
    for p in parts[1:]:
        k, sep, v = p.partition(":")
        if not sep or not re.fullmatch(r"[A-Za-z]+", k) or k in vals:
            raise _malformed(f"bad status field {p!r} in {line!r}")
        vals[k] = v
    mpos = _floats(vals.pop("MPos"), "MPos", line) if "MPos" in vals else None
    wpos = _floats(vals.pop("WPos"), "WPos", line) if "WPos" in vals else None
    if (mpos is None) == (wpos is None):
        raise _malformed(f"status report needs exactly one of MPos / WPos: {line!r}")
    wco = _floats(vals.pop("WCO"), "WCO", line) if "WCO" in vals else None
    feed = None
    for k in ("FS", "F"):
        if k in vals:
            feed = _floats(vals.pop(k), k, line)[0]
    return GrblStatus(head[0], sub, mpos, wpos, wco, feed, vals, line)


def classify_line(raw: bytes) -> GrblLine:
    """Classify one received line (without its end of line). Raises :class:`MalformedReply` when the
    line is not printable ASCII or fits no GRBL 1.1 message (a garbled or foreign line)."""
    try:
        line = raw.decode("ascii")
    except UnicodeDecodeError:
        raise _malformed(f"non-ASCII bytes in {raw[:60]!r} (line noise or wrong baud rate)") from None
    if not _PRINTABLE.match(line):
        raise _malformed(f"control characters in {raw[:60]!r}")
    line = line.strip()
    if line == "ok":
        return GrblLine("ok")
    m = re.fullmatch(r"(error|ALARM):(\d{1,3})", line)
    if m:
        code = int(m.group(2))
        table = GRBL_ERRORS if m.group(1) == "error" else GRBL_ALARMS
        return GrblLine("error" if m.group(1) == "error" else "alarm", code,
                        table.get(code, f"{m.group(1)} code {code} (see the GRBL documentation)"))
    if line.startswith("<"):
        st = parse_status(line)
        return GrblLine("status", text=line, status=st)
    if _BANNER.match(line):
        return GrblLine("banner", text=line)
    if line.startswith("[") and line.endswith("]"):
        return GrblLine("message", text=line[1:-1])
    if re.fullmatch(r"\$\d+=\S+|>.*:(ok|error:\d+)", line):
        return GrblLine("message", text=line)
    raise _malformed(f"not a GRBL reply: {line[:60]!r}")


def format_move(axis: str, deg: float, feed_deg_min: float | None = None) -> bytes:
    """``G90 G0 X<deg>`` (rapid) or ``G90 G1 X<deg> F<feed>``: one absolute, idempotent move line."""
    if axis not in AXES:
        raise InputError(f"turntable axis {axis!r} is not one of {AXES}", fix="set axis in rig.toml")
    if not math.isfinite(deg):
        raise InputError(f"turntable target {deg!r} is not a finite angle")
    if feed_deg_min:
        if not (math.isfinite(feed_deg_min) and feed_deg_min > 0):
            raise InputError(f"turntable feed {feed_deg_min!r} deg/min must be positive")
        return f"G90 G1 {axis}{deg:.4f} F{feed_deg_min:.1f}\n".encode("ascii")
    return f"G90 G0 {axis}{deg:.4f}\n".encode("ascii")


# ---------------------------------------------------------------------------------------- driver

class GrblTurntable(SerialDriver):
    """A GRBL-controlled turntable; implements :class:`disco_core.rig.devices.Turntable`.

    Angles are degrees in the frames convention (counter-clockwise about +Z seen from above, as
    ``View.turntable_deg``); ``invert=True`` flips the controller's sign for stages wired the other way.
    Transient faults (timeout, garbled reply, disconnect) are retried ``retries`` times: every command is
    absolute and so idempotent. Faults that lose state (reset, alarm) are raised for the caller, who calls
    :meth:`reset_and_recover`. Every handled fault is appended to :attr:`events`.
    """

    def __init__(self, transport: SerialTransport, *, axis: str = "X", feed_deg_min: float | None = None,
                 timeout_s: float = RIG_REPLY_TIMEOUT_S, move_timeout_s: float = 120.0,
                 home_timeout_s: float = 180.0, reset_timeout_s: float = 5.0, retries: int = RIG_RETRIES,
                 reconnect_attempts: int = 5, reconnect_delay_s: float = 0.2, poll_s: float = RIG_POLL_S,
                 homing: bool = True, travel_deg: tuple[float, float] = (-720.0, 720.0), invert: bool = False,
                 position_tol_deg: float = TURNTABLE_POSITION_TOL_DEG, name: str = "turntable"):
        if axis not in AXES:
            raise InputError(f"turntable axis {axis!r} is not one of {AXES}", fix="set axis in rig.toml")
        self.t, self.name, self.axis = transport, name, axis
        self.t.device = name
        self.feed_deg_min, self.timeout_s, self.move_timeout_s = feed_deg_min, timeout_s, move_timeout_s
        self.home_timeout_s, self.reset_timeout_s, self.retries = home_timeout_s, reset_timeout_s, int(retries)
        self.reconnect_attempts, self.reconnect_delay_s, self.poll_s = reconnect_attempts, reconnect_delay_s, poll_s
        self.homing, self.travel_deg, self.sign = bool(homing), tuple(map(float, travel_deg)), -1.0 if invert else 1.0
        self.position_tol_deg = float(position_tol_deg)
        self.events = EventLog()
        self.target_deg: float | None = None     # last commanded angle (restored by reset_and_recover)
        self.last_status: GrblStatus | None = None
        self._wco: tuple[float, ...] | None = None

    # ----------------------------------------------------------------- lifecycle
    def open(self) -> GrblStatus:
        """Open the port, drop pending output (a boot banner is fine) and read one status report."""
        self.t.open()
        for raw in self.t.drain(quiet_s=2 * self.poll_s):
            self.events.add(DeviceEvent(self.name, "boot-output", None, raw.decode("ascii", "replace")))
        try:
            return self.status()
        except DeviceReset as e:                          # it booted while we connected: no state to lose yet
            self.events.add(DeviceEvent(self.name, "boot", "?", e.detail, "ignored"))
            self.t.drain(quiet_s=2 * self.poll_s)
            return self.status()

    # ----------------------------------------------------------------- low level
    def _handle(self, ln: GrblLine, command: str) -> None:
        """Raise for the lines that end a command abnormally; record feedback."""
        if ln.kind == "banner":
            raise self._err(DeviceReset, f"the controller restarted ({ln.text!r}): position lost", command)
        if ln.kind == "alarm":
            raise self._err(DeviceAlarm, f"ALARM:{ln.code}: {ln.text}", command, code=ln.code)
        if ln.kind == "message":
            self.events.add(DeviceEvent(self.name, "message", command, ln.text))

    def _await(self, command: str, timeout: float, want: str) -> GrblLine:
        deadline = time.monotonic() + timeout
        while True:
            raw = self.t.read_line(max(0.0, deadline - time.monotonic()), command=command)
            try:
                ln = classify_line(raw)
            except ProtocolError as e:
                raise e.at(device=self.name, port=self.t.port, command=command) from None
            self._handle(ln, command)
            if ln.kind == want == "status":
                self.last_status = ln.status
                if ln.status.wco is not None:
                    self._wco = ln.status.wco
                return ln
            if want == "ok" and ln.kind == "ok":
                return ln
            if want == "ok" and ln.kind == "error":
                if ln.code == 9:
                    raise self._err(DeviceAlarm, f"error:9: {ln.text} (the controller is in alarm)", command,
                                    code=9)
                raise self._err(DeviceRejected, f"error:{ln.code}: {ln.text}", command, code=ln.code)

    def _resync(self, command: str) -> None:
        """After a failure: discard pending input, then a ``?`` whose report marks the end of stale replies."""
        self.t.drain(quiet_s=self.poll_s)
        self.t.write(STATUS_QUERY, command="?")
        self._await("?", self.timeout_s, "status")

    def _pending(self, command: str) -> None:
        """Before a command: lines that arrived since the last one are stale replies — or news (a banner,
        an alarm), which is raised."""
        for raw in self.t.drain():
            try:
                ln = classify_line(raw)
            except ProtocolError:
                continue
            self._handle(ln, command)

    def _retrying(self, command: str, once):
        last: DeviceError | None = None
        for attempt in range(self.retries + 1):
            try:
                if attempt:
                    if not self.t.is_open or isinstance(last, DeviceDisconnected) or (
                            isinstance(last, DeviceTimeout) and attempt >= 2):
                        self.t.reconnect(self.reconnect_attempts, self.reconnect_delay_s)
                    self._resync(command)
                else:
                    self._pending(command)
                return once()
            except (DeviceTimeout, ProtocolError, DeviceDisconnected) as e:
                last = e
                self.events.add(DeviceEvent(self.name, type(e).__name__, command, e.detail,
                                            "retry" if attempt < self.retries else "give up"))
                log.info("%s: %s on %r (attempt %d/%d)", self.name, type(e).__name__, command, attempt + 1,
                         self.retries + 1)
        raise type(last)(f"{last.detail} — still failing after {self.retries + 1} attempts",
                         device=self.name, port=self.t.port, command=command) from last

    def command(self, line: str, timeout: float | None = None) -> None:
        """Send one line and wait for its ``ok`` (retried on transient faults: use idempotent lines only)."""
        data = line.strip().encode("ascii") + b"\n"
        tmo = self.timeout_s if timeout is None else timeout

        def once():
            self.t.write(data, command=line)
            self._await(line, tmo, "ok")
        self._retrying(line, once)

    def status(self) -> GrblStatus:
        """One ``?`` status report (retried on transient faults)."""
        def once():
            self.t.write(STATUS_QUERY, command="?")
            return self._await("?", self.timeout_s, "status").status
        return self._retrying("?", once)

    def _angle_of(self, st: GrblStatus) -> float:
        pos = st.work_position(self._wco)
        i = AXES.index(self.axis)
        if i >= len(pos):
            raise self._err(MalformedReply, f"status reports {len(pos)} axes, axis {self.axis} needs {i + 1}",
                            "?", fix="set axis in rig.toml to the stage's axis letter")
        return self.sign * pos[i]

    # ----------------------------------------------------------------- Turntable interface
    def angle(self) -> float:
        """Current angle (degrees) from a fresh status report."""
        return self._angle_of(self.status())

    def home(self, timeout: float | None = None) -> float:
        """Run the homing cycle ``$H`` (blocks until done) and return the angle (0 at the home switch)."""
        if not self.homing:
            raise self._err(DeviceRejected, "homing is disabled for this stage", "$H",
                            fix="set homing = true in rig.toml once the stage has a home switch")
        self._home(self.home_timeout_s if timeout is None else float(timeout))
        return self.angle()

    def _home(self, timeout: float) -> None:
        """``$H``, waiting for its ``ok`` up to ``timeout``; while the line is silent for ``timeout_s``,
        ``?`` reports are requested: two Idle reports in a row mean the cycle ended and its ``ok`` was
        lost (so a lost ``ok`` costs seconds, not the whole homing timeout)."""
        def once():
            self.t.write(b"$H\n", command="$H")
            deadline = time.monotonic() + timeout
            idle = 0
            while True:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise self._err(DeviceTimeout, f"homing not finished after {timeout:.3g} s", "$H",
                                    fix="raise home_timeout_s in rig.toml; check the home switch and its wiring")
                try:
                    raw = self.t.read_line(min(remaining, self.timeout_s), command="$H")
                except DeviceTimeout:
                    self.t.write(STATUS_QUERY, command="?")
                    continue
                try:
                    ln = classify_line(raw)
                except ProtocolError as e:
                    raise e.at(device=self.name, port=self.t.port, command="$H") from None
                self._handle(ln, "$H")
                if ln.kind == "ok":
                    return
                if ln.kind == "error":
                    cls = DeviceAlarm if ln.code == 9 else DeviceRejected
                    raise self._err(cls, f"error:{ln.code}: {ln.text}", "$H", code=ln.code)
                if ln.kind == "status":
                    idle = idle + 1 if ln.status.state == "Idle" else 0
                    if idle >= 2:
                        self.events.add(DeviceEvent(self.name, "DeviceTimeout", "$H", "homing ended (Idle) but "
                                                    "its ok never came", "accepted"))
                        return
        self._retrying("$H", once)

    def unlock(self) -> None:
        """``$X``: leave the alarm state without homing (the position is then only as good as before)."""
        self.command("$X")

    def move_to(self, deg: float) -> None:
        """Start an absolute move to ``deg`` degrees; returns once the controller accepted it (``ok``)."""
        deg = float(deg)
        lo, hi = self.travel_deg
        if not (math.isfinite(deg) and lo <= deg <= hi):
            raise InputError(f"turntable angle {deg} deg is outside the travel [{lo}, {hi}]",
                             where=self.name, fix="fix the scan plan or travel_deg in rig.toml")
        line = format_move(self.axis, self.sign * deg, self.feed_deg_min).decode().strip()
        self.target_deg = deg
        self.command(line)

    def wait_idle(self, timeout: float | None = None) -> float:
        """Poll ``?`` until Idle at the commanded angle; return the angle (degrees).

        Raises :class:`DeviceTimeout` (still moving at the deadline), :class:`DeviceAlarm` (Alarm state),
        :class:`InterlockOpen` (Door state), :class:`PositionError` (Idle elsewhere than commanded, seen
        in reports spanning at least 10 polls), :class:`DeviceReset` (banner).
        """
        tmo = self.move_timeout_s if timeout is None else float(timeout)
        deadline = time.monotonic() + tmo
        off_since: float | None = None
        off_polls = 0
        while True:
            st = self.status()
            ang = self._angle_of(st)
            if st.state == "Alarm":
                raise self._err(DeviceAlarm, f"the controller is in Alarm at {ang:.3f} deg", "?")
            if st.state == "Door":
                raise self._err(InterlockOpen, "the safety door input is open", "?")
            if st.state == "Idle":
                if self.target_deg is None or abs(ang - self.target_deg) <= self.position_tol_deg:
                    return ang
                off_polls += 1
                off_since = off_since or time.monotonic()
                if off_polls >= 10 and time.monotonic() - off_since >= 5 * self.poll_s:
                    raise self._err(PositionError, f"idle at {ang:.3f} deg, commanded {self.target_deg:.3f} deg",
                                    "?")
            else:
                off_since, off_polls = None, 0
            if time.monotonic() > deadline:
                raise self._err(DeviceTimeout, f"not idle after {tmo:.3g} s (state {st.state}, at {ang:.3f} deg, "
                                f"target {self.target_deg})", "?",
                                fix="raise move_timeout_s in rig.toml, or release a feed hold (cycle start)")
            time.sleep(self.poll_s)

    def soft_reset(self) -> list[str]:
        """Send Ctrl-X and wait for the banner; return the lines that followed it (e.g. the unlock hint)."""
        deadline = time.monotonic() + self.reset_timeout_s
        self.t.drain()
        self.t.write(SOFT_RESET, command="Ctrl-X")
        while True:
            try:
                ln = classify_line(self.t.read_line(max(0.0, deadline - time.monotonic()), command="Ctrl-X"))
            except ProtocolError as e:
                self.events.add(DeviceEvent(self.name, type(e).__name__, "Ctrl-X", e.detail, "ignored"))
                continue
            if ln.kind == "banner":
                break
        return [raw.decode("ascii", "replace") for raw in self.t.drain(quiet_s=2 * self.poll_s)]

    def reset_and_recover(self) -> float:
        """Bring the stage back to a known state after a reset, alarm, disconnect or position error.

        Soft reset (reconnecting first if the port is gone), then ``$H`` (or ``$X`` when ``homing`` is
        false: the controller's position is then trusted as is), then the move back to the last commanded
        angle and :meth:`wait_idle`. The whole sequence is tried ``retries + 1`` times (a fault may strike
        during the recovery itself). Returns the angle (degrees). Frames taken since the fault must be
        discarded by the caller. Raises the last error when every attempt failed; never retries
        :class:`InterlockOpen` or :class:`DeviceRejected`.
        """
        last: DeviceError | None = None
        for attempt in range(self.retries + 1):
            try:
                return self._recover_once()
            except (DeviceTimeout, DeviceDisconnected, ProtocolError, DeviceReset, DeviceAlarm, PositionError) as e:
                last = e
                self.events.add(DeviceEvent(self.name, type(e).__name__, e.command, e.detail,
                                            "retry recovery" if attempt < self.retries else "give up"))
        raise type(last)(f"recovery failed {self.retries + 1} times: {last.detail}", device=self.name,
                         port=self.t.port, command=last.command) from last

    def _recover_once(self) -> float:
        target = self.target_deg
        if not self.t.is_open:
            self.t.reconnect(self.reconnect_attempts, self.reconnect_delay_s)
        self.soft_reset()
        self.events.add(DeviceEvent(self.name, "recover", "Ctrl-X", f"reset done; restoring {target}",
                                    "home" if self.homing else "unlock"))
        if self.homing:
            self._home(self.home_timeout_s)
        else:
            self.unlock()
        if target is None:
            return self.angle()
        self.move_to(target)
        return self.wait_idle()
