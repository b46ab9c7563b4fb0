"""OpenEXR frame I/O: lossless linear HDR frames (DESIGN.md, "Formats").

Single-channel frames are ``(H, W) float32`` in memory and stored as half (default) or float;
compression is a speed/size trade-off measured in ``disco bench exr`` (on noisy frames zip decodes
faster than RLE at a fifth of the raw size; table in docs/simulation.md).
Reading validates size and finiteness and raises ``FrameError`` naming the file.

Uncompressed single-channel scanline frames (the fastest storage, ``disco bench exr``) are read by
:func:`read_plain_frame`, which parses the header and the line-offset table itself and takes the pixels
as one strided view of the file's bytes (the OpenEXR file layout; 768x496 half frames: ~0.3 ms against
~1.3 ms through the OpenEXR binding, which copies every scanline); every other file goes through OpenEXR.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import OpenEXR

from ..errors import FrameError
from ..fsutil import crc32
from ..halffloat import half_to_float32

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
        if a.dtype == np.float16:
            a, finite = half_to_float32(a)
        else:
            a = a.astype(np.float32, copy=False)
            finite = bool(np.isfinite(a).all())
        if not finite:
            raise FrameError(f"channel {k!r} holds NaN or Inf pixels", str(path), "re-capture the frame")
        out[k] = a
    return out


_EXR_MAGIC = 20000630
#: version flags of a tiled, deep or multi-part file (the plain reader handles none of them)
_EXR_NOT_PLAIN = 0x200 | 0x800 | 0x1000
_PIXEL_DTYPES = {1: np.dtype("<f2"), 2: np.dtype("<f4")}  # EXR pixel types half and float


def _plain_header(buf: bytes) -> tuple[dict, int] | None:
    """The attributes a plain frame needs (``channels``, ``compression``, ``dataWindow``, ``lineOrder``)
    and the offset after the header, or None when the file is not a single-part scanline EXR."""
    if len(buf) < 8 or int.from_bytes(buf[:4], "little") != _EXR_MAGIC:
        return None
    ver = int.from_bytes(buf[4:8], "little")
    if (ver & 0xFF) != 2 or ver & _EXR_NOT_PLAIN:
        return None
    attrs, pos = {}, 8
    while pos < len(buf) and buf[pos] != 0:
        name_end = buf.find(b"\0", pos)
        type_end = buf.find(b"\0", name_end + 1)
        if name_end < 0 or type_end < 0 or type_end + 5 > len(buf):
            return None
        size = int.from_bytes(buf[type_end + 1:type_end + 5], "little", signed=True)
        start = type_end + 5
        if size < 0 or start + size > len(buf):
            return None
        attrs[buf[pos:name_end].decode("latin-1")] = buf[start:start + size]
        pos = start + size
    return attrs, pos + 1


def read_plain_frame(path: str | Path, out: np.ndarray | None = None, crc: int | None = None) -> np.ndarray | None:
    """``(H, W) float32`` (with Inf or NaN pixels checked) of an uncompressed, single-channel, increasing-Y scanline EXR whose scanlines are
    stored in order; None for any other file (the caller falls back to OpenEXR). Raises ``FrameError`` for
    a plain file whose offsets or line headers do not add up (truncated or corrupt). ``out``: a C-contiguous
    ``(H, W) float32`` array to decode into (returned); a frame of another size is returned as a new array.
    ``crc``: the file's expected CRC-32 (the capture journal's), checked on the bytes read."""
    path = Path(path)
    with path.open("rb") as f:
        head = f.read(4096)
    got = _plain_header(head)
    if got is None:
        return None
    attrs, pos = got
    ch, comp, dw, order = (attrs.get(k) for k in ("channels", "compression", "dataWindow", "lineOrder"))
    if ch is None or comp is None or dw is None or len(dw) != 16 or comp[:1] != b"\0" or (order or b"\0")[:1] != b"\0":
        return None
    name_end = ch.find(b"\0")
    if name_end < 1 or len(ch) != name_end + 1 + 16 + 1:  # exactly one channel, then the list's terminator
        return None
    ptype, _, xs, ys = np.frombuffer(ch[name_end + 1:name_end + 17], "<i4")
    if ptype not in _PIXEL_DTYPES or xs != 1 or ys != 1:
        return None
    x0, y0, x1, y1 = (int(v) for v in np.frombuffer(dw, "<i4"))
    W, H = x1 - x0 + 1, y1 - y0 + 1
    if W < 1 or H < 1:
        return None
    dt = _PIXEL_DTYPES[int(ptype)]
    line = 8 + W * dt.itemsize  # int32 y, int32 byte count, the pixels
    data = np.fromfile(path, np.uint8)
    if crc is not None and crc32(data) != crc:
        raise FrameError("frame checksum differs from the journal (corrupt)", str(path), "re-capture the frame")
    if data.size < pos + 8 * H:
        raise FrameError("EXR line offset table is truncated", str(path), "re-capture the frame")
    offsets = data[pos:pos + 8 * H].view("<u8")
    first = int(offsets[0])
    if not np.array_equal(offsets, first + line * np.arange(H, dtype=np.uint64)):
        return None  # scanlines out of order or padded: leave it to OpenEXR
    if first + line * H > data.size:
        raise FrameError(f"EXR pixel data is truncated ({data.size} bytes, {first + line * H} needed)", str(path),
                         "re-capture the frame")
    rows = data[first:first + line * H].reshape(H, line)
    heads = np.ascontiguousarray(rows[:, :8]).view("<i4")
    if not (np.array_equal(heads[:, 0], y0 + np.arange(H)) and np.all(heads[:, 1] == W * dt.itemsize)):
        raise FrameError("EXR scanline headers are corrupt", str(path), "re-capture the frame")
    px = np.ascontiguousarray(rows[:, 8:]).view(dt).reshape(H, W)
    if out is None or out.shape != (H, W):
        out = None
    if dt.itemsize == 2:
        out, finite = half_to_float32(px, out)
    else:
        if out is None:
            out = px.astype(np.float32)
        else:
            np.copyto(out, px)
        finite = bool(np.isfinite(out).all())
    if not finite:
        raise FrameError("channel holds NaN or Inf pixels", str(path), "re-capture the frame")
    return out


def write_frame(path, image: np.ndarray, storage: str = "half", compression: str = "rle") -> None:
    """One monochrome frame ``(H, W)`` in channel ``Y``."""
    write_exr(path, {"Y": image}, storage, compression)


def read_frame(path, expect_shape: tuple[int, int] | None = None, out: np.ndarray | None = None,
               crc: int | None = None) -> np.ndarray:
    """One monochrome frame ``(H, W) float32`` from channel ``Y`` (:func:`read_plain_frame` where it can;
    ``out``: decode into this ``(H, W) float32`` array where the plain reader can; ``crc``: the file's
    expected CRC-32, checked)."""
    try:
        a = read_plain_frame(path, out, crc)
    except OSError:
        a = None  # missing or unreadable: read_exr says which
    if a is None:
        if crc is not None and Path(path).is_file() and crc32(Path(path).read_bytes()) != crc:
            raise FrameError("frame checksum differs from the journal (corrupt)", str(path), "re-capture the frame")
        return read_exr(path, expect_shape, ("Y",))["Y"]
    if expect_shape is not None and tuple(a.shape) != tuple(expect_shape):
        raise FrameError(f"image size {a.shape[1]}x{a.shape[0]}, expected {expect_shape[1]}x{expect_shape[0]}",
                         str(path))
    return a


def write_rgb(path, rgb: np.ndarray, storage: str = "half", compression: str = "zips") -> None:
    """An ``(H, W, 3)`` image in channels R, G, B."""
    rgb = np.asarray(rgb)
    write_exr(path, {"R": rgb[..., 0], "G": rgb[..., 1], "B": rgb[..., 2]}, storage, compression)


def read_rgb(path, expect_shape: tuple[int, int] | None = None) -> np.ndarray:
    c = read_exr(path, expect_shape, ("R", "G", "B"))
    return np.stack([c["R"], c["G"], c["B"]], axis=-1)
