"""Online processing: the scan is resampled while it is acquired (paper §5's single streaming pass over
the frames, run as the frames arrive), so a scan is a model minutes after its last frame
(``disco acquire --process BUNDLE``).

:class:`OnlineResampler` is told of every committed capture (``committed(item)``, called by the
acquisition runner after the frame's journal line is on disk). A background thread resamples the views in
the capture's view order with the same code and the same batches as an offline run
(:func:`.resample.resample_view`, batches of ``ResampleOptions.batch`` frames per colour): a batch is read
from its committed files — the stored values, as offline — once its last frame is committed. After each
view the running :class:`~.resample.ResampleState` is checkpointed in ``<bundle>.work/online/``: written
atomically, read back by a restricted unpickler (:func:`~disco_core.fsutil.load_state`), keyed on a
fingerprint of the capture's views, the mesh and the options. So an interrupted scan resumed with ``--resume --process`` continues from the last finished view, reading the
frames committed before the crash from their files. Because the views are added one after another into one
state, exactly as offline, **the resampled sums equal an offline run's bit for bit**, interrupted or not
(``tests/core/test_online.py``).

When the acquisition ends, :meth:`OnlineResampler.process` runs the rest of the pipeline
(:func:`.pipeline.process_capture` with this resampler as its engine: hole filling, the second pass,
closure). Those stages read the accepted frames again, so the raw frames stay on disk until the model is
written; then laser frames are deleted unless ``keep_frames`` (lit images, journal and manifest stay; the
manifest records the deletion so that ``disco validate`` does not call the capture broken).

The resampling mesh and mode follow the pipeline's options: the prior-residual estimator resamples onto its
transport mesh (:func:`.transport.choose_transport`, from the capture's geometry alone) with a sample store;
the paper's estimator splats onto the capture's mesh. Where the pipeline asks for something else (the
exit factor's second resampling on the user's mesh), it resamples from the files as offline.
"""
from __future__ import annotations

import hashlib
import json
import queue
import threading
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from ..capture.dataset import CaptureDataset
from ..errors import DiscoError, ProcessingError
from ..fsutil import atomic_write_json, load_state, read_json, save_state

#: seconds the resampling thread waits for a commit before it checks for a stop request
_POLL_S = 0.2


class OnlineResampler:
    """Resample a capture as it is acquired (module docstring). ``capture``: the capture folder (its manifest
    and mesh written, as ``disco acquire`` does before the first frame); ``bundle``: the model to make;
    ``options``: :class:`~.pipeline.ProcessOptions`."""

    def __init__(self, capture: str | Path, bundle: str | Path, options=None):
        from .pipeline import ProcessOptions

        self.capture, self.bundle = Path(capture), Path(bundle)
        self.options = options or ProcessOptions()
        self.work = self.bundle.with_name(self.bundle.name + ".work") / "online"
        self._committed: set[tuple] = set()
        self._cv = threading.Condition()
        self._stop = False
        self._error: BaseException | None = None
        self._thread: threading.Thread | None = None
        self.state = None
        self.stats: dict = {"views_resumed": 0, "views_resampled": 0, "frames_waited_s": 0.0}

    # ------------------------------------------------------------------------------------------ setup
    def _resample_target(self, ds):
        """``(mesh, splat, samples)`` the pipeline's options resample onto (module docstring)."""
        g = self.options.global_term
        g.check()
        if g.estimator == "paper":
            return ds.mesh, True, False
        from .transport import choose_transport

        return choose_transport(ds, ds.mesh, g.resolution, g.edge_per_spacing).mesh, True, True

    def _fingerprint(self, ds, mesh) -> str:
        raw = {k: v for k, v in ds.manifest.raw.items() if k != "acquisition"}  # "complete" is set at the end
        h = hashlib.sha256(json.dumps(raw, sort_keys=True, default=str).encode())
        h.update(np.ascontiguousarray(mesh.vertices).tobytes())
        h.update(np.ascontiguousarray(mesh.faces).tobytes())
        h.update(json.dumps(asdict(self.options.resample), sort_keys=True, default=str).encode())
        return h.hexdigest()

    def start(self) -> "OnlineResampler":
        """Load the checkpoint of an interrupted run (if it matches), take the frames already committed from
        the journal, and start the resampling thread."""
        from .resample import ResampleState
        from .spot_samples import SpotSamples

        self.ds = ds = CaptureDataset(self.capture)
        self.mesh, splat, samples = self._resample_target(ds)
        self.fp = self._fingerprint(ds, self.mesh)
        self.state = self._load()
        if self.state is None:
            self.state = ResampleState(self.mesh.n_vertices, None, splat, SpotSamples() if samples else None)
        else:
            self.stats["views_resumed"] = len(self.state.views)
        for e in self._journal():
            if "event" not in e and {"view", "color", "laser"} <= set(e):  # a laser frame's line
                self._committed.add((int(e["view"]), str(e["color"]), int(e["laser"])))
        self._thread = threading.Thread(target=self._run, name="disco-online-resample", daemon=True)
        self._thread.start()
        return self

    def _journal(self) -> list[dict]:
        try:
            return self.ds.journal()
        except Exception:  # no journal yet: nothing committed
            return []

    # ------------------------------------------------------------------------------------------ checkpoint
    def _load(self):
        meta = self.work / "state.json"
        if not meta.is_file():
            return None
        try:
            m = read_json(meta)
            if m.get("fingerprint") != self.fp:
                return None
            state = load_state(self.work / "state.pkl")  # refuses anything but arrays and our classes
        except DiscoError:
            return None
        if state.views != [v.index for v in self.ds.views[:len(state.views)]]:
            return None
        return state

    def _save(self) -> None:
        self.work.mkdir(parents=True, exist_ok=True)
        save_state(self.work / "state.pkl", self.state)
        atomic_write_json(self.work / "state.json", {"fingerprint": self.fp, "views": list(self.state.views),
                                                     "t_wall": round(time.time(), 3)})

    # ------------------------------------------------------------------------------------------ frames in
    def committed(self, item) -> None:
        """The acquisition committed ``item`` (a :class:`~disco_core.rig.plan.Item`): its frame is on disk.
        Starts the resampler on the first call (the capture's manifest exists by then); never raises — an
        error stops the online resampling and is reported by :meth:`wait`, the acquisition goes on."""
        if self._thread is None and self._error is None:
            try:
                self.start()
            except Exception as exc:
                self._error = exc
        if getattr(item, "kind", None) != "frame":
            return
        with self._cv:
            self._committed.add((int(item.view), str(item.color), int(item.laser)))
            self._cv.notify_all()

    def _wait(self, keys: list[tuple]) -> None:
        t = time.perf_counter()
        with self._cv:
            while not all(k in self._committed for k in keys):
                if self._stop:
                    raise _Stopped()
                self._cv.wait(_POLL_S)
        self.stats["frames_waited_s"] += time.perf_counter() - t

    def _frames(self, view):
        """The view's batches as :func:`.stream.view_frames` gives them offline, each once it is committed."""
        batch = int(self.options.resample.batch)
        for ci, color in enumerate(self.ds.manifest.colors):
            lasers = view.lasers
            for s in range(0, lasers.size, batch):
                idx = lasers[s:s + batch]
                self._wait([(view.index, color, int(l)) for l in idx])
                yield ci, idx, self.ds.read_frames(view.index, color, idx)

    def _run(self) -> None:
        from .resample import _setup, resample_view

        try:
            setup = _setup(self.ds, self.options.resample)
            for view in self.ds.views[len(self.state.views):]:
                resample_view(self.ds, view, self.mesh, self.options.resample, self.state, setup,
                              frames=self._frames(view))
                if self.state.sink is not None:
                    self.state.sink.close()
                self.stats["views_resampled"] += 1
                self._save()
        except _Stopped:
            pass
        except BaseException as exc:  # handed to the caller at finish()
            self._error = exc

    # ------------------------------------------------------------------------------------------ the end
    def stop(self) -> None:
        """Stop the thread (an interrupted acquisition); finished views stay checkpointed."""
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=60)

    def wait(self, timeout_s: float | None = None) -> None:
        """Wait for the last view (the acquisition is complete); re-raises the thread's error."""
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                raise ProcessingError("online resampling did not finish", str(self.capture),
                                      "are all frames of the plan committed? resume the acquisition")
        if self._error is not None:
            raise ProcessingError(f"online resampling failed: {type(self._error).__name__}: {self._error}",
                                  str(self.capture), "process the capture offline with `disco process`") \
                from self._error

    def resample_state(self, ds, options, mesh, splat: bool, samples: bool, workdir=None, progress=None):
        """The finished state, for :func:`.resample.resample_capture` (the pipeline's engine), when asked for
        what was resampled online; else None (the caller resamples from the files)."""
        self.wait()
        s = self.state
        same = (s is not None and Path(ds.root).resolve() == self.capture.resolve() and options == self.options.resample
                and mesh.n_vertices == self.mesh.n_vertices and np.array_equal(mesh.vertices, self.mesh.vertices)
                and np.array_equal(mesh.faces, self.mesh.faces) and bool(splat) == (s.glob is not None)
                and bool(samples) == (s.sink is not None))
        if not same:
            return None
        if progress is not None:
            total = 3 * sum(int(v.lasers.size) for v in ds.views)
            progress(total, total)
        return s

    def process(self, progress=None) -> dict:
        """The rest of the pipeline on the online resampling; then the laser frames are deleted unless
        ``options.keep_frames`` is set (module docstring). Returns the pipeline's statistics."""
        from .pipeline import process_capture

        if self._thread is None and self._error is None:
            self.start()  # nothing was committed in this session (a resumed, complete acquisition)
        self.wait()
        t = time.perf_counter()
        stats = process_capture(self.capture, self.bundle, self.options, progress=progress, engine=self)
        stats["online"] = dict(self.stats, after_last_frame_s=time.perf_counter() - t)
        return stats


def discard_frames(capture: str | Path) -> int:
    """Delete a finished capture's laser and reference frames (its model is made); the manifest records it
    (``acquisition.frames = "discarded"``). Returns the files deleted."""
    root = Path(capture)
    n = 0
    for p in sorted((root / "frames").glob("v*/*.exr")):
        p.unlink()
        n += 1
    man = root / "manifest.json"
    raw = read_json(man)
    raw.setdefault("acquisition", {})["frames"] = "discarded"
    atomic_write_json(man, raw)
    return n


class _Stopped(Exception):
    """The resampling thread was asked to stop."""


__all__ = ["OnlineResampler", "discard_frames"]
