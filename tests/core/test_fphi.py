"""F Phi at the memory limit (render/fphi.py): the compiled kernel against a float64 reference."""
import numpy as np
import pytest

from disco_core.errors import InputError
from disco_core.numba_support import HAVE_NUMBA
from disco_core.render.fphi import MAX_KERNEL_LIGHTS, fphi, fphi_blocks, kernel_reads, read_bandwidth


def _reference(F, phi, scale=1.0):
    return scale * np.einsum("rkc,lkc->lrc", np.asarray(F, np.float64), np.asarray(phi, np.float64))


@pytest.mark.parametrize("N", [1, 3, 7, 8, 9, 37])  # row blocks of 4 with a remainder, 3N % 24 != 0
@pytest.mark.parametrize("dtype", [np.float32, np.float16])
def test_fphi_matches_the_float64_sum_for_any_size_and_light_count(N, dtype):
    rng = np.random.default_rng(N)
    F = (rng.random((N, N, 3)) - 0.2).astype(dtype)  # negative entries too (F minus its near part)
    for L in (1, 2, MAX_KERNEL_LIGHTS, MAX_KERNEL_LIGHTS + 1):  # the last one takes the BLAS path
        phi = rng.random((L, N, 3))
        ref = _reference(F, phi, 2.5)
        tol = 1e-5 * np.abs(_reference(np.abs(F.astype(np.float64)), phi, 2.5)).max()
        for fn in (fphi, fphi_blocks):
            B = fn(F, phi, 2.5)
            assert B.shape == (L, N, 3) and B.dtype == np.float64
            np.testing.assert_allclose(B, ref, atol=tol, rtol=0)
    np.testing.assert_allclose(fphi(F, phi[0]), _reference(F, phi[:1]), atol=tol, rtol=0)  # (N, 3) flux


def test_half_precision_is_read_exactly_subnormals_and_signs_included():
    N = 16
    rng = np.random.default_rng(1)
    F = rng.random((N, N, 3)).astype(np.float16)
    F[0, :4, 0] = np.array([0x0001, 0x8001, 0x03ff, 0x0400], np.uint16).view(np.float16)  # subnormal, -subnormal, ...
    F[1, :, :] = 0
    F[1, 5, 2] = np.float16(6e-8)  # the smallest subnormal alone decides row 1, channel 2
    phi = np.zeros((1, N, 3))
    phi[0, 5, 2] = 1.0
    assert fphi(F, phi)[0, 1, 2] == float(np.float16(6e-8))
    phi = rng.random((1, N, 3))
    np.testing.assert_allclose(fphi(F, phi), _reference(F, phi), rtol=1e-5, atol=1e-12)


def test_memory_mapped_and_non_contiguous_F(tmp_path):
    N = 21
    rng = np.random.default_rng(2)
    F = rng.random((N, N, 3)).astype(np.float16)
    np.save(tmp_path / "F.npy", F)
    Fm = np.load(tmp_path / "F.npy", mmap_mode="r")
    phi = rng.random((3, N, 3))
    assert kernel_reads(Fm, 3) == HAVE_NUMBA
    np.testing.assert_allclose(fphi(Fm, phi), _reference(F, phi), rtol=1e-5)
    G = np.asarray(rng.random((N, N, 6)), np.float32)[:, :, ::2]  # a strided view: the block path
    assert not kernel_reads(G, 1)
    np.testing.assert_allclose(fphi(G, phi), _reference(G, phi), rtol=1e-5)
    F64 = F.astype(np.float64)  # another dtype: the block path, same numbers
    assert not kernel_reads(F64, 1)
    np.testing.assert_allclose(fphi(F64, phi), _reference(F, phi), rtol=1e-5)


def test_bad_shapes_are_refused():
    F = np.zeros((4, 4, 3), np.float32)
    for phi in (np.zeros((1, 5, 3)), np.zeros((1, 4, 2)), np.zeros(4)):
        with pytest.raises(InputError):
            fphi(F, phi)
    with pytest.raises(InputError):
        fphi(np.zeros((4, 5, 3), np.float32), np.zeros((1, 4, 3)))


def test_read_bandwidth_is_a_positive_rate():
    bw, how = read_bandwidth(1 << 22, reps=2)
    assert np.isfinite(bw) and bw > 1e8 and how


def test_concurrent_calls_from_threads_are_safe():
    from concurrent.futures import ThreadPoolExecutor

    rng = np.random.default_rng(3)
    F = rng.random((40, 40, 3)).astype(np.float32)
    phis = [rng.random((1, 40, 3)) for _ in range(8)]
    with ThreadPoolExecutor(4) as ex:
        got = list(ex.map(lambda p: fphi(F, p), phis))
    for B, p in zip(got, phis):
        np.testing.assert_allclose(B, _reference(F, p), rtol=1e-5)
