"""Device simulators for the rig (paper §4's turntable and laser projector), speaking the same protocols
as the real devices over a pty or a loopback socket, with fault injection.

- :class:`GrblSimulator` (:mod:`.sim_grbl`): a GRBL 1.1h turntable controller.
- :class:`ProjectorSimulator` (:mod:`.sim_projector`): a ``disco-galvo/1`` galvo + three lasers.
- :class:`FaultPlan` (:mod:`.sim_base`): disconnect, timeout, garble, reset, alarm — at given requests or
  at random with a seed.
- :class:`SimulatedRig`: both simulators started together, with the :class:`~.devices.RigConfig` (or a
  rig.toml) that points the drivers at them.
- :class:`DeviceClock` (:mod:`.sim_base`): the simulated physics' time, which a test can hold and step
  (a move caught half done, whatever the load on the machine).

A simulated camera reads the devices' *physical* state (``GrblSimulator.physical_angle_deg()``,
``ProjectorSimulator.physical_state()``), not what the drivers believe, so a frame taken at the wrong
moment shows what real hardware would have shown.
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from .devices import ProjectorConfig, RigConfig, TurntableConfig
from .sim_base import FAULT_KINDS, DeviceClock, DeviceSimulator, FaultPlan, PtyLink, TcpLink
from .sim_grbl import GrblSimulator
from .sim_projector import ProjectorSimulator

__all__ = ["FAULT_KINDS", "DeviceClock", "DeviceSimulator", "FaultPlan", "GrblSimulator", "ProjectorSimulator",
           "PtyLink", "SimulatedRig", "TcpLink"]


class SimulatedRig:
    """A simulated turntable and projector, and the rig config that reaches them.

    Parameters
    ----------
    directory : path
        Where the pty symlinks ``turntable`` and ``projector`` are made (pty transport).
    transport : "pty" | "tcp"
    turntable_plan, projector_plan : FaultPlan, optional
    seed : int
        Seeds the simulators (session ids, garbling); the fault plans carry their own seeds.
    time_scale : float
        Simulated durations are multiplied by this (0.01: moves and settling 100x faster than real).
    down_s : float
        How long a dropped link stays down (wall seconds).
    turntable_kw, projector_kw : dict
        Extra keyword arguments of :class:`GrblSimulator` / :class:`ProjectorSimulator`.
    clock : DeviceClock, optional
        The device time of both simulators (one rig, one time: holding it freezes the stage and the galvo);
        a new one by default, as :attr:`clock`.
    """

    def __init__(self, directory: str | Path, transport: str = "pty", *, turntable_plan: FaultPlan | None = None,
                 projector_plan: FaultPlan | None = None, seed: int = 0, time_scale: float = 0.01,
                 down_s: float = 0.1, turntable_kw: dict | None = None, projector_kw: dict | None = None,
                 clock: DeviceClock | None = None):
        self.directory = Path(directory)
        self.clock = clock if clock is not None else DeviceClock()
        common = dict(directory=self.directory, seed=seed, time_scale=time_scale, down_s=down_s, clock=self.clock)
        self.turntable = GrblSimulator(transport, plan=turntable_plan, **common, **(turntable_kw or {}))
        self.projector = ProjectorSimulator(transport, plan=projector_plan, **common, **(projector_kw or {}))

    def start(self) -> "SimulatedRig":
        self.directory.mkdir(parents=True, exist_ok=True)
        self.turntable.start()
        try:
            self.projector.start()
        except OSError:
            self.turntable.stop()
            raise
        return self

    def stop(self) -> None:
        self.projector.stop()
        self.turntable.stop()

    def __enter__(self) -> "SimulatedRig":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def config(self, **overrides) -> RigConfig:
        """A :class:`RigConfig` on the simulators' URLs with timeouts sized for them. ``overrides``:
        ``turntable_<key>=`` / ``projector_<key>=`` replace single keys."""
        tt = TurntableConfig(port=self.turntable.url, axis=self.turntable.axis, timeout_s=0.5, move_timeout_s=30.0,
                             home_timeout_s=30.0, reset_timeout_s=2.0, reconnect_attempts=40,
                             reconnect_delay_s=0.05, poll_s=0.01)
        pj = ProjectorConfig(port=self.projector.url, timeout_s=0.3, settle_timeout_s=2.0, reset_timeout_s=1.0,
                             reconnect_attempts=40, reconnect_delay_s=0.05, poll_s=0.002)
        tt = replace(tt, **{k[10:]: v for k, v in overrides.items() if k.startswith("turntable_")})
        pj = replace(pj, **{k[10:]: v for k, v in overrides.items() if k.startswith("projector_")})
        return RigConfig(tt, pj, name="simulated rig")

    def write_rig_toml(self, path: str | Path, **overrides) -> Path:
        p = Path(path)
        p.write_text(self.config(**overrides).to_toml(), encoding="utf-8")
        return p

    def faults_injected(self) -> dict[str, int]:
        """Injected faults by kind, both devices together."""
        out: dict[str, int] = {}
        for sim in (self.turntable, self.projector):
            for k, n in sim.plan.summary().items():
                out[k] = out.get(k, 0) + n
        return out
