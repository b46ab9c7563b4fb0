"""Closure of the training data: a finished model re-renders a sample of its own accepted laser frames
and is compared with them (DESIGN.md "Ground truth and honesty": "a model can also check itself without
any truth"; paper §3.2 Eq. 1 inverted, §3.1 / §8 the model rendered).

No ground truth is read, so this works on real scans too. Per sampled frame (view v, colour c, laser
position l, with the accepted spot's hit point x_s from :data:`~.resample.SPOT_FIELDS`):

1. **the light**: a collimated Gaussian beam (:mod:`disco_core.specs.lights`, type ``beam``) from the
   view's projector position towards ``x_s``, with the capture's 1/e^2 ``beam_radius_mm`` and the
   lasers' powers ``P`` (mW per channel) — the rig's own light, as the frames saw it;
2. **the model as a user renders it**: :func:`~disco_core.render.relight.relight_full` (both terms:
   light map, local kernels, global term with T_rho) and
   :func:`~disco_core.render.image.render_model_image` from the frame's own capture camera; the global
   term alone (``terms=("global",)``) is rendered too, as a diagnostic;
3. **in the frame's units**, the exact inverse of what resampling does (:mod:`.resample`,
   :mod:`.local_term`: ``R_d = pi value wb_c gain / (vpr F_t,o F_t,i P_c)``): the model's radiance
   ``L_c`` (mW mm^-2 sr^-1, channel c) becomes ``value = vpr L_c / (wb_c gain)`` with ``vpr`` the
   manifest's ``value_per_radiance``, ``wb_c`` its white balance and ``gain`` the frame's drift
   correction (the spot table's ``gain``: 1 / the laser's relative power; 1 without drift data).
   Fresnel factors and the beam radius are those resampling inverted with
   (:func:`~.resample.effective_optics`: a virtual capture without ``fresnel`` / ``beam_footprint``
   has none);
4. **the compared pixels**: pixels whose ray hits the object, seen under a non-grazing angle
   (``min_cos_view``, as resampling), not clipped (``saturation_value`` of the manifest, as
   resampling), outside the glint zone of frames resampling flagged specular (``specular_radius_mm``
   of the hit, as resampling), and above the noise: the model predicts at least
   :data:`~disco_core.constants.CLOSURE_MODEL_SIGMA` noise sigmas there, or the frame measures at
   least :data:`~disco_core.constants.CLOSURE_MEASURED_SIGMA` (the prediction selects, so noise does
   not select itself; the measured clause keeps places where the model is too dark);
5. **the ratio** of total model to total measured value over those pixels, per frame, and the same in
   distance bands from the hit point (3D: :data:`~disco_core.constants.CLOSURE_BANDS_MM`), so a user
   sees *where* the model is off.

**The noise floor** — the ratio's spread from the frames' noise alone, so that "within the frame noise"
is a test. Each pixel's variance is ``sigma_read^2 + g max(value, 0)``:

- ``sigma_read`` from the view's background pixels (:func:`~.sampling.estimate_sigma`, corrected for a
  camera that clips at 0), per view and colour;
- ``g`` (frame units per photon) from the manifest's ``camera_model`` (``value_at_full_scale /
  photons_at_full_scale``) when it has one, otherwise estimated **from pairs of independent samples**:
  two accepted frames of neighbouring laser positions (same view and colour) seen far (>=
  ``shot_far_mm``) from both spots have a log ratio that is smooth on the pixel scale (the exit side —
  Fresnel factor, surface detail — cancels; the entry side differs by a smooth factor), so its residual
  against its 8 neighbours is their independent noise, ``E[e^2] = 9/8 (var ln f1 + var ln f2)``,
  ``var ln f = sigma_read^2 / f^2 + g / f`` (:func:`pair_residuals`, :func:`gain_from_residuals`;
  on the test pebble the estimate is within 6 % of the simulator's photon gain).

A frame's ratio then has the relative noise sigma ``sqrt(sum var) / sum measured`` (per band likewise).
Per band a cross-check from pairs of independent samples too: the ratios over the even and the odd
pixels of a checkerboard (disjoint pixels, independent noise) differ by ``2 sigma`` in quadrature plus
the model's own pixel-scale misfit (``split_half_sigma``: an upper bound; it matches the noise sigma
far from the spot, where the misfit is smooth). The test (``within_noise`` per colour): the median is
within 3 standard errors of 1 (``1.2533 sigma / sqrt(n)``) and the frames' robust spread (IQR / 1.349)
within 1.5 noise sigmas.

Statistics (per colour and per band: median, IQR, quartiles, 5-95 %) go to ``model.json → statistics
→ closure`` (:func:`run_closure`, docs/formats.md), the per-frame table to
``diagnostics/closure_frames.npy``, the figure to ``diagnostics/closure.png``
(:mod:`disco_core.report.figures_closure`).

Cost: frames are grouped by view (one ray cast and one sampling matrix per camera) and by spot (the
three colours of one laser position share one render), beams are relit
:data:`~disco_core.constants.CLOSURE_BATCH` at a time; a beam lights a few hundred texels
(:func:`~disco_core.render.lights.beam_cubature`, sparse candidate search). Measured:
docs/processing.md ("Closure").
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..capture.dataset import CaptureDataset
from ..constants import (CHANNELS, CLOSURE_BANDS_MM, CLOSURE_BATCH, CLOSURE_FRAMES, CLOSURE_MEASURED_SIGMA,
                         CLOSURE_MODEL_SIGMA, CLOSURE_SHOT_FAR_MM, CLOSURE_SHOT_PAIRS, CLOSURE_SHOT_PIXELS,
                         EPS_LENGTH_MM, GRAZING_LIMIT_DEG, SPECULAR_RADIUS_MM)
from ..errors import InputError
from ..geometry.mesh import interpolated_normals
from ..model.bundle import Model, load_bundle
from ..render.image import pixel_hits, render_model_image
from ..render.relight import has_local_term, relight_full
from ..specs.lights import LightSpec
from .precompute import _background_pixels
from .resample import SPOT_FIELDS, _manifest_saturation, effective_optics
from .sampling import estimate_sigma

#: the per-frame table (``ClosureResult.frames`` and ``diagnostics/closure_frames.npy``), in column order;
#: per band ``band_<name>_ratio``, ``_measured`` (sum), ``_noise`` (the ratio's relative noise sigma) and
#: ``_split`` (the split-half estimate of it) follow (:func:`frame_columns`)
FRAME_COLUMNS = ("view", "color", "laser", "valid", "ratio", "ratio_global", "noise_sigma", "n_pixels",
                 "measured_sum")
#: normal-distribution constants of the test (IQR of a unit Gaussian; the median's standard error factor)
_IQR_SIGMA = 1.349
_MEDIAN_SE = 1.2533


@dataclass
class ClosureOptions:
    """Options of :func:`closure` (module docstring)."""

    frames: int = CLOSURE_FRAMES  # accepted frames to re-render (0: closure off)
    seed: int = 0  # the sample
    bands_mm: tuple = CLOSURE_BANDS_MM  # band edges (mm from the hit point)
    model_sigma: float = CLOSURE_MODEL_SIGMA  # pixels the model predicts above this many noise sigmas ...
    measured_sigma: float = CLOSURE_MEASURED_SIGMA  # ... or the frame measures above this many
    batch: int = CLOSURE_BATCH  # beams relit at once
    min_cos_view: float = math.cos(math.radians(GRAZING_LIMIT_DEG))
    specular_radius_mm: float = SPECULAR_RADIUS_MM  # the glint zone of specular frames (as resampling)
    min_pixels: int = 8  # a frame (or band) with fewer compared pixels is not scored
    global_only: bool = True  # also render the global term alone (diagnostic)
    shot_pairs: int = CLOSURE_SHOT_PAIRS  # at most this many pairs of neighbouring frames per colour for the
    #                                      photon gain (0: none)
    shot_far_mm: float = CLOSURE_SHOT_FAR_MM  # ... from their pixels this far from both spots

    def check(self) -> None:
        if int(self.frames) < 0 or int(self.batch) < 1 or int(self.min_pixels) < 1:
            raise InputError(f"closure frames {self.frames}, batch {self.batch}, min_pixels {self.min_pixels}",
                             "ClosureOptions", "need frames >= 0, batch >= 1, min_pixels >= 1")
        b = np.asarray(self.bands_mm, float)
        if b.ndim != 1 or not np.all(np.isfinite(b)) or np.any(b <= 0) or np.any(np.diff(b) <= 0):
            raise InputError(f"closure bands {self.bands_mm}", "ClosureOptions",
                             "give increasing positive band edges in mm, e.g. (2, 6, 15)")
        for name in ("model_sigma", "measured_sigma"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise InputError(f"{name} = {v}", "ClosureOptions", "give a number of sigmas >= 0")


@dataclass
class ClosureResult:
    """What :func:`closure` measured. ``stats``: JSON-ready (``statistics.closure``); ``frames``: the
    per-frame table, ``(n, len(columns)) float64`` with ``columns`` (:data:`FRAME_COLUMNS` then the
    bands'), invalid frames with ``valid = 0`` and zeros (never NaN); ``example``: one frame for the
    figure — ``measured``, ``model`` ``(H, W) float32`` frame values, ``used (H, W) bool``, and its
    ``view``, ``color``, ``laser``, ``ratio``."""

    stats: dict
    frames: np.ndarray
    columns: tuple
    example: dict | None = None
    seconds: dict = field(default_factory=dict)


def band_names(bands_mm) -> list[str]:
    """``["0-2", "2-6", "6-15", "15-inf"]`` for edges ``(2, 6, 15)`` (mm)."""
    e = [0.0] + [float(b) for b in bands_mm] + [math.inf]
    fmt = lambda x: "inf" if math.isinf(x) else f"{x:g}"
    return [f"{fmt(a)}-{fmt(b)}" for a, b in zip(e[:-1], e[1:])]


def frame_columns(bands_mm) -> tuple:
    """The per-frame table's columns for these bands."""
    return FRAME_COLUMNS + tuple(f"band_{n}_{q}" for n in band_names(bands_mm)
                                 for q in ("ratio", "measured", "noise", "split"))


# ------------------------------------------------------------------------------------------- sampling

def sample_frames(spots: dict, n_frames: int, seed: int = 0) -> np.ndarray:
    """Rows of the accepted-spot table to re-render: a seeded sample stratified over views, laser
    positions and colours.

    Spots (view, laser position) are allotted to the views in turn (as evenly as their counts allow);
    within a view, spots whose three colours were all accepted are preferred and picked one per stratum
    of the view's laser order (the raster: spread over the object), at a seeded random place in it; every
    accepted colour of a picked spot is taken (the three colours share one render and are paired). Returns
    ``(<= n_frames,) int64`` rows, sorted.
    """
    n_frames = int(n_frames)
    view = np.asarray(spots["view"], np.int64)
    if n_frames <= 0 or view.size == 0:
        return np.zeros(0, np.int64)
    laser = np.asarray(spots["laser"], np.int64)
    rng = np.random.default_rng(int(seed))
    key = view * (int(laser.max()) + 1) + laser
    uk, inv, count = np.unique(key, return_inverse=True, return_counts=True)
    g_view = view[_first_rows(inv, uk.size)]
    views = np.unique(g_view)
    n_groups = min(int(math.ceil(n_frames / 3)), uk.size)
    cap = np.array([np.count_nonzero(g_view == v) for v in views])
    quota = np.zeros(views.size, np.int64)
    order = rng.permutation(views.size)
    while quota.sum() < n_groups:  # round-robin over the views (seeded order) while they have spots left
        for k in order:
            if quota.sum() < n_groups and quota[k] < cap[k]:
                quota[k] += 1
    picked = []
    for k, v in enumerate(views):
        if quota[k] == 0:
            continue
        g = np.flatnonzero(g_view == v)
        full = g[count[g] == 3]
        cand = full if full.size >= quota[k] else g
        cand = cand[np.argsort(uk[cand], kind="stable")]  # the view's laser order (the raster)
        edges = np.floor(np.linspace(0, cand.size, quota[k] + 1)).astype(np.int64)  # strata of the raster
        lo, hi = edges[:-1], np.maximum(edges[1:], edges[:-1] + 1)
        picked.append(cand[np.minimum(lo + (rng.random(quota[k]) * (hi - lo)).astype(np.int64), cand.size - 1)])
    groups = np.unique(np.concatenate(picked)) if picked else np.zeros(0, np.int64)
    rows = np.flatnonzero(np.isin(inv, groups))
    if rows.size > n_frames:  # the last spots' extra colours (n_frames not a multiple of 3)
        keep = np.ones(rows.size, bool)
        over = rows.size - n_frames
        can = np.flatnonzero(count[inv[rows]] > 1)
        drop = rng.choice(can, size=min(over, can.size), replace=False)
        keep[drop] = False
        rows = rows[keep]
    return np.sort(rows).astype(np.int64)


def _first_rows(inv: np.ndarray, n: int) -> np.ndarray:
    """For each of ``n`` groups the first row that belongs to it (``inv``: row -> group)."""
    first = np.full(n, -1, np.int64)
    r = np.arange(inv.size)[::-1]
    first[inv[::-1]] = r
    return first


# ------------------------------------------------------------------------------------------- the pass

def neighbour_pairs(spots: dict, per_color: int, seed: int = 0, max_mm: float = 4.0) -> list[tuple[int, int]]:
    """Pairs of accepted-spot rows ``(a, b)``: the same view and colour, neighbouring laser-grid indices
    (``laser_b = laser_a + 1``, hits less than ``max_mm`` apart). Up to ``per_color`` pairs per colour, in
    the order to use them: the views in turn (seeded), a seeded random place in each view's raster."""
    view = np.asarray(spots["view"], np.int64)
    laser = np.asarray(spots["laser"], np.int64)
    color = np.asarray(spots["color"], np.int64)
    pts = np.asarray(spots["point"], np.float64)
    rng = np.random.default_rng(int(seed) + 1)
    order = np.lexsort((laser, color, view))
    a, b = order[:-1], order[1:]
    ok = (view[a] == view[b]) & (color[a] == color[b]) & (laser[b] == laser[a] + 1) & \
        (np.linalg.norm(pts[a] - pts[b], axis=1) < max_mm)
    a, b = a[ok], b[ok]
    out = []
    for ci in range(3):
        m = np.flatnonzero(color[a] == ci)
        if m.size == 0 or per_color <= 0:
            continue
        by_view = [list(rng.permutation(m[view[a[m]] == v])) for v in rng.permutation(np.unique(view[a[m]]))]
        picked = []
        while len(picked) < per_color and any(by_view):
            for q in by_view:  # round-robin over the views
                if q and len(picked) < per_color:
                    picked.append(int(q.pop(0)))
        out += [(int(a[i]), int(b[i])) for i in picked]
    return out


def pair_residuals(f1: np.ndarray, f2: np.ndarray, ok: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Photon statistics from a pair of frames of neighbouring spots (``f1, f2 (H, W)``, frame units) over
    the pixels ``ok (H, W)`` (object, far from both spots): the log ratio ``y = ln f1 - ln f2`` is smooth
    in the far field (exit-side detail and Fresnel factors cancel; the entry side differs by a smooth
    factor), so its residual ``e`` against the mean of its 8 neighbours is noise:
    ``E[e^2] = 9/8 (var ln f1 + var ln f2)`` with ``var ln f = sigma^2 / f^2 + g / f``. Returns
    ``(z, x)`` per usable pixel with ``E[z] = g x``: ``z = e^2 / (9/8) - sigma^2 (1/f1^2 + 1/f2^2)``,
    ``x = 1/f1 + 1/f2`` (pixels above 10 read-noise sigmas in both frames, all 8 neighbours usable)."""
    thr = 10.0 * max(float(sigma), 1e-30)
    good = ok & (f1 > thr) & (f2 > thr)
    y = np.where(good, np.log(np.maximum(f1, thr)) - np.log(np.maximum(f2, thr)), 0.0)
    H, W = y.shape
    gp = np.pad(good, 1)
    yp = np.pad(y, 1)
    nb_ok = np.ones_like(good)
    nb_sum = np.zeros_like(y)
    for di in (-1, 0, 1):  # the 8 neighbours, vectorised over the image
        for dj in (-1, 0, 1):
            if di or dj:
                nb_ok &= gp[1 + di:1 + di + H, 1 + dj:1 + dj + W]
                nb_sum += yp[1 + di:1 + di + H, 1 + dj:1 + dj + W]
    use = good & nb_ok
    e = (y - nb_sum / 8.0)[use]
    a, b = f1[use].astype(np.float64), f2[use].astype(np.float64)
    return e * e / 1.125 - sigma * sigma * (1.0 / a**2 + 1.0 / b**2), 1.0 / a + 1.0 / b


def gain_from_residuals(z: np.ndarray, x: np.ndarray) -> float:
    """``g >= 0`` with ``E[z] = g x`` (:func:`pair_residuals`): the mean of ``z / x`` (weights ``1/x^2``:
    ``var z ~ (g x)^2``), then again without pixels beyond 6 expected sigmas (occlusion edges, glints)."""
    if z.size == 0:
        return 0.0
    r = z / x
    g = max(float(np.mean(r)), 0.0)
    for _ in range(2):
        keep = r <= 36.0 * max(g, float(np.median(np.abs(r))))
        g = max(float(np.mean(r[keep])), 0.0) if keep.any() else g
    return g


def estimate_shot_gain(ds, spots: dict, geometry, options: "ClosureOptions", sat) -> tuple[list, dict]:
    """Per colour, the photon gain ``g`` (frame units per photon: a pixel's shot-noise variance is
    ``g * value``) from pairs of neighbouring accepted frames (:func:`neighbour_pairs`,
    :func:`pair_residuals`): pairs are read until :data:`~disco_core.constants.CLOSURE_SHOT_PIXELS` pixels
    are usable or ``shot_pairs`` pairs are used. A colour with fewer than 100 usable pixels (a fast
    fall-off leaves little far field above the noise) takes the gain pooled over the others (listed in
    ``info["pooled"]``); None when no colour has any. ``geometry(view)`` gives the view's
    :class:`_ViewGeometry`. Returns ``(g per colour, info)``."""
    pairs = neighbour_pairs(spots, int(options.shot_pairs), options.seed)
    z = {c: [] for c in range(3)}
    x = {c: [] for c in range(3)}
    used = {c: 0 for c in range(3)}
    lasers = np.asarray(spots["laser"], np.int64)
    pts = np.asarray(spots["point"], np.float64)
    for a, b in pairs:  # two frames per pair, until the colour has enough pixels
        v, ci = int(spots["view"][a]), int(spots["color"][a])
        if sum(len(q) for q in z[ci]) >= CLOSURE_SHOT_PIXELS:
            continue
        geo = geometry(v)
        cam = ds.views[v].camera
        f = ds.read_frames(v, ds.manifest.colors[ci], [lasers[a], lasers[b]])
        sigma = estimate_sigma(f, geo.background) if geo.background.size else 0.0
        f = f.astype(np.float64)
        d = np.minimum(np.linalg.norm(geo.point - pts[a], axis=1), np.linalg.norm(geo.point - pts[b], axis=1))
        ok = np.zeros(int(cam.height) * int(cam.width), bool)
        ok[geo.pix[d >= float(options.shot_far_mm)]] = True
        if sat is not None:
            ok &= (f[0].ravel() < sat) & (f[1].ravel() < sat)
        zz, xx = pair_residuals(f[0], f[1], ok.reshape(f[0].shape), sigma)
        z[ci].append(zz)
        x[ci].append(xx)
        used[ci] += 1
    g, n = [], []
    for ci in range(3):
        zc = np.concatenate(z[ci]) if z[ci] else np.zeros(0)
        xc = np.concatenate(x[ci]) if x[ci] else np.zeros(0)
        n.append(int(zc.size))
        g.append(gain_from_residuals(zc, xc) if zc.size >= 100 else None)
    pooled = [CHANNELS[c] for c in range(3) if g[c] is None]
    have = [c for c in range(3) if g[c] is not None]
    if pooled and have:
        zc = np.concatenate([q for c in have for q in z[c]])
        xc = np.concatenate([q for c in have for q in x[c]])
        gp = gain_from_residuals(zc, xc)
        g = [gp if v is None else v for v in g]
    return g, {"pairs": dict(zip(CHANNELS, (used[c] for c in range(3)))), "pixels": dict(zip(CHANNELS, n)),
               "pooled": pooled if have else []}


def _fresnel_of(man) -> bool:
    """Render with Fresnel factors unless a virtual capture says it simulated none (as resampling inverts)."""
    effects = man.raw.get("effects")
    return not (isinstance(effects, list) and "fresnel" not in effects)


def shot_gain(man) -> float | None:
    """Frame units per photon from the manifest's ``camera_model`` (``value_at_full_scale`` /
    ``photons_at_full_scale``), or None when the capture does not describe its photon statistics."""
    cm = man.raw.get("camera_model")
    if not isinstance(cm, dict):
        return None
    full, photons = cm.get("value_at_full_scale"), cm.get("photons_at_full_scale")
    if isinstance(full, (int, float)) and isinstance(photons, (int, float)) and full > 0 and photons > 0:
        return float(full) / float(photons)
    return None


@dataclass
class _ViewGeometry:
    """The object pixels of one camera: flat indices, surface points and the checkerboard parity."""

    pix: np.ndarray  # (P,) int64 flat indices, hit and non-grazing
    point: np.ndarray  # (P, 3) mm
    parity: np.ndarray  # (P,) bool (row + column) odd
    background: np.ndarray  # flat indices that see no object (noise)


def _view_geometry(mesh, cam, min_cos: float) -> _ViewGeometry:
    hit, face, point, bary, d = pixel_hits(mesh, cam)
    p = np.flatnonzero(hit)
    n = interpolated_normals(mesh, face[p], bary[p])
    cos_o = np.clip(-np.einsum("ij,ij->i", d[p], n), 0.0, 1.0)
    p = p[cos_o >= min_cos]
    W = int(cam.width)
    return _ViewGeometry(p.astype(np.int64), point[p], ((p // W + p % W) % 2) == 1, _background_pixels(mesh, cam))


def _beam_lights(spots: dict, rows: np.ndarray, origin: np.ndarray, power: np.ndarray, radius: float):
    """One beam per distinct (laser position, hit point) among ``rows``: ``(lights, beam of each row)``."""
    pts = np.asarray(spots["point"], np.float64)[rows]
    key = np.column_stack([np.asarray(spots["laser"], np.float64)[rows], pts])
    uniq, beam_of = np.unique(key, axis=0, return_inverse=True)
    lights = []
    for b, (las, *hit) in enumerate(uniq):
        d = np.asarray(hit, float) - origin
        dist = float(np.linalg.norm(d))
        if dist < EPS_LENGTH_MM:
            raise InputError(f"the spot of laser {int(las)} lies at the projector", "closure",
                             "check the capture's projector pose")
        lights.append(LightSpec(f"laser{int(las)}", "beam", np.asarray(power, float),
                                position=np.asarray(origin, float), direction=d / dist, radius_mm=float(radius)))
    return lights, np.asarray(beam_of, np.int64).reshape(-1)


def closure(model, dataset, spots: dict, options: ClosureOptions | None = None, progress=None) -> ClosureResult:
    """Re-render a sample of the accepted frames with ``model`` and compare (module docstring).

    ``model``: a :class:`~disco_core.model.bundle.Model` or a bundle path; ``dataset``: the
    :class:`~disco_core.capture.dataset.CaptureDataset` (or its folder) the model was processed from;
    ``spots``: its accepted-spot table (``Resampled.spots``, :data:`~.resample.SPOT_FIELDS`).
    ``progress(done, total)`` after every batch of beams. Raises ``InputError`` for a spot table that
    does not fit the capture or the model.
    """
    options = options or ClosureOptions()
    options.check()
    t0, c0 = time.perf_counter(), time.process_time()
    model = model if isinstance(model, Model) else load_bundle(model)
    ds = dataset if isinstance(dataset, CaptureDataset) else CaptureDataset(dataset)
    man, mesh = ds.manifest, model.mesh
    missing = [k for k in SPOT_FIELDS if k not in spots]
    if missing:
        raise InputError(f"the spot table lacks {missing}", "closure", "pass Resampled.spots of this capture")
    if mesh.n_vertices != ds.mesh.n_vertices:
        raise InputError(f"the model has {mesh.n_vertices} vertices, the capture's mesh {ds.mesh.n_vertices}",
                         str(ds.root), "close a model with the capture it was processed from")
    bands = np.asarray(options.bands_mm, float)
    names = band_names(bands)
    cols = frame_columns(bands)
    rows = sample_frames(spots, options.frames, options.seed)
    _, beam_r = effective_optics(man)
    fresnel = _fresnel_of(man)
    vpr = float(man.value_per_radiance)
    wb = np.asarray(man.white_balance, float)
    power = np.array([float(l.get("power_mw", 0.0)) for l in man.lasers])
    if not (vpr > 0 and np.all(power > 0)):
        raise InputError(f"value_per_radiance {vpr}, laser powers {power.tolist()}", str(ds.root / "manifest.json"),
                         "must be positive")
    sat = _manifest_saturation(ds)
    geos: dict = {}

    def geometry(v: int) -> _ViewGeometry:  # once per view
        if v not in geos:
            geos[v] = _view_geometry(mesh, ds.views[v].camera, options.min_cos_view)
        return geos[v]

    t = time.perf_counter()
    g_man = shot_gain(man)
    if g_man is not None:
        g_shot, shot = [g_man] * 3, {"source": "manifest"}
    elif int(options.shot_pairs) > 0:
        g_shot, shot = estimate_shot_gain(ds, spots, geometry, options, sat)
        shot["source"] = "pairs"
    else:
        g_shot, shot = [None] * 3, {"source": None}
    shot["gain"] = dict(zip(CHANNELS, g_shot))
    t_shot = time.perf_counter() - t
    want_global = bool(options.global_only) and has_local_term(model)
    table = np.zeros((rows.size, len(cols)))
    C = {c: i for i, c in enumerate(cols)}
    sec = dict(render=0.0, read=0.0, compare=0.0, shot_gain=t_shot)
    example, ex_score = None, -np.inf
    views = np.asarray(spots["view"], np.int64)[rows]
    done, total = 0, rows.size
    for v in np.unique(views):
        t = time.perf_counter()
        if not 0 <= v < len(ds.views):
            raise InputError(f"the spot table names view {v}; the capture has {len(ds.views)}", str(ds.root))
        view = ds.views[int(v)]
        cam = view.camera
        geo = geometry(int(v))
        vr = rows[views == v]
        lights, beam_of = _beam_lights(spots, vr, np.asarray(view.projector.position, float), power, beam_r)
        img = np.zeros((len(lights), geo.pix.size, 3), np.float32)
        img_g = np.zeros_like(img) if want_global else None
        for b0 in range(0, len(lights), int(options.batch)):  # batches of beams
            ls = lights[b0:b0 + int(options.batch)]
            im, _ = render_model_image(model, relight_full(model, ls, fresnel=fresnel), cam, fresnel)
            img[b0:b0 + len(ls)] = im.reshape(len(ls), -1, 3)[:, geo.pix]
            if want_global:
                im, _ = render_model_image(model, relight_full(model, ls, terms=("global",), fresnel=fresnel),
                                           cam, fresnel)
                img_g[b0:b0 + len(ls)] = im.reshape(len(ls), -1, 3)[:, geo.pix]
        sec["render"] += time.perf_counter() - t
        for ci, color in enumerate(man.colors):  # the frames of this view, colour by colour
            sel = np.flatnonzero(np.asarray(spots["color"])[vr] == ci)
            if sel.size == 0:
                continue
            t = time.perf_counter()
            r_c = vr[sel]
            frames = ds.read_frames(int(v), color, np.asarray(spots["laser"], np.int64)[r_c])
            sigma = estimate_sigma(frames, geo.background) if geo.background.size else 0.0
            sec["read"] += time.perf_counter() - t
            t = time.perf_counter()
            meas = frames.reshape(len(r_c), -1)[:, geo.pix].astype(np.float64)
            gain = np.asarray(spots["gain"], np.float64)[r_c]
            scale = vpr / (wb[ci] * np.where(gain > 0, gain, 1.0))  # radiance -> frame value, as resampling inverts
            pred = img[beam_of[sel], :, ci].astype(np.float64) * scale[:, None]
            pred_g = img_g[beam_of[sel], :, ci].astype(np.float64) * scale[:, None] if want_global else pred
            var = sigma * sigma + (g_shot[ci] or 0.0) * np.maximum(meas, 0.0)
            sd = np.sqrt(var)
            use = (pred >= options.model_sigma * sd) | (meas >= options.measured_sigma * sd)
            if sd.max(initial=0.0) <= 0.0:  # no noise estimate: every lit pixel
                use = (pred > 0) | (meas > 0)
            if sat is not None:
                use &= meas < sat
            dist = np.linalg.norm(geo.point[None, :, :] - np.asarray(spots["point"], np.float64)[r_c][:, None, :],
                                  axis=2)
            spec = np.asarray(spots["specular"], bool)[r_c]
            use &= ~(spec[:, None] & (dist < options.specular_radius_mm))
            _score(table, C, r_c=r_c, rows=rows, use=use, pred=pred,
                   pred_g=pred_g, meas=meas, var=var, parity=geo.parity, dist=dist, bands=bands, names=names,
                   min_pixels=int(options.min_pixels), v=int(v), ci=ci, spots=spots)
            # the example frame: the valid one whose ratio is nearest 1 among those with the most pixels
            pos = np.searchsorted(rows, r_c)
            for j, rr in enumerate(pos):
                if table[rr, C["valid"]] > 0:
                    s = table[rr, C["n_pixels"]] / (1.0 + 20.0 * abs(table[rr, C["ratio"]] - 1.0))
                    if s > ex_score:
                        ex_score = s
                        example = _example(cam, geo, meas[j], pred[j], use[j], int(v), ci,
                                           int(spots["laser"][r_c[j]]), float(table[rr, C["ratio"]]))
            sec["compare"] += time.perf_counter() - t
            done += sel.size
            if progress is not None:
                progress(done, total)
    seconds = {**sec, "total": time.perf_counter() - t0, "cpu": time.process_time() - c0}
    stats = summarise(table, cols, names, [float(b) for b in bands], int(options.frames), shot)
    stats["seed"] = int(options.seed)
    stats["terms"] = ["local", "global"] if has_local_term(model) else ["global"]
    stats["beam_radius_mm"] = float(beam_r)
    stats["seconds"] = {k: round(float(x), 3) for k, x in seconds.items()}
    return ClosureResult(stats, table, cols, example, seconds)


def _score(table, C, *, r_c, rows, use, pred, pred_g, meas, var, parity, dist, bands, names, min_pixels,
           v, ci, spots) -> None:
    """Fill the table rows of the frames ``r_c`` (one view and colour) from their pixels."""
    pos = np.searchsorted(rows, r_c)
    u = use.astype(np.float64)
    M, S, G, V = (pred * u).sum(1), (meas * u).sum(1), (pred_g * u).sum(1), (var * u).sum(1)
    n = use.sum(1)
    ok = (n >= min_pixels) & (S > 0)
    T = table
    T[pos, C["view"]] = v
    T[pos, C["color"]] = ci
    T[pos, C["laser"]] = np.asarray(spots["laser"], np.float64)[r_c]
    T[pos, C["valid"]] = ok
    Sd = np.where(ok, S, 1.0)
    T[pos, C["ratio"]] = np.where(ok, M / Sd, 0.0)
    T[pos, C["ratio_global"]] = np.where(ok, G / Sd, 0.0)
    T[pos, C["noise_sigma"]] = np.where(ok, np.sqrt(V) / Sd, 0.0)
    T[pos, C["n_pixels"]] = n
    T[pos, C["measured_sum"]] = S
    edges = np.r_[0.0, bands, np.inf]
    for k, name in enumerate(names):  # the bands, vectorised over the frames
        inb = use & (dist >= edges[k]) & (dist < edges[k + 1])
        ub = inb.astype(np.float64)
        Mk, Sk, Vk = (pred * ub).sum(1), (meas * ub).sum(1), (var * ub).sum(1)
        oa, ob = ub * parity[None, :], ub * ~parity[None, :]
        Ma, Sa, Mb, Sb = (pred * oa).sum(1), (meas * oa).sum(1), (pred * ob).sum(1), (meas * ob).sum(1)
        okk = (inb.sum(1) >= min_pixels) & (Sk > 0) & (Sa > 0) & (Sb > 0)
        Sd = np.where(okk, Sk, 1.0)
        T[pos, C[f"band_{name}_ratio"]] = np.where(okk, Mk / Sd, 0.0)
        T[pos, C[f"band_{name}_measured"]] = np.where(okk, Sk, 0.0)
        T[pos, C[f"band_{name}_noise"]] = np.where(okk, np.sqrt(Vk) / Sd, 0.0)
        T[pos, C[f"band_{name}_split"]] = np.where(
            okk, 0.5 * np.abs(Ma / np.where(okk, Sa, 1.0) - Mb / np.where(okk, Sb, 1.0)) / np.maximum(Mk / Sd, 1e-30),
            0.0)


def _example(cam, geo: _ViewGeometry, meas, pred, use, v, ci, laser, ratio) -> dict:
    H, W = int(cam.height), int(cam.width)
    out = {}
    for name, vals in (("measured", meas), ("model", pred)):
        a = np.zeros(H * W, np.float32)
        a[geo.pix] = vals
        out[name] = a.reshape(H, W)
    u = np.zeros(H * W, bool)
    u[geo.pix] = use
    out.update(used=u.reshape(H, W), view=v, color=ci, laser=laser, ratio=ratio)
    return out


def _quantiles(x: np.ndarray) -> dict:
    """Median, quartiles, IQR, 5-95 % and count of ``x`` (None for no data)."""
    if x.size == 0:
        return {"median": None, "q25": None, "q75": None, "iqr": None, "p05": None, "p95": None, "n_frames": 0}
    q = np.percentile(x, [5, 25, 50, 75, 95])
    return {"median": float(q[2]), "q25": float(q[1]), "q75": float(q[3]), "iqr": float(q[3] - q[1]),
            "p05": float(q[0]), "p95": float(q[4]), "n_frames": int(x.size)}


def summarise(table: np.ndarray, cols, names, bands: list, requested: int, shot: dict) -> dict:
    """``statistics.closure`` from the per-frame table (module docstring for the keys); ``shot``: where the
    photon gain came from (``source``: "manifest", "pairs" or None; ``gain`` per colour)."""
    src = shot.get("source")
    known = {c: shot.get("gain", {}).get(c) is not None for c in CHANNELS}
    how = {"manifest": " + photon shot noise (gain from the manifest's camera_model)",
           "pairs": " + photon shot noise (gain from pairs of neighbouring frames: the far-field residual of "
                    "their log ratio)"}.get(src, "") if any(known.values()) else \
        " (shot noise unknown: no photon gain in the manifest and no usable frame pairs)"
    C = {c: i for i, c in enumerate(cols)}
    valid = table[:, C["valid"]] > 0
    color = table[:, C["color"]].astype(np.int64)
    out = {"frames": int(valid.sum()), "frames_sampled": int(len(table)), "frames_requested": int(requested),
           "bands_mm": bands, "band_names": list(names), "ratio": {}, "ratio_global": {},
           "bands": {n: {} for n in names},
           "noise": {"method": "per pixel: read noise of the view's background pixels" + how,
                     "shot_noise": bool(all(known.values())), "shot_source": src,
                     **{k: v for k, v in shot.items() if k != "source"},
                     "sigma": {}, "iqr": {}},
           "within_noise": {}}
    for ci, c in enumerate(CHANNELS):
        m = valid & (color == ci)
        r = table[m, C["ratio"]]
        q = _quantiles(r)
        out["ratio"][c] = q
        out["ratio_global"][c] = _quantiles(table[m, C["ratio_global"]])
        for name in names:
            mb = m & (table[:, C[f"band_{name}_measured"]] > 0)
            qb = _quantiles(table[mb, C[f"band_{name}_ratio"]])
            qb["noise_sigma"] = float(np.median(table[mb, C[f"band_{name}_noise"]])) if mb.any() else None
            # |r_a - r_b| / 2 is one draw of the ratio's sigma; the median of |N(0, 1)| is 0.6745
            qb["split_half_sigma"] = float(np.median(table[mb, C[f"band_{name}_split"]]) / 0.6745) if mb.any() \
                else None
            out["bands"][name][c] = qb
        if q["n_frames"]:
            rel = table[m, C["noise_sigma"]]
            sig = float(np.median(rel))
            se = _MEDIAN_SE * sig / math.sqrt(q["n_frames"])
            within = abs(q["median"] - 1.0) <= 3.0 * se and q["iqr"] / _IQR_SIGMA <= 1.5 * sig * q["median"]
            out["noise"]["sigma"][c] = sig
            out["noise"]["iqr"][c] = _IQR_SIGMA * sig
            out["within_noise"][c] = bool(within)
        else:
            out["noise"]["sigma"][c] = out["noise"]["iqr"][c] = None
            out["within_noise"][c] = None
    out["summary"] = summary_line(out)
    return out


def summary_line(st: dict) -> str:
    """``closure (150 frames): model/measured 1.012 r, 0.998 g, 1.021 b (IQR ...); frame noise ±...``."""
    f = lambda x, p=3: "—" if x is None else f"{x:.{p}f}"
    med = ", ".join(f"{f(st['ratio'][c]['median'])} {c}" for c in CHANNELS)
    iqr = ", ".join(f(st["ratio"][c]["iqr"]) for c in CHANNELS)
    noise = ", ".join(f(st["noise"]["sigma"][c], 4) for c in CHANNELS)
    w = [st["within_noise"][c] for c in CHANNELS]
    verdict = "within the frame noise" if all(x is True for x in w) else \
        "not within the frame noise" if any(x is False for x in w) else "not scored"
    return (f"closure ({st['frames']} frames): model/measured {med} (IQR {iqr}); frame noise ±{noise}"
            f"{'' if st['noise']['shot_noise'] else ' (read noise only)'} — {verdict}")


# ------------------------------------------------------------------------------------------- the bundle

def run_closure(bundle, dataset, spots: dict, options: ClosureOptions | None = None, progress=None,
                figure: bool = True) -> dict:
    """:func:`closure` of a written bundle, its results stored in it: ``statistics.closure`` in
    ``model.json`` (rewritten atomically), the per-frame table ``diagnostics/closure_frames.npy`` and
    (``figure``) ``diagnostics/closure.png``. Returns the statistics."""
    from ..fsutil import atomic_save_npy, atomic_write_json, read_json

    bundle = Path(bundle)
    res = closure(bundle, dataset, spots, options, progress)
    diag = bundle / "diagnostics"
    atomic_save_npy(diag / "closure_frames.npy", res.frames)
    st = dict(res.stats)
    st["frame_table"] = {"file": "diagnostics/closure_frames.npy", "columns": list(res.columns)}
    if figure and len(res.frames):
        from ..report.figures_closure import closure_figure

        t = time.perf_counter()
        closure_figure(diag / "closure.png", res)
        st["figure"] = "diagnostics/closure.png"
        st["seconds"]["figure"] = round(time.perf_counter() - t, 3)
    meta = read_json(bundle / "model.json")
    meta.setdefault("statistics", {})["closure"] = st
    files = meta.setdefault("files", {})
    files["diagnostics"] = sorted(set(files.get("diagnostics", [])) | {"diagnostics/closure_frames.npy"})
    atomic_write_json(bundle / "model.json", meta)
    return st


def flat_metrics(closure_stats: dict, prefix: str = "closure") -> dict:
    """``statistics.closure`` as flat dotted keys (``closure.ratio.r.median``, ``closure.bands.0-2.g.iqr``,
    ``closure.noise.sigma.b``, ``closure.within_noise.r``, ...) of numbers, booleans and strings."""
    out = {}

    def walk(d, key):
        if isinstance(d, dict):
            for k, v in d.items():
                walk(v, f"{key}.{k}")
        elif isinstance(d, (bool, int, float, str)) or d is None:
            out[key] = d

    walk({k: v for k, v in closure_stats.items() if k not in ("frame_table",)}, prefix)
    return out


__all__ = ["ClosureOptions", "ClosureResult", "closure", "run_closure", "sample_frames", "summarise",
           "summary_line", "flat_metrics", "band_names", "frame_columns", "shot_gain", "FRAME_COLUMNS"]
