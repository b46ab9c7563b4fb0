"""The plain EXR reader (uncompressed single-channel scanline frames) reads exactly what OpenEXR reads,
refuses what it cannot read to OpenEXR, and names truncated or corrupt files; the float16 conversion is
exact for every bit pattern."""
from __future__ import annotations

import numpy as np
import pytest

from disco_core.capture.exr import read_exr, read_frame, read_plain_frame, write_frame, write_rgb
from disco_core.errors import FrameError
from disco_core.halffloat import half_to_float32


def test_every_half_bit_pattern_converts_exactly():
    bits = np.arange(1 << 16, dtype=np.uint16)
    h = bits.view(np.float16)
    ref = h.astype(np.float32)
    got, finite = half_to_float32(h)
    same = (got.view(np.uint32) == ref.view(np.uint32)) | (np.isnan(got) & np.isnan(ref))
    assert same.all() and not finite  # NaN and Inf patterns are in there
    ok = h[np.isfinite(h)]
    got, finite = half_to_float32(ok.reshape(-1, 8))
    assert finite and got.shape == (ok.size // 8, 8) and np.array_equal(got.ravel(), ok.astype(np.float32))
    with pytest.raises(ValueError):
        half_to_float32(ok, out=np.empty(3, np.float32))


@pytest.mark.parametrize("storage", ["half", "float"])
@pytest.mark.parametrize("shape", [(1, 1), (7, 13), (496, 768)])
def test_plain_reader_equals_openexr(tmp_path, storage, shape):
    rng = np.random.default_rng(3)
    img = (rng.standard_normal(shape) * 10 ** rng.uniform(-6, 3, shape)).astype(np.float32)
    img.flat[0] = 6e-8  # a half subnormal
    p = tmp_path / "f.exr"
    write_frame(p, img, storage, "none")
    plain = read_plain_frame(p)
    assert plain is not None and plain.dtype == np.float32
    assert np.array_equal(plain, read_exr(p)["Y"])
    out = np.full(shape, -1.0, np.float32)
    assert read_plain_frame(p, out) is out and np.array_equal(out, plain)
    assert np.array_equal(read_frame(p, shape), plain)


def test_other_files_go_to_openexr(tmp_path):
    img = np.linspace(0, 1, 60, dtype=np.float32).reshape(6, 10)
    for comp in ("rle", "zip", "zips", "piz"):
        write_frame(tmp_path / f"{comp}.exr", img, "half", comp)
        assert read_plain_frame(tmp_path / f"{comp}.exr") is None
        assert np.allclose(read_frame(tmp_path / f"{comp}.exr"), img, atol=1e-3)
    write_rgb(tmp_path / "rgb.exr", np.stack([img] * 3, -1), "half", "none")  # three channels
    assert read_plain_frame(tmp_path / "rgb.exr") is None
    (tmp_path / "junk.exr").write_bytes(b"not an exr at all")
    assert read_plain_frame(tmp_path / "junk.exr") is None
    with pytest.raises(FrameError, match="cannot decode"):
        read_frame(tmp_path / "junk.exr")


def test_truncated_corrupt_and_nonfinite_plain_frames_are_named(tmp_path):
    img = np.ones((20, 30), np.float32)
    p = tmp_path / "f.exr"
    write_frame(p, img, "half", "none")
    good = p.read_bytes()
    line = 8 + 2 * 30
    first = len(good) - 20 * line

    p.write_bytes(good[:-5])
    with pytest.raises(FrameError, match="truncated") as e:
        read_frame(p)
    assert str(p) in str(e.value)

    bad = bytearray(good)
    bad[first + 5 * line: first + 5 * line + 4] = (999).to_bytes(4, "little")  # line 5 claims y = 999
    p.write_bytes(bytes(bad))
    with pytest.raises(FrameError, match="scanline headers"):
        read_frame(p)

    bad = bytearray(good)
    bad[first + 3 * line + 8 + 10: first + 3 * line + 8 + 12] = (0x7E00).to_bytes(2, "little")  # a NaN pixel
    p.write_bytes(bytes(bad))
    with pytest.raises(FrameError, match="NaN or Inf"):
        read_frame(p)
