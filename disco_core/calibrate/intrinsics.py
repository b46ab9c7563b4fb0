"""Camera intrinsics from ChArUco board images (paper §4.4: "We performed a geometric camera calibration
[Bouguet 2003] to recover the intrinsic parameters of the HDR camera").

Method: the board's ArUco markers are detected and its chessboard corners interpolated
(``cv2.aruco.CharucoDetector``); the matched object / image points of every usable image go to
``cv2.calibrateCameraExtended`` (Zhang's closed form, then Levenberg-Marquardt on the reprojection error:
the same pinhole + Brown-Conrady model as Bouguet's toolbox, ``dist = (k1, k2, p1, p2, k3)``).

Departures, and why:

- ChArUco instead of a plain chessboard: corners are identified by the markers, so a partly visible or
  partly occluded board still counts (a technician does not have to frame the whole board every time).
- Images with fewer than ``min_corners`` corners, or whose corners are collinear, are rejected *by name*
  before the fit; after it, images whose own RMS exceeds ``outlier_factor`` times the median are dropped
  (named) and the fit is run again once: one blurred or misdetected image cannot pull the model.
- ``k3`` is fixed at 0 unless asked for (``fit_k3``): for the mild distortion of a measurement lens it is
  not resolved by a dozen images and only adds variance.

The result, :class:`Intrinsics`, gives ``K`` in this project's OpenCV convention
(:class:`disco_core.geometry.frames.Camera`: pixel centres at integer coordinates) and the distortion;
our cameras are pinholes, so frames of a real lens are undistorted with :meth:`Intrinsics.undistort`
(same ``K``) before they enter a capture dataset.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ..constants import CALIB_MIN_CORNERS, CALIB_OUTLIER_FACTOR
from ..errors import InputError
from ..geometry.frames import Camera
from .common import CalibrationError


def _cv2():
    try:
        import cv2
    except ImportError as exc:  # pragma: no cover - a declared dependency
        raise InputError("OpenCV with the contrib modules is missing", "disco_core.calibrate",
                         "pip install opencv-contrib-python-headless") from exc
    if not hasattr(cv2, "aruco") or not hasattr(cv2.aruco, "CharucoDetector"):
        raise InputError(f"this OpenCV ({cv2.__version__}) has no cv2.aruco.CharucoDetector", "disco_core.calibrate",
                         "pip install 'opencv-contrib-python-headless>=4.8'")
    return cv2


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board: ``squares_x`` x ``squares_y`` chessboard squares of ``square_mm``, markers of
    ``marker_mm`` from the predefined ArUco ``dictionary`` (e.g. ``"DICT_4X4_50"``)."""

    squares_x: int = 7
    squares_y: int = 5
    square_mm: float = 20.0
    marker_mm: float = 15.0
    dictionary: str = "DICT_4X4_50"

    def __post_init__(self):
        if self.squares_x < 3 or self.squares_y < 3:
            raise InputError(f"board of {self.squares_x}x{self.squares_y} squares", "BoardSpec",
                             "a ChArUco board needs at least 3x3 squares")
        if not (0 < self.marker_mm < self.square_mm):
            raise InputError(f"marker {self.marker_mm} mm, square {self.square_mm} mm", "BoardSpec",
                             "the marker must be smaller than the square")

    @staticmethod
    def parse(text: str) -> "BoardSpec":
        """``"7x5:20:15[:DICT_4X4_50]"`` (squares, square mm, marker mm, dictionary) -> BoardSpec."""
        parts = str(text).split(":")
        try:
            sx, sy = (int(v) for v in parts[0].lower().split("x"))
            sq, mk = float(parts[1]), float(parts[2])
        except (ValueError, IndexError) as exc:
            raise InputError(f"board {text!r}", "--board", "write SQUARESxSQUARES:SQUARE_MM:MARKER_MM[:DICT], "
                             "e.g. 7x5:20:15:DICT_4X4_50") from exc
        return BoardSpec(sx, sy, sq, mk, parts[3] if len(parts) > 3 else "DICT_4X4_50")

    def board(self):
        """The ``cv2.aruco.CharucoBoard`` (object points in mm, board plane z = 0)."""
        cv2 = _cv2()
        code = getattr(cv2.aruco, self.dictionary, None)
        if not isinstance(code, int):
            raise InputError(f"unknown ArUco dictionary {self.dictionary!r}", "BoardSpec",
                             "use a cv2.aruco predefined name such as DICT_4X4_50 or DICT_5X5_100")
        d = cv2.aruco.getPredefinedDictionary(code)
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_mm, self.marker_mm, d)

    @property
    def n_corners(self) -> int:
        return (self.squares_x - 1) * (self.squares_y - 1)

    def to_dict(self) -> dict:
        return {"squares_x": self.squares_x, "squares_y": self.squares_y, "square_mm": self.square_mm,
                "marker_mm": self.marker_mm, "dictionary": self.dictionary}


@dataclass
class Detection:
    """The ChArUco corners found in one image."""

    name: str
    image_points: np.ndarray  # (n, 2) float64 pixels (OpenCV: pixel centres at integers)
    object_points: np.ndarray  # (n, 3) float64 mm on the board (z = 0)
    ids: np.ndarray  # (n,) int64 corner ids
    n_markers: int


@dataclass(frozen=True)
class Intrinsics:
    """Calibrated intrinsics. ``K (3, 3)``, ``dist (5,)`` = (k1, k2, p1, p2, k3), image ``width`` x
    ``height``; ``rms_px`` overall reprojection RMS, ``per_image_rms`` by image name, ``rejected`` image
    name -> reason."""

    K: np.ndarray
    dist: np.ndarray
    width: int
    height: int
    rms_px: float
    per_image_rms: dict = field(default_factory=dict)
    rejected: dict = field(default_factory=dict)
    n_corners: dict = field(default_factory=dict)

    def camera(self, R=np.eye(3), t=np.zeros(3)) -> Camera:
        """A pinhole :class:`Camera` with this ``K`` (for undistorted images) and pose ``R, t``."""
        return Camera(np.asarray(self.K, float).copy(), np.asarray(R, float), np.asarray(t, float),
                      int(self.width), int(self.height))

    def undistort(self, image: np.ndarray) -> np.ndarray:
        """The pinhole image (same ``K``) of a distorted ``(H, W[, C])`` image; dtype kept (float images
        bilinear, so linear HDR values stay linear)."""
        cv2 = _cv2()
        img = np.asarray(image)
        if img.shape[:2] != (self.height, self.width):
            raise InputError(f"image is {img.shape[1]}x{img.shape[0]}, the calibration {self.width}x{self.height}",
                             "Intrinsics.undistort", "undistort images of the calibrated camera only")
        m1, m2 = cv2.initUndistortRectifyMap(self.K, self.dist, None, self.K, (self.width, self.height), cv2.CV_32FC1)
        return cv2.remap(img, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def to_dict(self) -> dict:
        return {"K": np.asarray(self.K).tolist(), "dist": np.asarray(self.dist).tolist(), "width": int(self.width),
                "height": int(self.height), "rms_px": float(self.rms_px),
                "per_image_rms": {k: float(v) for k, v in self.per_image_rms.items()},
                "n_corners": {k: int(v) for k, v in self.n_corners.items()}, "rejected": dict(self.rejected),
                "distortion_model": "opencv (k1, k2, p1, p2, k3)", "convention": "OpenCV, pixel centres at integers"}

    @staticmethod
    def from_dict(d: dict) -> "Intrinsics":
        return Intrinsics(np.asarray(d["K"], float), np.asarray(d["dist"], float), int(d["width"]),
                          int(d["height"]), float(d.get("rms_px", 0.0)), dict(d.get("per_image_rms", {})),
                          dict(d.get("rejected", {})), dict(d.get("n_corners", {})))


def to_gray8(image: np.ndarray) -> np.ndarray:
    """``(H, W[, 3])`` image of any dtype -> ``(H, W) uint8`` for the detector; float (linear HDR) images are
    scaled so that their 99.5th percentile is white (a bright specular spot cannot darken the board)."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = img[..., :3].mean(axis=2) if img.shape[2] >= 3 else img[..., 0]
    if img.ndim != 2:
        raise InputError(f"image has shape {np.asarray(image).shape}", "to_gray8", "give an (H, W) or (H, W, 3) image")
    if img.dtype == np.uint8:
        return img
    f = np.nan_to_num(img.astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    top = float(np.percentile(f, 99.5)) if f.size else 0.0
    if img.dtype == np.uint16 and top <= 0:
        top = 65535.0
    if not top > 0:
        return np.zeros(f.shape, np.uint8)
    return np.clip(f * (255.0 / top), 0, 255).round().astype(np.uint8)


def load_image(path: str | Path) -> np.ndarray:
    """A board photograph as ``(H, W) uint8``: PNG/JPEG/TIFF through OpenCV, EXR through the project's reader."""
    cv2 = _cv2()
    p = Path(path)
    if not p.is_file():
        raise InputError("image not found", str(p))
    if p.suffix.lower() == ".exr":
        from ..capture.exr import read_exr

        ch = read_exr(p)
        img = np.stack([ch[c] for c in ("R", "G", "B")], -1) if {"R", "G", "B"} <= set(ch) else next(iter(ch.values()))
        return to_gray8(img)
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError("cannot decode the image", str(p), "give PNG, JPEG, TIFF or EXR files")
    return to_gray8(img)


def detect_board(image: np.ndarray, spec: BoardSpec, name: str = "image") -> Detection:
    """ChArUco corners of one ``(H, W)`` image. Returns a :class:`Detection` (possibly with 0 corners)."""
    cv2 = _cv2()
    board = spec.board()
    gray = to_gray8(image)
    det = cv2.aruco.CharucoDetector(board)
    cc, ci, mc, _ = det.detectBoard(gray)
    n_markers = 0 if mc is None else len(mc)
    if cc is None or ci is None or len(cc) == 0:
        z = np.zeros((0, 2))
        return Detection(name, z, np.zeros((0, 3)), np.zeros(0, np.int64), n_markers)
    obj, img = board.matchImagePoints(cc, ci)
    return Detection(name, np.asarray(img, float).reshape(-1, 2), np.asarray(obj, float).reshape(-1, 3),
                     np.asarray(ci, np.int64).reshape(-1), n_markers)


def _usable(d: Detection, spec: BoardSpec, min_corners: int) -> str | None:
    """Why a detection cannot be used (None if it can)."""
    if len(d.ids) < min_corners:
        return (f"{len(d.ids)} ChArUco corners found ({d.n_markers} markers), need {min_corners}: "
                "retake it with the whole board sharp and well lit")
    if spec.board().checkCharucoCornersCollinear(d.ids.reshape(-1, 1).astype(np.int32)):
        return "the corners found lie on one line: retake it with more of the board visible"
    return None


def calibrate_intrinsics(images: Sequence, spec: BoardSpec, names: Sequence[str] | None = None,
                         min_corners: int = CALIB_MIN_CORNERS, fit_k3: bool = False,
                         outlier_factor: float = CALIB_OUTLIER_FACTOR, pinhole: bool = False) -> Intrinsics:
    """Calibrate from board ``images`` (``(H, W[, 3])`` arrays or paths; all the same size).

    ``names`` label the images in the result (default: the paths, or ``image_000`` ...). Images with fewer
    than ``min_corners`` corners are rejected (named, with the reason); at least 3 usable images are needed
    (``CalibrationError`` otherwise, naming the rejected ones). ``pinhole``: fit K alone, the distortion
    held at 0 (a lens known to be distortion-free, or images already undistorted). Returns
    :class:`Intrinsics` with the overall and per-image reprojection RMS (pixels).
    """
    cv2 = _cv2()
    if len(images) == 0:
        raise InputError("no board images given", "calibrate_intrinsics", "give 10-20 photographs of the board")
    if names is None:
        names = [str(im) if isinstance(im, (str, Path)) else f"image_{i:03d}" for i, im in enumerate(images)]
    if len(names) != len(images):
        raise InputError(f"{len(names)} names for {len(images)} images", "calibrate_intrinsics")
    size = None
    dets, rejected = [], {}
    for im, name in zip(images, names):
        arr = load_image(im) if isinstance(im, (str, Path)) else to_gray8(im)
        if size is None:
            size = arr.shape[::-1]
        elif arr.shape[::-1] != size:
            raise InputError(f"image is {arr.shape[1]}x{arr.shape[0]}, the first one {size[0]}x{size[1]}", name,
                             "calibrate one camera (one image size) at a time")
        d = detect_board(arr, spec, name)
        why = _usable(d, spec, min_corners)
        if why is None:
            dets.append(d)
        else:
            rejected[name] = why
    flags = 0 if fit_k3 else cv2.CALIB_FIX_K3
    if pinhole:
        flags = (cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST)
    K, dist, rms, per = _fit(cv2, dets, size, flags, rejected)
    med = float(np.median(per))
    bad = [d.name for d, e in zip(dets, per) if e > outlier_factor * max(med, 0.05)]
    if bad and len(dets) - len(bad) >= 3:
        for n, e in zip([d.name for d in dets], per):
            if n in bad:
                rejected[n] = (f"reprojection RMS {e:.2f} px is over {outlier_factor:g} x the median {med:.2f} px: "
                               "blurred or misdetected; dropped and the fit repeated")
        dets = [d for d in dets if d.name not in bad]
        K, dist, rms, per = _fit(cv2, dets, size, flags, rejected)
    return Intrinsics(K, dist, int(size[0]), int(size[1]), float(rms),
                      {d.name: float(e) for d, e in zip(dets, per)}, rejected,
                      {d.name: int(len(d.ids)) for d in dets})


def _fit(cv2, dets: list[Detection], size, flags: int, rejected: dict):
    if len(dets) < 3:
        raise CalibrationError(f"only {len(dets)} usable board images (need 3; 10-20 are recommended)",
                               "calibrate_intrinsics", "rejected: " + "; ".join(f"{k}: {v}" for k, v in rejected.items())
                               if rejected else "give more images of the board")
    obj = [d.object_points.astype(np.float32).reshape(-1, 1, 3) for d in dets]
    img = [d.image_points.astype(np.float32).reshape(-1, 1, 2) for d in dets]
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    out = cv2.calibrateCameraExtended(obj, img, tuple(int(v) for v in size), None, None, flags=flags, criteria=crit)
    rms, K, dist = out[0], out[1], out[2]
    per = np.asarray(out[-1], float).reshape(-1)
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(dist)) and np.isfinite(rms)):
        raise CalibrationError("the calibration did not converge", "calibrate_intrinsics",
                               "give images with the board at several tilts, covering the whole frame")
    d5 = np.zeros(5)
    dv = np.asarray(dist, float).reshape(-1)
    d5[:min(5, dv.size)] = dv[:5]
    return np.asarray(K, float), d5, float(rms), per


def reprojection_errors(intr: Intrinsics, det: Detection) -> tuple[np.ndarray, np.ndarray]:
    """Per-corner reprojection residuals ``(n, 2)`` px of one detection under ``intr`` (its board pose from
    ``solvePnP``), and the reprojected points ``(n, 2)``."""
    cv2 = _cv2()
    ok, rvec, tvec = cv2.solvePnP(det.object_points, det.image_points, intr.K, intr.dist)
    if not ok:
        raise CalibrationError("solvePnP failed", det.name, "the detection is degenerate")
    proj, _ = cv2.projectPoints(det.object_points, rvec, tvec, intr.K, intr.dist)
    proj = proj.reshape(-1, 2)
    return det.image_points - proj, proj
