import numpy as np

from disco_core.optics.dipole import Material, dipole_rd
from disco_core.simulate.material_field import Crack, MaterialField, Patch, Veins


def _field():
    return MaterialField(Material.named("marble"),
                         veins=(Veins(Material.named("skin2"), np.array([1.0, 0, 0]), period_mm=10, width_mm=2),),
                         patches=(Patch(np.array([0, 0, 10.0]), 4.0, np.array([0.3, 0.1, 0.05])),),
                         cracks=(Crack(np.array([0, 5.0, 0]), np.array([0, 1.0, 0]), 6.0, 0.02),))


def test_symmetric_positive_and_pairs_match_cross():
    f = _field()
    rng = np.random.default_rng(0)
    a, b = rng.normal(0, 10, (60, 3)), rng.normal(0, 10, (50, 3))
    M = f.rd_cross(a, b)
    assert np.all(M > 0) and np.all(np.isfinite(M))
    assert np.allclose(M, f.rd_cross(b, a).transpose(1, 0, 2))
    assert np.allclose(f.rd_pairs(a[:50], b), M[np.arange(50), np.arange(50)])


def test_homogeneous_field_is_the_dipole():
    m = Material.named("skin1")
    f = MaterialField(m)
    x = np.array([[0, 0, 0.0]])
    y = np.array([[3.0, 4.0, 0.0]])
    assert np.allclose(f.rd_cross(x, y)[0, 0], dipole_rd(5.0, m.sigma_s_prime, m.sigma_a))


def test_crack_blocks_and_patch_darkens():
    f = _field()
    left, right = np.array([[0, 3.0, 0]]), np.array([[0, 7.0, 0]])
    far_right = np.array([[20, 7.0, 0]])  # crossing point outside the crack disk
    free = MaterialField(f.base, f.veins).rd_cross(left, right)
    assert np.allclose(f.rd_cross(left, right), 0.02 * free)
    assert np.allclose(f.rd_cross(left + [20, 0, 0], far_right),
                       MaterialField(f.base, f.veins).rd_cross(left + [20, 0, 0], far_right))
    inside = f.params(np.array([[0, 0, 10.0]])).tau
    assert np.allclose(inside, [[0.3, 0.1, 0.05]], atol=1e-6)


def test_veins_vary_smoothly():
    f = _field()
    x = np.column_stack([np.linspace(0, 20, 401), np.zeros(401), np.zeros(401)])
    w = f.veins[0].weight(x)
    assert w.max() > 0.9 and w.min() < 0.01
    assert np.abs(np.diff(w)).max() < 0.1
