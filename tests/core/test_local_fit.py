"""§7.1: the fall-off fit m(d), the correction texture C, the receiving texels and Figure 8, against known truth
(two-exponential spots with known parameters, the beam-blurred dipole of marble, a known surface detail)."""
from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from disco_core.errors import InputError
from disco_core.model.kernels import (C_CLAMP, FLAG_ALPHA_MERGED, FLAG_FEW_POINTS, FLAG_MEASURED, FLAG_NO_FAR_SIGNAL,
                                      falloff)
from disco_core.optics.dipole import Material, dipole_rd_disk
from disco_core.process.local_fit import (accumulate_correction, finish_correction, fit_local, kernel_for_texels,
                                          robust_prior)
from disco_core.report.figures_local import blurred_dipole, luminance, synthetic_spots, write_figure8_demo

A1, A2 = -0.5, -4.0
C1 = np.array([0.02, 0.015, 0.01])
C2 = np.array([0.5, 0.4, 0.3])
SIG = 1e-5


def two_exp(d, a1=A1, a2=A2, c1=C1, c2=C2):
    return c1 * np.exp(a1 * d)[..., None] + c2 * np.exp(a2 * d)[..., None]


def spot_distances(rng, S, n=150, n_near=40, near=1.2, far=7.0):
    """Sample distances: ``n_near`` uniform in [0, near], the rest uniform over the annulus out to ``far``."""
    inner = rng.uniform(0, near, (S, n_near))
    return np.concatenate([inner, np.sqrt(rng.uniform(near ** 2, far ** 2, (S, n - n_near)))], 1)


def measured(rng, truth, detail=0.1, sig=SIG):
    return truth * np.exp(rng.normal(0, detail, truth.shape[:2] + (1,))) + rng.normal(0, sig, truth.shape)


def assert_finite(fit):
    assert np.all(np.isfinite(fit.params)) and np.all(np.isfinite(fit.rms_log))
    assert fit.params.dtype == np.float32 and fit.flags.dtype == np.uint8
    assert np.all(fit.params[:, :2] < 0) and np.all(fit.params[:, 2:] >= 0)


def has(fit, flag):
    return (fit.flags & flag) != 0


def test_blurred_dipole_keeps_the_flux():
    """The beam convolution moves light, it neither makes nor loses any: the flux within 20 mm matches the
    closed-form disk integral of the dipole (less what the blur carries past the rim)."""
    mat = Material.named("marble")
    r = np.linspace(0.0, 20.0, 2001)
    f = blurred_dipole(r) * (2 * np.pi * r)[:, None]
    flux = ((f[1:] + f[:-1]) / 2 * np.diff(r)[:, None]).sum(0)
    np.testing.assert_allclose(flux, dipole_rd_disk(20.0, mat.sigma_s_prime, mat.sigma_a, mat.eta), rtol=2e-4)


@pytest.mark.parametrize("refine", [True, False])
def test_two_exponential_truth_is_recovered(refine):
    rng = np.random.default_rng(1)
    d = spot_distances(rng, 60)
    truth = two_exp(d)
    fit = fit_local(d, measured(rng, truth), noise=SIG, refine=refine)
    assert_finite(fit)
    assert np.all(fit.flags == FLAG_MEASURED)
    p = np.median(fit.params.astype(float), axis=0)
    assert abs(p[0] / A1 - 1) < 0.02 and abs(p[1] / A2 - 1) < 0.03
    np.testing.assert_allclose(p[2:5], C1, rtol=0.03)
    np.testing.assert_allclose(p[5:8], C2, rtol=0.03)
    err = np.abs(fit.evaluate(d) / truth - 1)
    assert err.max() < 0.15  # measured: 0.109 (refined), 0.108 (the paper's staged fit alone)
    assert np.median(err.max(axis=(1, 2))) < 0.06
    assert np.all(fit.n_used == d.shape[1])
    assert 0.05 < np.median(fit.rms_log) < 0.2  # the 0.1 log-normal surface detail


def test_beam_blurred_dipole_falloff_is_recovered():
    """Marble's dipole blurred by the 1 mm beam, on 0.2-0.4 mm texels with surface detail and noise: the fitted
    m(d) stays within 20 % (luminance; 25 % per channel) of the truth on [0.5, 6] mm for every spot."""
    sp = synthetic_spots(24, seed=11, max_samples=600)
    fit = fit_local(sp.d_peak, sp.values, sp.valid, noise=sp.noise)
    assert_finite(fit)
    assert np.all(fit.flags == FLAG_MEASURED)
    r = np.linspace(0.5, 6.0, 45)
    tv = blurred_dipole(r)
    m = falloff(r[None, :], fit.params[:, None, :])
    e_lum = np.abs(luminance(m) / luminance(tv)[None] - 1).max(axis=1)
    e_ch = np.abs(m / tv[None] - 1).max(axis=(1, 2))
    assert e_lum.max() < 0.20 and np.median(e_lum) < 0.13  # measured (200 spots): worst 0.16, median 0.105
    assert e_ch.max() < 0.25  # measured: worst 0.18 (alpha is shared by the channels; marble's are not)
    # the far exponent is the blurred dipole's mean log slope beyond xi1, shared by the channels
    lv = np.log(luminance(blurred_dipole(np.array([3.0, 7.0]))))
    assert abs(np.median(fit.params[:, 0]) / ((lv[1] - lv[0]) / 4.0) - 1) < 0.2


def test_alpha1_close_to_alpha2_merges():
    rng = np.random.default_rng(2)
    d = spot_distances(rng, 50)
    truth = two_exp(d, -0.8, -0.85)
    fit = fit_local(d, measured(rng, truth), noise=SIG)
    assert_finite(fit)
    merged = has(fit, FLAG_ALPHA_MERGED)
    assert merged.mean() >= 0.7  # measured 0.84; the others keep a near part at the bound |alpha2| = 1.25 |alpha1|
    assert np.all(fit.params[~merged, 1] <= 1.25 * fit.params[~merged, 0] + 1e-6)
    assert np.all(fit.params[merged, 1] == fit.params[merged, 0]) and np.all(fit.params[merged, 5:] == 0)
    assert abs(np.median(fit.params[merged, 0]) / -0.825 - 1) < 0.05
    err = np.abs(fit.evaluate(d) / truth - 1)
    err[d > 6.0] = 0.0
    assert err.max() < 0.2 and np.median(err.max(axis=(1, 2))) < 0.05


@pytest.mark.parametrize("n", [0, 1, 2, 3])
def test_too_few_points_give_one_exponential_from_the_prior(n):
    rng = np.random.default_rng(3)
    d = rng.uniform(0.0, 2.0, (5, n))
    v = measured(rng, two_exp(d))
    fit = fit_local(d, v, noise=SIG, alpha1_prior=-0.7)
    assert_finite(fit)
    assert np.all(has(fit, FLAG_FEW_POINTS)) and np.all(has(fit, FLAG_NO_FAR_SIGNAL))
    assert np.all(fit.params[:, 5:] == 0)
    np.testing.assert_allclose(fit.params[:, :2], -0.7, rtol=1e-6)
    if n == 0:
        assert not np.any(has(fit, FLAG_MEASURED)) and np.all(fit.params[:, 2:] == 0)
    else:  # one exponential through the points: the right magnitude where the samples are
        assert np.all(has(fit, FLAG_MEASURED))
        ratio = fit.evaluate(d).sum((1, 2)) / two_exp(d).sum((1, 2))
        assert np.all((ratio > 0.3) & (ratio < 3.0))


def test_no_far_signal_uses_the_prior():
    rng = np.random.default_rng(4)
    d = spot_distances(rng, 40)
    truth = two_exp(d)
    sig = 5e-3  # the far part (< 1.5e-2 beyond 3 mm) drowns: nothing above 3 sigma there
    fit = fit_local(d, measured(rng, truth, sig=sig), noise=sig, alpha1_prior=-0.45)
    assert_finite(fit)
    assert np.all(has(fit, FLAG_NO_FAR_SIGNAL) & has(fit, FLAG_MEASURED))
    np.testing.assert_allclose(fit.params[:, 0], -0.45, rtol=1e-6)
    near = d < 1.0
    err = np.abs(fit.evaluate(d) / truth - 1)[near]
    assert np.median(err) < 0.1
    # without an explicit prior the call's good spots give it; with none, the default
    good = fit_local(d, measured(rng, truth), noise=SIG)
    prior = robust_prior([good, fit])
    assert abs(prior / A1 - 1) < 0.02
    mixed = fit_local(np.concatenate([d, d]), np.concatenate([measured(rng, truth, sig=sig), measured(rng, truth)]),
                      noise=np.concatenate([np.full((40, 3), sig), np.full((40, 3), SIG)]))
    assert np.all(has(mixed, FLAG_NO_FAR_SIGNAL)[:40]) and not np.any(has(mixed, FLAG_NO_FAR_SIGNAL)[40:])
    assert np.ptp(mixed.params[:40, 0]) == 0 and abs(mixed.params[0, 0] / A1 - 1) < 0.02  # the good spots' median


def test_zero_negative_and_invalid_values_never_give_nan():
    rng = np.random.default_rng(5)
    d = spot_distances(rng, 6, n=60, n_near=20)
    for v, noise in [(np.zeros((6, 60, 3)), SIG), (np.zeros((6, 60, 3)), None),
                     (-np.abs(measured(rng, two_exp(d))), SIG), (rng.normal(0, SIG, (6, 60, 3)), SIG)]:
        fit = fit_local(d, v, noise=noise)
        assert_finite(fit)
        assert np.all(fit.params[:, 2:] < 10 * SIG)  # no light: (almost) no kernel
    v = measured(rng, two_exp(d))
    bad = v.copy()
    bad[:, ::7, 1] = np.nan
    dd = d.copy()
    dd[:, 3] = np.inf
    fit = fit_local(dd, bad, noise=SIG)
    assert_finite(fit)
    assert np.all(fit.n_used == 60 - 9 - 1)
    ref = np.abs(fit.evaluate(d) / two_exp(d) - 1)
    assert np.median(ref) < 0.1


def test_huge_dynamic_range_and_scale_invariance():
    d = np.linspace(0.0, 8.0, 200)[None].repeat(3, 0)
    truth = 1e2 * np.exp(-8.0 * d)[..., None] * np.ones(3) + 1e-2 * np.exp(-0.9 * d)[..., None]
    assert truth.max() / truth.min() > 1e7
    fit = fit_local(d, truth, noise=1e-9)
    assert_finite(fit)
    assert np.abs(fit.evaluate(d) / truth - 1).max() < 0.01
    np.testing.assert_allclose(fit.params[0, :2], [-0.9, -8.0], rtol=1e-3)
    tiny = fit_local(d, truth * 1e-12, noise=1e-21)
    np.testing.assert_allclose(tiny.params[:, :2], fit.params[:, :2], rtol=1e-4)
    np.testing.assert_allclose(tiny.params[:, 2:] * 1e12, fit.params[:, 2:], rtol=1e-4)


def test_samples_at_zero_distance():
    rng = np.random.default_rng(6)
    d = spot_distances(rng, 20)
    d[:, :15] = 0.0
    truth = two_exp(d)
    fit = fit_local(d, measured(rng, truth), noise=SIG)
    assert_finite(fit)
    assert np.median(np.abs(fit.evaluate(d) / truth - 1)) < 0.05


def test_bad_inputs_raise():
    d = np.ones((2, 5))
    v = np.ones((2, 5, 3))
    with pytest.raises(InputError):
        fit_local(-d, v)
    with pytest.raises(InputError):
        fit_local(d, v[..., :2])
    with pytest.raises(InputError):
        fit_local(d, v, noise=np.ones(2))
    with pytest.raises(InputError):
        fit_local(d, v, weights=-d)
    with pytest.raises(InputError):
        fit_local(d, v, xi1=1.0, xi2=3.0)
    with pytest.raises(InputError):
        fit_local(d, v, alpha1_prior=np.ones(3))


def test_correction_texture_recovers_the_surface_detail():
    """Spots on a texel grid with a known multiplicative detail T: C = m / measured must be 1 / T."""
    rng = np.random.default_rng(7)
    G, h = 64, 0.3
    T = np.exp(rng.normal(0, 0.2, (G * G, 1)) + rng.normal(0, 0.05, (G * G, 3)))
    ii, jj = np.divmod(np.arange(G * G), G)
    xy = np.stack([jj, ii], 1) * h
    peaks = rng.uniform(6.0, G * h - 6.0, (150, 2))
    dist = np.linalg.norm(xy[None] - peaks[:, None], axis=2)  # (S, G*G)
    order = np.argsort(dist, axis=1)[:, :900]  # the texels out to ~4.8 mm
    d = np.take_along_axis(dist, order, 1)
    truth = two_exp(d)
    v = truth * T[order] + rng.normal(0, SIG, truth.shape)
    fit = fit_local(d, v, noise=SIG)
    m = fit.evaluate(d)
    parts = [accumulate_correction(order[s], m[s], v[s], None, None, G * G, noise=SIG)
             for s in (slice(0, 75), slice(75, None))]  # two batches, added
    C, clamped = finish_correction(parts[0][0] + parts[1][0], parts[0][1] + parts[1][1])
    seen = (parts[0][1] + parts[1][1]) > 0
    assert seen.sum() > 2000 and not clamped.any()
    err = np.log(C[seen] * T[seen])  # 0 where C = 1 / T exactly
    assert abs(np.median(err)) < 0.05 and np.std(err) < 0.05
    assert np.corrcoef(np.log(C[seen]).ravel(), -np.log(T[seen]).ravel())[0, 1] > 0.97
    np.testing.assert_array_equal(C[~seen], 1.0)
    assert C.dtype == np.float32


def test_correction_clamps_and_never_divides_by_zero():
    m = np.array([[[1.0, 1.0, 1.0], [1.0, 1.0, 1.0], [1e-3, 1e-3, 1e-3], [1e-12, 1e-12, 1e-12]]])
    v = np.array([[[0.0, -1.0, 1e-30], [1.0, 1.0, 1.0], [1.0, 1.0, 1.0], [0.0, 0.0, 0.0]]])
    idx = np.array([[0, 1, 2, 3]])
    ls, ws = accumulate_correction(idx, m, v, None, None, 5, noise=1e-6)
    C, clamped = finish_correction(ls, ws)
    assert np.all(np.isfinite(C))
    np.testing.assert_allclose(C[0], C_CLAMP)  # data at zero under a bright fit
    np.testing.assert_allclose(C[1], 1.0)
    np.testing.assert_allclose(C[2], 1.0 / C_CLAMP)  # fit near zero under bright data
    np.testing.assert_array_equal(C[3:], 1.0)  # both in the noise: no information; never seen: 1
    assert ws[3] < 1e-6 * ws[1] and ws[4] == 0
    np.testing.assert_array_equal(clamped, [True, False, True, False, False])
    with pytest.raises(InputError):
        accumulate_correction(idx + 2, m, v, None, None, 5)


def test_kernel_for_texels_bilinear_geometry():
    S = 32
    rng = np.random.default_rng(8)
    uv = rng.uniform(0, 1, (500, 2))
    uv = np.concatenate([uv, [[0.0, 0.0], [1.0, 1.0], [0.5 / S, 0.5 / S], [(3 + 0.5) / S, (7 + 0.5) / S]]])
    tex, w = kernel_for_texels(uv, S)
    assert tex.shape == (504, 4) and np.all((tex >= 0) & (tex < S * S))
    np.testing.assert_allclose(w.sum(1), 1.0)
    assert np.all(w >= 0)
    i, j = np.divmod(tex, S)
    centre = np.stack([(j + 0.5) / S, (i + 0.5) / S], -1)
    inner = np.all((uv > 0.5 / S) & (uv < 1 - 0.5 / S), axis=1)
    np.testing.assert_allclose((w[..., None] * centre).sum(1)[inner], uv[inner], atol=1e-12)
    assert np.all(np.abs(centre - uv[:, None]).max(-1)[w > 1e-12] <= 1.0 / S + 1e-12)
    assert tex[500, np.argmax(w[500])] == 0 and tex[501, np.argmax(w[501])] == S * S - 1
    assert w[502].max() == pytest.approx(1.0) and tex[502, np.argmax(w[502])] == 0
    assert w[503].max() == pytest.approx(1.0) and tex[503, np.argmax(w[503])] == 7 * S + 3
    with pytest.raises(InputError):
        kernel_for_texels(np.full((1, 2), np.nan), S)


def test_figure8_demo(tmp_path):
    out = write_figure8_demo(tmp_path / "figure8.png")
    with Image.open(out["path"]) as img:
        w, h = img.size
    assert w > 2 * h and h > 300
    assert out["max_rel_err_lum"] < 0.2  # the shipped figure: 0.09
