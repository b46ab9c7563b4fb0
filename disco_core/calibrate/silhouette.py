"""Object pose per view by silhouette registration (paper §4.4: "we use a silhouette based registration
algorithm [Lensch et al. 2001] to recover the pose of the target object relative to the camera"; the
silhouette comes from the fully lit image of each view, §4).

1. **Segmentation** (:func:`segment_silhouette`): the lit image's luminance above a threshold between the
   background level (median of the image border) and the object's bright level (99th percentile), then
   morphological closing, holes filled, components smaller than ``min_area_px`` dropped (specks; an
   opening would also erase thin parts such as ears and tails, so it is off by default).
2. **Rendering** (:func:`render_coverage`): the mesh's silhouette for a pose is the union of its projected
   front-facing triangles, rasterised on a ``supersample``-times finer grid (vectorised edge functions
   over all triangle / sample pairs) and area-averaged to pixel *coverage* in [0, 1].
3. **Optimisation** (:func:`register_pose`): the 6-DoF pose correction (a rotation about the object's
   centre and a translation, in the camera frame) minimises the squared difference between the
   Gaussian-blurred rendered coverage and the blurred image mask (scipy ``least_squares``, numeric
   Jacobian) over a coarse-to-fine schedule of blur widths (``BLUR_SCHEDULE_PX``): the wide blur gives the
   capture range of a few millimetres and degrees, the narrow one the accuracy. Parameters are scaled to
   millimetres of contour motion (rotation x object radius, depth x radius / distance), so one finite
   difference step fits all six.

Departures from Lensch et al. 2001, and why: they compare binary silhouettes by XOR area on graphics
hardware with a downhill simplex; the XOR of binary masks is piecewise constant in the pose, so here the
rendered side is a coverage (area-sampled) and both are blurred, which makes the objective smooth enough
for Gauss-Newton and unbiased against a centre-sampled image mask. With ``joint=True``
(:func:`register_views`) all views of one camera position share one pose correction: the turntable moves
the object, not the camera, so the views differ by the known turntable rotation — several silhouettes
pin the depth along the optical axis that one silhouette resolves worst (measured in
``docs/calibration.md``).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from ..constants import (SIL_BLUR_SCHEDULE_PX, SIL_FD_STEP_PX, SIL_MIN_AREA_PX, SIL_SUPERSAMPLE,
                         SIL_THRESHOLD_REL)
from ..errors import InputError
from ..geometry.frames import Camera
from ..geometry.mesh import Mesh
from .common import CalibrationError, rotation_angle_deg, rotvec_to_matrix

#: most (triangle, sample) pairs tested at once by the rasteriser
_RASTER_BATCH = 1 << 21


# ------------------------------------------------------------------------------------------ segmentation

def luminance(image: np.ndarray) -> np.ndarray:
    """``(H, W)`` float64 luminance of an ``(H, W)`` or ``(H, W, 3)`` linear image (NaN/Inf -> 0)."""
    img = np.asarray(image, dtype=np.float64)
    if img.ndim == 3:
        img = img[..., :3] @ np.array([0.2126, 0.7152, 0.0722])[: img.shape[2]] if img.shape[2] >= 3 else img[..., 0]
    if img.ndim != 2:
        raise InputError(f"lit image has shape {np.asarray(image).shape}", "segment_silhouette",
                         "give an (H, W) or (H, W, 3) image")
    return np.nan_to_num(img, nan=0.0, posinf=0.0, neginf=0.0)


def segment_silhouette(image: np.ndarray, threshold_rel: float = SIL_THRESHOLD_REL, open_px: int = 0,
                       close_px: int = 0, min_area_px: int = SIL_MIN_AREA_PX, where: str = "lit image") -> np.ndarray:
    """The object's silhouette ``(H, W) bool`` in a fully lit image ``(H, W[, 3])``.

    Threshold ``bg + threshold_rel * (p99 - bg)`` with ``bg`` the median of the image border, then opening
    with a ``(2 open_px + 1)`` square, closing with ``(2 close_px + 1)``, hole filling, and components under
    ``min_area_px`` pixels removed. Raises ``CalibrationError`` (naming ``where``) when nothing is left or
    the object touches the whole border (no background).
    """
    y = luminance(image)
    H, W = y.shape
    border = np.concatenate([y[0], y[-1], y[1:-1, 0], y[1:-1, -1]])
    bg = float(np.median(border))
    top = float(np.percentile(y, 99.0))
    if not top > bg:
        raise CalibrationError("the lit image shows no object brighter than its border", where,
                               "check the lit image: spotlights on, object in view, background dark")
    m = y > bg + threshold_rel * (top - bg)
    if open_px > 0:
        m = ndimage.binary_opening(m, np.ones((2 * open_px + 1,) * 2, bool))
    if close_px > 0:
        m = ndimage.binary_closing(m, np.ones((2 * close_px + 1,) * 2, bool), border_value=0)
    m = ndimage.binary_fill_holes(m)
    lab, n = ndimage.label(m)
    if n:
        sizes = np.bincount(lab.ravel(), minlength=n + 1)
        keep = sizes >= int(min_area_px)
        keep[0] = False
        m = keep[lab]
    if not m.any():
        raise CalibrationError("no silhouette found in the lit image", where,
                               "lower threshold_rel or check the exposure of the lit image")
    if np.mean(np.concatenate([m[0], m[-1], m[:, 0], m[:, -1]])) > 0.5:
        raise CalibrationError("the silhouette covers most of the image border", where,
                               "the background is not darker than the object: darken it or lower the spotlights")
    return m


# ------------------------------------------------------------------------------------------ rendering

def _raster_union(tri: np.ndarray, W: int, H: int) -> np.ndarray:
    """``(H, W) bool``: sample centres (integer coordinates) inside any of the 2D triangles ``tri (n, 3, 2)``
    (per triangle the samples of its bounding box, three edge functions; vectorised over all pairs)."""
    out = np.zeros(H * W, bool)
    if len(tri) == 0:
        return out.reshape(H, W)
    lo = np.maximum(np.ceil(tri.min(axis=1)), 0).astype(np.int32)
    hi = np.minimum(np.floor(tri.max(axis=1)), [W - 1, H - 1]).astype(np.int32)
    w = hi[:, 0] - lo[:, 0] + 1
    h = hi[:, 1] - lo[:, 1] + 1
    ok = (w > 0) & (h > 0)
    tri, lo, w, h = tri[ok], lo[ok], w[ok], h[ok]
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    sgn = np.where(area >= 0, 1.0, -1.0)
    # edge e (p0 -> p1): f = A x + B y + C >= 0 inside, relative to the bounding box's corner
    coef = []
    for p0, p1 in ((a, b), (b, c), (c, a)):
        A = -(p1[:, 1] - p0[:, 1]) * sgn
        B = (p1[:, 0] - p0[:, 0]) * sgn
        C = A * (lo[:, 0] - p0[:, 0]) + B * (lo[:, 1] - p0[:, 1])
        coef.append((A.astype(np.float32), B.astype(np.float32), C.astype(np.float32)))
    cnt = (w * h).astype(np.int64)
    ends = np.cumsum(cnt)
    s = 0
    while s < len(cnt):  # batches of triangles with bounded (triangle, sample) pairs
        base = int(ends[s - 1]) if s else 0
        e = max(int(np.searchsorted(ends, base + _RASTER_BATCH, side="right")), s + 1)
        idx = np.repeat(np.arange(s, e, dtype=np.int32), cnt[s:e])
        local = (np.arange(idx.size, dtype=np.int64) - np.repeat(ends[s:e] - cnt[s:e] - base, cnt[s:e])).astype(np.int32)
        wi = w[idx]
        dy = local // wi
        dx = local - dy * wi
        inside = np.ones(idx.size, bool)
        for A, B, C in coef:
            inside &= A[idx] * dx + B[idx] * dy + C[idx] >= 0
        out[((lo[idx, 1] + dy) * W + lo[idx, 0] + dx)[inside]] = True
        s = e
    return out.reshape(H, W)


def render_coverage(mesh: Mesh, camera: Camera, supersample: int = SIL_SUPERSAMPLE) -> np.ndarray:
    """``(H, W) float32`` fraction of each pixel covered by the mesh's silhouette from ``camera``
    (``supersample`` x ``supersample`` samples per pixel; triangles behind the camera are skipped)."""
    S = int(supersample)
    V = mesh.vertices
    F = mesh.faces
    uv, z = camera.project(V)
    c = camera.center
    n = mesh.face_normals
    front = np.einsum("ij,ij->i", V[F[:, 0]] - c, n) < 0
    front &= np.all(z[F] > 1e-6, axis=1)
    tri = ((uv[F[front]] + 0.5) * S - 0.5)
    m = _raster_union(tri, camera.width * S, camera.height * S)
    return m.reshape(camera.height, S, camera.width, S).mean(axis=(1, 3), dtype=np.float32)


# ------------------------------------------------------------------------------------------ optimisation

@dataclass
class PoseResult:
    """The registered pose of one view (or of the views of one camera position, ``joint``)."""

    views: list  # view indices
    cameras: list  # registered Camera per view
    initial_cameras: list
    rotation_deg: float  # size of the applied correction
    translation_mm: float
    iou: list  # per view, rendered (registered) silhouette vs image mask, coverage > 0.5
    iou_initial: list
    residual_rms: float  # final blurred-coverage residual (fraction of a pixel)
    evaluations: int
    history: list = field(default_factory=list)  # (blur px, cost) per level

    def to_dict(self) -> dict:
        return {"views": [int(v) for v in self.views], "cameras": [c.to_dict() for c in self.cameras],
                "correction_rotation_deg": float(self.rotation_deg),
                "correction_translation_mm": float(self.translation_mm),
                "iou": [float(v) for v in self.iou], "iou_initial": [float(v) for v in self.iou_initial],
                "residual_rms": float(self.residual_rms), "evaluations": int(self.evaluations),
                "history": [[float(a), float(b)] for a, b in self.history]}


def _apply(camera: Camera, x: np.ndarray, centre_cam: np.ndarray, scale: np.ndarray) -> Camera:
    """The camera after the correction ``x (6,)`` (scaled units) about ``centre_cam (3,)`` (camera frame)."""
    p = x / scale
    Rw = rotvec_to_matrix(p[:3])
    R = Rw @ camera.R
    t = Rw @ (camera.t - centre_cam) + centre_cam + p[3:]
    return Camera(camera.K, R, t, camera.width, camera.height)


def _iou(cov: np.ndarray, mask: np.ndarray) -> float:
    a = cov > 0.5
    u = np.logical_or(a, mask).sum()
    return float(np.logical_and(a, mask).sum() / u) if u else 0.0


def register_views(mesh: Mesh, cameras: list[Camera], masks: list[np.ndarray], views: list[int] | None = None,
                   schedule=SIL_BLUR_SCHEDULE_PX, supersample: int = SIL_SUPERSAMPLE,
                   max_iter: int = 12) -> PoseResult:
    """Register the mesh to the silhouettes ``masks`` (``(H, W) bool`` each) of views seen by ``cameras``
    (initial poses) with ONE correction shared by all of them (a rotation about the object's centre and a
    translation, both in the frame of the first camera; for views of one lab-fixed camera at several
    turntable angles that frame is the same for all). One view: the paper's per-view registration.

    Returns :class:`PoseResult`. Raises ``CalibrationError`` when the initial pose does not overlap the
    silhouette at all or the result does (IoU below 0.5: wrong object, or the start is too far off).
    """
    if len(cameras) == 0 or len(cameras) != len(masks):
        raise InputError(f"{len(cameras)} cameras, {len(masks)} masks", "register_views", "give one mask per camera")
    views = list(range(len(cameras))) if views is None else list(views)
    ref = cameras[0]
    for c, m in zip(cameras, masks):
        if m.shape != (c.height, c.width):
            raise InputError(f"mask {m.shape} for a {c.width}x{c.height} camera", f"view {views[0]}",
                             "segment the lit image of the same view")
        if not (np.allclose(c.R @ c.R.T, np.eye(3), atol=1e-6)):
            raise InputError("camera rotation is not orthonormal", f"view {views[0]}")
    # the object's centre in the (shared) camera frame and the scales: mm of contour motion per unit
    centre_w = 0.5 * (mesh.vertices.min(0) + mesh.vertices.max(0))
    cc = ref.R @ centre_w + ref.t
    radius = float(np.linalg.norm(mesh.vertices - centre_w, axis=1).max())
    depth = max(float(cc[2]), 1e-6)
    f = float(ref.K[0, 0])
    px_mm = depth / f  # mm per pixel at the object
    scale = np.array([radius, radius, radius, 1.0, 1.0, radius / depth])
    init_cov = [render_coverage(mesh, c, supersample) for c in cameras]
    iou0 = [_iou(cv, m) for cv, m in zip(init_cov, masks)]
    if max(iou0) == 0.0:
        raise CalibrationError("the initial pose puts the mesh where the lit image shows no object",
                               f"view(s) {views}", "give a rough initial pose (a few mm and degrees) in the manifest")
    masks_f = [m.astype(np.float32) for m in masks]
    # region of interest: where either silhouette can be, with the widest blur's margin
    pad = int(np.ceil(3 * max(schedule))) + int(np.ceil(4 * 3.0 / max(px_mm, 1e-9)))
    rois = []
    for cv, m in zip(init_cov, masks):
        ys, xs = np.nonzero((cv > 0) | m)
        rois.append((slice(max(0, ys.min() - pad), ys.max() + pad + 1), slice(max(0, xs.min() - pad), xs.max() + pad + 1)))
    x = np.zeros(6)
    nfev = 0
    history = []
    res_rms = 0.0
    for sigma in schedule:
        targets = [ndimage.gaussian_filter(mf, sigma, mode="constant")[r] for mf, r in zip(masks_f, rois)]

        def resid(xx, sigma=sigma, targets=targets):
            out = []
            for c, t, r in zip(cameras, targets, rois):
                cov = render_coverage(mesh, _apply(c, xx, cc, scale), supersample)
                out.append((ndimage.gaussian_filter(cov, sigma, mode="constant")[r] - t).ravel())
            return np.concatenate(out)

        step = max(SIL_FD_STEP_PX, 0.25 * sigma) * px_mm
        x, cost, n = _levenberg_marquardt(resid, x, step, tol=0.01 * px_mm, max_iter=max_iter)
        nfev += n
        history.append((float(sigma), float(cost)))
        res_rms = float(np.sqrt(cost / max(sum(r[0].stop - r[0].start for r in rois), 1)))
    final = [_apply(c, x, cc, scale) for c in cameras]
    iou = [_iou(render_coverage(mesh, c, supersample), m) for c, m in zip(final, masks)]
    if min(iou) < 0.5:
        raise CalibrationError(f"the registered silhouette overlaps the image's by IoU {min(iou):.2f} only",
                               f"view(s) {views}", "check the mesh and the lit image, or start closer to the pose")
    p = x / scale
    return PoseResult(views, final, list(cameras), float(np.degrees(np.linalg.norm(p[:3]))),
                      float(np.linalg.norm(p[3:])), iou, iou0, res_rms, nfev, history)


def _levenberg_marquardt(resid, x0: np.ndarray, step: float, tol: float, max_iter: int):
    """Minimise ``|resid(x)|^2`` from ``x0`` by Levenberg-Marquardt with a forward-difference Jacobian of
    step ``step`` (the objective is piecewise smooth at the sample spacing: a fixed, not-too-small step).
    Stops when a step is below ``tol``. Returns ``(x, cost, evaluations)``."""
    x = np.asarray(x0, float).copy()
    r = resid(x)
    cost = float(r @ r)
    n = 1
    lam = 1e-3
    for _ in range(int(max_iter)):
        J = np.empty((r.size, x.size))
        for i in range(x.size):
            e = np.zeros_like(x)
            e[i] = step
            J[:, i] = (resid(x + e) - r) / step
        n += x.size
        A = J.T @ J
        g = J.T @ r
        d = np.maximum(np.diag(A), 1e-12 * max(float(np.max(np.diag(A))), 1e-300))
        accepted = False
        for _try in range(6):
            dx = -np.linalg.solve(A + lam * np.diag(d), g)
            r_new = resid(x + dx)
            n += 1
            c_new = float(r_new @ r_new)
            if c_new < cost:
                x, r, cost = x + dx, r_new, c_new
                lam = max(lam / 3.0, 1e-6)
                accepted = True
                break
            lam *= 4.0
        if not accepted or np.linalg.norm(dx) < tol:
            break
    return x, cost, n


def register_pose(mesh: Mesh, camera: Camera, lit_image: np.ndarray, view: int = 0, **kw) -> PoseResult:
    """Per-view registration (paper §4.4): segment ``lit_image`` and register the mesh from the initial
    ``camera``. Keywords go to :func:`register_views`."""
    mask = segment_silhouette(lit_image, where=f"view {view} lit image")
    return register_views(mesh, [camera], [mask], [view], **kw)


def pose_error(est: Camera, true: Camera, mesh: Mesh) -> tuple[float, float]:
    """``(position error mm, rotation error deg)`` of an estimated camera pose: the object's centre in
    the two camera frames (the pose of the object relative to the camera, §4.4) and the relative rotation."""
    c = 0.5 * (mesh.vertices.min(0) + mesh.vertices.max(0))
    d = (est.R @ c + est.t) - (true.R @ c + true.t)
    return float(np.linalg.norm(d)), rotation_angle_deg(est.R, true.R)


def calibrate_pose(capture, update: bool = False, per_view: bool = False, views=None) -> dict:
    """``disco calibrate pose``: register the mesh to the lit image of every view, starting from the
    manifest's camera poses. By default the views of one camera position are registered together (one
    shared correction: the camera does not move while the turntable turns); ``per_view`` registers each
    view alone (the paper). ``update``: write the registered cameras into the manifest (atomically)."""
    from ..capture.dataset import CaptureDataset
    from .common import update_manifest

    ds = capture if isinstance(capture, CaptureDataset) else CaptureDataset(capture)
    mesh = ds.mesh
    sel = list(range(len(ds.views))) if views is None else [int(v) for v in views]
    groups: dict = {}
    for v in sel:
        groups.setdefault(v if per_view else ds.views[v].camera_index, []).append(v)
    results = []
    for key, vs in groups.items():
        masks = [segment_silhouette(ds.lit_image(v), where=f"{ds.root / ds.views[v].lit_image}") for v in vs]
        results.append(register_views(mesh, [ds.views[v].camera for v in vs], masks, vs))
    out = {"capture": str(ds.root), "mode": "per view" if per_view else "per camera position",
           "groups": [r.to_dict() for r in results]}
    if update:
        cams = {v: c for r in results for v, c in zip(r.views, r.cameras)}

        def change(m):
            for v, c in cams.items():
                m["views"][v]["camera"] = c.to_dict()

        update_manifest(ds.root, change, f"camera poses by silhouette registration ({out['mode']}; disco calibrate pose)")
        out["updated"] = str(ds.root / "manifest.json")
    return out
