"""The real rig (paper §4): serial transport, GRBL turntable, galvo laser projector, device simulators.

Public API: :func:`load_rig`, :func:`open_rig`, :class:`Rig`, the interfaces :class:`Turntable` and
:class:`LaserProjector`, the drivers :class:`GrblTurntable` and :class:`GalvoProjector`, the
:class:`SerialTransport`, and the errors of :mod:`.errors`. Simulators live in :mod:`.simulators`
(imported on demand: they start threads and ptys).
"""
from .devices import (LaserProjector, ProjectorConfig, Rig, RigConfig, Turntable, TurntableConfig, load_rig,
                      open_rig, register_driver, rig_config_from_dict)
from .errors import (ChecksumError, DeviceAlarm, DeviceDisconnected, DeviceError, DeviceRejected, DeviceReset,
                     DeviceTimeout, FrameLengthError, InterlockOpen, LaserFault, MalformedReply, PositionError,
                     ProtocolError)
from .events import DeviceEvent, EventLog
from .grbl import GrblStatus, GrblTurntable
from .projector import GalvoProjector, ProjectorState
from .transport import SerialTransport

__all__ = ["ChecksumError", "DeviceAlarm", "DeviceDisconnected", "DeviceError", "DeviceEvent", "DeviceRejected",
           "DeviceReset", "DeviceTimeout", "EventLog", "FrameLengthError", "GalvoProjector", "GrblStatus",
           "GrblTurntable", "InterlockOpen", "LaserFault", "LaserProjector", "MalformedReply", "PositionError",
           "ProjectorConfig", "ProjectorState", "ProtocolError", "Rig", "RigConfig", "SerialTransport", "Turntable",
           "TurntableConfig", "load_rig", "open_rig", "register_driver", "rig_config_from_dict"]
