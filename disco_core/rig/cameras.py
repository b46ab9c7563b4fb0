"""Cameras of the rig: one linear HDR frame per trigger (paper §4.2).

The paper records with an HDR video camera returning linear radiance over ~120 dB; "linear response
can be achieved by a simple HDR calibration step [Debevec and Malik 1997; Robertson et al. 1999]".
Three implementations of :class:`Camera`:

- :class:`OpenCVCamera`: any ``cv2.VideoCapture`` source; an exposure bracket of 8-bit images merged
  into linear HDR with OpenCV's response calibration (``createCalibrateDebevec`` + ``createMergeDebevec``,
  or Robertson's). The response is calibrated once (:meth:`OpenCVCamera.calibrate_response`, saved as
  ``.npy``) and reused; radiance is known up to one global factor (``value_scale``), which photometric
  calibration fixes.
- :class:`FolderCamera`: vendor HDR software that writes one EXR per frame into a folder: waits for a
  *new, complete* file (size stable, decodable) with a timeout.
- :class:`VirtualCamera`: the virtual rig's camera. It renders
  (:class:`disco_core.simulate.rig_frame.FrameRenderer`) what the object looks like for the state the
  simulated devices are *physically* in — turntable angle, galvo deflection, emitting laser — so a
  frame grabbed at the wrong moment is as wrong as a real one.

Camera faults are :class:`~.errors.DeviceError` s with device ``camera`` (the acquisition treats them as
any device's): :class:`CameraTimeout` (``retry``), :class:`CameraDisconnected` (``reconnect``).
Departure: the paper's camera is monochrome; so are our laser frames — a colour source is averaged over
its channels — while the lit image keeps RGB (a monochrome camera gives three equal channels).
"""
from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from ..constants import CAMERA_FOLDER_POLL_S, CAMERA_FOLDER_STABLE_S, CAMERA_TIMEOUT_S
from ..errors import FrameError, InputError, SchemaError
from .errors import DeviceError


class CameraError(DeviceError):
    """The camera failed to deliver a frame."""

    recovery = "retry"
    default_fix = "check the camera, its cable and the [camera] table of rig.toml"


class CameraTimeout(CameraError):
    """No frame arrived in time."""

    recovery = "retry"
    default_fix = ("check that the camera (or its vendor software) is running and writing frames; raise "
                   "[camera] timeout_s in rig.toml if it is merely slow")


class CameraDisconnected(CameraError):
    """The camera could not be opened or went away."""

    recovery = "reconnect"
    default_fix = "check the camera's cable / index / URL and the [camera] table of rig.toml"


@dataclass(frozen=True)
class CaptureRequest:
    """What the acquisition is about to record. Real cameras ignore everything but ``kind``; the virtual
    camera uses ``camera_index`` (which camera position it stands at), ``t_s`` (laser drift) and ``key``
    (seeds its noise, so a retaken frame is the same frame)."""

    kind: str                       # "frame" | "ref" | "lit"
    view: int
    camera_index: int
    color: str | None = None
    laser: int | None = None
    t_s: float = 0.0
    key: tuple[int, ...] = ()


@dataclass
class Capture:
    """A frame: ``image`` ``(H, W) float32`` linear (``(H, W, 3)`` for a lit image), finite, >= 0, and
    its ``exposure`` metadata (exposure times, saturated fraction, source file...)."""

    image: np.ndarray
    exposure: dict = field(default_factory=dict)


@runtime_checkable
class Camera(Protocol):
    """An HDR camera: one linear frame per call, for the current state of the rig."""

    name: str

    def open(self) -> None:
        """Connect (CameraDisconnected on failure)."""

    def close(self) -> None:
        """Disconnect (never raises)."""

    def capture(self, request: CaptureRequest) -> Capture:
        """One laser frame ``(H, W) float32`` (CameraTimeout / CameraDisconnected)."""

    def capture_lit(self, request: CaptureRequest) -> Capture:
        """The fully lit image ``(H, W, 3) float32``."""


def _clean(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, np.float32)
    return np.where(np.isfinite(a), np.maximum(a, 0.0), 0.0).astype(np.float32)


# ------------------------------------------------------------------------------------------- OpenCV

_UNITS = ("s", "ms", "100us", "log2")


class OpenCVCamera:
    """``cv2.VideoCapture`` + exposure bracketing merged to linear HDR (Debevec or Robertson).

    Parameters
    ----------
    source : int | str | VideoCapture-like
        Device index, URL / file, or an object with ``read() -> (ok, image)``, ``set(prop, value)``,
        ``isOpened()``, ``release()`` (tests feed synthetic brackets this way).
    exposures_s : sequence of float
        The bracket, seconds (a factor 2-4 apart; together they must cover the scene's range).
    response : (256, 1, 3) float32 array | path | None
        The camera response from :meth:`calibrate_response`; None: calibrated from the first bracket.
    method : "debevec" | "robertson"
    exposure_units : how the driver takes CAP_PROP_EXPOSURE: "s", "ms", "100us" (V4L2), "log2" (log2 s)
    flush_frames : frames read and dropped after each exposure change (still exposed the old way)
    value_scale : frame value per merged unit (from photometric calibration)
    manual_exposure : value written to CAP_PROP_AUTO_EXPOSURE at open (driver-specific, e.g. 1 or 0.25
        for manual on V4L2), None: left alone
    """

    def __init__(self, source=0, exposures_s=(1 / 1000, 1 / 250, 1 / 60, 1 / 15, 1 / 4), response=None,
                 method: str = "debevec", exposure_units: str = "s", flush_frames: int = 1,
                 value_scale: float = 1.0, manual_exposure: float | None = None, name: str = "camera"):
        self.source, self.name = source, name
        self.exposures = np.asarray(sorted(float(e) for e in exposures_s), np.float32)
        if self.exposures.size < 2 or np.any(self.exposures <= 0):
            raise InputError(f"exposures_s = {list(exposures_s)} needs two or more positive exposure times",
                             "[camera]", "give a bracket such as [0.001, 0.004, 0.016, 0.064]")
        if method not in ("debevec", "robertson"):
            raise InputError(f"method {method!r} is not 'debevec' or 'robertson'", "[camera]")
        if exposure_units not in _UNITS:
            raise InputError(f"exposure_units {exposure_units!r} is not one of {_UNITS}", "[camera]")
        self.method, self.units, self.flush = method, exposure_units, int(flush_frames)
        self.value_scale, self.manual_exposure = float(value_scale), manual_exposure
        self.response = self._load_response(response)
        self.cap = None

    @staticmethod
    def _load_response(response):
        if response is None:
            return None
        if isinstance(response, (str, Path)):
            from ..fsutil import load_npy

            response = load_npy(response)
        r = np.asarray(response, np.float32)
        if r.shape != (256, 1, 3) or not np.all(np.isfinite(r)) or np.any(r <= 0):
            raise InputError(f"camera response has shape {r.shape}; expected positive finite (256, 1, 3)",
                             "[camera] response", "recalibrate with OpenCVCamera.calibrate_response()")
        return r

    def open(self) -> None:
        import cv2

        cap = self.source
        if isinstance(cap, (int, str)):
            cap = cv2.VideoCapture(cap)
        if not cap.isOpened():
            raise CameraDisconnected(f"cannot open video source {self.source!r}", device=self.name)
        if self.manual_exposure is not None:
            cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, float(self.manual_exposure))
        self.cap = cap

    def close(self) -> None:
        if self.cap is not None and isinstance(self.source, (int, str)):
            self.cap.release()
        self.cap = None

    def _driver_value(self, t: float) -> float:
        return {"s": t, "ms": t * 1e3, "100us": t * 1e4, "log2": math.log2(t)}[self.units]

    def bracket(self) -> list[np.ndarray]:
        """One image per exposure, ``(H, W, 3) uint8`` (grey sources replicated)."""
        import cv2

        if self.cap is None:
            raise CameraDisconnected("the camera is not open", device=self.name, fix="call open() first")
        out = []
        for t in self.exposures:
            self.cap.set(cv2.CAP_PROP_EXPOSURE, self._driver_value(float(t)))
            img = None
            for _ in range(self.flush + 1):
                ok, img = self.cap.read()
                if not ok or img is None:
                    raise CameraTimeout(f"no image from {self.source!r} at exposure {t:g} s", device=self.name)
            img = np.asarray(img)
            if img.dtype != np.uint8:
                raise FrameError(f"the source gives {img.dtype} images; bracketing merges 8-bit ones",
                                 f"camera {self.source!r}", "use the folder camera for HDR sources")
            if img.ndim == 2:
                img = np.repeat(img[:, :, None], 3, axis=2)
            if out and img.shape != out[0].shape:
                raise FrameError(f"image size changed within a bracket: {img.shape} after {out[0].shape}",
                                 f"camera {self.source!r}")
            out.append(np.ascontiguousarray(img))
        return out

    def calibrate_response(self, brackets: list[list[np.ndarray]] | None = None, samples: int = 300,
                           lambda_: float = 10.0, save: str | Path | None = None) -> np.ndarray:
        """Recover the response ``(256, 1, 3) float32`` from a bracket of a static, textured scene (one
        taken now when ``brackets`` is None; several are concatenated). Saved as ``.npy`` if ``save``."""
        import cv2

        imgs = [i for b in (brackets or [self.bracket()]) for i in b]
        times = np.tile(self.exposures, len(imgs) // len(self.exposures))
        if self.method == "debevec":
            cal = cv2.createCalibrateDebevec(samples=int(samples), lambda_=float(lambda_), random=False)
        else:
            cal = cv2.createCalibrateRobertson()
        resp = np.asarray(cal.process(imgs, times), np.float32)
        resp = np.where(np.isfinite(resp) & (resp > 0), resp, np.float32(1e-6)).astype(np.float32)
        self.response = resp
        if save is not None:
            from ..fsutil import atomic_save_npy

            atomic_save_npy(save, resp)
        return resp

    def merge(self, images: list[np.ndarray]) -> tuple[np.ndarray, dict]:
        """Bracket -> ``(H, W, 3) float32`` linear radiance (x ``value_scale``) and metadata."""
        import cv2

        if self.response is None:
            self.calibrate_response([images])
        m = cv2.createMergeDebevec() if self.method == "debevec" else cv2.createMergeRobertson()
        hdr = _clean(m.process(images, self.exposures, self.response)) * np.float32(self.value_scale)
        sat = float(np.mean(images[0].max(axis=2) >= 250))      # clipped even at the shortest exposure
        dark = float(np.mean(images[-1].max(axis=2) <= 5))      # black even at the longest
        return hdr, {"exposures_s": self.exposures.tolist(), "method": self.method, "saturated_fraction": sat,
                     "underexposed_fraction": dark}

    def capture(self, request: CaptureRequest) -> Capture:
        hdr, meta = self.merge(self.bracket())
        return Capture(hdr.mean(axis=2).astype(np.float32), meta)

    def capture_lit(self, request: CaptureRequest) -> Capture:
        hdr, meta = self.merge(self.bracket())
        return Capture(np.ascontiguousarray(hdr[:, :, ::-1]), meta)        # OpenCV's BGR -> RGB


# ------------------------------------------------------------------------------------------- folder

class FolderCamera:
    """Frames from vendor HDR software that drops one EXR per frame into ``folder``.

    A capture waits for a file matching ``pattern`` that was not there before, whose size stopped changing
    for ``stable_s`` and that decodes; ``discard`` new files are skipped first (exposed while the galvo
    still moved, for free-running software); ``consume = "delete"`` removes used files. Channel ``Y`` is
    read if present, else the mean of R, G, B (``channel`` forces one).
    """

    def __init__(self, folder, pattern: str = "*.exr", timeout_s: float = CAMERA_TIMEOUT_S,
                 stable_s: float = CAMERA_FOLDER_STABLE_S, poll_s: float = CAMERA_FOLDER_POLL_S,
                 channel: str | None = None, discard: int = 0, consume: str = "keep", name: str = "camera"):
        if consume not in ("keep", "delete"):
            raise InputError(f"consume {consume!r} is not 'keep' or 'delete'", "[camera]")
        self.folder, self.pattern, self.name = Path(folder), pattern, name
        self.timeout_s, self.stable_s, self.poll_s = float(timeout_s), float(stable_s), float(poll_s)
        self.channel, self.discard, self.consume = channel, int(discard), consume
        self._seen: set[str] = set()

    def open(self) -> None:
        if not self.folder.is_dir():
            raise CameraDisconnected(f"frame folder {self.folder} does not exist", device=self.name,
                                     fix="start the vendor software and set [camera] folder in rig.toml")
        self._seen = {p.name for p in self.folder.glob(self.pattern)}

    def close(self) -> None:
        return None

    def _new(self) -> list[Path]:
        files = [p for p in self.folder.glob(self.pattern) if p.name not in self._seen and not p.name.startswith(".")]
        def mtime(p):
            try:
                return p.stat().st_mtime_ns
            except FileNotFoundError:
                return 0
        return sorted(files, key=lambda p: (mtime(p), p.name))

    def _read(self, path: Path) -> dict[str, np.ndarray] | None:
        from ..capture.exr import read_exr

        try:
            s1 = path.stat().st_size
            time.sleep(self.stable_s)
            if path.stat().st_size != s1 or s1 == 0:
                return None
            return read_exr(path)
        except (FileNotFoundError, FrameError):
            return None                                   # still being written (or gone): wait

    def _next(self) -> tuple[Path, dict[str, np.ndarray]]:
        deadline = time.monotonic() + self.timeout_s
        skip = self.discard
        while True:
            for p in self._new():
                ch = self._read(p)
                if ch is None:
                    continue
                self._seen.add(p.name)
                if self.consume == "delete":
                    p.unlink(missing_ok=True)
                if skip > 0:
                    skip -= 1
                    continue
                return p, ch
            if time.monotonic() > deadline:
                raise CameraTimeout(f"no new complete {self.pattern} in {self.folder} within {self.timeout_s:g} s",
                                    device=self.name)
            time.sleep(self.poll_s)

    def _grey(self, p: Path, ch: dict[str, np.ndarray]) -> np.ndarray:
        name = self.channel or ("Y" if "Y" in ch else None)
        if name is not None:
            if name not in ch:
                raise FrameError(f"channel {name!r} missing (has {sorted(ch)})", str(p), "set [camera] channel")
            return ch[name]
        if all(c in ch for c in "RGB"):
            return (ch["R"] + ch["G"] + ch["B"]) / np.float32(3.0)
        raise FrameError(f"no Y or R, G, B channels (has {sorted(ch)})", str(p), "set [camera] channel")

    def capture(self, request: CaptureRequest) -> Capture:
        p, ch = self._next()
        return Capture(_clean(self._grey(p, ch)), {"file": p.name})

    def capture_lit(self, request: CaptureRequest) -> Capture:
        p, ch = self._next()
        rgb = np.stack([ch[c] for c in "RGB"], -1) if all(c in ch for c in "RGB") else \
            np.repeat(self._grey(p, ch)[:, :, None], 3, axis=2)
        return Capture(_clean(rgb), {"file": p.name})


# ------------------------------------------------------------------------------------------- virtual

class VirtualCamera:
    """The virtual rig's camera, triggered like a real one: it asks the simulated devices where they
    physically are and renders that (:class:`disco_core.simulate.rig_frame.FrameRenderer`).

    ``turntable`` needs ``physical_angle_deg()`` (a :class:`~.simulators.GrblSimulator`), ``projector``
    ``physical_state()`` (a :class:`~.simulators.ProjectorSimulator`); ``invert``: the turntable's
    rig.toml ``invert`` (controller sign).
    """

    simulated = True

    def __init__(self, scene, turntable, projector, invert: bool = False, name: str = "camera"):
        from ..simulate.rig_frame import FrameRenderer

        self.scene, self.name = scene, name
        self.renderer = FrameRenderer(scene)
        self.turntable, self.projector, self.sign = turntable, projector, -1.0 if invert else 1.0

    def open(self) -> None:
        return None

    def close(self) -> None:
        return None

    def _state(self):
        angle = self.sign * float(self.turntable.physical_angle_deg())
        st = self.projector.physical_state()
        return angle, (math.radians(st["x_deg"]), math.radians(st["y_deg"])), st["emitting"], st

    def capture(self, request: CaptureRequest) -> Capture:
        angle, defl, emitting, st = self._state()
        img = self.renderer.render(request.camera_index, angle, defl, emitting, request.t_s, request.key)
        return Capture(img, {"turntable_deg": angle, "deflection_deg": (st["x_deg"], st["y_deg"]),
                             "emitting": emitting, "moving": bool(st["moving"])})

    def capture_lit(self, request: CaptureRequest) -> Capture:
        angle, _, emitting, _ = self._state()
        return Capture(_clean(self.renderer.render_lit(request.camera_index, angle)),
                       {"turntable_deg": angle, "emitting": emitting})


# ------------------------------------------------------------------------------------------- rig.toml

#: simulated rigs reachable by a ``driver = "virtual"`` camera, by turntable port (see attach_simulators)
_ATTACHED: dict[str, object] = {}


def _port_key(port: str) -> str:
    return port if "://" in port else os.path.abspath(port)


def attach_simulators(sims) -> None:
    """Make a running :class:`~.simulators.SimulatedRig` (in this process) visible to ``driver =
    "virtual"`` cameras whose rig.toml points at its ports."""
    _ATTACHED[_port_key(sims.turntable.url)] = sims


def detach_simulators(sims) -> None:
    _ATTACHED.pop(_port_key(sims.turntable.url), None)


_KEYS = {"driver", "source", "exposures_s", "response", "method", "exposure_units", "flush_frames",
         "value_scale", "manual_exposure", "folder", "pattern", "timeout_s", "stable_s", "poll_s", "channel",
         "discard", "consume", "scene"}


def open_camera(table: dict | None, rig_config=None, plan=None, base: Path | None = None) -> Camera:
    """Build (not open) the camera that rig.toml's ``[camera]`` table describes (see docs/rig.md).

    ``driver = "virtual"`` renders the plan's (or ``scene = ...``) scene for the simulators attached with
    :func:`attach_simulators` on rig.toml's ports.
    """
    t = dict(table or {})
    where = f"{getattr(rig_config, 'source', None) or 'rig.toml'} [camera]"
    unknown = sorted(set(t) - _KEYS)
    if unknown:
        raise SchemaError(f"unknown keys {unknown}", where, f"known keys: {sorted(_KEYS)}")
    base = Path(base) if base is not None else (Path(rig_config.source).resolve().parent
                                                if getattr(rig_config, "source", None) else Path("."))
    driver = t.pop("driver", None)

    def path(p):
        return p if Path(p).is_absolute() else str(base / p)
    if driver == "opencv":
        if "response" in t:
            t["response"] = path(t["response"])
        allowed = {"source", "exposures_s", "response", "method", "exposure_units", "flush_frames", "value_scale",
                   "manual_exposure"}
        return OpenCVCamera(**{k: v for k, v in t.items() if k in allowed})
    if driver == "folder":
        if "folder" not in t:
            raise SchemaError("a folder camera needs folder = \"/path/to/the/vendor/output\"", where)
        allowed = {"folder", "pattern", "timeout_s", "stable_s", "poll_s", "channel", "discard", "consume"}
        t["folder"] = path(t["folder"])
        return FolderCamera(**{k: v for k, v in t.items() if k in allowed})
    if driver == "virtual":
        from ..simulate.scene import load_scene

        scene_path = path(t["scene"]) if "scene" in t else getattr(plan, "scene_path", None)
        if scene_path is None:
            raise SchemaError("a virtual camera needs a scene: [camera] scene = \"scene.toml\" or a plan made "
                              "by `disco plan SCENE`", where)
        port = _port_key(rig_config.turntable.port) if rig_config is not None else None
        sims = _ATTACHED.get(port)
        if sims is None:
            raise InputError(f"no device simulators of this process serve {port}", where,
                             "use `disco acquire PLAN --simulate` (starts them), or attach_simulators() in Python")
        return VirtualCamera(load_scene(scene_path), sims.turntable, sims.projector,
                             invert=bool(rig_config.turntable.invert))
    raise SchemaError(f"[camera] driver = {driver!r}", where, "use driver = \"opencv\", \"folder\" or \"virtual\"")


__all__ = ["Camera", "CameraDisconnected", "CameraError", "CameraTimeout", "Capture", "CaptureRequest",
           "FolderCamera", "OpenCVCamera", "VirtualCamera", "attach_simulators", "detach_simulators",
           "open_camera"]
