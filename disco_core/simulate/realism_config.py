"""The ``[realism]`` table of a scene file: how a virtual-rig capture is made to differ from its truth
the way a real scan does (DESIGN.md "Ground truth and honesty"; paper §4.4 calibration).

Parsed from ``Scene.raw`` (the scene parser of :mod:`.scene` does not need to know the keys); every
error is a ``SchemaError`` naming the scene file and the key. ``docs/scene.md`` documents the keys::

    [realism]
    eta_error = 0.03            # the manifest's eta = the truth's x (1 + eta_error)
    intrinsics = "charuco"      # "exact" (default) | "charuco": K from synthetic ChArUco photographs
    poses = "silhouette"        # "exact" (default) | "silhouette": registration of the scan mesh
    projector = "calibrated"    # "exact" (default) | "calibrated": from the capture's detected spots
    pose_start_mm = 3.0         # the technician's start for the registration: this far off ...
    pose_start_deg = 3.0        # ... and turned by this much (per camera position, seeded)
    projector_start_mm = 5.0    # the projector's start, likewise
    projector_start_deg = 1.0
    seed = 7                    # default: the scene's seed (streams of their own, not the frames')

    [realism.charuco]           # with intrinsics = "charuco"
    images = 15                 # board photographs
    noise = 2.0                 # Gaussian noise, 8-bit grey levels
    board = "9x6:20:15:DICT_4X4_50"
    min_width_px = 640          # photographs at least this wide (a small virtual camera is a binned sensor)
    distortion = false          # also fit lens distortion (k1 k2 p1 p2), then left out of the manifest

    [realism.scan_mesh]         # the user's mesh is a scan, not the truth's mesh
    method = "isotropic"        # "isotropic" (default) | "decimate"
    edge_mm = 1.5               # target edge length, or: vertices = 2500
    noise_mm = 0.05             # scanner noise along the normal (standard deviation) ...
    noise_correlation_mm = 2.0  # ... smoothed along the surface over this length

Everything is optional and off by default: a scene without ``[realism]``, or whose ``[realism]`` turns
nothing on, is simulated exactly as before (byte-identical frames and manifest).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ..errors import SchemaError

#: choices of the method keys (the first is the default: exact, i.e. off)
INTRINSICS_CHOICES = ("exact", "charuco")
POSES_CHOICES = ("exact", "silhouette")
PROJECTOR_CHOICES = ("exact", "calibrated")
SCAN_METHODS = ("isotropic", "decimate")

_TOP_KEYS = {"eta_error", "intrinsics", "poses", "projector", "pose_start_mm", "pose_start_deg",
             "projector_start_mm", "projector_start_deg", "seed", "charuco", "scan_mesh"}
_CHARUCO_KEYS = {"images", "noise", "board", "min_width_px", "distortion"}
_SCAN_KEYS = {"method", "edge_mm", "vertices", "noise_mm", "noise_correlation_mm"}


@dataclass(frozen=True)
class ScanMeshSpec:
    """How the scanned mesh differs from the truth's: ``method`` (:data:`SCAN_METHODS`), a target
    ``edge_mm`` or ``vertices`` (exactly one is set), scanner noise ``noise_mm`` (standard deviation
    along the normal) smoothed over ``noise_correlation_mm`` along the surface."""

    method: str = "isotropic"
    edge_mm: float | None = None
    vertices: int | None = None
    noise_mm: float = 0.0
    noise_correlation_mm: float = 2.0


@dataclass(frozen=True)
class CharucoSpec:
    """The synthetic ChArUco photographs of ``intrinsics = "charuco"``."""

    images: int = 15
    noise: float = 2.0
    board: str = "9x6:20:15:DICT_4X4_50"
    min_width_px: int = 640
    #: also fit the lens distortion (the frames are pinhole images, so the fitted distortion is left out
    #: of the manifest: its K then carries the bias of the spurious distortion); default: a pinhole fit
    distortion: bool = False


@dataclass(frozen=True)
class RealismSpec:
    """The parsed ``[realism]`` table (see the module docstring)."""

    seed: int
    eta_error: float = 0.0
    intrinsics: str = "exact"
    poses: str = "exact"
    projector: str = "exact"
    pose_start_mm: float = 3.0
    pose_start_deg: float = 3.0
    projector_start_mm: float = 5.0
    projector_start_deg: float = 1.0
    charuco: CharucoSpec = CharucoSpec()
    scan_mesh: ScanMeshSpec | None = None

    @property
    def enabled(self) -> bool:
        """Does the table turn anything on?"""
        return (self.scan_mesh is not None or self.eta_error != 0.0 or self.intrinsics != "exact"
                or self.poses != "exact" or self.projector != "exact")

    def to_dict(self) -> dict:
        return asdict(self)


class _Table:
    """Typed access to one TOML table; errors name the scene file and the dotted key."""

    def __init__(self, d, where: str, prefix: str, allowed: set):
        if not isinstance(d, dict):
            raise SchemaError(f"{prefix.rstrip('.')} must be a table", where, f"write [{prefix.rstrip('.')}]")
        unknown = sorted(set(d) - allowed)
        if unknown:
            raise SchemaError(f"unknown key(s) {', '.join(prefix + k for k in unknown)}", where,
                              f"known keys of [{prefix.rstrip('.')}]: {', '.join(sorted(allowed))}")
        self.d, self.where, self.prefix = d, where, prefix

    def num(self, k: str, default: float, lo: float, hi: float) -> float:
        v = self.d.get(k, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
            raise SchemaError(f"{self.prefix}{k} must be a number, got {v!r}", self.where)
        if not lo <= float(v) <= hi:
            raise SchemaError(f"{self.prefix}{k} = {v} outside [{lo}, {hi}]", self.where)
        return float(v)

    def int_(self, k: str, default: int, lo: int, hi: int) -> int:
        v = self.d.get(k, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise SchemaError(f"{self.prefix}{k} must be a whole number, got {v!r}", self.where)
        if not lo <= v <= hi:
            raise SchemaError(f"{self.prefix}{k} = {v} outside [{lo}, {hi}]", self.where)
        return int(v)

    def choice(self, k: str, choices: tuple) -> str:
        v = self.d.get(k, choices[0])
        if v not in choices:
            raise SchemaError(f"{self.prefix}{k} = {v!r}", self.where, f"use one of {', '.join(map(repr, choices))}")
        return str(v)


def parse_realism(raw: dict, where: str, scene_seed: int = 0) -> RealismSpec | None:
    """The ``[realism]`` table of a scene's raw TOML dict, or None when the scene has none or it turns
    nothing on. Raises ``SchemaError`` naming ``where`` (the scene file) and the key."""
    if not isinstance(raw, dict) or "realism" not in raw:
        return None
    t = _Table(raw["realism"], where, "realism.", _TOP_KEYS)
    scan = None
    if "scan_mesh" in t.d:
        s = _Table(t.d["scan_mesh"], where, "realism.scan_mesh.", _SCAN_KEYS)
        has_e, has_v = "edge_mm" in s.d, "vertices" in s.d
        if has_e == has_v:
            raise SchemaError("realism.scan_mesh needs exactly one of edge_mm and vertices", where,
                              "give the scan's target edge length (mm) or its vertex count")
        scan = ScanMeshSpec(method=s.choice("method", SCAN_METHODS),
                            edge_mm=s.num("edge_mm", 1.0, 0.05, 1000.0) if has_e else None,
                            vertices=s.int_("vertices", 0, 20, 2_000_000) if has_v else None,
                            noise_mm=s.num("noise_mm", 0.0, 0.0, 5.0),
                            noise_correlation_mm=s.num("noise_correlation_mm", 2.0, 0.01, 1000.0))
    ch = CharucoSpec()
    if "charuco" in t.d:
        c = _Table(t.d["charuco"], where, "realism.charuco.", _CHARUCO_KEYS)
        board = c.d.get("board", ch.board)
        if not isinstance(board, str):
            raise SchemaError(f"realism.charuco.board must be a string, got {board!r}", where,
                              "write SQUARESxSQUARES:SQUARE_MM:MARKER_MM[:DICT], e.g. 9x6:20:15:DICT_4X4_50")
        dist = c.d.get("distortion", False)
        if not isinstance(dist, bool):
            raise SchemaError(f"realism.charuco.distortion must be true or false, got {dist!r}", where)
        ch = CharucoSpec(images=c.int_("images", ch.images, 3, 200), noise=c.num("noise", ch.noise, 0.0, 50.0),
                         board=board, min_width_px=c.int_("min_width_px", ch.min_width_px, 64, 8192), distortion=dist)
        _check_board(board, where)
    seed = t.int_("seed", int(scene_seed), 0, 2**63 - 1)
    spec = RealismSpec(seed=seed, eta_error=t.num("eta_error", 0.0, -0.5, 0.5),
                       intrinsics=t.choice("intrinsics", INTRINSICS_CHOICES), poses=t.choice("poses", POSES_CHOICES),
                       projector=t.choice("projector", PROJECTOR_CHOICES),
                       pose_start_mm=t.num("pose_start_mm", 3.0, 0.0, 50.0),
                       pose_start_deg=t.num("pose_start_deg", 3.0, 0.0, 30.0),
                       projector_start_mm=t.num("projector_start_mm", 5.0, 0.0, 100.0),
                       projector_start_deg=t.num("projector_start_deg", 1.0, 0.0, 30.0), charuco=ch, scan_mesh=scan)
    return spec if spec.enabled else None


def _check_board(board: str, where: str) -> None:
    from ..errors import InputError
    from ..calibrate.intrinsics import BoardSpec

    try:
        BoardSpec.parse(board)
    except InputError as exc:
        raise SchemaError(f"realism.charuco.board = {board!r}: {exc.what}", where, exc.fix) from exc


def scene_realism(scene) -> RealismSpec | None:
    """:func:`parse_realism` of a loaded :class:`~disco_core.simulate.scene.Scene`."""
    return parse_realism(getattr(scene, "raw", None) or {}, str(scene.path), int(getattr(scene, "seed", 0)))
