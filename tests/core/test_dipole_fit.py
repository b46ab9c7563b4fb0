"""The homogeneous-dipole baseline against ground truth: F built from a KNOWN material field with the
true-throughput integrator (no capture), with noise and missing entries; the fit must return the
material's coefficients (or, for a heterogeneous field, coefficients between its components)."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from disco_core.errors import ProcessingError
from disco_core.geometry.mesh import make_mesh
from disco_core.model.bundle import Model
from disco_core.optics.dipole import Material, dipole_rd
from disco_core.render.dipole_fit import coefficients, column_sum_weights, fit_dipole, parameters, radial_weights
from disco_core.simulate.material_field import MaterialField, Veins
from disco_core.simulate.truth_throughput import truth_F


#: a smaller stratified subset than the default (the test mesh has 642 vertices)
SMALL = {"n_per_bin": 800, "n_check_columns": 24}


@pytest.fixture(scope="module")
def ball():
    s = trimesh.creation.icosphere(subdivisions=3, radius=15.0)  # 642 vertices, 2.3 mm edges
    return make_mesh(np.asarray(s.vertices), np.asarray(s.faces), name="ball")


def noisy_model(mesh, F, rng, noise=0.05, observed_fraction=0.6):
    N = mesh.n_vertices
    obs = rng.random((N, N)) < observed_fraction
    Fn = F * np.exp(noise * rng.standard_normal(F.shape))
    Fn[~obs] = 0.0  # missing entries carry nothing the fit may use
    return Model(mesh, Fn.astype(np.float32), obs, obs.any(axis=0), np.ones(N, np.float32), 1.3)


def test_radial_weights_reproduce_true_throughput(ball):
    """Like with like: the fit's prediction of an entry (hat average over the fan, diagonal included)
    equals the true F of a homogeneous material."""
    mat = Material.named("marble")
    rng = np.random.default_rng(0)
    N = ball.n_vertices
    cols = rng.choice(N, 12, replace=False)
    Ft = truth_F(ball, MaterialField(base=mat), cols)
    rows = np.tile(np.arange(N), len(cols))
    W, grid = radial_weights(ball, rows, np.repeat(cols, N))
    P = (W @ dipole_rd(grid[:, None], mat.sigma_s_prime[None], mat.sigma_a[None], 1.3)).reshape(len(cols), N, 3)
    rel = P / np.transpose(Ft, (1, 0, 2)) - 1
    assert np.abs(rel).max() < 3e-3  # measured 2.0e-3 (truth_F's own quadrature error on the diagonal)
    assert np.abs(rel[:, cols[0]]).max() < 3e-3
    # column sums: the total diffuse reflectance on the mesh
    E, g2 = column_sum_weights(ball, cols)
    tot = E @ dipole_rd(g2[:, None], mat.sigma_s_prime[None], mat.sigma_a[None], 1.3)
    assert np.allclose(tot, np.einsum("r,rkc->kc", ball.vertex_areas, Ft), rtol=3e-3)


@pytest.mark.parametrize("name", ["marble", "skimmilk"])
def test_recovers_homogeneous_material(ball, name):
    mat = Material.named(name)
    N = ball.n_vertices
    F = truth_F(ball, MaterialField(base=mat), np.arange(N))
    model = noisy_model(ball, F, np.random.default_rng(1))
    fit = fit_dipole(model, **SMALL)
    # measured (marble / skimmilk): sigma_a within 2.7 / 1.5 %, sigma_s' within 0.9 / 0.6 %; the
    # residual is the 5 % noise
    assert np.allclose(fit.sigma_a, mat.sigma_a, rtol=0.05), (fit.sigma_a, mat.sigma_a)
    assert np.allclose(fit.sigma_s_prime, mat.sigma_s_prime, rtol=0.03), (fit.sigma_s_prime, mat.sigma_s_prime)
    assert np.all(np.abs(fit.log_rmse - 0.05) < 0.01)
    assert np.allclose(fit.energy_observed_fit, fit.energy_observed_F, rtol=1e-3)
    # without the energy tie both parameters come from the entries' shape and amplitude
    free = fit_dipole(model, match_energy=False, **SMALL)
    assert np.allclose(free.sigma_a, mat.sigma_a, rtol=0.03)
    assert np.allclose(free.sigma_s_prime, mat.sigma_s_prime, rtol=0.02)
    assert fit.material_field.base.name == "dipole_fit" and fit.eta == 1.3
    keys = fit.metrics()
    assert keys["dipole.sigma_a.r"] == pytest.approx(fit.sigma_a[0])
    assert all(isinstance(v, (int, float)) and np.isfinite(v) for v in keys.values())


def test_heterogeneous_field_fits_between_components(ball):
    """Marble with bands of skin2: the best homogeneous material lies between the two."""
    base, vein = Material.named("marble"), Material.named("skin2")
    field = MaterialField(base=base, veins=(Veins(vein, np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2]),
                                                  period_mm=10.0, width_mm=3.0, warp_mm=1.0),))
    N = ball.n_vertices
    F = truth_F(ball, field, np.arange(N))
    fit = fit_dipole(noisy_model(ball, F, np.random.default_rng(2), noise=0.02), **SMALL)
    for got, a, b in ((fit.sigma_a, base.sigma_a, vein.sigma_a), (fit.sigma_s_prime, base.sigma_s_prime, vein.sigma_s_prime)):
        assert np.all(got > np.minimum(a, b)) and np.all(got < np.maximum(a, b)), (got, a, b)
    assert np.all(fit.log_rmse > 0.02)  # a homogeneous material cannot explain the bands


def test_parameters_round_trip_and_empty_model(ball):
    ss, sa = np.array([2.19, 0.7, 1.0]), np.array([0.0021, 0.01, 0.2])
    s2, a2 = coefficients(*parameters(ss, sa))
    assert np.allclose(s2, ss) and np.allclose(a2, sa)
    N = ball.n_vertices
    empty = Model(ball, np.zeros((N, N, 3), np.float32), np.ones((N, N), bool), np.ones(N, bool),
                  np.ones(N, np.float32), 1.3)
    with pytest.raises(ProcessingError, match="channel r"):
        fit_dipole(empty)
