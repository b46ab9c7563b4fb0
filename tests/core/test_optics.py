import numpy as np
import pytest

from disco_core.optics.color import rgb_to_yuv, yuv_to_rgb
from disco_core.optics.dipole import (JENSEN_2001, Material, dipole_rd, dipole_rd_disk,
                                      dipole_total_reflectance)
from disco_core.optics.fresnel import fresnel_reflectance, fresnel_transmittance


def test_fresnel_normal_and_grazing():
    assert np.isclose(fresnel_reflectance(1.0, 1.3), ((1.3 - 1) / (1.3 + 1)) ** 2)
    assert np.isclose(fresnel_transmittance(0.0, 1.3), 0.0)
    c = np.linspace(0, 1, 50)
    assert np.all(np.diff(fresnel_transmittance(c)) >= -1e-12)


@pytest.mark.parametrize("name", sorted(JENSEN_2001))
def test_dipole_integrates_to_total_reflectance(name):
    m = Material.named(name)
    r = np.concatenate([np.linspace(0, 5, 200001), np.linspace(5, 400, 200001)[1:]])
    f = dipole_rd(r[:, None], m.sigma_s_prime, m.sigma_a) * 2 * np.pi * r[:, None]
    num = np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(r)[:, None], axis=0)
    assert np.allclose(num, dipole_total_reflectance(m.sigma_s_prime, m.sigma_a), rtol=2e-3)
    assert np.allclose(dipole_rd_disk(1e6, m.sigma_s_prime, m.sigma_a),
                       dipole_total_reflectance(m.sigma_s_prime, m.sigma_a))
    assert np.all(dipole_rd(np.array([0.0, 1.0, 100.0])[:, None], m.sigma_s_prime, m.sigma_a) > 0)


def test_marble_numbers_from_jensen_table():
    m = Material.named("marble")
    assert np.allclose(m.sigma_s_prime, [2.19, 2.62, 3.00]) and np.allclose(m.sigma_a, [0.0021, 0.0041, 0.0071])


def test_colour_round_trip_and_white():
    rng = np.random.default_rng(1)
    x = rng.uniform(1e-6, 10, (100, 3))
    assert np.allclose(yuv_to_rgb(rgb_to_yuv(x)), x, rtol=1e-9)
    y = rgb_to_yuv([[1.0, 1.0, 1.0], [0, 0, 0]])
    assert np.isclose(y[0, 0], 1.0, atol=1e-6) and np.allclose(y[1, 1:], y[0, 1:], atol=1e-6)
    assert np.all(np.isfinite(y))
