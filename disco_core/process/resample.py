"""Resampling the laser frames into the global term F (paper §6.1, "Data Resampling"; §5 for the
streaming and the per-view precompute; §3.2 for inverting Eq. 1).

For every view (:func:`.precompute.precompute_view`, once) frames are streamed colour by colour in
batches (``CaptureDataset.iter_frames``, decoded one batch ahead in a thread; memory never scales with
the number of frames):

1. **spot** (:func:`.spots.detect_spots`, vectorised over the batch): visible?, integer and sub-pixel
   peak (Gaussian fit on the log of the 3x3 neighbourhood), searched around the projector's predicted
   spot;
2. **hit point**: the camera ray through the sub-pixel peak is cast against the mesh (one
   ``first_hits`` call per batch) -> face, barycentric coordinates, point, and checked against the
   projector's predicted hit: frames that disagree are rejected and counted. The paper uses the
   back-projected peak as the hit (``hit_source="peak"``, tolerance ``hit_tolerance_mm``); the default
   ``"projector"`` takes the hit from the calibrated projector ray and the peak only checks that the
   camera saw that spot (``PROJECTOR_CHECK_FACTOR`` times the tolerance: ``check_tolerance``). Measured
   on the demo cow: relit smooth / spot_flank / back rel. RMSE 0.163 / 0.118 / 0.331 against 0.176 /
   0.126 / 0.325 with the peak, 7749 frames accepted instead of 7537; on one view of the demo without
   noise, F 5-20 mm off the spot p99 error 2.5-5 % against 16-28 % (the peak's hit errors reach
   ~1.5 mm at grazing views; ``test_resample``). A real rig whose projector calibration is worse than
   its cameras' should use ``"peak"``;
3. **samples**: every usable vertex's value — by default (``sampling="hat"``) the hat-function
   projection of the pixels that see its triangle fan (one sparse product per batch, :mod:`.sampling`),
   with ``"bilinear"`` the paper's look-up from its four-pixel stencil (one gather per batch) — ``(b, n)``,
   turned into R_d by inverting Eq. 1 — outside the beam the foreshortening is omitted (§3.2)::

       R_d(x_s, x_r) = pi * value / (value_per_radiance * F_t,o(r) * F_t,i(s) * P_c) * white_balance_c

   (``white_balance`` multiplies after dividing by the power: ``capture.dataset.Manifest``);
4. **splatting** (§6.1: "the incident light ... is assumed to contribute to the three vertices of
   the enclosing triangle. We weight the light according to the barycentric coordinates"): with the
   confidence ``w = conf_view(r) * conf_light(s)`` (cosines of the viewing and incidence angles)::

       num[r, j, c] += w * b_j * sample        den[r, j, c] += w * b_j      (j: the hit face's vertices)

   as one sparse-dense product per batch (:mod:`.accumulate` has the layout and why);
5. **combine** all views and colours: ``F = num / den``, clamped at 0; with ``censor`` (default) a
   channel whose mean is below ``detect_sigma`` times the mean noise sigma of its samples is set to 0
   (still observed; ``Resampled.censored`` marks entries censored in all channels), see below.

Steps 1-4 of one view are :func:`resample_view`, into a :class:`ResampleState`; states of consecutive
groups of views merge, so the views can also be resampled on Dask workers (:mod:`.distributed`) or while
they are acquired (:mod:`.online`) — :func:`resample_capture`'s ``engine``.

Departures from the paper, and why (numbers: ``tests/core/test_resample.py`` and the report):

- **hat-function sampling** (``sampling="hat"``, default; ``"bilinear"`` is §6.1's "look-up of the
  bi-linearly interpolated image intensity at each vertex location"). F is a Galerkin model with linear
  elements: its out-vertex value is the hat projection of the exitant radiosity, not its value at x_r,
  and the two differ by tens of percent near the spot, where it is sharply peaked; the projection
  conserves each column's exitant flux (sphere test: 0.2 % median error against 31 % with the point
  look-up). Measured on the demo cow (full_scale 2): relit smooth / spot_flank / back rel. RMSE 0.108 /
  0.068 / 0.320 against 0.163 / 0.118 / 0.331, mean ratios 0.97 / 0.99 / 1.22 against 0.89 / 0.92 /
  1.20, observed fraction 30 % against 23 %, at the same speed. ``interpolation`` applies to the
  bilinear look-up only;

- **log-space interpolation** (``interpolation="log"``, default; ``"linear"`` is the paper's
  bilinear intensity): R_d falls off exponentially, and bilinear interpolation of the intensity over
  the demo's 0.65 mm pixels overestimates by ~1 % on average and up to 10-15 % near the spot; where
  all four pixels exceed ``LOG_INTERP_SNR`` noise floors the logarithm is interpolated instead (exact
  for a local exponential), elsewhere the intensity (unbiased under noise). The stencil weights
  themselves are exact for functions linear *on the surface* (:func:`.precompute.surface_weights`)
  and each pixel's own F_t,o is divided out before interpolating;
- frames whose mirror direction at the hit points within ``specular_reject_deg`` of the camera lose
  the samples within ``specular_radius_mm`` of the spot (a glint sits there), instead of §5's
  per-pixel "close to a specular highlight" mask (our frames are per spot, so the highlight is
  where the spot is); clipped pixels (``saturation_value``) are rejected too;
- frames whose beam footprint straddles an occluding contour are rejected (``reject_split_beams``;
  part of the power lands elsewhere: :func:`.precompute.split_beams`);
- the noise floor (spot visibility, where to interpolate in log space) is estimated per view and
  colour from pixels that see no object, unless ``noise_floor`` is given;
- **censoring** (``censor=True``; ``False`` is the paper's plain mean of every sample). A camera that
  clips at 0 after the read noise (the virtual rig's LARS model; HDR cameras without a black-level
  offset) records ``max(0, s + n)``, whose mean is ``~0.4 sigma`` for ``s << sigma``: averaging does
  not remove it. On the demo cow (full_scale 2) R_d 20-40 mm from the spot is ~1e-7 mm^-2 while one
  sample's noise is ~1e-6: the plain mean read those entries 2x too high, beyond 40 mm e^4.8 = 120x, and
  the relit back light came out 22x too bright (rel. RMSE 16). Each sample's noise in R_d units is the
  view's and colour's pixel sigma (:func:`.sampling.estimate_sigma`) through the same inversion as the
  sample, ``pi sigma wb_c / (value_per_radiance F_t,o F_t,i P_c)``; an entry whose mean is below
  ``detect_sigma`` times the weighted mean of its samples' sigmas is *observed as 0*, which hole
  filling holds at its log floor (``LOG_FLOOR_REL`` of the column peaks). Measured on the demo:
  relit back light rel. RMSE 16 -> 0.33, smooth 1.2 -> 0.16. The threshold is
  on the samples' sigma, not on the standard error of the mean (``censor_statistic="mean"``): the
  rectified bias does not average away, so entries seen many times pass the smaller threshold with
  their bias (measured: 440x the truth beyond 40 mm, back light 0.35 instead of 0.33); 2 sigmas
  let single-sample noise through (back light 4.5), 3 and 5 sigmas are equal to 1 %. Correcting the
  rectification bias above the threshold is not worth it: at 3 sigmas it is 4e-4 sigma. Below the
  threshold the true signal is lost (entries under 1e-5 mm^-2 carry 0.3 % of the demo's relit radiance);
- a virtual capture's manifest lists the simulated ``effects``; F_t and the beam footprint are only
  corrected for when listed (:func:`effective_optics`); a real capture's manifest has no such list;
- ``use_hidden_spots`` (off by default, better than the paper): when the spot is hidden from the
  camera but the calibrated projector ray hits the mesh, the frame's other pixels are still valid
  samples of R_d(x_s, .) and are used with the projector's hit;
- **laser drift** (the paper's main colour artefact, §9.1): when the manifest holds a ``drift_correction``
  (``disco calibrate drift``), each frame's samples are divided by its laser's relative power at the
  frame's journal time (:class:`disco_core.calibrate.drift.FrameGains`, the one gain hook: ``frame_gain``);
- ``exclude_radius_mm`` optionally drops samples next to the spot (inside the beam Eq. 1's
  inversion without foreshortening is wrong; the paper keeps them, and so does the default).

The accepted spots (view, colour, laser, hit face / barycentrics / point, cos_i, F_t,i, sub-pixel peak) are
returned as a table, ``Resampled.spots`` (:data:`SPOT_FIELDS`), for the second pass (:mod:`.local_term`).

Output indexing (the project convention): ``F[r, k, c]`` = R_d from vertex k (light in) to vertex r
(light out), mm^-2; ``weight``/``observed`` are ``(N, N)`` over the same indices.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import scipy.sparse as sp

from ..calibrate.drift import FrameGains
from ..capture.dataset import CaptureDataset
from ..constants import (EPS_DIV, GRAZING_LIMIT_DEG, HIT_TOLERANCE_MM, LIT_MIN_BARY, SPECULAR_RADIUS_MM,
                         SPECULAR_REJECT_DEG, SPOT_RING_PX, SPOT_THRESHOLD, DETECT_SIGMA,
                         PROJECTOR_CHECK_FACTOR)
from ..errors import InputError, ProcessingError
from ..geometry.mesh import interpolated_normals
from ..geometry.raycast import first_hits
from .accumulate import GlobalAccumulator, ViewAccumulator
from .precompute import ViewPrecompute, incidence, precompute_view
from .sampling import (colour_context, estimate_noise, estimate_sigma, hat_samples, hat_saturated, hat_view,
                       interpolate_stencils, search_window)
from .stream import prefetch, view_frames
from .spots import detect_spots

_COS_GRAZING = math.cos(math.radians(GRAZING_LIMIT_DEG))
#: histogram of hit errors (mm): bin width and range, for the mean / p95 without storing per-frame values
_HIST_STEP_MM, _HIST_MAX_MM = 0.005, 50.0


@dataclass
class ResampleOptions:
    """Options of :func:`resample_capture` (see the module docstring)."""

    batch: int = 256  # frames per batch (streaming)
    min_cos_view: float = _COS_GRAZING  # reject grazing viewing angles
    min_cos_light: float = _COS_GRAZING  # reject grazing laser incidence
    specular_reject_deg: float = SPECULAR_REJECT_DEG  # mirror direction this close to the camera: glint
    specular_radius_mm: float = SPECULAR_RADIUS_MM  # ... then drop samples this close to the spot
    spot_threshold: float = SPOT_THRESHOLD  # peak / local background for a visible spot
    spot_ring_px: int = SPOT_RING_PX  # radius of the background ring (pixels)
    noise_floor: float | None = None  # frame units; None: estimated per view and colour (background pixels);
    #                                  given, it is also the read noise sigma that censoring uses
    interpolation: str = "log"  # bilinear look-up: "linear" (paper: intensity) or "log" (in log space)
    saturation_value: float | None = None  # frame value of clipped pixels (None: manifest's, if any)
    hit_tolerance_mm: float = HIT_TOLERANCE_MM  # camera-derived hit vs projector-predicted hit
    hit_source: str = "projector"  # "projector" (calibrated ray; measured more accurate) or "peak" (paper)
    hit_check_mm: float | None = None  # tolerance of that check; None: hit_tolerance_mm with "peak" hits,
    #                                    PROJECTOR_CHECK_FACTOR times it with "projector" hits
    spot_search: str = "window"  # "window" (around the projector's predicted spot) or "frame" (whole frame)
    use_hidden_spots: bool = False  # use frames whose spot is hidden but predicted by the projector
    exclude_radius_mm: float = 0.0  # drop samples this close to the spot
    prefetch: bool = True  # decode the next batch in a background thread while this one is processed
    reject_split_beams: bool = True  # drop frames whose beam footprint straddles an occluding contour
    censor: bool = True  # entries below detect_sigma noise sigmas are observed as 0 (False: the paper's plain mean)
    detect_sigma: float = DETECT_SIGMA  # ... in units of the entry's noise (see censor_statistic)
    censor_statistic: str = "sample"  # "sample": the samples' mean sigma; "mean": the standard error of the mean
    sampling: str = "hat"  # "hat": hat-function projection of the pixels; "bilinear": point look-up (paper)
    silhouette_px: int = 0  # hat sampling: pixels within this many pixels of the silhouette or an occluding
    # contour are not used (partly covered: they hold part background or another surface, :func:`.sampling.hat_view`)

    def check_tolerance(self) -> float:
        """The tolerance (mm) of the check of the back-projected peak against the projector's hit."""
        if self.hit_check_mm is not None:
            return float(self.hit_check_mm)
        f = 1.0 if self.hit_source == "peak" else PROJECTOR_CHECK_FACTOR
        return f * float(self.hit_tolerance_mm)

    def check(self) -> None:
        if self.spot_search not in ("window", "frame"):
            raise InputError(f"spot_search {self.spot_search!r}", "ResampleOptions", "use 'window' or 'frame'")
        if self.interpolation not in ("linear", "log"):
            raise InputError(f"interpolation {self.interpolation!r}", "ResampleOptions", "use 'linear' or 'log'")
        if self.hit_source not in ("peak", "projector"):
            raise InputError(f"hit_source {self.hit_source!r}", "ResampleOptions", "use 'peak' or 'projector'")
        if self.sampling not in ("hat", "bilinear"):
            raise InputError(f"sampling {self.sampling!r}", "ResampleOptions", "use 'hat' or 'bilinear'")
        if not (isinstance(self.silhouette_px, (int, np.integer)) and 0 <= self.silhouette_px <= 8):
            raise InputError(f"silhouette_px = {self.silhouette_px}", "ResampleOptions",
                             "give a whole number of pixels in [0, 8] (0: every object pixel is used)")
        if self.censor_statistic not in ("sample", "mean"):
            raise InputError(f"censor_statistic {self.censor_statistic!r}", "ResampleOptions", "use 'sample' or 'mean'")
        if not (self.detect_sigma >= 0 and math.isfinite(self.detect_sigma)):
            raise InputError(f"detect_sigma = {self.detect_sigma}", "ResampleOptions", "give a number of sigmas >= 0")
        if int(self.batch) < 1:
            raise InputError(f"batch {self.batch} < 1", "ResampleOptions")
        for name in ("min_cos_view", "min_cos_light"):
            v = getattr(self, name)
            if not (0.0 < v <= 1.0):
                raise InputError(f"{name} = {v} outside (0, 1]", "ResampleOptions",
                                 "give a cosine, e.g. cos(80 deg)")


@dataclass
class Resampled:
    """The resampled global term (before hole filling)."""

    F: np.ndarray  # (N, N, 3) float32 mm^-2; 0 where unobserved
    weight: np.ndarray  # (N, N) float32 summed confidence x barycentric weight, minimum over channels
    observed: np.ndarray  # (N, N) bool  weight > 0
    lit: np.ndarray  # (N,) bool  some accepted spot put barycentric weight on vertex k
    row_confidence: np.ndarray  # (N,) float32 best viewing confidence of vertex r over all views
    stats: dict = field(default_factory=dict)
    censored: np.ndarray | None = None  # (N, N) bool observed, below the noise in all channels (F = 0 there)
    #: every accepted spot (one row per view, colour and laser position), for the second pass of
    #: :mod:`.local_term` (§7.1) and :mod:`.detail` (§6.3): the arrays of :data:`SPOT_FIELDS`
    spots: dict | None = None


#: the table of accepted spots (``Resampled.spots``): name -> (dtype, trailing shape)
SPOT_FIELDS = {
    "view": (np.int32, ()),  # view index
    "color": (np.int8, ()),  # colour index (0 r, 1 g, 2 b)
    "laser": (np.int32, ()),  # laser-grid index
    "face": (np.int32, ()),  # hit face
    "bary": (np.float32, (3,)),  # barycentrics of the hit in that face
    "point": (np.float64, (3,)),  # hit point (mm, world)
    "cos_i": (np.float32, ()),  # cosine of incidence (the light confidence)
    "ft_i": (np.float32, ()),  # Fresnel transmittance of the incident beam
    "peak_uv": (np.float32, (2,)),  # sub-pixel peak in the image (column, row)
    "peak_value": (np.float32, ()),  # frame value at the integer peak
    "specular": (bool, ()),  # mirror direction near the camera: a glint may sit at the spot
    "seen": (bool, ()),  # the spot itself is visible in the frame (False: a hidden spot, use_hidden_spots)
    "gain": (np.float32, ()),  # the frame's drift correction (1 / the laser's relative power; 1 without)
}


def empty_spots() -> dict:
    """A spot table with no rows."""
    return {k: np.zeros((0,) + shp, dt) for k, (dt, shp) in SPOT_FIELDS.items()}


def concat_spots(parts: list[dict]) -> dict:
    """One spot table from several (in order)."""
    if not parts:
        return empty_spots()
    return {k: np.concatenate([np.asarray(p[k], dt).reshape((-1,) + shp) for p in parts])
            for k, (dt, shp) in SPOT_FIELDS.items()}


class _Stats:
    """Counters and timers of one run."""

    def __init__(self):
        self.c = dict(frames_read=0, frames_skipped=0, spots_visible=0, frames_accepted=0, hidden_used=0,
                      rejected_not_visible=0, rejected_hit_mismatch=0, rejected_grazing=0, rejected_split_beam=0,
                      specular_frames=0,
                      samples=0, samples_rejected_specular=0, samples_rejected_saturated=0,
                      samples_rejected_excluded=0)
        self.hist = np.zeros(int(_HIST_MAX_MM / _HIST_STEP_MM) + 1, np.int64)
        self.err_sum = 0.0
        self.err_max = 0.0
        self.noise: list[float] = []
        self.sigma: list[float] = []
        self.spots: list[dict] = []  # accepted spots, one table per batch (Resampled.spots)
        self.n_spots = 0  # rows in those tables so far
        self.t = dict(precompute_s=0.0, decode_s=0.0, process_s=0.0, finish_s=0.0)

    def add_errors(self, e: np.ndarray) -> None:
        if e.size:
            self.err_sum += float(e.sum())
            self.err_max = max(self.err_max, float(e.max()))
            np.add.at(self.hist, np.minimum((e / _HIST_STEP_MM).astype(np.int64), len(self.hist) - 1), 1)

    def merge(self, other: "_Stats") -> None:
        """Add the counters, histogram, noise estimates, spot tables and timers of ``other`` (later views)."""
        for k, v in other.c.items():
            self.c[k] += v
        self.hist += other.hist
        self.err_sum += other.err_sum
        self.err_max = max(self.err_max, other.err_max)
        self.noise += other.noise
        self.sigma += other.sigma
        self.spots += other.spots
        self.n_spots += other.n_spots
        for k, v in other.t.items():
            self.t[k] += v

    def as_dict(self) -> dict:
        n = int(self.hist.sum())
        p95 = float(np.searchsorted(np.cumsum(self.hist), 0.95 * n) * _HIST_STEP_MM) if n else 0.0
        noise = {"noise_floor_median": float(np.median(self.noise)) if self.noise else 0.0,
                 "noise_sigma_median": float(np.median(self.sigma)) if self.sigma else 0.0}
        return {**self.c, **noise, "hit_checked": n, "hit_error_mean_mm": self.err_sum / n if n else 0.0,
                "hit_error_p95_mm": p95, "hit_error_max_mm": self.err_max, **self.t}


def effective_optics(man) -> tuple[float, float]:
    """``(eta, beam_radius_mm)`` to invert Eq. 1 with. A virtual capture's manifest lists the effects it
    simulated (``effects``); an effect it does not list is not in the frames and is not corrected for:
    without ``fresnel`` F_t = 1 (eta = 1), without ``beam_footprint`` the beam is a ray. A real capture's
    manifest has no ``effects`` list: both always hold."""
    eta, beam = float(man.eta), float(man.beam_radius_mm)
    effects = man.raw.get("effects")
    if isinstance(effects, list):
        if "fresnel" not in effects:
            eta = 1.0
        if "beam_footprint" not in effects:
            beam = 0.0
    return eta, beam


def _manifest_saturation(ds: CaptureDataset) -> float | None:
    raw = ds.manifest.raw
    for key in ("saturation_value", "value_at_full_scale"):
        for d in (raw, raw.get("camera_model", {}) if isinstance(raw.get("camera_model"), dict) else {}):
            v = d.get(key)
            if isinstance(v, (int, float)) and v > 0:
                return float(v)
    return None


@dataclass
class _CaptureSetup:
    """What every view of one capture shares: Eq. 1's optics and powers, drift gains, the clip level."""

    eta: float
    beam_r: float
    vpr: float
    power: np.ndarray  # (3,) laser powers, mW
    wb: np.ndarray  # (3,) white balance
    drift_gain: FrameGains | None
    sat: float | None
    total: int  # frames of the whole capture


def _setup(ds: CaptureDataset, options: ResampleOptions) -> _CaptureSetup:
    man = ds.manifest
    eta, beam_r = effective_optics(man)
    vpr = float(man.value_per_radiance)
    if not vpr > 0:
        raise InputError(f"value_per_radiance = {vpr}", str(ds.root / "manifest.json"), "must be positive")
    power = np.array([float(l.get("power_mw", 0.0)) for l in man.lasers])
    if not np.all(power > 0):
        raise InputError(f"laser powers {power.tolist()} mW", str(ds.root / "manifest.json"), "must be positive")
    sat = options.saturation_value if options.saturation_value is not None else _manifest_saturation(ds)
    return _CaptureSetup(eta, beam_r, vpr, power, np.asarray(man.white_balance, float), FrameGains.from_dataset(ds),
                         sat, 3 * sum(int(v.lasers.size) for v in ds.views))


class ResampleState:
    """The running sums of resampling some views of a capture (§6.1): the splat accumulator (or None), the
    lit vertices, the best row confidences, the counters and the accepted-spot table, and the sink of the
    samples. States of disjoint, consecutive groups of views :meth:`merge` into the state of all of them —
    the distributed run (:mod:`.distributed`) and online processing (:mod:`.online`) rely on that."""

    def __init__(self, N: int, workdir: Path | None = None, splat: bool = True, sink=None):
        self.N = int(N)
        self.glob = GlobalAccumulator(N, workdir) if splat else None
        self.lit = np.zeros(N, bool)
        self.row_conf = np.zeros(N, np.float32)
        self.st = _Stats()
        self.sink = sink
        self.views: list[int] = []  # resampled views, in order

    def merge(self, other: "ResampleState") -> "ResampleState":
        """Add ``other`` (the views after this state's) in place; returns self. The splat numerators add
        (float32: the sum's order differs from one run over all views, the only difference), every per-view
        list is concatenated in view order (the denominators and noise sums come out bit-identical)."""
        if other.N != self.N or (other.glob is None) != (self.glob is None):
            raise ProcessingError("cannot merge resampling states of different meshes or modes",
                                  f"{self.N} and {other.N} vertices")
        offset = self.st.n_spots
        if self.glob is not None:
            self.glob.merge(other.glob)
        self.lit |= other.lit
        np.maximum(self.row_conf, other.row_conf, out=self.row_conf)
        self.st.merge(other.st)
        if self.sink is not None and other.sink is not None:
            self.sink.extend(other.sink, spot_offset=offset)
        elif other.sink is not None:
            raise ProcessingError("cannot merge resampled samples into a state without a sink", "ResampleState")
        self.views += other.views
        return self

    @property
    def nbytes(self) -> int:
        """Bytes of the arrays this state holds (what a worker sends for it)."""
        n = 0 if self.glob is None else self.glob.nbytes
        if self.sink is not None:
            n += self.sink.nbytes
        n += sum(int(np.asarray(v).nbytes) for t in self.st.spots for v in t.values())
        return int(n + self.lit.nbytes + self.row_conf.nbytes + self.st.hist.nbytes)

    def __sizeof__(self) -> int:  # Dask's sizeof() falls back to sys.getsizeof: count the arrays
        return self.nbytes + object.__sizeof__(self)


def resample_capture(dataset, options: ResampleOptions | None = None,
                     progress: Callable[[int, int], object] | None = None,
                     workdir: str | Path | None = None, mesh=None, sink=None, splat: bool = True,
                     engine=None) -> Resampled:
    """Resample a capture into F (§6.1). ``dataset``: a :class:`CaptureDataset` or its folder.

    ``progress(done_frames, total_frames)`` is called after every batch; returning ``False``
    cancels (``ProcessingError``). ``workdir``: memory-map the ``(N, N, 3)`` accumulator, which becomes
    ``F``, as ``workdir/F.npy``. ``mesh``: resample onto this mesh instead of the capture's (a transport
    mesh, :mod:`.transport`). ``sink``: a :class:`~.spot_samples.SpotSamples` that also receives every
    accepted spot's samples (the prior-residual estimator, :mod:`.residual`). ``splat=False`` (with a
    ``sink``): no ``(N, N, 3)`` matrix is accumulated — only the samples and the spot table are wanted — and
    the result's ``F``, ``weight``, ``observed`` and ``censored`` are None. ``engine``: where the views are
    resampled instead of here, in order — a :class:`~.distributed.Cluster` (on its workers, the sums reduced
    there) or an :class:`~.online.OnlineResampler` (already, while the capture was acquired); anything with
    ``resample_state(ds, options, mesh, splat, samples, workdir, progress)`` returning the
    :class:`ResampleState` of all views, or None to resample here. Returns :class:`Resampled`.
    """
    options = options or ResampleOptions()
    options.check()
    ds = dataset if isinstance(dataset, CaptureDataset) else CaptureDataset(dataset)
    mesh = ds.mesh if mesh is None else mesh
    if not splat and sink is None:
        raise InputError("resampling without splatting keeps nothing", str(ds.root), "pass a sink or splat=True")
    setup = _setup(ds, options)
    state = None if engine is None else engine.resample_state(ds, options, mesh, splat, sink is not None, workdir,
                                                              progress)
    if state is not None:
        if sink is not None:
            sink.extend(state.sink)
            state.sink = sink
    else:
        state = ResampleState(mesh.n_vertices, workdir, splat, sink)
        done = 0
        for view in ds.views:
            done = resample_view(ds, view, mesh, options, state, setup, progress=progress, done=done)
    return finish_resampling(state, ds, options)


def resample_views(dataset, views, options: ResampleOptions, mesh, splat: bool = True, samples: bool = False,
                   workdir: str | Path | None = None) -> ResampleState:
    """The :class:`ResampleState` of the views with indices ``views`` (in that order), with a fresh
    :class:`~.spot_samples.SpotSamples` sink when ``samples``; one task of a distributed run."""
    from .spot_samples import SpotSamples

    ds = dataset if isinstance(dataset, CaptureDataset) else CaptureDataset(dataset)
    setup = _setup(ds, options)
    state = ResampleState(mesh.n_vertices, workdir, splat, SpotSamples() if samples else None)
    for v in views:
        resample_view(ds, ds.views[int(v)], mesh, options, state, setup)
    if state.sink is not None:
        state.sink.close()
    return state


def resample_view(ds: CaptureDataset, view, mesh, options: ResampleOptions, state: ResampleState,
                  setup: _CaptureSetup | None = None, frames=None,
                  progress: Callable[[int, int], object] | None = None, done: int = 0) -> int:
    """Resample one view into ``state`` (steps 1-4 of the module docstring). ``frames``: an iterator of
    ``(colour index, lasers (b,), frames (b, H, W) float32)`` in acquisition order instead of the view's
    files (online processing, the streaming bench); ``progress`` as in :func:`resample_capture`, with
    ``done`` frames of the capture before this view. Returns the frames done after it."""
    setup = setup or _setup(ds, options)
    man = ds.manifest
    st, lit, sink = state.st, state.lit, state.sink
    N = mesh.n_vertices
    eta = setup.eta
    t0 = time.perf_counter()
    pre = precompute_view(ds, view, mesh, eta, options, beam_radius_mm=setup.beam_r)
    if options.sampling == "hat":
        pre = hat_view(pre, mesh, view.camera, eta, options.min_cos_view, silhouette_px=int(options.silhouette_px))
    np.maximum(state.row_conf, pre.conf, out=state.row_conf)
    st.t["precompute_s"] += time.perf_counter() - t0
    state.views.append(int(view.index))
    if pre.n_usable == 0:
        st.c["frames_skipped"] += 3 * int(view.lasers.size)
        return done + 3 * int(view.lasers.size)
    acc = ViewAccumulator(N, pre.n_usable, mesh.faces[pre.pred_face[pre.pred_hit]].ravel())
    stencil = np.ascontiguousarray(pre.stencil.T).ravel()  # corner-major: 4 runs of n pixel indices
    window = search_window(pre, view.camera, options.check_tolerance(), options.spot_search == "frame")
    ctx: dict = {}
    source = frames if frames is not None else view_frames(ds, view.index, man.colors, int(options.batch))
    stream = prefetch(source, options.prefetch)
    try:
        while True:
            t1 = time.perf_counter()
            item = next(stream, None)
            if item is None:
                break
            ci, lasers, batch = item
            t2 = time.perf_counter()
            st.t["decode_s"] += t2 - t1
            if ctx.get("ci") != ci:
                ctx = colour_context(pre, ci, setup.vpr, setup.wb, setup.power, options.noise_floor)
                ctx.update(stencil=stencil, sat=setup.sat, acc=acc, lit=lit, view=view, eta=eta, window=window)
            if ctx["floor"] is None:
                ctx["floor"] = estimate_noise(batch, pre.background)
                st.noise.append(ctx["floor"])
            if "sigma" not in ctx:  # the colour's read noise, as a sample's sigma in R_d units
                sigma = estimate_sigma(batch, pre.background) if options.noise_floor is None \
                    else float(options.noise_floor)
                ctx["sigma"] = sigma
                st.sigma.append(sigma)
                acc.noise_row[ci] = sigma * ctx["noise_row"]
            _process_batch(ds, mesh, options, st, lasers, batch,
                           frame_gain=None if setup.drift_gain is None else setup.drift_gain(view.index, ci, lasers),
                           sink=None if sink is None else (sink, ctx["sigma"] * ctx["noise_row"]),
                           **{k: v for k, v in ctx.items() if k not in ("sigma", "noise_row")})
            st.t["process_s"] += time.perf_counter() - t2
            done += len(lasers)
            if progress is not None and progress(done, setup.total) is False:
                raise ProcessingError("resampling cancelled", f"view {view.index}, colour {man.colors[ci]}")
    finally:
        stream.close()
    t3 = time.perf_counter()
    if state.glob is not None:
        state.glob.flush(acc, pre.idx, pre.conf[pre.idx])
    st.t["process_s"] += time.perf_counter() - t3
    return done


def finish_resampling(state: ResampleState, ds: CaptureDataset, options: ResampleOptions) -> Resampled:
    """Step 5 of the module docstring: F = num / den with censoring, the masks and statistics."""
    st, N, lit = state.st, state.N, state.lit
    total = 3 * sum(int(v.lasers.size) for v in ds.views)
    if state.sink is not None:
        state.sink.close()
    if state.glob is None:
        stats = st.as_dict()
        stats.update(views=len(ds.views), n_vertices=N, frames_total=total, lit_fraction=float(np.mean(lit)))
        return Resampled(F=None, weight=None, observed=None, lit=lit, row_confidence=state.row_conf, stats=stats,
                         censored=None, spots=concat_spots(st.spots))
    t4 = time.perf_counter()
    F, weight, censored, cst = state.glob.finish(options.censor_statistic if options.censor else None,
                                                 options.detect_sigma)
    st.t["finish_s"] = time.perf_counter() - t4
    stats = st.as_dict()
    stats.update(cst)
    stats.update(views=len(ds.views), n_vertices=N, frames_total=total,
                 observed_fraction=float(np.mean(weight > 0)), lit_fraction=float(np.mean(lit)))
    observed = weight > 0
    if censored is not None:
        stats["censored_fraction"] = float(censored.sum() / max(int(observed.sum()), 1))  # of the observed
    return Resampled(F=F, weight=weight, observed=observed, lit=lit, row_confidence=state.row_conf, stats=stats,
                     censored=censored, spots=concat_spots(st.spots))


def _process_batch(ds, mesh, options: ResampleOptions, st: _Stats, lasers, frames, *, pre: ViewPrecompute,
                   ci: int, w4: tuple, gain: np.ndarray, stencil: np.ndarray, power: float, sat,
                   acc: ViewAccumulator, lit: np.ndarray, view, eta: float, floor: float, window: int,
                   frame_gain: np.ndarray | None = None, sink=None) -> None:
    """Spot, hit, samples and splatting for one batch ``frames (b, H, W)`` of laser positions ``lasers``;
    ``frame_gain (b,)``: the drift correction of each frame (multiplies its samples), None for none;
    ``sink``: ``(SpotSamples, noise_row (n,))`` — the samples also go there, per spot."""
    b = len(lasers)
    st.c["frames_read"] += b
    k = np.searchsorted(pre.lasers, lasers)
    if np.any(k >= pre.lasers.size) or np.any(pre.lasers[np.minimum(k, pre.lasers.size - 1)] != lasers):
        raise ProcessingError("frame laser indices are not in the view's laser list", f"view {pre.view}")
    centers = np.where(pre.pred_hit[k][:, None], pre.pred_uv[k], np.nan) if window > 0 else None
    spots = detect_spots(frames, options.spot_threshold, options.spot_ring_px, noise_floor=floor,
                         centers=centers, radius=window)
    vis = spots.visible
    st.c["spots_visible"] += int(vis.sum())
    cam = view.camera

    # camera-derived hits (one ray cast for the batch) and the check against the projector
    face = np.full(b, -1, np.int64)
    point = np.zeros((b, 3))
    bary = np.zeros((b, 3))
    cam_hit = np.zeros(b, bool)
    vi = np.flatnonzero(vis)
    if vi.size:
        o, d = cam.pixel_rays(spots.peak_uv[vi])
        h, f_, p_, b_ = first_hits(mesh, o, d)
        cam_hit[vi], face[vi], point[vi], bary[vi] = h, f_, p_, b_
    ph = pre.pred_hit[k]
    both = cam_hit & ph
    err = np.full(b, np.inf)
    err[both] = np.linalg.norm(point[both] - pre.pred_point[k[both]], axis=1)
    st.add_errors(err[both])
    match = both & (err <= options.check_tolerance())
    accept = vis & match
    use_pred = np.zeros(b, bool) if options.hit_source == "peak" else accept.copy()
    if options.use_hidden_spots:
        # hidden: the image shows no consistent spot where the projector's ray hits the mesh unseen, or
        # shows none at all; a visible, inconsistent spot where the camera should see it is an error
        hidden = ph & ~accept & (~vis | ~pre.pred_visible[k])
        st.c["hidden_used"] += int(hidden.sum())
        use_pred |= hidden
        accept |= hidden
    st.c["rejected_not_visible"] += int((~vis & ~accept).sum())
    st.c["rejected_hit_mismatch"] += int((vis & ~accept).sum())
    if options.reject_split_beams:
        split = accept & pre.pred_split[k]
        st.c["rejected_split_beam"] += int(split.sum())
        accept &= ~split
    face = np.where(use_pred, pre.pred_face[k], face)
    bary = np.where(use_pred[:, None], pre.pred_bary[k], bary)
    point = np.where(use_pred[:, None], pre.pred_point[k], point)

    a_idx = np.flatnonzero(accept)
    if a_idx.size == 0:
        return
    fa, ba, pa = face[a_idx], bary[a_idx], point[a_idx]
    normals = interpolated_normals(mesh, fa, ba)
    spec_c = math.cos(math.radians(options.specular_reject_deg))
    cos_i, ft_i, spec = incidence(pa, normals, view.projector.position, cam.center, eta, spec_c)
    ok = cos_i >= options.min_cos_light
    st.c["rejected_grazing"] += int((~ok).sum())
    if not ok.any():
        return
    a_idx, fa, ba, pa, cos_i, ft_i, spec = (x[ok] for x in (a_idx, fa, ba, pa, cos_i, ft_i, spec))
    st.c["frames_accepted"] += int(a_idx.size)
    a = a_idx.size
    first_spot = st.n_spots
    st.n_spots += a
    st.spots.append(dict(view=np.full(a, pre.view), color=np.full(a, ci), laser=lasers[a_idx], face=fa, bary=ba,
                         point=pa, cos_i=cos_i, ft_i=ft_i, peak_uv=spots.peak_uv[a_idx],
                         peak_value=spots.peak_value[a_idx], specular=spec, seen=vis[a_idx],
                         gain=np.ones(a) if frame_gain is None else frame_gain[a_idx]))

    # samples: bilinear look-up at the usable vertices (one gather for the batch) or their hat projections
    # (one sparse product), Eq. 1 inverted: (a, n) conf_v * R_d * F_t,i * P_c
    n = pre.n_usable
    flat = frames.reshape(b, -1)
    if pre.hat is not None:
        vals, g = hat_samples(flat[a_idx] if a < b else flat, pre.hat, gain)
    else:
        g = np.take(flat, stencil, axis=1).reshape(b, 4, n)  # corner-major (measured fastest)
        if a < b:
            g = g[a_idx]
        vals = interpolate_stencils(g, w4, gain, options.interpolation, floor)
    conf_v = pre.conf[pre.idx]
    mask = None
    # per-sample rejections only in the frames that need them
    need_dist = spec if options.exclude_radius_mm <= 0 else np.ones(a, bool)
    need_sat = np.zeros(a, bool) if sat is None else (spots.peak_value[a_idx] >= sat)
    if need_dist.any() or need_sat.any():
        mask = np.ones((a, n), bool)
        if need_dist.any():
            rd = np.flatnonzero(need_dist)
            dist = np.linalg.norm(mesh.vertices[pre.idx][None, :, :] - pa[rd][:, None, :], axis=2)  # (m, n)
            if options.exclude_radius_mm > 0:
                ex = dist < options.exclude_radius_mm
                st.c["samples_rejected_excluded"] += int(ex.sum())
                mask[rd] &= ~ex
            sr = spec[rd]
            if sr.any():
                sx = (dist[sr] < options.specular_radius_mm) & mask[rd[sr]]
                st.c["samples_rejected_specular"] += int(sx.sum())
                mask[rd[sr]] &= ~sx
            st.c["specular_frames"] += int(spec.sum())
        if need_sat.any():
            rs = np.flatnonzero(need_sat)
            sx = (hat_saturated(g[rs], pre.hat, sat) if pre.hat is not None else g[rs].max(axis=1) >= sat) & mask[rs]
            st.c["samples_rejected_saturated"] += int(sx.sum())
            mask[rs] &= ~sx
        if mask.all():
            mask = None
        else:
            vals[~mask] = 0.0
    st.c["samples"] += int(a * n - (0 if mask is None else (~mask).sum()))
    if sink is not None:  # per spot: R_d = vals / (conf_v F_t,i P_c) x drift gain; sigma likewise
        store, noise_row = sink
        spot_factor = 1.0 / (np.maximum(ft_i, EPS_DIV) * power)
        if frame_gain is not None:
            spot_factor = spot_factor * frame_gain[a_idx]
        inv_conf = 1.0 / np.maximum(conf_v, EPS_DIV)
        store.add(pre.view, ci, first_spot + np.arange(a), pre.idx, conf_v,
                  vals * (inv_conf[None, :] * spot_factor[:, None]).astype(np.float32), mask,
                  noise_row * inv_conf, spot_factor)

    # splat over the three vertices of the hit face: W^T (|U| x a) sparse, 3 entries per frame
    fv = mesh.faces[fa]  # (a, 3)
    lit[fv[ba > LIT_MIN_BARY]] = True
    uniq, inv = np.unique(fv.ravel(), return_inverse=True)
    wj = cos_i[:, None] * ba  # (a, 3) conf_light * b_j
    wn = wj / (np.maximum(ft_i, EPS_DIV) * power)[:, None]  # ... / the spot's F_t,i * P_c
    if frame_gain is not None:  # ... and / the laser's relative power when the frame was taken (drift)
        wn *= frame_gain[a_idx][:, None]
    inv = inv.ravel()
    Wn = sp.csr_matrix((wn.ravel().astype(np.float32), (inv, np.repeat(np.arange(a), 3))), shape=(uniq.size, a))
    pos = acc.positions(uniq)
    acc.num[ci, pos] += Wn @ vals
    acc.lsum[ci, pos] += np.bincount(inv, wj.ravel(), uniq.size)
    acc.nsum[ci, pos] += np.bincount(inv, wn.ravel(), uniq.size)  # the noise sums (censoring)
    acc.n2sum[ci, pos] += np.bincount(inv, (wn * wn).ravel(), uniq.size)
    if mask is not None:  # the denominators of the masked samples, subtracted when F is finished
        f_m, r_m = np.nonzero(~mask)
        acc.add_masked(ci, np.repeat(pre.idx[r_m], 3), fv[f_m].ravel(),
                       (conf_v[r_m, None] * wj[f_m]).ravel())
