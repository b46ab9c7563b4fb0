"""A simulated GRBL 1.1h turntable controller (the device side of :mod:`disco_core.rig.grbl`).

Behaviour modelled: one rotary axis (configurable letter) with a finite rate, linear motion profile;
``G0``/``G1`` with ``F``, ``G90``/``G91``, ``G4``; ``?`` status, ``$H`` homing (``ok`` only when the cycle
ends, the switch at machine 0), ``$X`` unlock, ``$I``, ``$G``, ``$$``; soft limits (``ALARM:2``); start-up
in Alarm (homing enabled, position unknown) with ``[MSG:'$H'|'$X' to unlock]``; soft reset ``0x18`` (during a
move: ``ALARM:3``, position no longer trusted); ``error:9`` for G-code while in alarm.

Fault kinds (:class:`~.sim_base.FaultPlan`): ``reset`` = power glitch (banner, position lost, homing
needed); ``alarm`` = hard limit ``ALARM:1`` (reset then homing needed); ``garble`` = a byte of the reply
gets its high bit set (UART noise; GRBL has no checksum, so the corruption is made detectable, never a
plausible wrong digit); ``timeout`` = the reply is swallowed after the command ran; ``disconnect``.

Departures: no acceleration (constant rate), no planner queue (a new move replans from where the stage
is), other axes than the stage's are accepted and ignored.
"""
from __future__ import annotations

import re

from .grbl import AXES
from .sim_base import DeviceSimulator

BANNER = b"Grbl 1.1h ['$' for help]\r\n"
UNLOCK_MSG = b"[MSG:'$H'|'$X' to unlock]\r\n"
_WORD = re.compile(r"([A-Z])([-+]?(?:\d+\.?\d*|\.\d+))")


def _ok() -> list[bytes]:
    return [b"ok\r\n"]


def _error(code: int) -> list[bytes]:
    return [b"error:%d\r\n" % code]


class GrblSimulator(DeviceSimulator):
    """GRBL turntable simulator.

    Parameters (besides :class:`~.sim_base.DeviceSimulator`'s): ``axis`` letter; ``rate_deg_s`` rapid
    rate; ``homing_rate_deg_s``; ``travel_deg`` soft limits; ``homed`` start already homed (Idle) instead of
    in Alarm; ``position_deg`` start position.
    """

    name = "turntable"
    realtime = b"?\x18!~"

    def __init__(self, transport: str = "pty", *, axis: str = "X", rate_deg_s: float = 30.0,
                 homing_rate_deg_s: float = 45.0, travel_deg=(-720.0, 720.0), homed: bool = False,
                 position_deg: float = 0.0, **kw):
        super().__init__(transport, **kw)
        self.axis_index = AXES.index(axis)
        self.axis, self.n_axes = axis, max(3, self.axis_index + 1)
        self.rate, self.homing_rate = float(rate_deg_s), float(homing_rate_deg_s)
        self.travel = tuple(map(float, travel_deg))
        self.pos = float(position_deg)
        self._move: tuple[float, float, float, float] | None = None   # (from, to, t0, t1)
        self.state = "Idle" if homed else "Alarm"
        self.critical = False          # hard-limit alarm: only a reset gets out
        self.homed = bool(homed)
        self.relative = False
        self.feed: float | None = None
        self._home_done: tuple[float, str | None] | None = None       # (wall time, fault on its ok)
        self._held: list[bytes] = []
        self._reports = 0
        self.boots = 1

    # ---------------------------------------------------------------- physics
    def _position(self, now: float | None = None) -> float:
        if self._move is None:
            return self.pos
        a, b, t0, t1 = self._move
        now = self.now() if now is None else now
        if now >= t1:
            return b
        return a + (b - a) * (now - t0) / (t1 - t0)

    def _stop_motion(self) -> None:
        self.pos, self._move = self._position(), None

    def physical_angle_deg(self) -> float:
        """Where the stage really is (machine degrees), for a simulated camera. Thread-safe."""
        with self.lock:
            return self._position()

    def moving(self) -> bool:
        with self.lock:
            return self._move is not None or self.state in ("Run", "Home")

    def tick(self) -> list[bytes]:
        out: list[bytes] = []
        if self._move is not None and self.now() >= self._move[3]:
            self.pos, self._move = self._move[1], None
            if self.state == "Run":
                self.state = "Idle"
        if self._home_done is not None and self.now() >= self._home_done[0]:
            fault = self._home_done[1]
            self._home_done, self.pos, self._move = None, 0.0, None
            self.state, self.homed = "Idle", True
            reply = _ok()
            if fault == "garble":
                reply = self.garble(reply)
            if fault != "timeout":
                out += reply
            held, self._held = self._held, []
            for line in held:
                out += self.handle(line)
        return out

    def _start_move(self, target: float, rate: float) -> None:
        t0 = self.now()                      # one clock read: the move starts where the stage is at t0
        here = self._position(t0)
        dur = self.scaled(abs(target - here) / max(rate, 1e-9))
        self._move = (here, target, t0, t0 + max(dur, 1e-6))
        self.state = "Run"

    # ---------------------------------------------------------------- protocol
    def is_poll(self, req: bytes) -> bool:
        return req == b"?"

    def status_line(self) -> bytes:
        pos = [0.0] * self.n_axes
        pos[self.axis_index] = self._position()
        state = self.state
        self._reports += 1
        txt = f"<{state}|MPos:{','.join(f'{p:.3f}' for p in pos)}|FS:{0 if state == 'Idle' else int(self.rate * 60)},0"
        if self._reports % 10 == 1:
            txt += "|WCO:" + ",".join("0.000" for _ in pos)
        return (txt + ">\r\n").encode("ascii")

    def soft_reset(self) -> list[bytes]:
        out: list[bytes] = []
        moving = self._move is not None or self.state in ("Run", "Home")
        self._stop_motion()
        self._home_done, self._held = None, []
        self.relative, self.feed = False, None
        if moving:
            out.append(b"ALARM:3\r\n" if self.state == "Run" else b"ALARM:6\r\n")
            self.homed = False
        out.append(BANNER)
        self.critical = False
        if moving or self.state == "Alarm" or not self.homed:
            self.state = "Alarm"
            out.append(UNLOCK_MSG)
        else:
            self.state = "Idle"
        return out

    def power_cycle(self) -> list[bytes]:
        self.pos, self._move, self._home_done, self._held = 0.0, None, None, []
        self.state, self.homed, self.critical, self.relative, self.feed = "Alarm", False, False, False, None
        self.boots += 1
        return [BANNER, UNLOCK_MSG]

    def alarm(self, req: bytes) -> tuple[list[bytes], bool]:
        self._stop_motion()
        self._home_done, self._held = None, []
        self.state, self.homed, self.critical = "Alarm", False, True
        return [b"ALARM:1\r\n", b"[MSG:Reset to continue]\r\n"], True

    def garble(self, lines: list[bytes]) -> list[bytes]:
        i = self.rng.randrange(len(lines))
        line = bytearray(lines[i])
        body = len(line.rstrip(b"\r\n"))
        j = self.rng.randrange(max(1, body))
        line[j] |= 0x80
        return lines[:i] + [bytes(line)] + lines[i + 1:]

    def handle(self, req: bytes, fault: str | None = None) -> list[bytes]:
        if req == b"?":
            return [self.status_line()]
        if req == b"\x18":
            return self.soft_reset()
        if req in (b"!", b"~"):
            return []
        if self._home_done is not None:          # lines wait while homing, as in GRBL's serial buffer
            self._held.append(req)
            return []
        text = req.decode("ascii", "replace").upper()
        text = re.sub(r"\(.*?\)|;.*$", "", text).replace(" ", "")
        if not text:
            return _ok()
        if len(text) > 80:
            return _error(11)
        if text.startswith("$"):
            return self._dollar(text, fault)
        if self.state == "Alarm":
            return _error(9)
        return self._gcode(text)

    def _dollar(self, text: str, fault: str | None) -> list[bytes]:
        if text == "$H":
            if self.critical:
                return _error(9)
            now = self.now()
            here = self._position(now)
            self.state = "Home"
            dur = self.scaled(abs(here) / self.homing_rate + 0.5)   # seek + pull-off
            self._move = (here, 0.0, now, now + max(dur, 1e-6))
            self._home_done = (now + dur, fault)
            return []
        if text == "$X":
            if self.critical:
                return _error(9)
            if self.state == "Alarm":
                self.state = "Idle"
                return [b"[MSG:Caution: Unlocked]\r\n"] + _ok()
            return _ok()
        if text == "$I":
            return [b"[VER:1.1h.20190825:]\r\n", b"[OPT:V,15,128]\r\n"] + _ok()
        if text == "$G":
            mode = "G91" if self.relative else "G90"
            return [f"[GC:G0 G54 G17 G21 {mode} G94 M5 M9 T0 F{self.feed or 0:g} S0]\r\n".encode()] + _ok()
        if text == "$$":
            return [b"$22=1\r\n", f"$110={self.rate * 60:.3f}\r\n".encode()] + _ok()
        return _error(3)

    def _gcode(self, text: str) -> list[bytes]:
        words = _WORD.findall(text)
        if "".join(a + b for a, b in words) != text:
            first = re.match(r"(?:[A-Z][-+]?(?:\d+\.?\d*|\.\d+))*", text).end()
            return _error(1 if not text[first].isalpha() else 2)
        motion, dwell, target, seen = None, None, None, set()
        for letter, val in words:
            if letter == "G":
                g = float(val)
                if g in (0.0, 1.0):
                    if motion is not None:
                        return _error(21)
                    motion = int(g)
                elif g == 90.0:
                    self.relative = False
                elif g == 91.0:
                    self.relative = True
                elif g == 4.0:
                    dwell = 0.0
                elif g in (21.0, 94.0, 54.0, 17.0):
                    pass
                else:
                    return _error(20)
            else:
                if letter in seen:
                    return _error(25)
                seen.add(letter)
                if letter == "F":
                    self.feed = float(val)
                elif letter == "P" and dwell is not None:
                    dwell = float(val)
                elif letter == self.axis:
                    target = float(val)
                elif letter not in AXES:
                    return _error(20)
        if motion is None and target is not None:
            motion = 0
        if motion is not None and target is not None:
            if self.relative:
                target += self._position()
            if not self.travel[0] <= target <= self.travel[1]:
                self._stop_motion()
                self.state, self.homed = "Alarm", self.homed
                return [b"ALARM:2\r\n"]
            if motion == 1 and not self.feed:
                return _error(22)
            rate = self.rate if motion == 0 else min(self.rate, self.feed / 60.0)
            self._start_move(target, rate)
        return _ok()
