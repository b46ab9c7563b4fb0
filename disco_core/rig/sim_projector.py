"""A simulated ``disco-galvo/1`` laser projector (the device side of :mod:`disco_core.rig.projector`).

Modelled: the two galvo axes with a settling time after every deflection change (``settle_s +
settle_per_deg_s * step``, scaled by ``time_scale``; the reported position moves linearly to the target
meanwhile, ``moving=1``), three lasers of which at most one is on, the interlock (lasers refuse to switch
on, and go off, while it is open), a latched laser fault, a boot session id that changes on every reset.

Fault kinds (:class:`~.sim_base.FaultPlan`): ``reset`` = power glitch (lasers off, deflection 0, new sid,
unsolicited ``READY``); ``alarm`` = laser fault latched (lasers off, ``LASER .. ON`` refused with ``ERR 21``
until ``RESET``; the request itself is then executed); ``garble`` = one byte flipped, the line truncated,
or the checksum corrupted (all caught by the CRC-8); ``timeout`` = the reply is swallowed after the
command ran; ``disconnect``.
"""
from __future__ import annotations

import re

from ..constants import GALVO_LIMIT_DEG
from .errors import ProtocolError
from .projector import (COLORS, ERR_CHECKSUM, ERR_COLOR, ERR_INTERLOCK, ERR_LASER_FAULT, ERR_LENGTH, ERR_RANGE,
                        ERR_SYNTAX, ERR_UNKNOWN, ERROR_TEXT, MAX_LINE, MODEL, ChecksumError, FrameLengthError,
                        frame, unframe)
from .sim_base import DeviceSimulator

FIRMWARE = "1.0"
_NUM = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)$")


class ProjectorSimulator(DeviceSimulator):
    """Galvo + three lasers simulator.

    Parameters (besides :class:`~.sim_base.DeviceSimulator`'s): ``limit_deg`` per-axis optical limit;
    ``settle_s`` and ``settle_per_deg_s`` the settling model (device seconds); ``serial`` the serial number.
    """

    name = "projector"
    max_line = MAX_LINE + 8

    def __init__(self, transport: str = "pty", *, limit_deg: float = GALVO_LIMIT_DEG, settle_s: float = 0.002,
                 settle_per_deg_s: float = 0.0005, serial: str = "SIM0001", **kw):
        super().__init__(transport, **kw)
        self.limit, self.settle_s, self.settle_per_deg_s, self.serial = float(limit_deg), settle_s, settle_per_deg_s, serial
        self.interlock_open = False
        self.boots = 0
        self._boot()

    def _boot(self) -> None:
        self.x = self.y = 0.0
        self._from = (0.0, 0.0)
        self._t0 = self._t1 = self.now()
        self.laser: str | None = None
        self.fault = False
        self.sid = f"{self.rng.getrandbits(32):08X}"
        self.boots += 1

    # ---------------------------------------------------------------- physics
    # one snapshot reads the clock once: position and moving flag of the same instant (a thread preempted
    # between two reads would otherwise report a half-way position as settled)
    def _moving(self, now: float | None = None) -> bool:
        return (self.now() if now is None else now) < self._t1

    def _position(self, now: float | None = None) -> tuple[float, float]:
        now = self.now() if now is None else now
        if now >= self._t1:
            return self.x, self.y
        a = (now - self._t0) / (self._t1 - self._t0)
        return self._from[0] + a * (self.x - self._from[0]), self._from[1] + a * (self.y - self._from[1])

    def physical_state(self) -> dict:
        """What the hardware really does, for a simulated camera (thread-safe): deflection (deg),
        ``emitting`` (the colour whose beam leaves the projector, or None), ``moving``."""
        with self.lock:
            now = self.now()
            x, y = self._position(now)
            emitting = self.laser if not (self.fault or self.interlock_open) else None
            return {"x_deg": x, "y_deg": y, "emitting": emitting, "moving": self._moving(now), "sid": self.sid}

    def set_interlock(self, open_: bool) -> None:
        """Open or close the safety interlock (opening it switches the lasers off at once)."""
        with self.lock:
            self.interlock_open = bool(open_)
            if open_:
                self.laser = None

    # ---------------------------------------------------------------- protocol
    def is_poll(self, req: bytes) -> bool:
        return req.startswith(b"STATE?")

    def _reply(self, body: str, seq: int | None) -> list[bytes]:
        return [frame(body, seq, eol=b"\r\n")]

    def _err(self, code: int, seq: int | None, extra: str = "") -> list[bytes]:
        return self._reply(f"ERR {code} {ERROR_TEXT[code]}{(': ' + extra) if extra else ''}"[:90], seq)

    def state_body(self) -> str:
        now = self.now()
        x, y = self._position(now)
        temp = 25.0 + (0.8 if self.laser else 0.0)
        return (f"STATE x={x:.6f} y={y:.6f} laser={self.laser or 'off'} moving={int(self._moving(now))} "
                f"temp={temp:.1f} interlock={int(self.interlock_open)} fault={int(self.fault)} sid={self.sid}")

    def power_cycle(self) -> list[bytes]:
        self._boot()
        return self._reply(f"READY {MODEL} fw={FIRMWARE} sid={self.sid}", None)

    def alarm(self, req: bytes) -> tuple[list[bytes], bool]:
        self.fault, self.laser = True, None
        return [], False

    def garble(self, lines: list[bytes]) -> list[bytes]:
        line = bytearray(lines[0].rstrip(b"\r\n"))
        mode = self.rng.randrange(3)
        if mode == 0:                                   # one byte flipped
            j = self.rng.randrange(len(line))
            mask = self.rng.randrange(1, 256)
            while (line[j] ^ mask) in (10, 13):
                mask = self.rng.randrange(1, 256)
            line[j] ^= mask
        elif mode == 1:                                 # truncated
            line = line[: self.rng.randrange(1, len(line))]
        else:                                           # checksum corrupted
            line[-1] = ord("0") if line[-1] != ord("0") else ord("1")
        return [bytes(line) + b"\r\n"] + lines[1:]

    def handle(self, req: bytes, fault: str | None = None) -> list[bytes]:
        if len(req) > MAX_LINE:
            return self._err(ERR_LENGTH, None)
        try:                                  # a line with a #seq tag is a program's: it must carry its CRC
            body, seq = unframe(req, require_checksum=b"#" in req)
        except (ChecksumError, FrameLengthError):
            return self._err(ERR_CHECKSUM, None)
        except ProtocolError:
            return self._err(ERR_SYNTAX, None)
        words = body.split()
        verb, args = words[0].upper(), words[1:]
        if verb == "ID?" and not args:
            return self._reply(f"ID {MODEL} fw={FIRMWARE} sn={self.serial} limit={self.limit:.3f} sid={self.sid}", seq)
        if verb == "STATE?" and not args:
            return self._reply(self.state_body(), seq)
        if verb == "OFF" and not args:
            self.laser = None
            return self._reply("OK", seq)
        if verb == "RESET" and not args:
            ok = self._reply("OK", seq)
            return ok + self.power_cycle()
        if verb == "DEFL":
            if len(args) != 2 or not all(_NUM.match(a) for a in args):
                return self._err(ERR_SYNTAX, seq, "DEFL <x_deg> <y_deg>")
            x, y = float(args[0]), float(args[1])
            if abs(x) > self.limit or abs(y) > self.limit:
                return self._err(ERR_RANGE, seq, f"limit {self.limit:g}")
            now = self.now()
            px, py = self._position(now)
            self._from, self._t0 = (px, py), now
            step = max(abs(x - px), abs(y - py))
            self._t1 = self._t0 + (self.scaled(self.settle_s + self.settle_per_deg_s * step) if step > 0 else 0.0)
            self.x, self.y = x, y
            return self._reply("OK", seq)
        if verb == "LASER":
            if len(args) != 2 or args[1].upper() not in ("ON", "OFF"):
                return self._err(ERR_SYNTAX, seq, "LASER <r|g|b> <ON|OFF>")
            color, on = args[0].lower(), args[1].upper() == "ON"
            if color not in COLORS:
                return self._err(ERR_COLOR, seq, color)
            if not on:
                if self.laser == color:
                    self.laser = None
                return self._reply("OK", seq)
            if self.interlock_open:
                return self._err(ERR_INTERLOCK, seq)
            if self.fault:
                return self._err(ERR_LASER_FAULT, seq, "RESET to clear")
            self.laser = color
            return self._reply("OK", seq)
        return self._err(ERR_UNKNOWN, seq, verb[:20])

