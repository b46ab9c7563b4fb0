"""Synthetic calibration inputs with known answers (board images rendered with known intrinsics and
noise; paper §4.4): ChArUco board photographs and laser hit points from a known projector.

Board images are rendered the way a camera forms them, not warped: every (supersampled) pixel of the
distorted image is undistorted (``cv2.undistortPointsIter``), its ray intersected with the board plane at
the given pose and the board's texture (``CharucoBoard.generateImage``, white margin) sampled bilinearly;
then area averaging to the sensor (anti-aliasing), the lens blur (Gaussian), a vignette (``1 - v r^2``),
a dark background where the ray misses the board, Gaussian noise and 8-bit quantisation. The corners'
true positions are therefore exactly the distorted projections of the board's object points.
"""
from __future__ import annotations

import numpy as np

from .intrinsics import BoardSpec, _cv2

#: texture resolution of the rendered board (pixels per mm)
_TEXTURE_PX_PER_MM = 8.0
#: white margin around the printed board, in squares
_MARGIN_SQUARES = 0.5


def board_texture(spec: BoardSpec, px_per_mm: float = _TEXTURE_PX_PER_MM) -> tuple[np.ndarray, float, float]:
    """``(texture (h, w) uint8, px_per_mm, margin_px)``: the printed board; board point ``(X, Y)`` mm is at
    texture pixel ``(margin + X * px_per_mm - 0.5, margin + Y * px_per_mm - 0.5)`` (pixel centres at integers)."""
    sq = int(round(spec.square_mm * px_per_mm))
    ppm = sq / spec.square_mm
    m = int(round(_MARGIN_SQUARES * sq))
    w, h = spec.squares_x * sq + 2 * m, spec.squares_y * sq + 2 * m
    img = spec.board().generateImage((w, h), marginSize=m, borderBits=1)
    return img, ppm, float(m)


def distort_normalized(xy: np.ndarray, dist) -> np.ndarray:
    """OpenCV's lens model on normalised coordinates ``(n, 2)``: ``dist = (k1, k2, p1, p2[, k3])``."""
    k = np.zeros(5)
    dv = np.asarray(dist, float).reshape(-1)[:5]
    k[:dv.size] = dv
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    rad = 1.0 + r2 * (k[0] + r2 * (k[1] + r2 * k[4]))
    xd = x * rad + 2 * k[2] * x * y + k[3] * (r2 + 2 * x * x)
    yd = y * rad + k[2] * (r2 + 2 * y * y) + 2 * k[3] * x * y
    return np.column_stack([xd, yd])


def undistort_normalized(uv: np.ndarray, K, dist, iterations: int = 12) -> np.ndarray:
    """Pixels ``(n, 2)`` -> undistorted normalised coordinates ``(n, 2)`` (fixed-point iteration of the
    inverse of :func:`distort_normalized`; converges to ~1e-12 for mild lens distortion)."""
    K = np.asarray(K, float)
    xd = (uv[:, 0] - K[0, 2]) / K[0, 0]
    yd = (uv[:, 1] - K[1, 2]) / K[1, 1]
    target = np.column_stack([xd, yd])
    x = target.copy()
    for _ in range(int(iterations)):
        x = x + (target - distort_normalized(x, dist))
    return x


_RAYS_CACHE: dict = {}


def sensor_rays(K, dist, size: tuple[int, int], supersample: int) -> np.ndarray:
    """``(H*s * W*s, 2)`` undistorted normalised coordinates of the supersampled pixel centres (row-major),
    cached per camera (rendering many images of one camera undistorts once)."""
    W, H, s = int(size[0]), int(size[1]), int(supersample)
    key = (np.asarray(K, float).tobytes(), np.asarray(dist, float).tobytes(), W, H, s)
    if key not in _RAYS_CACHE:
        off = (np.arange(s) + 0.5) / s - 0.5
        uu = (np.arange(W)[:, None] + off[None, :]).ravel()
        vv = (np.arange(H)[:, None] + off[None, :]).ravel()
        gu, gv = np.meshgrid(uu, vv)
        _RAYS_CACHE.clear()
        _RAYS_CACHE[key] = undistort_normalized(np.column_stack([gu.ravel(), gv.ravel()]), K, dist)
    return _RAYS_CACHE[key]


def render_board(spec: BoardSpec, K, dist, rvec, tvec, size: tuple[int, int], rng: np.random.Generator,
                 blur_px: float = 0.6, noise: float = 2.0, vignette: float = 0.25, background: float = 40.0,
                 supersample: int = 2, texture=None) -> np.ndarray:
    """One photograph ``(H, W) uint8`` of the board at pose ``rvec, tvec`` (board -> camera, mm) through a
    camera ``K (3, 3)``, ``dist (5,)`` of ``size = (W, H)``. ``noise``: Gaussian sigma in 8-bit steps;
    ``vignette``: relative darkening at the image corner; ``background``: grey level off the board."""
    cv2 = _cv2()
    W, H = int(size[0]), int(size[1])
    tex, ppm, m = texture if texture is not None else board_texture(spec)
    s = int(supersample)
    und = sensor_rays(K, dist, size, s)
    R, _ = cv2.Rodrigues(np.asarray(rvec, float).reshape(3, 1))
    t = np.asarray(tvec, float).reshape(3)
    d = np.column_stack([und, np.ones(len(und))])  # rays in the camera frame
    db = d @ R  # R^T d, in the board frame
    ob = -R.T @ t  # camera centre in the board frame
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = -ob[2] / db[:, 2]
    ok = np.isfinite(lam) & (lam > 0)
    X = np.where(ok, ob[0] + lam * db[:, 0], -1e9)
    Y = np.where(ok, ob[1] + lam * db[:, 1], -1e9)
    mx = (m + X * ppm - 0.5).astype(np.float32).reshape(H * s, W * s)
    my = (m + Y * ppm - 0.5).astype(np.float32).reshape(H * s, W * s)
    img = cv2.remap(tex.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=float(background))
    img = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA) if s > 1 else img
    # the board's white is ~235, its black ~20 (print contrast), then the lens
    img = 20.0 + img * ((235.0 - 20.0) / 255.0)
    if blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), float(blur_px))
    yy, xx = np.mgrid[0:H, 0:W]
    r2 = ((xx - (W - 1) / 2) ** 2 + (yy - (H - 1) / 2) ** 2) / (((W - 1) / 2) ** 2 + ((H - 1) / 2) ** 2)
    img = img * (1.0 - vignette * r2)
    if noise > 0:
        img = img + rng.normal(0.0, noise, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def board_poses(spec: BoardSpec, K, size: tuple[int, int], n: int, rng: np.random.Generator,
                fill: float = 0.55, max_tilt_deg: float = 40.0) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` board poses ``(rvec (3,), tvec (3,))`` (board -> camera, mm) that a technician would take:
    tilted up to ``max_tilt_deg`` about random in-plane axes, the board filling about ``fill`` of the
    image width, its centre spread over the frame."""
    cv2 = _cv2()
    W, H = size
    bw, bh = spec.squares_x * spec.square_mm, spec.squares_y * spec.square_mm
    f = float(K[0][0])
    dist = f * bw / (fill * W)
    out = []
    for _ in range(int(n)):
        axis = rng.normal(size=3)
        axis[2] *= 0.3
        axis /= np.linalg.norm(axis)
        ang = np.radians(rng.uniform(10.0, max_tilt_deg))
        Rt, _ = cv2.Rodrigues(axis * ang)
        spin = np.radians(rng.uniform(-15, 15))
        Rs, _ = cv2.Rodrigues(np.array([0.0, 0.0, spin]))
        R = Rt @ Rs
        z = dist * rng.uniform(0.85, 1.15)
        cx = rng.uniform(-0.22, 0.22) * W * z / f
        cy = rng.uniform(-0.22, 0.22) * H * z / f
        centre = np.array([bw / 2, bh / 2, 0.0])
        t = np.array([cx, cy, z]) - R @ centre
        rvec, _ = cv2.Rodrigues(R)
        out.append((rvec.reshape(3), t))
    return out


def projector_hits(projector, deflections, surface_points_fn=None, noise_mm: float = 0.0,
                   rng: np.random.Generator | None = None):
    """Hit points of a known projector's rays: ``surface_points_fn(origins, dirs) -> (hit (n,) bool,
    points (n, 3))`` (e.g. ray casting against a mesh), plus isotropic Gaussian noise of ``noise_mm`` (the
    camera's back-projection error). Returns ``(kept deflections (k, 2), points (k, 3))``."""
    o, d = projector.rays(deflections)
    hit, pts = surface_points_fn(o, d)
    pts = np.asarray(pts, float)[hit]
    if noise_mm > 0:
        pts = pts + (rng or np.random.default_rng(0)).normal(0.0, noise_mm, pts.shape)
    return np.asarray(deflections, float).reshape(-1, 2)[hit], pts
