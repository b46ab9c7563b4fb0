"""The acquisition runner: a scan plan through the rig into a capture dataset, losing nothing (paper §4,
Figure 3).

Order (Figure 3): for each camera position, for each turntable angle — the lit image, then for each
laser colour (after its warm-up), for each laser position, one frame — plus the plan's reference-spot
frames. Per frame (``devices.py``): ``set_deflection`` → ``wait_settled`` → pacing (``fps``, the paper's
15) → grab → ``verify`` (and, by default, the turntable still idle at its angle); a frame whose
verification fails is discarded — "we discard all frames during which the laser position was changed".

Every capture is committed by its journal line (:mod:`.journal`): file written atomically and fsynced,
then the line, fsynced. After a crash, a fault or Ctrl-C, ``resume=True`` repairs the folder (torn
line cut, uncommitted files deleted, last CRCs checked), checks that the journal is a prefix of the plan
and continues with the first capture not committed — no frame lost, duplicated or half-written.

On every device fault: a message naming the device, the capture and the fix; the lasers off (safe stop);
then the ``[acquisition]`` policy of rig.toml (:class:`AcquirePolicy`): ``recover`` faults (reset,
alarm, position) → ``reset_and_recover()`` of that device; ``reconnect`` faults → the rig is closed and
opened again; ``retry`` → the capture is retaken; ``operator`` / ``none`` faults, or too many faults on
one capture, abort (:class:`AcquisitionAborted`, resumable). Faults are journaled (``"event":
"fault"``) with the driver events.

Departures: the paper's camera positions change by hand; the runner asks the operator (``prompt``) when
the plan moves to another camera position, and around the lit image when ``[lit] prompt`` is set.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ..capture.dataset import CaptureWriter
from ..constants import ACQUIRE_MAX_ATTEMPTS, ACQUIRE_VERIFY_LAST
from ..errors import DiscoError, FrameError, InputError, SchemaError
from .cameras import Camera, CaptureRequest
from .errors import DeviceAlarm, DeviceError, DeviceReset, PositionError
from .journal import acquisition_status, capture_manifest, finish, prepare  # noqa: F401 (re-exported)
from .plan import Item, ScanPlan

log = logging.getLogger("disco.acquire")


class AcquisitionAborted(DiscoError):
    """The acquisition stopped safely (lasers off) and can be resumed. ``device``, ``item`` (the capture
    it stopped at) and ``cause`` (the device error) say why."""

    def __init__(self, what: str, where: str | None = None, fix: str | None = None, *, device: str | None = None,
                 item: Item | None = None, cause: BaseException | None = None):
        super().__init__(what, where, fix)
        self.device, self.item, self.cause = device, item, cause


@dataclass(frozen=True)
class AcquirePolicy:
    """The ``[acquisition]`` table of rig.toml: what the runner does about each kind of device fault."""

    on_recover: str = "recover"        # reset / alarm / position faults: "recover" | "abort"
    on_reconnect: str = "reconnect"    # timeouts and disconnects the drivers gave up on: "reconnect" | "abort"
    on_retry: str = "retry"            # garbled replies the drivers gave up on, camera timeouts: "retry" | "abort"
    max_attempts: int = ACQUIRE_MAX_ATTEMPTS   # faults on one capture before aborting
    reconnect_delay_s: float = 1.0
    verify_turntable: bool = True      # after each frame: the stage is still idle at its angle
    home: str = "if-needed"            # at session start: "if-needed" (un-homed / alarm) | "always" | "never"

    _CHOICES = {"on_recover": ("recover", "abort"), "on_reconnect": ("reconnect", "abort"),
                "on_retry": ("retry", "abort"), "home": ("if-needed", "always", "never")}

    @classmethod
    def from_table(cls, d: dict | None, where: str = "rig.toml [acquisition]") -> "AcquirePolicy":
        d = dict(d or {})
        known = {"on_recover", "on_reconnect", "on_retry", "max_attempts", "reconnect_delay_s", "verify_turntable",
                 "home"}
        unknown = sorted(set(d) - known)
        if unknown:
            raise SchemaError(f"unknown keys {unknown}", where, f"known keys: {sorted(known)}")
        for k, ch in cls._CHOICES.items():
            if k in d and d[k] not in ch:
                raise SchemaError(f"{k} = {d[k]!r} must be one of {list(ch)}", where)
        if "max_attempts" in d and (isinstance(d["max_attempts"], bool) or not isinstance(d["max_attempts"], int)
                                    or d["max_attempts"] < 1):
            raise SchemaError(f"max_attempts = {d['max_attempts']!r} must be an integer >= 1", where)
        if "reconnect_delay_s" in d and (not isinstance(d["reconnect_delay_s"], (int, float))
                                         or not math.isfinite(d["reconnect_delay_s"]) or d["reconnect_delay_s"] < 0):
            raise SchemaError(f"reconnect_delay_s = {d['reconnect_delay_s']!r} must be >= 0", where)
        if "verify_turntable" in d and not isinstance(d["verify_turntable"], bool):
            raise SchemaError("verify_turntable must be true or false", where)
        return cls(**d)


@dataclass
class Progress:
    """Passed to the progress callback after every committed capture."""

    done: int                 # captures committed (all sessions)
    total: int
    item: Item
    fps: float                # committed laser frames per second in this session
    eta_s: float
    faults: int               # device faults in this session


@dataclass
class AcquireOptions:
    """How to run: ``resume`` an existing capture; ``policy`` (rig.toml ``[acquisition]``); ``time_scale``
    multiplies every wait of the plan (pacing, warm-up, settle; the simulators' time scale); ``clock``:
    frame times ``t_s`` from the ``wall`` clock (since the first session) or the ``plan``'s nominal
    schedule (the virtual rig: its laser drift is evaluated at the same times); ``progress(Progress)``;
    ``prompt(message)`` for the operator (camera moves, spotlights); ``message(text)`` for fault reports;
    ``hook(point, item, out)`` — test instrumentation, called at ``"capture"`` and ``"commit"``;
    ``on_commit(item)`` — after each capture is committed (its journal line on disk): online processing
    (:class:`disco_core.process.online.OnlineResampler`)."""

    resume: bool = False
    policy: AcquirePolicy = field(default_factory=AcquirePolicy)
    time_scale: float = 1.0
    clock: str = "wall"
    verify_all: bool = False
    verify_last: int = ACQUIRE_VERIFY_LAST
    progress: Callable[[Progress], object] | None = None
    prompt: Callable[[str], object] | None = None
    message: Callable[[str], object] | None = None
    hook: Callable[[str, Item, Path], object] | None = None
    on_commit: Callable[[Item], object] | None = None


class _Runner:
    def __init__(self, plan: ScanPlan, rig, camera: Camera, out: Path, opt: AcquireOptions):
        self.plan, self.rig, self.camera, self.out, self.opt = plan, rig, camera, out, opt
        self.items = plan.items()
        self.views = {v.index: v for v in plan.views}
        self.at_view: int | None = None
        self.laser: str | None = None
        self.camera_at: int | None = None
        self.next_grab = 0.0
        self.faults = 0
        self.pending: tuple[str, str] | None = None
        self.t0_wall = time.time()
        self.events_seen = 0

    # ----------------------------------------------------------------- small things
    def _sleep(self, s: float) -> None:
        s *= self.opt.time_scale
        if s > 0:
            time.sleep(s)

    def _say(self, text: str) -> None:
        log.warning(text)
        if self.opt.message is not None:
            self.opt.message(text)

    def _t_s(self, item: Item) -> float:
        return float(item.t_nominal) if self.opt.clock == "plan" else time.time() - self.t0_wall

    def _request(self, item: Item) -> CaptureRequest:
        v = self.views[item.view]
        return CaptureRequest(item.kind, item.view, v.camera_index, item.color, item.laser, self._t_s(item),
                              item.seed_key())

    def _device_events(self) -> None:
        """Copy the drivers' handled faults into the journal (once each)."""
        evs = self.rig.events()
        for e in evs[self.events_seen:]:
            self.writer.log_event({"event": "device", **e.to_dict()})
        self.events_seen = len(evs)

    # ----------------------------------------------------------------- device state
    def _open_session(self, item: Item) -> None:
        """Open the rig and bring it to a known state, retried up to ``max_attempts`` whatever the policy
        (starting or resuming is the operator's decision to go on; nothing is lit yet)."""
        for attempt in range(1, self.opt.policy.max_attempts + 1):
            try:
                self._session_start()
                return
            except DeviceError as e:
                self.faults += 1
                self.rig.close()
                self._device_events()
                last = attempt >= self.opt.policy.max_attempts or e.recovery in ("operator", "none")
                self.writer.log_event({"event": "fault", "device": e.device, "kind": type(e).__name__,
                                       "recovery": e.recovery, "action": "abort" if last else "reconnect",
                                       "item": item.n_item, "what": "opening the rig", "attempt": attempt,
                                       "detail": e.detail, "t_wall": round(time.time(), 3)})
                self._say(f"FAULT on the {e.device} while opening the rig: {e} — "
                          + ("stopping" if last else "trying again"))
                if last:
                    raise AcquisitionAborted(f"cannot open the rig ({e.device}): {e.detail}", str(self.out),
                                             f"{e.fix}; then resume with `disco acquire ... --resume`",
                                             device=e.device, item=item, cause=e) from e
                time.sleep(self.opt.policy.reconnect_delay_s * min(self.opt.time_scale, 1.0))

    def _session_start(self) -> None:
        """Open the rig and bring it to a known state: lasers off, a latched laser fault reset, the stage
        homed if it needs it (a resume is the operator's decision to go on)."""
        self.rig.open()
        self.rig.projector.all_off()
        self.laser = None
        if self.rig.projector.state(check=False).fault:
            self.rig.projector.reset_and_recover()
            self.rig.projector.all_off()
        tt, home = self.rig.turntable, self.opt.policy.home
        try:
            tt.wait_idle()
            if home == "always":
                tt.home()
        except (DeviceAlarm, DeviceReset, PositionError):
            if home == "never":
                raise
            tt.reset_and_recover()                             # soft reset, homing, back to the last angle

    def _ensure_view(self, item: Item) -> None:
        v = self.views[item.view]
        if self.camera_at != v.camera_index:
            if self.opt.prompt is not None:
                self.rig.projector.all_off()
                self.laser = None
                self.opt.prompt(f"place the camera at position {v.camera_index} for view {v.index}, then continue")
            self.camera_at = v.camera_index
        if self.at_view != v.index:
            self.rig.projector.all_off()
            self.laser = None
            self.rig.turntable.move_to(v.turntable_deg)
            self.rig.turntable.wait_idle()
            self.at_view = v.index

    def _ensure_laser(self, color: str) -> None:
        if self.laser != color:
            self.rig.projector.laser(color, True)
            self.laser = color
            self._sleep(self.plan.pacing.laser_warmup_s)      # §4: "the warmup curve of the lasers"

    # ----------------------------------------------------------------- one capture
    def _capture(self, item: Item):
        pj, tt = self.rig.projector, self.rig.turntable
        self._ensure_view(item)
        if item.kind == "lit":
            pj.all_off()
            self.laser = None
            if self.plan.lit_prompt and self.opt.prompt is not None:
                self.opt.prompt(f"switch the spotlights ON for the lit image of view {item.view}, then continue")
            cap = self.camera.capture_lit(self._request(item))
            if self.plan.lit_prompt and self.opt.prompt is not None:
                self.opt.prompt("switch the spotlights OFF, then continue")
            if self.opt.policy.verify_turntable:
                tt.wait_idle()
            return cap
        self._ensure_laser(item.color)
        pj.set_deflection(*self.plan.deflection(item))
        pj.wait_settled()                                     # moving = 0 at the commanded deflection
        self._sleep(self.plan.pacing.galvo_settle_s)
        wait = self.next_grab - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        self.next_grab = time.monotonic() + self.opt.time_scale / self.plan.pacing.fps
        if self.opt.hook is not None:
            self.opt.hook("capture", item, self.out)
        cap = self.camera.capture(self._request(item))
        pj.verify()                                           # raises -> the frame is discarded
        if self.opt.policy.verify_turntable:
            tt.wait_idle()
        return cap

    def _commit(self, item: Item, cap) -> None:
        cam = self.plan.cameras[self.views[item.view].camera_index]
        want = (cam.height, cam.width, 3) if item.kind == "lit" else (cam.height, cam.width)
        img = np.asarray(cap.image, np.float32)
        if img.shape != want:
            raise FrameError(f"the camera delivered {img.shape}, the plan's camera {self.views[item.view].camera_index}"
                             f" is {want}", item.label(), "fix the camera's size in the plan (or the camera settings)")
        if not np.all(np.isfinite(img)):
            raise FrameError("the camera delivered NaN or Inf pixels", item.label())
        if self.opt.hook is not None:
            self.opt.hook("commit", item, self.out)
        w, t = self.writer, self._t_s(item)
        if item.kind == "lit":
            w.write_lit(item.view, img)
        elif item.kind == "frame":
            w.write_frame(item.view, item.color, item.laser, img, t)
        else:
            w.write_ref(item.view, item.color, item.n, item.laser, img, t)

    # ----------------------------------------------------------------- faults
    def _device(self, name: str):
        return {"turntable": self.rig.turntable, "projector": self.rig.projector}.get(name)

    def _fault(self, e: DeviceError, item: Item, attempts: int) -> None:
        self.faults += 1
        problems = self.rig.safe_stop()
        self.laser = None
        action = {"recover": self.opt.policy.on_recover, "reconnect": self.opt.policy.on_reconnect,
                  "retry": self.opt.policy.on_retry}.get(e.recovery, "abort")
        if problems:
            action = "abort"
        if attempts >= self.opt.policy.max_attempts:
            action = "abort"
        self._device_events()
        self.writer.log_event({"event": "fault", "device": e.device, "kind": type(e).__name__, "recovery": e.recovery,
                               "action": action, "item": item.n_item, "what": item.label(), "attempt": attempts,
                               "detail": e.detail, "t_wall": round(time.time(), 3)})
        n = f"capture {item.n_item + 1}/{len(self.items)}"
        self._say(f"FAULT on the {e.device} during {item.label()} ({n}): {e} — lasers "
                  + ("NOT confirmed off: switch the laser system off by hand! " if problems else "off; ")
                  + {"abort": "stopping", "recover": f"resetting the {e.device} and retaking the frame",
                     "reconnect": "reconnecting and retaking the frame", "retry": "retaking the frame"}[action])
        if action == "abort":
            why = ("too many faults on one capture" if attempts >= self.opt.policy.max_attempts
                   else f"policy for '{e.recovery}' faults" if e.recovery in ("recover", "reconnect", "retry")
                   else "a person must act")
            raise AcquisitionAborted(f"stopped at {item.label()} ({n}) after a {e.device} fault ({why}): {e.detail}",
                                     str(self.out), f"{e.fix}; then resume with `disco acquire ... --resume`",
                                     device=e.device, item=item, cause=e)
        self.pending = (action, e.device)

    def _recover(self) -> None:
        action, device = self.pending
        self.pending = None
        if device == "camera" or action == "retry":
            if device == "camera" and action == "reconnect":
                self.camera.close()
                self.camera.open()
            return
        if action == "recover":
            dev = self._device(device)
            if dev is None:
                raise AcquisitionAborted(f"no device {device!r} to recover", str(self.out))
            dev.reset_and_recover()
        else:                                                  # reconnect the whole rig
            self.rig.close()
            time.sleep(self.opt.policy.reconnect_delay_s * min(self.opt.time_scale, 1.0))
            self._session_start()
        self.at_view = None                                    # re-verify the stage before the next capture
        self.writer.log_event({"event": "recovered", "device": device, "action": action,
                               "t_wall": round(time.time(), 3)})

    def _run_item(self, item: Item):
        attempts = 0
        while True:
            try:
                if self.pending is not None:
                    self._recover()
                cap = self._capture(item)
                self._commit(item, cap)
                if self.opt.on_commit is not None:
                    self.opt.on_commit(item)
                return
            except DeviceError as e:
                attempts += 1
                self._fault(e, item, attempts)

    # ----------------------------------------------------------------- the session
    def run(self, start: int, writer: CaptureWriter) -> dict:
        self.writer = writer
        total = len(self.items)
        t_start = time.monotonic()
        frames = 0
        self._open_session(self.items[min(start, total - 1)])
        pauses = [0.0] * (total + 1)                           # nominal pauses still ahead (warm-ups, moves)
        dt = 1.0 / self.plan.pacing.fps
        for i in range(total - 1, -1, -1):
            gap = (self.items[i + 1].t_nominal - self.items[i].t_nominal - dt) if i + 1 < total else 0.0
            pauses[i] = pauses[i + 1] + max(gap, 0.0)
        for item in self.items[start:]:
            self._run_item(item)
            frames += 1
            if self.opt.progress is not None:
                el = time.monotonic() - t_start
                fps = frames / el if el > 0 else 0.0
                left = total - item.n_item - 1
                eta = (left / fps if fps > 0 else 0.0) + pauses[item.n_item + 1] * self.opt.time_scale
                self.opt.progress(Progress(item.n_item + 1, total, item, fps, eta, self.faults))
        self._device_events()
        return {"captures": frames, "faults": self.faults, "seconds": time.monotonic() - t_start}


# ------------------------------------------------------------------------------------------- entry point

def acquire(plan: ScanPlan, rig, camera: Camera, out: str | Path, options: AcquireOptions | None = None) -> dict:
    """Run ``plan`` on ``rig`` (a :class:`~.devices.Rig`, not yet open) with ``camera`` into the capture
    folder ``out`` (new or empty; or, with ``options.resume``, one this plan started).

    Returns statistics: captures this session, total, faults, seconds, frames per second, what the
    resume repair did. Raises :class:`AcquisitionAborted` after a safe stop (resumable), device errors
    never escape otherwise; Ctrl-C (KeyboardInterrupt) stops safely too and propagates.
    """
    opt = options or AcquireOptions()
    if opt.clock not in ("wall", "plan"):
        raise InputError(f"clock {opt.clock!r} is not 'wall' or 'plan'")
    out = Path(out)
    start, seq, rep, t0 = prepare(plan, out, opt.resume, opt.verify_last, opt.verify_all)
    total = len(plan.items())
    if start >= total:
        finish(out)
        return {"captures": 0, "total": total, "done": total, "faults": 0, "seconds": 0.0, "fps": 0.0,
                "repair": rep, "complete": True}
    writer = CaptureWriter(out, plan.storage, plan.compression, durable=True, start_seq=seq)
    runner = _Runner(plan, rig, camera, out, opt)
    runner.t0_wall = t0
    writer.log_event({"event": "session", "action": "resume" if start else "start", "from": start,
                      "t_wall": round(t0 if not start else time.time(), 3), "repair": rep,
                      "camera": type(camera).__name__})
    camera_open = False
    try:
        try:
            camera.open()
        except DeviceError as e:
            writer.log_event({"event": "fault", "device": e.device, "kind": type(e).__name__, "recovery": e.recovery,
                              "action": "abort", "item": start, "what": "opening the camera", "detail": e.detail,
                              "t_wall": round(time.time(), 3)})
            raise AcquisitionAborted(f"cannot open the camera: {e.detail}", str(out), f"{e.fix}; then resume with "
                                     "`disco acquire ... --resume`", device=e.device, cause=e) from e
        camera_open = True
        stats = runner.run(start, writer)
    except KeyboardInterrupt:
        writer.log_event({"event": "interrupted", "t_wall": round(time.time(), 3)})
        raise
    except AcquisitionAborted as e:
        writer.log_event({"event": "aborted", "device": e.device, "what": e.what, "t_wall": round(time.time(), 3)})
        raise
    finally:
        problems = rig.close()                                 # lasers off first, always
        if camera_open:
            camera.close()
        writer.close()
        if problems:
            log.error("lasers NOT confirmed off: %s", problems)
    finish(out)
    fr = stats["captures"] / stats["seconds"] if stats["seconds"] > 0 else 0.0
    return {**stats, "total": total, "done": total, "fps": round(fr, 2), "repair": rep, "complete": True}


__all__ = ["AcquireOptions", "AcquirePolicy", "AcquisitionAborted", "Progress", "acquire", "acquisition_status",
           "capture_manifest"]
