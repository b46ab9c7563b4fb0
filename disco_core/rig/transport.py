"""Line transport over pyserial for the rig's devices (paper §4: turntable and laser projector).

pymeasure's manner (STYLE.md): one transport with ``write`` / ``read_line`` / ``query`` that ALWAYS take
a timeout, opened from a port name or any :func:`serial.serial_for_url` URL (``socket://host:port``,
``loop://``, ``rfc2217://host:port``, a pty path), or wrapping an injected :class:`serial.SerialBase`, so
tests run the real pyserial stack against the simulators without hardware.

Every pyserial or OS failure becomes a :class:`~.errors.DeviceError` subclass naming the device, the port
and the command: ``SerialTimeoutException`` on write -> :class:`DeviceTimeout`; any other
``SerialException`` / ``OSError`` -> :class:`DeviceDisconnected`; a line longer than ``max_line`` without
an end-of-line -> :class:`FrameLengthError`.

The transport knows nothing of the protocols; it does not retry (the drivers do, because only they know
which commands are idempotent). Lines are bytes without their ``\\r\\n``.
"""
from __future__ import annotations

import logging
import time

import serial

try:                                   # POSIX: tcdrain / tcflush on a vanished pty raise termios.error
    import termios
    _TERMIOS_ERRORS: tuple = (termios.error,)
except ImportError:                    # Windows
    _TERMIOS_ERRORS = ()
#: what a failing port raises, besides serial.SerialTimeoutException
_IO_ERRORS = (serial.SerialException, OSError) + _TERMIOS_ERRORS

from ..constants import RIG_MAX_LINE_BYTES, RIG_READ_POLL_S
from .errors import DeviceDisconnected, DeviceTimeout, FrameLengthError

log = logging.getLogger("disco.rig")


class SerialTransport:
    """A line-oriented serial link to one device.

    Parameters
    ----------
    port : str, optional
        A device path (``/dev/ttyUSB0``, ``/dev/serial/by-id/...``, a pty or a symlink to one) or a pyserial
        URL (``socket://127.0.0.1:5000``, ``loop://``, ``rfc2217://host:port``). Exactly one of ``port`` /
        ``serial_port`` is given.
    serial_port : serial.SerialBase, optional
        An already constructed (open or closed) pyserial port; :meth:`reconnect` closes and reopens it.
    device : str
        Human name used in error messages ("turntable", "projector").
    baudrate : int
        Ignored by ``socket://`` and ptys.
    write_timeout_s : float
        A write blocked longer than this raises :class:`DeviceTimeout`.
    max_line : int
        A line longer than this many bytes without an end-of-line raises :class:`FrameLengthError`.
    """

    def __init__(self, port: str | None = None, *, serial_port: serial.SerialBase | None = None,
                 device: str = "device", baudrate: int = 115200, write_timeout_s: float = 1.0,
                 max_line: int = RIG_MAX_LINE_BYTES):
        if (port is None) == (serial_port is None):
            raise ValueError("SerialTransport needs exactly one of port= or serial_port=")
        self.device = device
        self.port = port if port is not None else str(getattr(serial_port, "port", None) or "injected port")
        self.baudrate, self.write_timeout_s, self.max_line = int(baudrate), float(write_timeout_s), int(max_line)
        self._injected = serial_port
        self._ser: serial.SerialBase | None = serial_port if serial_port is not None and serial_port.is_open else None
        self._buf = bytearray()

    # ------------------------------------------------------------------ lifecycle
    @property
    def is_open(self) -> bool:
        return self._ser is not None and bool(self._ser.is_open)

    def open(self) -> None:
        """Open the port (no-op when open). Raises :class:`DeviceDisconnected` if it cannot be opened."""
        if self.is_open:
            return
        self._buf.clear()
        try:
            if self._injected is not None:
                self._injected.timeout = RIG_READ_POLL_S
                self._injected.write_timeout = self.write_timeout_s
                self._injected.open()
                self._ser = self._injected
            else:
                self._ser = serial.serial_for_url(self.port, baudrate=self.baudrate, timeout=RIG_READ_POLL_S,
                                                  write_timeout=self.write_timeout_s)
            self._ser.reset_input_buffer()
        except _IO_ERRORS + (ValueError,) as e:
            self._ser = None
            raise DeviceDisconnected(f"cannot open the port: {e}", device=self.device, port=self.port) from e

    def close(self) -> None:
        """Close the port; never raises (a port that is already gone is closed)."""
        ser, self._ser = self._ser, None
        self._buf.clear()
        if ser is None:
            return
        try:
            ser.close()
        except _IO_ERRORS as e:
            log.warning("%s on %s: closing the port failed (%s); it is dropped", self.device, self.port, e)

    def reconnect(self, attempts: int = 5, delay_s: float = 0.2) -> None:
        """Close and reopen the port, trying ``attempts`` times ``delay_s`` apart.

        A USB adapter re-enumerating or a simulator re-creating its pty takes a moment: the last
        :class:`DeviceDisconnected` is raised only when every attempt failed.
        """
        self.close()
        last: DeviceDisconnected | None = None
        for i in range(max(1, int(attempts))):
            if i:
                time.sleep(delay_s)
            try:
                self.open()
                log.info("%s on %s: reconnected (attempt %d)", self.device, self.port, i + 1)
                return
            except DeviceDisconnected as e:
                last = e
        raise DeviceDisconnected(f"could not reconnect after {attempts} attempts ({last.detail})",
                                 device=self.device, port=self.port) from last

    def __enter__(self) -> "SerialTransport":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ I/O
    def _port(self, command: str | None) -> serial.SerialBase:
        if not self.is_open:
            raise DeviceDisconnected("the port is not open", device=self.device, port=self.port, command=command,
                                     fix="call open() or reconnect() first")
        return self._ser

    def write(self, data: bytes, *, command: str | None = None) -> None:
        """Send ``data`` (bytes, sent as given: add the end-of-line yourself)."""
        ser = self._port(command)
        try:
            ser.write(bytes(data))     # no flush(): tcdrain adds latency, and io's closed flag breaks a reopened loop://
        except serial.SerialTimeoutException as e:
            raise DeviceTimeout(f"write blocked for more than {self.write_timeout_s} s", device=self.device,
                                port=self.port, command=command) from e
        except _IO_ERRORS as e:
            self.close()
            raise DeviceDisconnected(f"write failed: {e}", device=self.device, port=self.port,
                                     command=command) from e

    def read_line(self, timeout: float, *, command: str | None = None) -> bytes:
        """The next line (bytes, without ``\\r``/``\\n``), waiting at most ``timeout`` seconds.

        Empty lines are skipped. Raises :class:`DeviceTimeout` when no complete line arrived in time
        (a partial line stays buffered for the next call), :class:`DeviceDisconnected` when the port
        fails, :class:`FrameLengthError` when a line exceeds ``max_line`` bytes (the garbage is dropped).
        """
        ser = self._port(command)
        deadline = time.monotonic() + max(0.0, float(timeout))
        while True:
            line = self._pop_line()
            if line is not None:
                if line:
                    return line
                continue
            if len(self._buf) > self.max_line:
                n = len(self._buf)
                self._buf.clear()
                raise FrameLengthError(f"{n} bytes without an end of line (limit {self.max_line})",
                                       device=self.device, port=self.port, command=command)
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise DeviceTimeout(f"no reply within {timeout:.3g} s"
                                    + (f" (partial: {bytes(self._buf[:40])!r})" if self._buf else ""),
                                    device=self.device, port=self.port, command=command)
            try:
                chunk = ser.read(max(1, ser.in_waiting))
            except _IO_ERRORS as e:
                self.close()
                raise DeviceDisconnected(f"read failed: {e}", device=self.device, port=self.port,
                                         command=command) from e
            self._buf.extend(chunk)

    def _pop_line(self) -> bytes | None:
        i = self._buf.find(b"\n")
        if i < 0:
            return None
        line = bytes(self._buf[:i]).strip(b"\r")
        del self._buf[:i + 1]
        return line

    def query(self, line: bytes | str, timeout: float, *, command: str | None = None) -> bytes:
        """Send one line (``\\n`` appended if missing) and return the next line received within ``timeout``."""
        data = line.encode("ascii") if isinstance(line, str) else bytes(line)
        if not data.endswith(b"\n"):
            data += b"\n"
        name = command if command is not None else data.strip().decode("ascii", "replace")
        self.write(data, command=name)
        return self.read_line(timeout, command=name)

    def drain(self, quiet_s: float = 0.0, max_s: float = 1.0) -> list[bytes]:
        """Discard pending input: return the complete lines received until ``quiet_s`` passes with no
        new byte (or ``max_s`` in total). A trailing partial line is dropped too."""
        ser = self._port("drain")
        lines: list[bytes] = []
        end = time.monotonic() + max_s
        quiet_end = time.monotonic() + quiet_s
        while True:
            try:
                n = ser.in_waiting
                if n:
                    self._buf.extend(ser.read(n))
                    quiet_end = time.monotonic() + quiet_s
                elif time.monotonic() >= min(quiet_end, end):
                    break
                else:
                    time.sleep(min(RIG_READ_POLL_S, max(0.0, quiet_end - time.monotonic())))
            except _IO_ERRORS as e:
                self.close()
                raise DeviceDisconnected(f"read failed while draining: {e}", device=self.device,
                                         port=self.port) from e
            if time.monotonic() >= end:
                break
        while (line := self._pop_line()) is not None:
            if line:
                lines.append(line)
        self._buf.clear()
        return lines


class SerialDriver:
    """What the device drivers on a :class:`SerialTransport` share (``t``: the transport, ``name``: the
    device): :meth:`close`, use as a context manager (``with`` opens with the driver's own ``open``), and
    errors naming the device, the port and the command."""

    t: SerialTransport
    name: str

    def open(self):
        raise NotImplementedError

    def close(self) -> None:
        self.t.close()

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _err(self, cls, what: str, command: str | None, fix: str | None = None, code: int | None = None):
        return cls(what, device=self.name, port=self.t.port, command=command, fix=fix, code=code)
