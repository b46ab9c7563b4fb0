"""``disco calibrate ...`` (paper §4.4): thin wrappers that read files, call one calibration function and
write its JSON result; ``--update`` changes a capture's manifest atomically (validated before it
replaces the old one).

    disco calibrate intrinsics IMAGES... --board 7x5:20:15:DICT_4X4_50 --out intrinsics.json
    disco calibrate pose CAPTURE [--per-view] [--update] [--out pose.json]
    disco calibrate projector CAPTURE [--update] | --hits hits.npz (deflections (n,2), points (n,3))
    disco calibrate white-balance R.exr G.exr B.exr (--power 10,10,10 | --capture CAPTURE [--update])
    disco calibrate drift CAPTURE [--update] [--figure drift.png]
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..fsutil import atomic_write_json
from .common import jsonable


def _emit(result: dict, out: str | None) -> int:
    res = jsonable(result)
    if out:
        atomic_write_json(Path(out), res)
        res = {**res, "written": str(out)}
    print(json.dumps(res, indent=2))
    return 0


def _cmd_intrinsics(a) -> int:
    from .intrinsics import BoardSpec, calibrate_intrinsics, detect_board, load_image

    spec = BoardSpec.parse(a.board)
    intr = calibrate_intrinsics([Path(p) for p in a.images], spec, names=list(a.images), min_corners=a.min_corners,
                                fit_k3=a.fit_k3)
    if a.figure:
        from .figures import corners_figure

        name = next(iter(intr.per_image_rms))
        corners_figure(load_image(name), detect_board(load_image(name), spec, name), intr, Path(a.figure))
    return _emit({"board": spec.to_dict(), **intr.to_dict()}, a.out)


def _cmd_pose(a) -> int:
    from .silhouette import calibrate_pose

    views = [int(v) for v in a.views.split(",")] if a.views else None
    return _emit(calibrate_pose(Path(a.capture), update=a.update, per_view=a.per_view, views=views), a.out)


def _cmd_projector(a) -> int:
    from .projector import calibrate_projector, fit_projector

    if a.hits:
        if a.update:
            raise InputError("--update needs a CAPTURE, not --hits", "disco calibrate projector")
        with np.load(a.hits, allow_pickle=False) as z:
            if "deflections" not in z or "points" not in z:
                raise InputError("the file needs arrays 'deflections' (n, 2) and 'points' (n, 3)", str(a.hits))
            fit = fit_projector(z["deflections"], z["points"])
        return _emit(fit.to_dict(), a.out)
    if not a.capture:
        raise InputError("give a CAPTURE folder or --hits FILE.npz", "disco calibrate projector")
    return _emit(calibrate_projector(Path(a.capture), update=a.update, color=a.color, stride=a.stride), a.out)


def _cmd_white_balance(a) -> int:
    from .common import update_manifest
    from .photometric import load_frame, white_balance

    if len(a.images) != 3:
        raise InputError(f"{len(a.images)} images", "disco calibrate white-balance", "give three: red, green, blue laser")
    if a.capture:
        from ..capture.dataset import CaptureDataset

        power = [float(l["power_mw"]) for l in CaptureDataset(a.capture).manifest.lasers]
    elif a.power:
        power = [float(v) for v in a.power.split(",")]
    else:
        raise InputError("laser powers unknown", "disco calibrate white-balance", "give --power R,G,B or --capture")
    if a.update and not a.capture:
        raise InputError("--update needs --capture", "disco calibrate white-balance")
    wb = white_balance([load_frame(p) for p in a.images], power, names=list(a.images))
    res = wb.to_dict()
    if a.update:
        update_manifest(Path(a.capture), lambda m: m.__setitem__("white_balance", [float(v) for v in wb.white_balance]),
                        "white balance from a white target (disco calibrate white-balance)")
        res["updated"] = str(Path(a.capture) / "manifest.json")
    return _emit(res, a.out)


def _cmd_drift(a) -> int:
    from .drift import calibrate_drift

    res = calibrate_drift(Path(a.capture), update=a.update, white_balance=not a.keep_white_balance)
    if a.figure:
        from .drift import DriftEstimate
        from .figures import drift_figure

        drift_figure(DriftEstimate.from_dict(res["drift_correction"]), None, Path(a.figure))
    return _emit(res, a.out)


def add_calibrate_parser(sub) -> None:
    """Add ``calibrate`` and its subcommands to the ``disco`` parser's subparsers ``sub``."""
    p = sub.add_parser("calibrate", help="geometric and photometric calibration (paper §4.4)")
    cs = p.add_subparsers(dest="what", required=True)

    s = cs.add_parser("intrinsics", help="camera intrinsics from ChArUco board images")
    s.add_argument("images", nargs="+")
    s.add_argument("--board", default="7x5:20:15:DICT_4X4_50",
                   help="SQUARESxSQUARES:SQUARE_MM:MARKER_MM[:DICT] (default 7x5:20:15:DICT_4X4_50)")
    s.add_argument("--min-corners", type=int, default=8, help="reject images with fewer ChArUco corners")
    s.add_argument("--fit-k3", action="store_true", help="also fit the 6th-order radial term")
    s.add_argument("--out", help="JSON result file")
    s.add_argument("--figure", help="PNG of the detected corners and reprojections of the first used image")
    s.set_defaults(func=_cmd_intrinsics)

    s = cs.add_parser("pose", help="object pose per view by silhouette registration of the lit images")
    s.add_argument("capture")
    s.add_argument("--per-view", action="store_true",
                   help="register each view alone (paper); default: the views of a camera position together")
    s.add_argument("--views", help="comma-separated view indices (default: all)")
    s.add_argument("--update", action="store_true", help="write the registered poses into the manifest")
    s.add_argument("--out", help="JSON result file")
    s.set_defaults(func=_cmd_pose)

    s = cs.add_parser("projector", help="laser projector pose from laser hits and deflections")
    s.add_argument("capture", nargs="?")
    s.add_argument("--hits", help="NPZ with 'deflections' (n, 2) radians and 'points' (n, 3) mm instead of a capture")
    s.add_argument("--color", default="g", help="laser colour whose frames give the hits (default g)")
    s.add_argument("--stride", type=int, default=3, help="use every N-th laser position (default 3)")
    s.add_argument("--update", action="store_true", help="write the projector into every view of the manifest")
    s.add_argument("--out", help="JSON result file")
    s.set_defaults(func=_cmd_projector)

    s = cs.add_parser("white-balance", help="white balance of the lasers from a white target (one image per laser)")
    s.add_argument("images", nargs="+", help="three images: red, green, blue laser on the target")
    s.add_argument("--power", help="laser powers R,G,B in mW (default: the capture's)")
    s.add_argument("--capture", help="capture whose laser powers to use (and whose manifest --update changes)")
    s.add_argument("--update", action="store_true")
    s.add_argument("--out", help="JSON result file")
    s.set_defaults(func=_cmd_white_balance)

    s = cs.add_parser("drift", help="laser drift from the reference frames (corrected by `disco process`)")
    s.add_argument("capture")
    s.add_argument("--update", action="store_true",
                   help="store the drift correction (and the white balance from the reference tile) in the manifest")
    s.add_argument("--keep-white-balance", action="store_true", help="do not change the manifest's white balance")
    s.add_argument("--figure", help="PNG of the estimated drift curves")
    s.add_argument("--out", help="JSON result file")
    s.set_defaults(func=_cmd_drift)
