"""Device errors of the real rig (paper §4: the acquisition must survive the hardware's faults).

Every device error names the device, the port and the command it was answering, and says what to do.
Each class carries a ``recovery`` hint the acquisition runner acts on:

==================  ============  ==================================================================
class               recovery      meaning
==================  ============  ==================================================================
DeviceTimeout       ``reconnect`` no complete reply in time (the drivers already retried)
DeviceDisconnected  ``reconnect`` the port vanished, was closed, or could not be opened
ProtocolError       ``retry``     a reply that cannot be decoded (garbled, bad checksum, bad length)
DeviceRejected      ``none``      the device refused the command (bad value, unknown command): a bug
                                  or a bad plan, re-sending it cannot help
DeviceAlarm         ``recover``   the device is locked in an alarm: ``reset_and_recover()``
DeviceReset         ``recover``   the controller restarted mid-session, state lost: ``reset_and_recover()``
PositionError       ``recover``   the turntable stopped somewhere else than commanded: re-home
InterlockOpen       ``operator``  a safety interlock is open: a person must close it
LaserFault          ``operator``  a laser reports a hardware fault that a reset did not clear
==================  ============  ==================================================================

The pure protocol functions (:mod:`.grbl`, :mod:`.projector`) raise these without a port (they only
know the protocol); the drivers re-raise them with the port and command filled in (:meth:`DeviceError.at`).
"""
from __future__ import annotations

from ..errors import DiscoError


class DeviceError(DiscoError):
    """A device of the rig failed. ``device``, ``port``, ``command`` say which, where and doing what."""

    recovery = "none"
    default_fix = "check the device, its cable and rig.toml"

    def __init__(self, what: str, *, device: str = "device", port: str | None = None,
                 command: str | None = None, fix: str | None = None, code: int | None = None):
        self.device, self.port, self.command, self.code, self.detail = device, port, command, code, what
        where = device + (f" on {port}" if port else "")
        if command is not None:
            where += f" (command {command!r})"
        super().__init__(what, where, fix or self.default_fix)

    def at(self, *, device: str | None = None, port: str | None = None,
           command: str | None = None) -> "DeviceError":
        """A copy of this error (same class) with device / port / command filled in where missing."""
        new = type(self)(self.detail, device=device or self.device, port=self.port or port,
                         command=self.command if self.command is not None else command, fix=self.fix,
                         code=self.code)
        new.__cause__ = self.__cause__
        return new


class DeviceTimeout(DeviceError):
    """No complete reply within the timeout."""

    recovery = "reconnect"
    default_fix = ("check that the device is powered and the cable is in; the drivers already retried: "
                   "reconnect, or raise timeout_s in rig.toml if the device is merely slow")


class DeviceDisconnected(DeviceError):
    """The port could not be opened, or it closed under us (cable pulled, USB re-enumerated, socket reset)."""

    recovery = "reconnect"
    default_fix = ("check the cable and the port name in rig.toml (prefer a stable /dev/serial/by-id/ path); "
                   "is the device or its simulator running?")


class ProtocolError(DeviceError):
    """A reply that cannot be decoded: the line is noisy or the baud rate is wrong."""

    recovery = "retry"
    default_fix = ("check the baud rate in rig.toml and the cable (shielding, length); "
                   "re-sending the (idempotent) command is safe")


class ChecksumError(ProtocolError):
    """The reply's checksum does not match its body (or is not two hex digits)."""


class FrameLengthError(ProtocolError):
    """The reply is longer than the protocol allows, or its checksum trailer has the wrong length."""


class MalformedReply(ProtocolError):
    """The reply is framed correctly but its content is not a reply this protocol knows."""


class DeviceRejected(DeviceError):
    """The device answered with an error code: the command itself is wrong. ``code`` holds the number."""

    recovery = "none"
    default_fix = "the command is invalid for this device: fix the plan or rig.toml, re-sending will not help"


class DeviceAlarm(DeviceError):
    """The device is locked in an alarm state (GRBL ``ALARM:N``, laser driver fault latch)."""

    recovery = "recover"
    default_fix = "call reset_and_recover() (soft reset, homing), or check limit switches and wiring"


class DeviceReset(DeviceError):
    """The controller restarted during the session (power glitch, watchdog): its state was lost."""

    recovery = "recover"
    default_fix = ("call reset_and_recover() (re-homes and restores the last commanded state); frames taken "
                   "since the last verified state must be discarded; check the power supply if it repeats")


class PositionError(DeviceError):
    """The turntable stopped at another angle than commanded (lost steps, a reset during the move)."""

    recovery = "recover"
    default_fix = "call reset_and_recover() to re-home; check the stage for mechanical obstruction"


class InterlockOpen(DeviceError):
    """A safety interlock (door, key switch) is open: lasers refuse to switch on."""

    recovery = "operator"
    default_fix = "close the enclosure door / turn the key switch, then resume the acquisition"


class LaserFault(DeviceError):
    """A laser driver reports a hardware fault that persists after a reset."""

    recovery = "operator"
    default_fix = "switch the laser system off, check the laser head temperature and fibre coupling"
