"""Laser drift: monitored by revisiting a reference spot during the scan, corrected in processing (paper
§9.1: "the observed intensity drift due to thermal effects lead currently to color artifacts ... These
issues can be solved by ... monitoring and calibrating for the variations"; §4.4 assumes constant power).

**Monitoring.** During each colour of each view the laser revisits a reference spot every ``N`` laser
frames (``manifest["reference"]``, ``ref`` journal entries with their time ``t_s``; docs/formats.md,
"Reference frames"). Each reference frame's spot is summed over a window (:mod:`.photometric`), so
``S_c(t) = G * W_c * P_c * d_c(t)`` with ``d_c`` the drift of laser ``c``, ``W_c`` the camera's response
and ``G`` the geometry of the reference.

**Estimation** (:func:`estimate_drift`). With a lab-fixed, spectrally flat reference target
(``reference.target = "tile"``, what the virtual rig simulates) ``G`` is the same for every turntable angle
of a camera position and the same for all colours, so per camera position ``q``::

    d_c(t) / d_c(t_c0) = S_c(t) / S_c(t_c0) / gamma_q

``t_c0`` is the first reference of colour ``c`` in the scan (the white-balance measurement, which
:func:`white_balance_from_reference` takes from the same frames, so drift and white balance share one
gauge) and ``gamma_q`` the achromatic change of ``G`` when the camera moved, estimated from the continuity
of the colour-mean drift across the move (a line fitted on each side, both evaluated at the middle of the
move). An error in ``gamma_q`` scales brightness only, never colour. Between references the curve is a
PCHIP interpolation of ``log d`` over time (no overshoot; the revisits are seconds apart, the drift's
time scale minutes). With references on the object itself (no ``target``, or ``"object"``: each view's
spot differs in geometry *and* colour), only the drift within each (view, colour) segment can be known:
each segment is referred to its first revisit and the drift between segments stays uncorrected (measured
in docs/calibration.md; place a small grey tile in the scene for the full correction).

**Correction** (:class:`FrameGains`, the one hook in :func:`disco_core.process.resample.resample_capture`):
a frame taken at ``t`` saw the power ``P_c d_c(t)``; its samples are multiplied by ``1 / d_c(t)``. The
estimate is stored in the manifest (``drift_correction``) by ``disco calibrate drift --update``, together
with the white balance from the same reference frames.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.interpolate import PchipInterpolator

from ..capture.dataset import CaptureDataset
from ..constants import CHANNELS, DRIFT_CONTINUITY_REFS
from ..errors import SchemaError
from ..fsutil import read_json, safe_join
from .common import CalibrationError
from .photometric import WhiteBalance, integrated_signal, spot_window

#: the manifest key that holds the drift correction
MANIFEST_KEY = "drift_correction"


@dataclass
class ReferenceSignals:
    """The integrated reference-spot signal of every reference frame, in journal (acquisition) order."""

    view: np.ndarray  # (m,) int64
    camera: np.ndarray  # (m,) int64 camera position of the view
    color: np.ndarray  # (m,) int64 channel index
    n: np.ndarray  # (m,) int64 revisit number within (view, colour)
    t_s: np.ndarray  # (m,) float64 acquisition time
    signal: np.ndarray  # (m,) float64 frame units x pixels
    target: str  # "tile" (lab-fixed, spectrally flat) or "object"


def _ref_entries(ds: CaptureDataset) -> list[dict]:
    out = [e for e in ds.journal() if e.get("event") == "ref" and "file" in e]
    if not out:
        raise CalibrationError("the capture has no reference frames", str(ds.root),
                               "capture with drift monitoring: [reference] every = N in the plan, or the "
                               "laser_drift effect in a virtual-rig scene")
    return out


def reference_signals(dataset) -> ReferenceSignals:
    """Read and integrate every reference frame of a capture (``dataset``: folder or CaptureDataset)."""
    from ..capture.exr import read_frame

    ds = dataset if isinstance(dataset, CaptureDataset) else CaptureDataset(dataset)
    ref = ds.manifest.raw.get("reference")
    if not isinstance(ref, dict):
        raise CalibrationError("the manifest has no 'reference' entry", str(ds.root / "manifest.json"),
                               "capture with drift monitoring enabled")
    target = str(ref.get("target", "object"))
    entries = _ref_entries(ds)
    views = ds.views
    cidx = {c: i for i, c in enumerate(ds.manifest.colors)}
    frames, meta = [], []
    for e in entries:
        v = int(e["view"])
        if not 0 <= v < len(views) or str(e.get("channel")) not in cidx:
            raise SchemaError(f"reference entry {e!r:.100} names an unknown view or colour", str(ds.root / "journal.jsonl"))
        cam = views[v].camera
        frames.append(read_frame(safe_join(ds.root, e["file"], str(ds.root)), (cam.height, cam.width)))
        meta.append((v, views[v].camera_index, cidx[str(e["channel"])], int(e.get("n", 0)), float(e["t_s"])))
    meta = np.array(meta, dtype=np.float64)
    view, camera, color = (meta[:, i].astype(np.int64) for i in range(3))
    signal = np.empty(len(frames))
    # one window per camera position (tile) or view (object spot), from the normalised mean of its frames
    group = camera if target == "tile" else view
    for g in np.unique(group):
        sel = np.flatnonzero(group == g)
        mean = sum(frames[i] / max(float(frames[i].max()), 1e-30) for i in sel)
        centre, radius = spot_window(mean)
        for i in sel:
            signal[i] = integrated_signal(frames[i], centre, radius)
    bad = np.flatnonzero(~(signal > 0))
    if bad.size:
        e = entries[int(bad[0])]
        raise CalibrationError(f"{bad.size} reference frames show no spot above the background", e["file"],
                               "check the reference spot's deflection and that the laser was on")
    return ReferenceSignals(view, camera, color, meta[:, 3].astype(np.int64), meta[:, 4], signal, target)


@dataclass
class DriftEstimate:
    """Relative laser power ``factor`` at reference times ``t_s`` per colour (1 at the colour's first
    reference), interpolated by :meth:`__call__`."""

    t_s: list  # per colour: (n_c,) float64 sorted times
    factor: list  # per colour: (n_c,) float64
    target: str
    gauge: dict = field(default_factory=dict)  # camera position -> gamma (achromatic), tile only
    segments: bool = False  # True: on-object references, only within (view, colour) segments

    def __call__(self, color: int, t) -> np.ndarray:
        """Relative power ``(n,)`` of colour ``color`` at times ``t (n,)`` seconds (constant beyond the
        first and last reference)."""
        ts, f = self.t_s[color], self.factor[color]
        t = np.asarray(t, float)
        if len(ts) == 1:
            return np.full(t.shape, float(f[0]))
        tt = np.clip(t, ts[0], ts[-1])
        return np.exp(PchipInterpolator(ts, np.log(f))(tt))

    def to_dict(self) -> dict:
        return {"method": "reference spot, PCHIP of log(power) over time", "target": self.target,
                "segments": bool(self.segments),
                "gauge": {str(k): float(v) for k, v in self.gauge.items()},
                "colors": {c: {"t_s": [round(float(x), 4) for x in self.t_s[i]],
                               "factor": [float(x) for x in self.factor[i]]} for i, c in enumerate(CHANNELS)},
                "applies_to": "laser frames: effective power = power_mw * factor(t_s of the frame's journal entry)"}

    @staticmethod
    def from_dict(d: dict, where: str = "drift_correction") -> "DriftEstimate":
        try:
            cols = d["colors"]
            ts = [np.asarray(cols[c]["t_s"], float) for c in CHANNELS]
            fs = [np.asarray(cols[c]["factor"], float) for c in CHANNELS]
        except (KeyError, TypeError, ValueError) as exc:
            raise SchemaError(f"malformed drift correction: {exc}", where, "re-run `disco calibrate drift`") from exc
        for t, f in zip(ts, fs):
            if t.ndim != 1 or t.shape != f.shape or t.size == 0 or not np.all(np.isfinite(t)) \
                    or not np.all(f > 0) or np.any(np.diff(t) <= 0):
                raise SchemaError("drift correction needs increasing times and positive factors per colour", where,
                                  "re-run `disco calibrate drift`")
        return DriftEstimate(ts, fs, str(d.get("target", "tile")), {int(k): float(v) for k, v in d.get("gauge", {}).items()},
                             bool(d.get("segments", False)))


def _line_at(t: np.ndarray, y: np.ndarray, at: float) -> float:
    """Least-squares line through ``(t, y)`` evaluated at ``at`` (the mean for a single point)."""
    if len(t) < 2 or float(np.ptp(t)) <= 0:
        return float(np.mean(y))
    a, b = np.polyfit(t - t.mean(), y, 1)
    return float(a * (at - t.mean()) + b)


def estimate_drift(refs: ReferenceSignals, continuity_refs: int = DRIFT_CONTINUITY_REFS) -> DriftEstimate:
    """The drift of each laser from the reference signals (module docstring). Returns :class:`DriftEstimate`."""
    y = np.log(refs.signal)
    logd = np.full(len(y), np.nan)
    gauge: dict = {}
    if refs.target == "tile":
        y0 = np.array([y[np.flatnonzero(refs.color == c)[0]] if np.any(refs.color == c) else np.nan for c in range(3)])
        if not np.all(np.isfinite(y0)):
            raise CalibrationError("a laser colour has no reference frame", "estimate_drift",
                                   "every colour of every view needs its reference revisits")
        order = []  # camera positions in the order the scan visited them
        for q in refs.camera:
            if not order or order[-1] != q:
                if q in order:
                    raise CalibrationError(f"camera position {q} was left and visited again", "estimate_drift",
                                           "the drift gauge chain needs each camera position's views in one block")
                order.append(int(q))
        for i, q in enumerate(order):
            sel = refs.camera == q
            rel = y - y0[refs.color]
            if i == 0:
                g = 0.0
            else:
                prev = refs.camera == order[i - 1]
                t_mid = 0.5 * (refs.t_s[prev].max() + refs.t_s[sel].min())
                diffs = []
                for c in range(3):
                    a = np.flatnonzero(prev & (refs.color == c))[-continuity_refs:]
                    b = np.flatnonzero(sel & (refs.color == c))[:continuity_refs]
                    if len(a) and len(b):
                        diffs.append(_line_at(refs.t_s[b], rel[b], t_mid) - _line_at(refs.t_s[a], logd[a], t_mid))
                g = float(np.mean(diffs)) if diffs else 0.0
            gauge[q] = float(np.exp(g))
            logd[sel] = rel[sel] - g
        segments = False
    else:  # references on the object: each (view, colour) segment on its own
        for v in np.unique(refs.view):
            for c in range(3):
                s = np.flatnonzero((refs.view == v) & (refs.color == c))
                if len(s):
                    logd[s] = y[s] - y[s[0]]
        segments = True
    ts, fs = [], []
    for c in range(3):
        s = np.flatnonzero(refs.color == c)
        o = np.argsort(refs.t_s[s], kind="stable")
        t, f = refs.t_s[s][o], np.exp(logd[s][o])
        keep = np.concatenate([[True], np.diff(t) > 0])
        ts.append(t[keep])
        fs.append(f[keep])
    return DriftEstimate(ts, fs, refs.target, gauge, segments)


def white_balance_from_reference(refs: ReferenceSignals, power_mw) -> WhiteBalance:
    """White balance (§4.4) from the first reference frame of each colour: with a spectrally flat,
    lab-fixed reference tile these are the white-target measurement, and they are the gauge of
    :func:`estimate_drift`."""
    if refs.target != "tile":
        raise CalibrationError("the reference spot is on the object, not on a white target", "white balance",
                               "measure the white balance with `disco calibrate white-balance IMAGES`")
    first = [np.flatnonzero(refs.color == c)[0] for c in range(3)]
    p = np.asarray(power_mw, float)
    s = refs.signal[first]
    return WhiteBalance((s[1] / p[1]) / (s / p), s, p)


# ------------------------------------------------------------------------------------------------ correction

def frame_times(dataset) -> dict:
    """Acquisition times of the laser frames from the journal: ``{(view, colour index): (lasers (k,) int64
    sorted, t_s (k,) float64)}``."""
    ds = dataset if isinstance(dataset, CaptureDataset) else CaptureDataset(dataset)
    colors = ds.manifest.colors
    acc: dict = {}
    for e in ds.journal():
        if "seq" in e and "t_s" in e and str(e.get("color")) in colors:
            acc.setdefault((int(e["view"]), colors.index(str(e["color"]))), []).append((int(e["laser"]), float(e["t_s"])))
    times = {}
    for k, rows in acc.items():
        a = np.array(rows)
        o = np.argsort(a[:, 0], kind="stable")
        times[k] = (a[o, 0].astype(np.int64), a[o, 1])
    return times


class FrameGains:
    """Per-frame gains ``1 / d_c(t)`` for resampling, from a manifest's ``drift_correction`` and the
    journal's frame times. ``gains(view, color index, lasers (b,)) -> (b,) float64``."""

    def __init__(self, estimate: DriftEstimate, times: dict):
        self.estimate, self.times = estimate, times

    @staticmethod
    def from_dataset(dataset) -> "FrameGains | None":
        """``None`` when the manifest holds no drift correction (then nothing changes)."""
        ds = dataset if isinstance(dataset, CaptureDataset) else CaptureDataset(dataset)
        d = ds.manifest.raw.get(MANIFEST_KEY)
        if d is None:
            return None
        where = f"{ds.root / 'manifest.json'} {MANIFEST_KEY}"
        if not isinstance(d, dict):
            raise SchemaError("drift_correction must be an object", where, "re-run `disco calibrate drift`")
        return FrameGains(DriftEstimate.from_dict(d, where), frame_times(ds))

    def __call__(self, view: int, color: int, lasers) -> np.ndarray:
        lasers = np.asarray(lasers, np.int64)
        key = (int(view), int(color))
        if key not in self.times:
            raise SchemaError(f"no journal times for view {view}, colour {CHANNELS[color]}", "journal.jsonl",
                              "the drift correction needs the journal of the capture")
        ls, ts = self.times[key]
        i = np.clip(np.searchsorted(ls, lasers), 0, len(ls) - 1)
        if np.any(ls[i] != lasers):
            raise SchemaError(f"laser frames without a journal time in view {view}", "journal.jsonl",
                              "the drift correction needs every frame's t_s")
        return 1.0 / self.estimate(int(color), ts[i])


# ------------------------------------------------------------------------------------------------ evaluation

def truth_drift(truth_dir: str | Path):
    """The virtual rig's true drift curves (``truth.json``): a list of 3 ``effects.DriftCurve`` or None."""
    from ..simulate.effects import DriftCurve

    info = read_json(Path(truth_dir) / "truth.json")
    d = info.get("drift")
    if not d:
        return None
    return [DriftCurve(l["name"], float(l["amplitude"]), float(l["period_s"]), float(l["phase"])) for l in d["lasers"]]


def colour_errors(dataset, truth_curves, estimate: DriftEstimate | None = None,
                  white_balance=None) -> dict:
    """Colour error of every (view, laser position) against the drift-free truth: the effective gain of
    channel ``c`` relative to green, ``m_c / m_g - 1`` with ``m_c = wb_c d_c(t_c) / d̂_c(t_c)`` (``d`` true,
    ``d̂`` estimated; ``estimate=None``: no correction, ``d̂ = 1``). Returns RMS / p95 / max over frames of
    ``max(|r/g - 1|, |b/g - 1|)`` in percent, and the brightness error (green) RMS in percent."""
    ds = dataset if isinstance(dataset, CaptureDataset) else CaptureDataset(dataset)
    times = frame_times(ds)
    wb = np.ones(3) if white_balance is None else np.asarray(white_balance, float)
    errs, bright = [], []
    for v in range(len(ds.views)):
        keys = [(v, c) for c in range(3)]
        if not all(k in times for k in keys):
            continue
        common = times[keys[0]][0]
        for k in keys[1:]:
            common = np.intersect1d(common, times[k][0])
        m = []
        for c in range(3):
            ls, ts = times[(v, c)]
            t = ts[np.searchsorted(ls, common)]
            est = estimate(c, t) if estimate is not None else np.ones(len(t))
            m.append(wb[c] * truth_curves[c](t) / est)
        m = np.array(m)
        errs.append(np.maximum(np.abs(m[0] / m[1] - 1), np.abs(m[2] / m[1] - 1)))
        bright.append(m[1] - 1)
    e = 100 * np.concatenate(errs) if errs else np.zeros(1)
    b = 100 * np.concatenate(bright) if bright else np.zeros(1)
    return {"rms_pct": float(np.sqrt(np.mean(e ** 2))), "p95_pct": float(np.percentile(e, 95)),
            "max_pct": float(e.max()), "brightness_rms_pct": float(np.sqrt(np.mean((b - b.mean()) ** 2))),
            "frames": int(e.size)}


def calibrate_drift(capture, update: bool = False, white_balance: bool = True) -> dict:
    """``disco calibrate drift``: reference signals -> drift estimate (+ white balance from the same frames
    when the reference is a tile and ``white_balance``). ``update``: store both in the manifest (atomically;
    ``drift_correction`` and ``white_balance``), so that ``disco process`` corrects the frames. Returns the
    JSON-ready result."""
    from .common import update_manifest

    ds = capture if isinstance(capture, CaptureDataset) else CaptureDataset(capture)
    refs = reference_signals(ds)
    est = estimate_drift(refs)
    power = [float(l["power_mw"]) for l in ds.manifest.lasers]
    wb = white_balance_from_reference(refs, power) if (white_balance and refs.target == "tile") else None
    out = {"capture": str(ds.root), "reference_frames": int(len(refs.signal)), "target": refs.target,
           "drift_correction": est.to_dict(),
           "range_pct": {c: [float(100 * (est.factor[i].min() - 1)), float(100 * (est.factor[i].max() - 1))]
                         for i, c in enumerate(CHANNELS)}}
    if wb is not None:
        out["white_balance"] = wb.to_dict()
    if update:
        def change(m):
            m[MANIFEST_KEY] = est.to_dict()
            if wb is not None:
                m["white_balance"] = [float(v) for v in wb.white_balance]

        update_manifest(ds.root, change, "drift correction" + (" and white balance" if wb is not None else "")
                        + " from the reference frames (disco calibrate drift)")
        out["updated"] = str(ds.root / "manifest.json")
    return out
