"""The rig facade: device interfaces for the acquisition runner, ``rig.toml`` and :func:`open_rig` (paper §4).

The acquisition order of the paper's Figure 3 — for each camera position, for each turntable angle, one
fully lit image, then for each laser colour, for each laser position, one frame — needs from the
devices exactly what :class:`Turntable` and :class:`LaserProjector` promise. A runner written against
these two interfaces works with the serial drivers (:class:`~.grbl.GrblTurntable`,
:class:`~.projector.GalvoProjector`), with the simulators behind them, or with any other implementation
registered by :func:`register_driver`.

Per frame, the runner is expected to do (frames taken while the galvo moves are discarded, §4)::

    projector.set_deflection(tx, ty)      # radians
    projector.wait_settled()              # moving = 0 at the commanded deflection
    frame = camera.grab()
    projector.verify()                    # raises -> discard the frame (reset, fault, moved, laser off)

and per view: ``turntable.move_to(deg); turntable.wait_idle()``; per colour: ``projector.laser(c, True)``
then the warm-up wait. On :class:`~.errors.DeviceReset` / :class:`~.errors.DeviceAlarm` /
:class:`~.errors.PositionError` it calls ``reset_and_recover()`` on that device and retakes the frames
since the last verified one; on any error it ends with :meth:`Rig.safe_stop` (lasers off).
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Callable, Protocol, runtime_checkable

from ..constants import RIG_POLL_S, RIG_REPLY_TIMEOUT_S, RIG_RETRIES, TURNTABLE_POSITION_TOL_DEG
from ..errors import InputError, SchemaError
from ..tomlio import read_toml, toml_value
from .errors import DeviceError, DeviceTimeout
from .errors import ProtocolError
from .events import DeviceEvent
from .grbl import STATUS_QUERY, GrblTurntable, classify_line
from .projector import MODEL, GalvoProjector, ProjectorState, decode_reply, frame
from .transport import SerialTransport

log = logging.getLogger("disco.rig")

RIG_FORMAT = "disco-rig"
RIG_SCHEMA_VERSION = 1


# ------------------------------------------------------------------------------------------- interfaces

@runtime_checkable
class Turntable(Protocol):
    """A rotary stage. Angles in degrees, counter-clockwise about +Z seen from above (``View.turntable_deg``)."""

    name: str
    #: last commanded angle (degrees) or None; restored by :meth:`reset_and_recover`
    target_deg: float | None

    def open(self) -> object:
        """Connect. The stage may be un-homed afterwards: call :meth:`home` before the first move."""

    def close(self) -> None:
        """Disconnect (never raises)."""

    def home(self, timeout: float | None = None) -> float:
        """Run the homing cycle (blocks up to ``timeout`` s); return the angle, 0 at the home switch."""

    def move_to(self, deg: float) -> None:
        """Start an absolute move; returns when the controller accepted it, NOT when it arrived.
        :class:`~disco_core.errors.InputError` if ``deg`` is outside the configured travel."""

    def wait_idle(self, timeout: float | None = None) -> float:
        """Block until the stage stands still at the commanded angle; return the angle (degrees).
        Raises DeviceTimeout / DeviceAlarm / PositionError / DeviceReset / InterlockOpen."""

    def angle(self) -> float:
        """The current angle (degrees), from the controller."""

    def reset_and_recover(self) -> float:
        """Reset the controller, re-home, and return to :attr:`target_deg`; return the angle.
        Frames taken since the fault must be retaken."""


@runtime_checkable
class LaserProjector(Protocol):
    """A 2D galvo scanner with three lasers (r, g, b), at most one on. Deflections are optical angles in
    radians, as :class:`disco_core.geometry.frames.Projector` and ``laser_grid.npy``."""

    name: str
    #: per-axis deflection limit (degrees) in force
    limit_deg: float

    def open(self) -> ProjectorState:
        """Connect, identify the device, return its state."""

    def close(self) -> None:
        """Disconnect (never raises). Call :meth:`all_off` first."""

    def set_deflection(self, theta_x: float, theta_y: float) -> None:
        """Command a deflection (radians); returns on acceptance, the galvo then moves.
        :class:`~disco_core.errors.InputError` beyond ``limit_deg``."""

    def wait_settled(self, timeout: float | None = None) -> ProjectorState:
        """Block until the galvo stands still at the commanded deflection; return the state."""

    def laser(self, color: str, on: bool) -> None:
        """Switch laser ``color`` ("r", "g", "b") on (the others go off) or off.
        InterlockOpen when the interlock is open, DeviceAlarm on a laser fault."""

    def all_off(self) -> None:
        """Safe stop: every laser off. Raises only if the device cannot be reached."""

    def state(self, check: bool = True) -> ProjectorState:
        """The reported state; ``check`` raises DeviceReset (restarted) and DeviceAlarm (fault)."""

    def verify(self) -> ProjectorState:
        """The state, which must equal what was commanded (settled, same deflection, same laser);
        PositionError otherwise. Call after each frame: if it raises, discard the frame."""

    def reset_and_recover(self) -> ProjectorState:
        """Reset the device and restore the commanded deflection and laser; return the verified state."""


# ------------------------------------------------------------------------------------------- rig.toml

@dataclass
class TurntableConfig:
    """``[turntable]`` of rig.toml (see docs/rig.md)."""

    port: str
    driver: str = "grbl"
    baudrate: int = 115200
    axis: str = "X"
    feed_deg_min: float = 0.0           # 0: rapid moves (G0)
    invert: bool = False
    homing: bool = True
    travel_deg: tuple[float, float] = (-720.0, 720.0)
    timeout_s: float = RIG_REPLY_TIMEOUT_S
    move_timeout_s: float = 120.0
    home_timeout_s: float = 180.0
    reset_timeout_s: float = 5.0
    retries: int = RIG_RETRIES
    reconnect_attempts: int = 5
    reconnect_delay_s: float = 0.5
    poll_s: float = RIG_POLL_S
    position_tol_deg: float = TURNTABLE_POSITION_TOL_DEG


@dataclass
class ProjectorConfig:
    """``[projector]`` of rig.toml (see docs/rig.md)."""

    port: str
    driver: str = "disco-galvo"
    baudrate: int = 115200
    timeout_s: float = 0.5
    settle_timeout_s: float = 1.0
    reset_timeout_s: float = 3.0
    retries: int = RIG_RETRIES
    reconnect_attempts: int = 5
    reconnect_delay_s: float = 0.5
    poll_s: float = 0.005
    limit_deg: float | None = None      # None: the device's own limit (ID?)


@dataclass
class RigConfig:
    """A parsed rig.toml. ``extra`` keeps the other top-level tables (``[camera]``, ``[acquisition]``...)
    for the modules that own them."""

    turntable: TurntableConfig
    projector: ProjectorConfig
    name: str = "rig"
    extra: dict = field(default_factory=dict)
    source: Path | None = None

    def to_toml(self) -> str:
        """The config as rig.toml text (``extra`` tables of plain values included)."""
        lines = [f'format = "{RIG_FORMAT}"', f"schema_version = {RIG_SCHEMA_VERSION}", f"name = {_toml(self.name)}"]
        for section, cfg in (("turntable", self.turntable), ("projector", self.projector)):
            lines += ["", f"[{section}]"]
            lines += [f"{k} = {_toml(v)}" for k, v in asdict(cfg).items() if v is not None]
        for section, table in self.extra.items():
            if isinstance(table, dict):
                lines += ["", f"[{section}]"] + [f"{k} = {_toml(v)}" for k, v in table.items()]
        return "\n".join(lines) + "\n"


def _toml(v) -> str:
    return toml_value(v, "rig.toml")


def _section(cls, table, where: str, base: Path | None):
    if not isinstance(table, dict):
        raise SchemaError(f"[{cls.__name__[:-6].lower()}] is missing or not a table", where,
                          "see docs/rig.md for a complete rig.toml")
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(table) - set(known))
    if unknown:
        raise SchemaError(f"unknown keys {unknown} in [{cls.__name__[:-6].lower()}]", where,
                          f"known keys: {sorted(known)}")
    if "port" not in table or not isinstance(table["port"], str) or not table["port"]:
        raise SchemaError(f"[{cls.__name__[:-6].lower()}] needs port = \"/dev/...\" or a pyserial URL", where)
    kw = {}
    for k, v in table.items():
        default = known[k].default
        if k == "travel_deg":
            if not (isinstance(v, list) and len(v) == 2 and all(isinstance(a, (int, float)) for a in v) and v[0] < v[1]):
                raise SchemaError(f"travel_deg = {v!r} must be [min, max] degrees with min < max", where)
            v = (float(v[0]), float(v[1]))
        elif isinstance(default, bool):
            if not isinstance(v, bool):
                raise SchemaError(f"{k} = {v!r} must be true or false", where)
        elif isinstance(default, (int, float)) or k == "limit_deg":
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise SchemaError(f"{k} = {v!r} must be a non-negative number", where)
            v = int(v) if isinstance(default, int) and not isinstance(default, float) else float(v)
        elif not isinstance(v, str):
            raise SchemaError(f"{k} = {v!r} must be a string", where)
        kw[k] = v
    port = kw["port"]
    if "://" not in port and base is not None and not Path(port).is_absolute():
        kw["port"] = str(base / port)              # a relative device path: relative to rig.toml
    return cls(**kw)


def rig_config_from_dict(d: dict, where: str = "rig.toml", base: Path | None = None) -> RigConfig:
    """Validate a rig.toml dictionary. ``base``: folder that relative device paths are relative to."""
    fmt, ver = d.get("format", RIG_FORMAT), d.get("schema_version", RIG_SCHEMA_VERSION)
    if fmt != RIG_FORMAT or ver != RIG_SCHEMA_VERSION:
        raise SchemaError(f"format {fmt!r} version {ver!r} is not {RIG_FORMAT!r} version {RIG_SCHEMA_VERSION}",
                          where, "update rig.toml to the documented format (docs/rig.md)")
    tt = _section(TurntableConfig, d.get("turntable"), where, base)
    pj = _section(ProjectorConfig, d.get("projector"), where, base)
    extra = {k: v for k, v in d.items() if k not in ("format", "schema_version", "name", "turntable", "projector")}
    return RigConfig(tt, pj, str(d.get("name", "rig")), extra)


def load_rig(path: str | Path) -> RigConfig:
    """Read and validate a rig.toml (:class:`~disco_core.errors.SchemaError` naming the key on a bad one)."""
    p = Path(path)
    d = read_toml(p, "rig description", "pass --rig PATH to an existing rig.toml")
    cfg = rig_config_from_dict(d, str(p), p.resolve().parent)
    cfg.source = p
    return cfg


# ------------------------------------------------------------------------------------------- the rig

def _grbl(c: TurntableConfig) -> GrblTurntable:
    t = SerialTransport(c.port, device="turntable", baudrate=c.baudrate)
    return GrblTurntable(t, axis=c.axis, feed_deg_min=c.feed_deg_min or None, timeout_s=c.timeout_s,
                         move_timeout_s=c.move_timeout_s, home_timeout_s=c.home_timeout_s,
                         reset_timeout_s=c.reset_timeout_s, retries=c.retries, reconnect_attempts=c.reconnect_attempts,
                         reconnect_delay_s=c.reconnect_delay_s, poll_s=c.poll_s, homing=c.homing,
                         travel_deg=c.travel_deg, invert=c.invert, position_tol_deg=c.position_tol_deg)


def _galvo(c: ProjectorConfig) -> GalvoProjector:
    t = SerialTransport(c.port, device="projector", baudrate=c.baudrate)
    return GalvoProjector(t, timeout_s=c.timeout_s, settle_timeout_s=c.settle_timeout_s,
                          reset_timeout_s=c.reset_timeout_s, retries=c.retries,
                          reconnect_attempts=c.reconnect_attempts, reconnect_delay_s=c.reconnect_delay_s,
                          poll_s=c.poll_s, limit_deg=c.limit_deg)


_DRIVERS: dict[tuple[str, str], Callable] = {("turntable", "grbl"): _grbl, ("projector", "disco-galvo"): _galvo}


def register_driver(kind: str, name: str, factory: Callable) -> None:
    """Make ``driver = "<name>"`` in ``[<kind>]`` (turntable | projector) build ``factory(config)``."""
    if kind not in ("turntable", "projector"):
        raise InputError(f"device kind {kind!r} is not turntable or projector")
    _DRIVERS[(kind, name)] = factory


class Rig:
    """The turntable and the projector, opened and closed together; closing always tries lasers off first."""

    def __init__(self, turntable: Turntable, projector: LaserProjector, config: RigConfig | None = None):
        self.turntable, self.projector, self.config = turntable, projector, config

    def open(self) -> "Rig":
        """Open both devices (the turntable is closed again if the projector fails)."""
        self.turntable.open()
        try:
            self.projector.open()
        except DeviceError:
            self.turntable.close()
            raise
        return self

    def safe_stop(self) -> list[str]:
        """Lasers off, whatever happened. Returns the problems met (empty: the lasers are off for sure);
        a non-empty list means a person must switch the laser system off."""
        try:
            self.projector.all_off()
            return []
        except DeviceError as e:
            log.error("SAFE STOP FAILED: %s — switch the laser system off by hand", e)
            return [str(e)]

    def close(self) -> list[str]:
        """:meth:`safe_stop`, then close both ports; returns the safe-stop problems."""
        problems = self.safe_stop()
        self.projector.close()
        self.turntable.close()
        return problems

    def events(self) -> list[DeviceEvent]:
        """The handled faults of both devices, in time order."""
        evs = list(getattr(self.turntable, "events", [])) + list(getattr(self.projector, "events", []))
        return sorted(evs, key=lambda e: e.t)

    def __enter__(self) -> "Rig":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()


def open_rig(config: RigConfig | str | Path) -> Rig:
    """Build (not open) the :class:`Rig` a rig.toml (or a parsed :class:`RigConfig`) describes."""
    cfg = config if isinstance(config, RigConfig) else load_rig(config)
    made = []
    for kind, c in (("turntable", cfg.turntable), ("projector", cfg.projector)):
        factory = _DRIVERS.get((kind, c.driver))
        if factory is None:
            known = sorted(n for k, n in _DRIVERS if k == kind)
            raise SchemaError(f"unknown {kind} driver {c.driver!r}", str(cfg.source or "rig.toml"),
                              f"known drivers: {known}")
        made.append(factory(c))
    return Rig(made[0], made[1], cfg)


def identify(port: str, baudrate: int = 115200, timeout_s: float = 2.0, boot_s: float = 2.5) -> str | None:
    """Which device answers on ``port``: ``"projector"``, ``"turntable"`` or None. Harmless probes only:
    ``ID?`` (a GRBL answers it with ``error:N``), then a ``?`` status query; nothing moves, no laser
    switches. Waits ``boot_s`` first, for a controller that resets when its port is opened (Arduino)."""
    t = SerialTransport(port, device="probe", baudrate=baudrate)
    t.open()
    try:
        for raw in t.drain(quiet_s=0.3, max_s=boot_s):
            try:
                if classify_line(raw).kind == "banner":
                    return "turntable"
            except ProtocolError:
                continue
        t.write(frame("ID?", 1))
        for probe in ("ID?", "?"):
            if probe == "?":
                t.write(STATUS_QUERY)
            end = time.monotonic() + timeout_s
            while time.monotonic() < end:
                try:
                    raw = t.read_line(max(0.0, end - time.monotonic()), command=probe)
                except DeviceTimeout:
                    break
                try:
                    r = decode_reply(raw)
                    if r.kind == "ID" and r.text == MODEL:
                        return "projector"
                except ProtocolError:
                    try:
                        if classify_line(raw).kind in ("ok", "error", "status", "banner"):
                            return "turntable"
                    except ProtocolError:
                        continue
        return None
    finally:
        t.close()
