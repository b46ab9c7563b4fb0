"""Machinery of the device simulators: the link (pty or loopback TCP), the device thread, fault plans.

A simulator is the device side of a real pyserial connection, so the drivers are tested through the
whole stack (termios on a pty, sockets) without hardware:

- ``pty``: :func:`os.openpty`; the slave is put in raw mode and published through a stable symlink
  (``<dir>/<name>``, like ``/dev/serial/by-id/...``); the client opens the symlink. A *disconnect*
  removes the symlink and closes the master (the client's reads fail with EIO) and, ``down_s`` later,
  creates a new pty and links it again — what a USB adapter does when it re-enumerates. (The symlink must
  go: the kernel hands a freed pty number to the next pty opened anywhere, so a stale link would lead the
  client into another device.)
- ``tcp``: a listener on ``127.0.0.1`` (``socket://127.0.0.1:PORT``); a *disconnect* closes the
  connection and the listener, and listens again on the same port ``down_s`` later.

Faults are scheduled by a :class:`FaultPlan`: at given request numbers, or at random with probability
``p`` from a seeded generator. Request numbering counts every line and real-time command the device
answers, except status polls unless ``count_polls=True`` (their number depends on timing, so a plan that
skips them places its faults on the same requests in every run).

Time: the simulated physics (moves, homing, galvo settling) runs on a :class:`DeviceClock`, which is wall
time (:func:`time.monotonic`) unless a test *holds* it: then the device stands still where it is (a move
stays half done, a galvo stays unsettled) until the test advances or releases the clock, so "the device is
still moving" can be asserted without racing a busy machine. Link downtime (``down_s``) is always wall time.
"""
from __future__ import annotations

import errno
import os
import random
import select
import socket
import threading
import time
import tty
from contextlib import contextmanager
from pathlib import Path

FAULT_KINDS = ("disconnect", "timeout", "garble", "reset", "alarm")


class FaultPlan:
    """When to inject which fault.

    Parameters
    ----------
    at : {int: str}
        Request number (1-based, in the plan's counting) -> fault kind, one of :data:`FAULT_KINDS`.
    p : float
        Probability of a random fault on every counted request (in addition to ``at``).
    kinds : sequence of str
        Kinds the random faults are drawn from (uniformly).
    seed : int
        Seed of the random draws (two draws per counted request, whatever the outcome).
    count_polls : bool
        Whether status polls (``?``, ``STATE?``) are counted and can be hit.
    max_faults : int, optional
        Stop injecting random faults after this many faults in total.
    """

    def __init__(self, at: dict[int, str] | None = None, p: float = 0.0, kinds=FAULT_KINDS, seed: int = 0,
                 count_polls: bool = False, max_faults: int | None = None):
        self.at = {int(k): str(v) for k, v in (at or {}).items()}
        self.kinds = tuple(kinds)
        for k in list(self.at.values()) + list(self.kinds):
            if k not in FAULT_KINDS:
                raise ValueError(f"unknown fault kind {k!r}: expected one of {FAULT_KINDS}")
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"fault probability {p} is not in [0, 1]")
        self.p, self.count_polls, self.max_faults = float(p), bool(count_polls), max_faults
        self.rng = random.Random(seed)
        self.count = 0
        self.injected: list[tuple[int, str, str]] = []   # (request number, kind, request text)
        self._lock = threading.Lock()

    def draw(self, request: str, is_poll: bool) -> str | None:
        """The fault to inject on this request, or None. Called by the simulator thread."""
        if is_poll and not self.count_polls:
            return None
        with self._lock:
            self.count += 1
            kind = self.at.get(self.count)
            if self.p > 0 and self.kinds:
                u, c = self.rng.random(), self.rng.randrange(len(self.kinds))
                if kind is None and u < self.p and (self.max_faults is None or len(self.injected) < self.max_faults):
                    kind = self.kinds[c]
            if kind is not None:
                self.injected.append((self.count, kind, request))
            return kind

    def summary(self) -> dict[str, int]:
        """Injected faults counted by kind."""
        with self._lock:
            out: dict[str, int] = {}
            for _, k, _ in self.injected:
                out[k] = out.get(k, 0) + 1
            return out


# ------------------------------------------------------------------------------------------- clock

class DeviceClock:
    """Device time (s) of the simulators: :func:`time.monotonic` while it runs; frozen while held.

    ``hold()`` stops device time (every simulated motion stands still), ``advance(s)`` steps it forward,
    ``release()`` lets it run again from where it stood (device time never jumps back). Thread-safe: the
    simulator thread reads it, the test thread holds and steps it. ``held()`` is the context-manager form.
    """

    def __init__(self):
        self._lock = threading.Lock()
        self._offset = 0.0                  # running: device time = monotonic() - offset
        self._frozen: float | None = None   # held: device time

    def __call__(self) -> float:
        with self._lock:
            return self._frozen if self._frozen is not None else time.monotonic() - self._offset

    @property
    def is_held(self) -> bool:
        return self._frozen is not None

    def hold(self) -> None:
        with self._lock:
            if self._frozen is None:
                self._frozen = time.monotonic() - self._offset

    def release(self) -> None:
        with self._lock:
            if self._frozen is not None:
                self._offset = time.monotonic() - self._frozen
                self._frozen = None

    def advance(self, seconds: float) -> None:
        """Step device time forward by ``seconds`` (clock seconds: a device duration ``d`` lasts
        ``sim.scaled(d)`` of them)."""
        if not seconds >= 0.0:
            raise ValueError(f"a device clock only runs forward: advance({seconds!r})")
        with self._lock:
            if self._frozen is not None:
                self._frozen += float(seconds)
            else:
                self._offset -= float(seconds)

    @contextmanager
    def held(self):
        """``with clock.held(): ...`` — device time stands still inside (and runs on after)."""
        self.hold()
        try:
            yield self
        finally:
            self.release()


# ------------------------------------------------------------------------------------------- links

class PtyLink:
    """Device end of a pty, published as the symlink ``path`` (which survives reconnects)."""

    kind = "pty"

    def __init__(self, path: Path):
        self.path = Path(path)
        self.master: int | None = None
        self._slave: int | None = None
        self.restore()

    @property
    def url(self) -> str:
        return str(self.path)

    def restore(self) -> None:
        m, s = os.openpty()
        tty.setraw(s)            # no echo, no line discipline, before the client opens it
        os.set_blocking(m, False)
        self.master, self._slave = m, s   # keeping a slave fd open: the master never sees EIO between clients
        tmp = self.path.with_name(self.path.name + ".new")
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
        os.symlink(os.ttyname(s), tmp)
        os.replace(tmp, self.path)

    def poll_read(self, timeout: float) -> bytes:
        if self.master is None:
            time.sleep(timeout)
            return b""
        r, _, _ = select.select([self.master], [], [], timeout)
        if not r:
            return b""
        try:
            return os.read(self.master, 4096)
        except BlockingIOError:
            return b""
        except OSError as e:
            if e.errno == errno.EIO:
                return b""
            raise

    def write(self, data: bytes) -> None:
        if self.master is None or not data:
            return
        end = time.monotonic() + 1.0
        while data and time.monotonic() < end:
            try:
                n = os.write(self.master, data)
                data = data[n:]
            except BlockingIOError:
                select.select([], [self.master], [], 0.01)

    def drop(self) -> None:
        if self.path.is_symlink():      # first: the freed pty number is reused by the next pty opened anywhere
            self.path.unlink()
        for fd in (self.master, self._slave):
            if fd is not None:
                os.close(fd)
        self.master = self._slave = None

    def close(self) -> None:
        self.drop()


class TcpLink:
    """Device end of a loopback TCP connection (``socket://127.0.0.1:PORT``), one client at a time."""

    kind = "tcp"

    def __init__(self, port: int = 0):
        self.port = int(port)
        self._lsock: socket.socket | None = None
        self._conn: socket.socket | None = None
        self.restore()

    @property
    def url(self) -> str:
        return f"socket://127.0.0.1:{self.port}"

    def restore(self) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", self.port))
        s.listen(1)
        s.setblocking(False)
        self.port = s.getsockname()[1]
        self._lsock = s

    def poll_read(self, timeout: float) -> bytes:
        if self._conn is None:
            if self._lsock is None:
                time.sleep(timeout)
                return b""
            r, _, _ = select.select([self._lsock], [], [], timeout)
            if r:
                try:
                    self._conn, _ = self._lsock.accept()
                except BlockingIOError:          # the client gave up between select and accept
                    return b""
                self._conn.setblocking(False)
            return b""
        r, _, _ = select.select([self._conn], [], [], timeout)
        if not r:
            return b""
        try:
            data = self._conn.recv(4096)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            data = b""
        if not data:                       # the client went away: wait for the next one
            self._conn.close()
            self._conn = None
        return data

    def write(self, data: bytes) -> None:
        if self._conn is None or not data:
            return
        try:
            self._conn.setblocking(True)
            self._conn.settimeout(1.0)
            self._conn.sendall(data)
        except OSError:
            self._conn.close()
            self._conn = None
            return
        self._conn.setblocking(False)

    def drop(self) -> None:
        for s in (self._conn, self._lsock):
            if s is not None:
                s.close()
        self._conn = self._lsock = None

    def close(self) -> None:
        self.drop()


# ---------------------------------------------------------------------------------------- device thread

class DeviceSimulator:
    """Base of the simulators: a thread that reads requests from the link, applies the fault plan and
    answers. Subclasses implement :meth:`handle`, :meth:`power_cycle`, :meth:`alarm`, :meth:`tick`,
    :meth:`garble` and say which bytes are real-time commands and which requests are polls.

    ``time_scale`` multiplies every simulated duration (moves, homing, galvo settling): 0.01 runs the
    device 100 times faster than real hardware. ``down_s`` is the time a dropped link stays down (wall s).
    ``clock`` is the :class:`DeviceClock` the physics runs on (a new one by default; tests hold it).
    All device state is guarded by ``self.lock`` so a simulated camera can read it from another thread.
    """

    name = "device"
    realtime = b""
    max_line = 128

    def __init__(self, transport: str = "pty", *, directory: str | Path | None = None,
                 plan: FaultPlan | None = None, seed: int = 0, time_scale: float = 1.0, down_s: float = 0.1,
                 port: int = 0, clock: DeviceClock | None = None):
        if transport not in ("pty", "tcp"):
            raise ValueError(f"transport {transport!r}: expected 'pty' or 'tcp'")
        if transport == "pty" and directory is None:
            raise ValueError("a pty simulator needs directory= for its symlink")
        self.transport, self.directory, self.port_request = transport, directory, port
        self.plan = plan or FaultPlan()
        self.rng = random.Random(seed + 7919)
        self.time_scale, self.down_s = float(time_scale), float(down_s)
        self.clock = clock if clock is not None else DeviceClock()
        self.lock = threading.RLock()
        self.link: PtyLink | TcpLink | None = None
        self.requests = 0
        self._buf = bytearray()
        self._down_until: float | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None

    # ---------------------------------------------------------------- lifecycle
    @property
    def url(self) -> str:
        """What to give :class:`~disco_core.rig.transport.SerialTransport` as ``port``."""
        return self.link.url

    def start(self) -> "DeviceSimulator":
        if self.transport == "pty":
            self.link = PtyLink(Path(self.directory) / self.name)
        else:
            self.link = TcpLink(self.port_request)
        self._thread = threading.Thread(target=self._run, name=f"sim-{self.name}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self.link is not None:
            self.link.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def now(self) -> float:
        """Device time (s): the clock the simulated physics runs on (see :class:`DeviceClock`)."""
        return self.clock()

    def scaled(self, seconds: float) -> float:
        """A device duration (s) in wall seconds."""
        return seconds * self.time_scale

    # ---------------------------------------------------------------- the loop
    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                if self._down_until is not None:
                    if time.monotonic() < self._down_until:
                        time.sleep(0.005)
                        continue
                    self._down_until = None
                    self.link.restore()
                data = self.link.poll_read(0.003)
                with self.lock:
                    self.send(self.tick())
                if data:
                    self._feed(data)
        except BaseException as e:   # kept for the test that started the thread to see
            self.error = e
            raise

    def _feed(self, data: bytes) -> None:
        for b in data:
            ch = bytes([b])
            if ch in self.realtime:
                self._request(ch)
            elif ch == b"\n":
                line, self._buf = bytes(self._buf).strip(b"\r"), bytearray()
                self._request(line)
            elif len(self._buf) <= self.max_line:
                self._buf.append(b)
            if self._down_until is not None:     # dropped mid-chunk: the rest is lost
                self._buf.clear()
                return

    def _request(self, req: bytes) -> None:
        self.requests += 1
        kind = self.plan.draw(req.decode("ascii", "replace"), self.is_poll(req))
        if kind == "disconnect":
            self.link.drop()
            self._buf.clear()
            self._down_until = time.monotonic() + self.down_s
            return
        with self.lock:
            if kind == "reset":
                self.send(self.power_cycle())
                return
            if kind == "alarm":
                out, handled = self.alarm(req)
                self.send(out)
                if handled:
                    return
            out = self.handle(req, fault=kind)
        if kind == "timeout":
            return
        if kind == "garble" and out:
            out = self.garble(out)
        self.send(out)

    def send(self, lines: list[bytes] | None) -> None:
        if lines:
            self.link.write(b"".join(lines))

    # ---------------------------------------------------------------- device behaviour (subclasses)
    def is_poll(self, req: bytes) -> bool:
        return False

    def handle(self, req: bytes, fault: str | None = None) -> list[bytes]:
        """Execute one request; return the reply lines (with their end of line)."""
        raise NotImplementedError

    def tick(self) -> list[bytes]:
        """Advance the device (moves, settling); return unsolicited output due now."""
        return []

    def power_cycle(self) -> list[bytes]:
        """The controller restarts (state lost); return its boot output."""
        raise NotImplementedError

    def alarm(self, req: bytes) -> tuple[list[bytes], bool]:
        """Trip the device's alarm at this request; return (output, whether the request is consumed)."""
        raise NotImplementedError

    def garble(self, lines: list[bytes]) -> list[bytes]:
        """Corrupt a reply so that the driver can tell (the protocol's error detection)."""
        raise NotImplementedError
