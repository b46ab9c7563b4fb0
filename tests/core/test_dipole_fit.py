"""The homogeneous-dipole baseline against ground truth: F built from a KNOWN material field with the
true-throughput integrator (no capture), with noise and missing entries; the fit must return the
material's coefficients (or, for a heterogeneous field, coefficients between its components). Then F
perturbed the ways a scan perturbs it (a blurred near field, an energy excess, single scattering, a
noise floor): the default fit stays physical and near the truth, the energy-tied one degenerates,
and the warnings say so exactly when a parameter sits at its bound."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from disco_core.errors import InputError, ProcessingError
from disco_core.geometry.mesh import make_mesh
from disco_core.model.bundle import Model
from disco_core.optics.dipole import Material, dipole_rd, dipole_total_reflectance
from disco_core.render import dipole_fit as df
from disco_core.render.dipole_fit import coefficients, column_sum_weights, fit_dipole, parameters, radial_weights
from disco_core.report.figures_local import blurred_dipole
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
    # every mode returns the material: the entries and the energy agree
    # measured, sigma_a / sigma_s' within (marble) joint 2.2 / 0.7 %, shape 1.2 / 0.4 %, match_energy
    # 2.8 / 0.9 %; (skimmilk) 0.9 / 0.4 %, 0.6 / 0.3 %, 1.5 / 0.6 %; the residual is the 5 % noise
    for mode, tol in (("joint", 0.03), ("shape", 0.03), ("match_energy", 0.05)):
        fit = fit_dipole(model, mode=mode, **SMALL)
        assert fit.mode == mode
        assert np.allclose(fit.sigma_a, mat.sigma_a, rtol=tol), (mode, fit.sigma_a, mat.sigma_a)
        assert np.allclose(fit.sigma_s_prime, mat.sigma_s_prime, rtol=tol / 2), (mode, fit.sigma_s_prime)
        assert np.all(np.abs(fit.log_rmse - 0.05) < 0.01)
        assert np.all(np.abs(fit.energy_residual) < (1e-3 if mode == "match_energy" else 0.02))
        assert fit.warnings == []
    assert fit.material_field.base.name == "dipole_fit" and fit.eta == 1.3
    keys = fit.metrics()
    assert keys["dipole.sigma_a.r"] == pytest.approx(fit.sigma_a[0])
    assert keys["dipole.mode"] == "match_energy" and keys["dipole.warnings"] == "" and keys["dipole.n_warnings"] == 0
    assert keys["dipole.energy_residual.g"] == pytest.approx(fit.energy_residual[1])
    assert all(isinstance(v, (int, float)) and np.isfinite(v) for v in keys.values() if not isinstance(v, str))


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


# --- F perturbed the ways a scan perturbs it ------------------------------------------------------

#: a smaller subset still (the perturbed cases fit F built on all N^2 entries of the 642-vertex ball)
TINY = {"n_per_bin": 400, "n_check_columns": 16}


@pytest.fixture(scope="module")
def scans(ball):
    """Marble's F (hat-averaged radial profiles on all entries) perturbed; 30 % of the columns lit and
    observed, the others hole-filled with a biased F the fit must not read."""
    mat = Material.named("marble")
    N = ball.n_vertices
    W, grid = radial_weights(ball, np.repeat(np.arange(N), N), np.tile(np.arange(N), N))  # all entries
    on = lambda prof: (W @ prof).reshape(N, N, 3)
    rd = dipole_rd(grid[:, None], mat.sigma_s_prime[None], mat.sigma_a[None], 1.3)
    F0 = on(rd)
    rng = np.random.default_rng(5)
    obs = np.broadcast_to(rng.random(N) < 0.3, (N, N)).copy()
    diag = np.median(F0[np.arange(N), np.arange(N)], axis=0)
    # single scattering: 15 % of the total reflectance more, within ~0.7 mm of the spot
    rt = dipole_total_reflectance(mat.sigma_s_prime, mat.sigma_a, 1.3)
    near = np.exp(-grid[:, None] / 0.7) / (2 * np.pi * 0.7 ** 2) * rt[None, :]
    blur = blurred_dipole(grid, mat, 1.3, beam_radius_mm=2.0)  # a 2 mm (1/e^2 radius) beam

    def noisy(F, rel, floor_rel):  # log-normal noise, additive noise at the floor, floored there
        sig = floor_rel * diag
        return np.maximum(F * np.exp(rel * rng.standard_normal(F.shape)) + sig * rng.standard_normal(F.shape), sig)

    cases = {"blur": on(blur), "energy+25%": 1.25 * F0, "single+15%": on(rd + 0.15 * near),
             "floor": noisy(F0, 0.15, 1e-3), "scan": noisy(1.15 * on(blur + 0.1 * near), 0.1, 1e-5)}
    ones = np.ones(N, np.float32)
    return mat, {k: Model(ball, np.where(obs[..., None], v, 2 * F0).astype(np.float32), obs, obs.any(axis=0), ones, 1.3)
                 for k, v in cases.items()}


def at_bound(fit) -> np.ndarray:
    """(3,) a parameter within the warning tolerance of its bound, per channel."""
    lo, hi = df._bounds()
    p = np.stack(parameters(fit.sigma_s_prime, fit.sigma_a))  # (2, 3)
    return (np.abs(p - lo[:, None]) <= df.DIPOLE_FIT_BOUND_TOL_LOG).any(axis=0) | \
        (np.abs(p - hi[:, None]) <= df.DIPOLE_FIT_BOUND_TOL_LOG).any(axis=0)


def bound_warned(fit) -> bool:
    return any("bound in channel" in w for w in fit.warnings)


#: the default fit's diffusion length against marble's per case (measured: blur -4 / -2 / +2 %, energy
#: +42 / +34 / +32 %, single scattering +25 / +19 / +16 %, floor -3 / +6 / +4 %, scan +16 / +15 / +18 %)
LENGTH_TOL = {"blur": 0.1, "energy+25%": 0.6, "single+15%": 0.35, "floor": 0.2, "scan": 0.3}


@pytest.mark.parametrize("case", list(LENGTH_TOL))
def test_perturbed_scan_default_fit_stays_physical(scans, case):
    mat, models = scans
    truth = 1 / np.sqrt(3 * mat.sigma_a * (mat.sigma_a + mat.sigma_s_prime))
    fit = fit_dipole(models[case], **TINY)
    assert fit.mode == "joint" and not at_bound(fit).any() and not bound_warned(fit), fit.warnings
    assert np.allclose(fit.diffusion_length_mm, truth, rtol=LENGTH_TOL[case]), (fit.diffusion_length_mm, truth)
    assert not any("reach" in w for w in fit.warnings)
    for v in (fit.log_rmse, fit.energy_residual, fit.threshold, fit.reach_mm):
        assert np.all(np.isfinite(v))
    assert np.all(fit.log_rmse > 0.01) and np.all(fit.log_rmse < 0.5)
    # a warning iff the energy residual is over 10 %: the measured energy the shape does not share
    assert any("energy residual" in w for w in fit.warnings) == bool(np.any(np.abs(fit.energy_residual) > 0.1))
    if case == "floor":  # the floor (1e-3 of the diagonal) is found and lifts the entry threshold to 3 x it
        m = models[case]
        lit = np.flatnonzero(m.lit)
        diag = np.median(m.F[lit, lit], axis=0)
        assert np.allclose(fit.noise_floor / diag, 1e-3, rtol=0.2) and np.allclose(fit.threshold, 3 * fit.noise_floor)


@pytest.mark.parametrize("case", ["energy+25%", "scan"])
def test_energy_tie_degenerates_and_says_so(scans, case):
    """Matching an energy the shape does not share pins the albedo at its bound (the diffusion
    length runs to 100 mm and more): the warnings name it."""
    fit = fit_dipole(scans[1][case], mode="match_energy", **TINY)
    assert at_bound(fit).any() and bound_warned(fit)
    assert np.all(fit.one_minus_albedo[at_bound(fit)] < 2e-6)
    assert any("albedo at its lower bound" in w for w in fit.warnings), fit.warnings
    keys = fit.metrics()
    assert keys["dipole.n_warnings"] == len(fit.warnings) > 0 and "bound" in keys["dipole.warnings"]


def test_warnings_fire_exactly_at_the_bounds():
    lo, hi = df._bounds()
    tol = df.DIPOLE_FIT_BOUND_TOL_LOG
    ok = dict(log_rmse=np.full(3, 0.1), energy_residual=np.zeros(3), reach_mm=np.full(3, 200.0))
    a, b = np.log([1e-3, 2e-3, 5e-3]), np.log([8.0, 5.0, 4.0])
    assert df._check_warnings(a, b, **ok) == []
    w = df._check_warnings(np.array([lo[0], a[1], a[2]]), np.array([b[0], b[1], hi[1] - 0.5 * tol]), **ok)
    assert len(w) == 2 and w[0].startswith("albedo at its lower bound in channel r: 1 - alpha' = 1e-06")
    assert w[1].startswith("diffusion length at its upper bound in channel b: 1 / sigma_tr = 97.5 mm (bound 100 mm)")
    assert df._check_warnings(np.array([lo[0] + 2 * tol, a[1], a[2]]), b, **ok) == []  # just inside: sound
    bad = df._check_warnings(a, b, log_rmse=np.array([0.1, 0.8, 0.1]), energy_residual=np.array([0.23, 0.0, -0.12]),
                             reach_mm=np.array([30.0, 30.0, 2.0]))
    assert bad == ["diffusion length beyond the fitted entries' reach in channel b: 4 mm against 2 mm: the fall-off "
                   "is not resolved",
                   "energy residual over 10 % in channels r, b: +23, -12 % (fit / measured - 1 on the measured rows "
                   "of the check columns)",
                   "shape residual over 0.5 in channel g: 0.80 (RMS, natural log): the object is far from "
                   "homogeneous, or F far from a diffusion profile"]


def test_unknown_mode_is_an_input_error(ball):
    N = ball.n_vertices
    m = Model(ball, np.ones((N, N, 3), np.float32), np.ones((N, N), bool), np.ones(N, bool),
              np.ones(N, np.float32), 1.3)
    with pytest.raises(InputError, match="mode 'tied'"):
        fit_dipole(m, mode="tied")
    with pytest.raises(InputError, match="energy_weight"):
        fit_dipole(m, energy_weight=-1.0)
