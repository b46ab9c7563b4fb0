"""OpenEXR frame I/O: lossless linear HDR frames (DESIGN.md, "Formats").

Single-channel frames are ``(H, W) float32`` in memory and stored as half (default) or float;
compression is a speed/size trade-off measured in ``disco bench exr`` (on noisy frames zip decodes
faster than RLE at a fifth of the raw size; table in docs/simulation.md).
Reading validates size and finiteness and raises ``FrameError`` naming the file.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import OpenEXR

from ..errors import FrameError

COMPRESSIONS = {
    "none": OpenEXR.NO_COMPRESSION,
    "rle": OpenEXR.RLE_COMPRESSION,
    "zips": OpenEXR.ZIPS_COMPRESSION,
    "zip": OpenEXR.ZIP_COMPRESSION,
    "piz": OpenEXR.PIZ_COMPRESSION,
}
STORAGE_DTYPES = {"half": np.float16, "float": np.float32}


def write_exr(path: str | Path, channels: dict[str, np.ndarray], storage: str = "half",
              compression: str = "rle") -> None:
    """Write named ``(H, W)`` channels atomically (temp file + rename)."""
    path = Path(path)
    dt = STORAGE_DTYPES[storage]
    data = {}
    for name, arr in channels.items():
        a = np.asarray(arr)
        if not np.all(np.isfinite(a)):
            raise FrameError(f"channel {name!r} holds NaN or Inf", str(path))
        if storage == "half" and np.abs(a).max(initial=0) > 65504:
            raise FrameError(f"channel {name!r} exceeds the half-float range", str(path), "store as 'float'")
        data[name] = np.ascontiguousarray(a, dtype=dt)
    header = {"compression": COMPRESSIONS[compression], "type": OpenEXR.scanlineimage}
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".exr")
    os.close(fd)
    try:
        with OpenEXR.File(header, data) as f:
            f.write(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def read_exr(path: str | Path, expect_shape: tuple[int, int] | None = None,
             channels: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
    """Read channels as ``(H, W) float32``; check shape and finiteness."""
    path = Path(path)
    if not path.is_file():
        raise FrameError("frame file is missing", str(path), "re-capture it or resume the acquisition")
    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:  # never group R,G,B into "RGB"
            chans = {k: np.asarray(v.pixels) for k, v in f.channels().items()}
    except Exception as exc:  # OpenEXR raises RuntimeError/OSError variants on truncation
        raise FrameError(f"cannot decode EXR (truncated or not an EXR): {exc}", str(path),
                         "re-capture the frame") from exc
    if channels is not None:
        missing = [c for c in channels if c not in chans]
        if missing:
            raise FrameError(f"missing channels {missing} (has {sorted(chans)})", str(path))
        chans = {c: chans[c] for c in channels}
    out = {}
    for k, a in chans.items():
        if a.ndim != 2:
            raise FrameError(f"channel {k!r} has shape {a.shape}, expected (H, W)", str(path))
        if expect_shape is not None and tuple(a.shape) != tuple(expect_shape):
            raise FrameError(f"image size {a.shape[1]}x{a.shape[0]}, expected "
                             f"{expect_shape[1]}x{expect_shape[0]}", str(path))
        a = a.astype(np.float32, copy=False)
        if not np.all(np.isfinite(a)):
            raise FrameError(f"channel {k!r} holds NaN or Inf pixels", str(path), "re-capture the frame")
        out[k] = a
    return out


def write_frame(path, image: np.ndarray, storage: str = "half", compression: str = "rle") -> None:
    """One monochrome frame ``(H, W)`` in channel ``Y``."""
    write_exr(path, {"Y": image}, storage, compression)


def read_frame(path, expect_shape: tuple[int, int] | None = None) -> np.ndarray:
    """One monochrome frame ``(H, W) float32`` from channel ``Y``."""
    return read_exr(path, expect_shape, ("Y",))["Y"]


def write_rgb(path, rgb: np.ndarray, storage: str = "half", compression: str = "zips") -> None:
    """An ``(H, W, 3)`` image in channels R, G, B."""
    rgb = np.asarray(rgb)
    write_exr(path, {"R": rgb[..., 0], "G": rgb[..., 1], "B": rgb[..., 2]}, storage, compression)


def read_rgb(path, expect_shape: tuple[int, int] | None = None) -> np.ndarray:
    c = read_exr(path, expect_shape, ("R", "G", "B"))
    return np.stack([c["R"], c["G"], c["B"]], axis=-1)
