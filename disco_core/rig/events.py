"""A log of the faults the drivers met and handled (paper §4: the acquisition must survive them).

The acquisition runner copies these into its journal; the soak test counts them against the faults the
simulators injected.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Iterator


@dataclass(frozen=True)
class DeviceEvent:
    """One thing that happened on a device link.

    ``kind``: an error class name (``DeviceTimeout``, ``ChecksumError``, ...) or ``recover`` /
    ``message`` / ``boot-output`` / ``stale-reply``; ``action``: what the driver did (``retry``,
    ``give up``, ``home``, ...); ``t``: wall-clock time (s since the epoch).
    """

    device: str
    kind: str
    command: str | None
    detail: str
    action: str | None = None
    t: float = field(default_factory=time.time)

    def to_dict(self) -> dict:
        return {"device": self.device, "kind": self.kind, "command": self.command, "detail": self.detail,
                "action": self.action, "t": self.t}


class EventLog:
    """Append-only list of :class:`DeviceEvent` (the newest ``maxlen`` kept), with listeners."""

    def __init__(self, maxlen: int = 10_000):
        self._items: list[DeviceEvent] = []
        self.maxlen = int(maxlen)
        self.listeners: list[Callable[[DeviceEvent], None]] = []

    def add(self, ev: DeviceEvent) -> None:
        self._items.append(ev)
        if len(self._items) > self.maxlen:
            del self._items[: len(self._items) - self.maxlen]
        for fn in self.listeners:
            fn(ev)

    def __iter__(self) -> Iterator[DeviceEvent]:
        return iter(list(self._items))

    def __len__(self) -> int:
        return len(self._items)

    def kinds(self) -> list[str]:
        return [e.kind for e in self._items]

    def clear(self) -> None:
        self._items.clear()
