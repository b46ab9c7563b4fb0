"""The prior-residual global term on a sparse scan against the truth (paper §6.1, §6.2).

A pebble of 642 vertices scanned with spots ~2.5 edges apart: most columns are never lit. The paper's
splat-and-filter estimator loses the energy of those columns; the prior-residual estimator must carry it
(column energies and relit radiosity against the truth's F on the same mesh). Also: the prior fit recovers
a known material, the transport mesh and its interpolation.
"""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh

DATA = Path(__file__).resolve().parents[1] / "data"


@pytest.fixture(scope="module")
def sparse(tmp_path_factory):
    from disco_core.cli import main

    d = tmp_path_factory.mktemp("sparse_pebble")
    trimesh.creation.icosphere(subdivisions=3, radius=12.0).export(d / "pebble.ply")
    text = (DATA / "pebble_scene.toml").read_text().replace("grid_step_mm = 2.0", "grid_step_mm = 4.5")
    (d / "scene.toml").write_text(text)
    assert main(["--quiet", "simulate", str(d / "scene.toml"), "--out", str(d / "capture")]) == 0
    return d


def _global(d, estimator: str):
    from disco_core.capture.dataset import CaptureDataset
    from disco_core.process.global_term import GlobalOptions, _paper, _residual
    from disco_core.process.holefill import FillOptions
    from disco_core.process.resample import ResampleOptions

    ds = CaptureDataset(d / "capture")
    opts = GlobalOptions(estimator=estimator, resolution="mesh")
    if estimator == "paper":
        return _paper(ds, ds.mesh, ResampleOptions(), FillOptions(), True, None, None, {})
    return _residual(ds, ds.mesh, ResampleOptions(), FillOptions(), opts, None, "x", False, None, {})


def test_sparse_scan_keeps_the_energy_of_never_lit_columns(sparse):
    from disco_core.simulate.scene import load_scene
    from disco_core.simulate.truth_throughput import truth_F

    sc = load_scene(sparse / "scene.toml")
    res, pap = _global(sparse, "residual"), _global(sparse, "paper")
    mesh = sc.mesh
    A = mesh.vertex_areas
    Ft = truth_F(mesh, sc.material, np.arange(mesh.n_vertices))
    Et = np.einsum("r,rkc->kc", A, Ft)
    unlit = ~pap.lit
    assert unlit.mean() > 0.4  # a sparse scan: many columns were never lit
    for gt, lo, hi in ((res, 0.9, 1.1),):
        E = np.einsum("r,rkc->kc", A, np.asarray(gt.F, float))
        ratio = np.median(E[unlit] / Et[unlit], axis=0)
        assert np.all((ratio > lo) & (ratio < hi)), ratio
    Ep = np.einsum("r,rkc->kc", A, np.asarray(pap.F, float))
    assert np.median(Ep[unlit] / Et[unlit]) < 0.85  # what the paper's fill gives here
    # relit radiosity under uniform flux: the residual estimate is much closer to the truth's
    phi = np.broadcast_to(A[:, None], (mesh.n_vertices, 3))
    Bt = np.einsum("rkc,kc->rc", Ft, phi)
    err = lambda F: np.sqrt(np.mean((np.einsum("rkc,kc->rc", np.asarray(F, float), phi) - Bt) ** 2) / np.mean(Bt ** 2))
    assert err(res.F) < 0.5 * err(pap.F) and err(res.F) < 0.15  # measured 0.117 against 0.344
    assert np.all(np.isfinite(res.F)) and np.allclose(res.F, np.swapaxes(res.F, 0, 1), rtol=1e-5)
    assert res.stats["prior"]["warnings"] == []


@pytest.fixture(scope="module")
def homogeneous(sparse):
    """The same pebble and rig without the veins (the marble alone)."""
    from disco_core.cli import main

    d = sparse / "homogeneous"
    d.mkdir(exist_ok=True)
    shutil.copy(sparse / "pebble.ply", d / "pebble.ply")
    text = (sparse / "scene.toml").read_text()
    start = text.index("[[material.veins]]")
    end = text.index("[rig]")
    (d / "scene.toml").write_text(text[:start] + text[end:])
    assert main(["--quiet", "simulate", str(d / "scene.toml"), "--out", str(d / "capture")]) == 0
    return d


def _samples(d):
    """(dataset, spot samples, spot table, beams, eta) of the capture in ``d``."""
    from disco_core.capture.dataset import CaptureDataset
    from disco_core.process.prior import beam_hits
    from disco_core.process.resample import effective_optics, resample_capture
    from disco_core.process.spot_samples import SpotSamples

    ds = CaptureDataset(d / "capture")
    store = SpotSamples()
    sp = resample_capture(ds, sink=store).spots
    views = {v.index: v for v in ds.views}
    origins = np.array([views[int(v)].projector.position for v in sp["view"]])
    eta, beam = effective_optics(ds.manifest)
    return ds, store, sp, beam_hits(ds.mesh, sp["point"], sp["face"], sp["bary"], origins, beam), eta


@pytest.mark.parametrize("objective", ["energy", "log"])
def test_prior_fit_recovers_a_homogeneous_material(homogeneous, objective):
    """A homogeneous capture of the same pebble: the fitted diffusion lengths within 10 % of the truth's,
    by either objective."""
    from disco_core.optics.dipole import Material
    from disco_core.process.prior_fit import fit_prior

    ds, store, sp, beams, eta = _samples(homogeneous)
    fit = fit_prior(ds.mesh, store, sp, beams, eta, objective=objective)
    m = Material.named("marble")
    truth_len = 1.0 / np.sqrt(3 * m.sigma_a * (m.sigma_a + m.sigma_s_prime))
    assert np.all(np.abs(fit.prior.diffusion_length_mm / truth_len - 1) < 0.1), fit.stats()
    assert np.all(fit.log_rms < 0.3) and not fit.warnings
    assert fit.stats()["objective"] == objective and len(fit.profile) == 3


def test_profile_fit_holds_the_light_of_a_profile_that_is_no_dipole(homogeneous):
    """Samples of a profile no dipole takes: half the light of a 2 mm diffusion length, half of a 7 mm one
    (long paths, as a vein or a body's interior adds them), through the beam's centre ray alone (the fit
    uses all seven). The profile fit must hold the light the samples carry over its distance bins — within
    10 %, and at most half the per-sample log fit's error in it — and fit the profile closer in the
    light-weighted log error. Measured: total light 0.93 against 0.76, log error 0.20 against 0.30."""
    from disco_core.optics.dipole import dipole_rd
    from disco_core.process.prior_fit import coefficients, fit_prior, pair_weights, radial_grid
    from disco_core.process.spot_samples import SpotSamples

    ds, store, sp, beams, eta = _samples(homogeneous)
    mesh = ds.mesh
    grid = radial_grid(60.0)

    def sigmas(length, one_minus_albedo):
        return coefficients(np.log(one_minus_albedo), np.log(length))

    mix = 0.5 * dipole_rd(grid, *sigmas(2.0, 0.02), eta) + 0.5 * dipole_rd(grid, *sigmas(7.0, 0.002), eta)
    fake = SpotSamples()
    for b in store.blocks:
        W = pair_weights(mesh, beams, np.repeat(b.spots, b.rows.size), np.tile(b.rows, b.spots.size), grid,
                         centre_only=True)
        fake.blocks.append(type(b)(b.view, b.color, b.spots, b.rows, b.conf,
                                   (W @ mix).reshape(b.values.shape).astype(np.float32), b.mask, b.sigma_row,
                                   b.spot_factor))
    fits = {o: fit_prior(mesh, fake, sp, beams, eta, objective=o) for o in ("energy", "log")}

    def light(p):  # measured / fitted light over the profile's bins (the weights are the measured shares)
        w, ratio = np.asarray(p["weight"]), np.asarray(p["measured_over_fit"])
        return float(np.sum(w) / np.sum(w / ratio))

    for pe, pl in zip(fits["energy"].profile, fits["log"].profile):
        assert pe["bins_mm"] == pl["bins_mm"] and len(pe["weight"]) >= 6
        assert abs(light(pe) - 1) < 0.1 and abs(light(pe) - 1) < 0.5 * abs(light(pl) - 1), (pe, pl)
        assert pe["log_rms"] < pl["log_rms"], (pe, pl)
    assert np.all(np.isfinite(fits["energy"].prior.diffusion_length_mm)) and not fits["energy"].warnings


def test_residual_trust_follows_what_withheld_spots_say(sparse, homogeneous):
    """Cross-validation over the spots: on the homogeneous marble the measured residual only adds noise
    and the fitted material alone predicts the withheld spots best (trust ~0); with the veins the
    residual predicts them better than the prior in some colour (trust well above 0). Measured: 0/0/0
    and 1.0/0.58/0.39."""
    from disco_core.process.prior_fit import fit_prior
    from disco_core.process.residual_trust import apply_trust, choose_trust

    lam = {}
    for name, d in (("veins", sparse), ("homogeneous", homogeneous)):
        ds, store, sp, beams, eta = _samples(d)
        fit = fit_prior(ds.mesh, store, sp, beams, eta)
        tr = choose_trust(ds.mesh, store, sp, beams, fit.prior)
        lam[name] = tr.lam
        assert np.all((tr.lam >= 0) & (tr.lam <= 1)) and np.all(np.isfinite(tr.stats["cv_rel_error"]))
        err = np.asarray(tr.stats["cv_rel_error"])
        if name == "homogeneous":
            assert np.all(tr.lam <= 0.25) and np.all(err[0] <= err[-1]), tr.stats
        else:
            assert tr.lam.max() >= 0.75 and np.any(err.min(axis=0) < 0.8 * err[0]), tr.stats
    q = np.full((4, 4, 3), 4.0, np.float32)
    assert np.allclose(apply_trust(q, np.array([1.0, 0.5, 0.0]))[0, 0], [4.0, 2.0, 1.0])


def test_transport_mesh_and_interpolation(sparse):
    from disco_core.capture.dataset import CaptureDataset
    from disco_core.geometry.mesh import make_mesh
    from disco_core.process.transport import choose_transport, interpolation

    ds = CaptureDataset(sparse / "capture")
    kept = choose_transport(ds, ds.mesh, mode="mesh")
    assert kept.same and kept.info["decimated"] is False
    auto = choose_transport(ds, ds.mesh)  # 642 vertices (~1.7 mm edges) against ~4 mm spots: decimated
    assert not auto.same and auto.mesh.n_vertices >= 200 and "spots" in auto.info["reason"]
    fine = trimesh.creation.icosphere(subdivisions=5, radius=12.0)
    fine_mesh = make_mesh(np.asarray(fine.vertices), np.asarray(fine.faces), "fine")
    tr = choose_transport(ds, fine_mesh)
    assert not tr.same and tr.mesh.n_vertices < fine_mesh.n_vertices // 4
    P = tr.P
    assert np.allclose(np.asarray(P.sum(axis=1)).ravel(), 1.0)
    lin = tr.mesh.vertices @ np.array([0.3, -0.2, 0.5])  # linear functions: interpolated up to the sagitta
    err = np.abs(P @ lin - fine_mesh.vertices @ np.array([0.3, -0.2, 0.5]))
    assert err.max() < 0.5 and np.all(interpolation(tr.mesh, tr.mesh).diagonal() > 0.99)


def test_conserve_energy_caps_columns_that_give_more_light_than_they_receive():
    """A column whose total diffuse reflectance exceeds 1 is scaled down to 1 (symmetrically, F stays
    symmetric); the others keep their values."""
    from disco_core.process.residual import conserve_energy

    N = 40
    rng = np.random.default_rng(1)
    A = rng.uniform(0.5, 1.5, N)
    F = rng.uniform(0.0, 0.01, (N, N, 3)).astype(np.float32)
    F = 0.5 * (F + F.transpose(1, 0, 2))
    F[3, 7, 2] = F[7, 3, 2] = 5.0  # one pair with several times the light
    keep = F[20:, 20:].copy()
    out, st = conserve_energy(F.copy(), A, limit=1.0)
    tot = np.einsum("r,rkc->kc", A, out)
    assert tot.max() <= 1.0 + 3e-3 and st["columns_capped"][2] >= 2 and st["columns_capped"][0] == 0
    assert np.allclose(out, out.transpose(1, 0, 2))
    assert np.allclose(out[20:, 20:, :2], keep[:, :, :2]) and np.all(np.isfinite(out))


def test_residual_trust_option_is_checked():
    """A trust outside [0, 1] is a clear error, from the options and from the command line."""
    from disco_core.cli import _trust_value
    from disco_core.errors import InputError
    from disco_core.process.global_term import GlobalOptions

    with pytest.raises(InputError, match="residual_trust"):
        GlobalOptions(residual_trust=1.5).check()
    with pytest.raises(InputError, match="--residual-trust"):
        _trust_value("half")
    assert _trust_value("0.25") == 0.25


def test_transport_decimation_never_fails_on_a_sliver(monkeypatch):
    """Quadric decimation that leaves a zero-area triangle at every face count tried: the sliver is removed
    and the transport mesh is valid (a 20k-vertex scan stopped on this once)."""
    import trimesh

    from disco_core.geometry.mesh import check_mesh, make_mesh
    from disco_core.process import transport

    ico = trimesh.creation.icosphere(2, radius=10.0)
    v = np.vstack([ico.vertices, ico.vertices[[0]] + [1e-9, 0.0, 0.0]])  # a vertex on top of vertex 0
    f = np.vstack([ico.faces, [[0, len(v) - 1, 1]]])  # and a sliver through it
    monkeypatch.setattr(trimesh.Trimesh, "simplify_quadric_decimation",
                        lambda self, face_count=None: trimesh.Trimesh(v, f, process=False))
    user = make_mesh(ico.vertices, ico.faces, "ico")
    t = transport.decimate(user, 100)
    check_mesh(t.vertices, t.faces)
    assert t.n_faces == len(ico.faces) and t.n_vertices == len(ico.vertices)


def test_a_measured_entry_is_the_spots_light_whatever_the_shape_factor_says(homogeneous):
    """Divided by the shape factor of the vertex pair F multiplies it by again (``shape_bound=1``), a measured
    entry of F is the spots' light moved by the dipole alone: the same under a shape factor that jumps
    30-fold between neighbouring vertices (a narrow gap the voxel solve sees at one vertex and not at the
    next) as under none. Divided by the shape factor at the spot's face (``inf``), the jump between the
    spot and the vertex multiplies the entry; a bound of 2 holds it within 2x."""
    from disco_core.process.prior import vertex_prior
    from disco_core.process.prior_fit import fit_prior
    from disco_core.process.residual import ResidualOptions, estimate

    ds, store, sp, beams, eta = _samples(homogeneous)
    mesh = ds.mesh
    prior = fit_prior(mesh, store, sp, beams, eta).prior
    rng = np.random.default_rng(3)
    g = np.exp(rng.uniform(-1.7, 1.7, (mesh.n_vertices, 3))).astype(np.float32)  # per vertex, 0.18-5.5
    kappa = g[:, None, :] * g[None, :, :]  # symmetric, rough from one vertex to the next
    P = vertex_prior(prior, mesh, np.arange(mesh.n_vertices))
    plain = estimate(mesh, store, sp, beams, prior)
    F0 = P * plain.q
    ratio = {}
    for where, bound in (("vertex", 1.0), ("spot", float("inf")), ("bound", 2.0)):
        rr = estimate(mesh, store, sp, beams, prior, ResidualOptions(shape_bound=bound), kappa=kappa)
        both = plain.known & rr.known
        both &= ~np.eye(mesh.n_vertices, dtype=bool)
        assert both.sum() > 1000 and np.all(np.isfinite(rr.q))
        ratio[where] = (P * rr.q * kappa)[both] / F0[both]
    # the fill blends the few entries measured one way only with their filled mirror (measured: 99 % of
    # the entries within 1 %, the spot's shape factor 0.10-6.3x at its 1st and 99th percentiles)
    dev = np.abs(ratio["vertex"] - 1)
    assert np.median(dev) < 1e-3 and np.percentile(dev, 99) < 0.02, np.percentile(dev, [50, 99, 100])
    assert np.percentile(np.abs(np.log(ratio["spot"])), 99) > 1.0  # what the spot's shape factor does to the same light
    assert np.percentile(np.abs(np.log(ratio["bound"])), 99) < np.log(2.0) + 0.02  # ... held within its bound


def test_shape_bound_is_checked():
    from disco_core.cli import _shape_bound_value
    from disco_core.errors import InputError
    from disco_core.process.residual import ResidualOptions

    with pytest.raises(InputError, match="shape_bound"):
        ResidualOptions(shape_bound=0.5).check()
    with pytest.raises(InputError, match="--shape-bound"):
        _shape_bound_value("wide")
    assert _shape_bound_value("inf") == float("inf") and _shape_bound_value("3") == 3.0


def _dipole_scan(d, mode):
    """The homogeneous capture's samples (a dipole truth), after checking that its radial profile in
    ``mode`` stays within 15 % of 1: ``(mesh, samples, spots, beams, eta)``."""
    from disco_core.process.prior_fit import fit_prior
    from disco_core.process.radial_profile import measure_profile

    ds, store, sp, beams, eta = _samples(d)
    fit = fit_prior(ds.mesh, store, sp, beams, eta)
    own = measure_profile(ds.mesh, store, sp, beams, fit.prior, None, mode=mode)
    for c in range(3):
        assert len(own.factor[c]) >= 5 and np.all(np.abs(np.asarray(own.factor[c]) - 1) < 0.15), own.stats()
    return ds.mesh, store, sp, beams, eta


def _two_lengths(eta):
    """A pointwise profile no dipole takes: half a short (2 mm), half a long (7 mm) diffusion length."""
    from disco_core.optics.dipole import dipole_rd
    from disco_core.process.prior_fit import coefficients

    sig = lambda length, one_minus_albedo: coefficients(np.log(one_minus_albedo), np.log(length))
    return lambda r: 0.5 * dipole_rd(r, *sig(2.0, 0.02), eta) + 0.5 * dipole_rd(r, *sig(7.0, 0.002), eta)


def _profile_samples(mesh, store, beams, grid, profile):
    """``store``'s samples replaced by what ``profile`` predicts for each, through its beam into its hat."""
    from disco_core.process.prior_fit import pair_weights
    from disco_core.process.spot_samples import SpotSamples

    fake = SpotSamples()
    for b in store.blocks:
        W = pair_weights(mesh, beams, np.repeat(b.spots, b.rows.size), np.tile(b.rows, b.spots.size), grid)
        fake.blocks.append(type(b)(b.view, b.color, b.spots, b.rows, b.conf,
                                   (W @ profile(grid)).reshape(b.values.shape).astype(np.float32), b.mask,
                                   b.sigma_row, b.spot_factor))
    return fake


def test_the_radial_profile_carries_the_light_the_fit_cannot(homogeneous):
    """The samples of the two-length profile above (no dipole): the fitted dipole times the measured radial
    profile (:mod:`disco_core.process.radial_profile`) predicts the samples' light in every distance bin
    it measured within 10 % and their total within 3 %, where the fit alone misses bins by more (measured:
    under 2 % against 12 %); on the homogeneous
    capture itself (a dipole truth) the profile stays within 15 % of 1."""
    from disco_core.optics.dipole import dipole_rd
    from disco_core.process.prior_fit import fit_prior, pair_weights, radial_grid
    from disco_core.process.radial_profile import apply_profile, measure_profile

    mesh, store, sp, beams, eta = _dipole_scan(homogeneous, "vertex")

    grid = radial_grid(60.0)
    fake = _profile_samples(mesh, store, beams, grid, _two_lengths(eta))
    fit = fit_prior(mesh, fake, sp, beams, eta)
    prof = measure_profile(mesh, fake, sp, beams, fit.prior, None, mode="vertex")
    kappa = apply_profile(None, mesh, prof)
    assert kappa.shape == (mesh.n_vertices, mesh.n_vertices, 3) and np.allclose(kappa, kappa.transpose(1, 0, 2))
    b = next(b for b in fake.blocks if b.color == 0)
    S, R = np.repeat(b.spots, b.rows.size), np.tile(b.rows, b.spots.size)
    y = b.values.ravel().astype(float)
    P = pair_weights(mesh, beams, S, R, grid) @ dipole_rd(grid, fit.prior.sigma_s_prime[0], fit.prior.sigma_a[0], eta)
    d = np.linalg.norm(mesh.vertices[R] - sp["point"][S], axis=1)
    Pc = P * prof(d, 0)
    edges = np.geomspace(0.5, max(prof.distance_mm[0]), 8)  # (beyond its last bin the profile is held constant)
    bins = np.digitize(d, edges)
    before, after = [], []
    for k in range(1, len(edges)):
        i = bins == k
        if y[i].sum() > 1e-3 * y.sum():
            before.append(y[i].sum() / P[i].sum()), after.append(y[i].sum() / Pc[i].sum())
    before, after = np.abs(np.log(before)), np.abs(np.log(after))
    assert len(after) >= 5 and after.max() < np.log(1.1) and after.max() < before.max(), (before, after)
    assert abs(y.sum() / Pc.sum() - 1) < 0.03, y.sum() / Pc.sum()


def test_the_radial_profile_inside_the_hats_recovers_the_point_profile(homogeneous):
    """Samples are hat averages; a profile whose ratio to the dipole changes within a hat's width is
    averaged into its near field. The ``"hat"`` profile (a factor of the kernel, solved inside the averages)
    recovers the pointwise ratio of the two-length truth above to the fitted dipole at its interior nodes
    within 3 % and predicts every bin's light within 3 %; the bins' ratios themselves (``"vertex"``) stand
    further from the pointwise truth (measured on the pebble, whose hats are small: under 1 % against 5 %;
    the first and last node, beyond which the factor is held, 4 % and 6 %). On the homogeneous capture (a
    dipole truth) it stays within 15 % of 1."""
    from dataclasses import replace

    from disco_core.optics.dipole import dipole_rd
    from disco_core.process.prior import vertex_prior
    from disco_core.process.prior_fit import fit_prior, pair_weights, radial_grid
    from disco_core.process.radial_profile import measure_profile

    mesh, store, sp, beams, eta = _dipole_scan(homogeneous, "hat")

    grid = radial_grid(60.0)
    truth = _two_lengths(eta)
    fake = _profile_samples(mesh, store, beams, grid, truth)
    fit = fit_prior(mesh, fake, sp, beams, eta)
    hat = measure_profile(mesh, fake, sp, beams, fit.prior, None, mode="hat")
    vertex = measure_profile(mesh, fake, sp, beams, fit.prior, None, mode="vertex")
    x = np.asarray(hat.distance_mm[0])
    point = truth(x) / dipole_rd(x, fit.prior.sigma_s_prime[0], fit.prior.sigma_a[0], eta)
    err_hat = np.abs(np.log(np.asarray(hat.factor[0]) / point))
    err_vertex = np.abs(np.log(np.asarray(vertex.factor[0]) / point))
    inner = slice(1, -1)
    assert len(x) >= 5 and err_hat[inner].max() < np.log(1.03), (err_hat, err_vertex)
    assert err_hat[inner].max() < err_vertex[inner].max() and err_hat.max() < np.log(1.12), (err_hat, err_vertex)

    # the prior with the profile inside: every bin's light
    prior = replace(fit.prior, profile=hat)
    b = next(b for b in fake.blocks if b.color == 0)
    S, R = np.repeat(b.spots, b.rows.size), np.tile(b.rows, b.spots.size)
    y = b.values.ravel().astype(float)
    Pc = pair_weights(mesh, beams, S, R, grid) @ prior.radial(grid)[:, 0]
    d = np.linalg.norm(mesh.vertices[R] - sp["point"][S], axis=1)
    edges = np.geomspace(0.5, max(x), 8)
    bins = np.digitize(d, edges)
    dev = [abs(np.log(y[bins == k].sum() / Pc[bins == k].sum())) for k in range(1, len(edges))
           if y[bins == k].sum() > 1e-3 * y.sum()]
    assert len(dev) >= 5 and max(dev) < np.log(1.03), dev
    # the vertex prior takes it too (the far expansion's derivatives of R c stay finite)
    V = vertex_prior(prior, mesh, np.arange(4))
    assert np.all(np.isfinite(V)) and np.all(V > 0)


def test_the_profile_and_shape_options_are_checked_and_parsed():
    """The options of the profile and the shape factor: bad values are refused by name, the CLI's choices
    reach :class:`~disco_core.process.global_term.GlobalOptions`, and a profile inside the kernel survives
    the checkpoint's statistics (smooth interpolation and all)."""
    from disco_core.cli import build_parser
    from disco_core.errors import InputError
    from disco_core.process.global_term import GlobalOptions
    from disco_core.process.prior import RadialProfile

    for bad in ({"radial_profile": "on"}, {"shape_prior_method": "photons"}, {"shape_prior_photons": 5}):
        with pytest.raises(InputError, match=next(iter(bad))):
            GlobalOptions(**bad).check()
    GlobalOptions(radial_profile="hat", shape_prior_method="montecarlo", shape_prior_photons=200).check()
    a = build_parser().parse_args(["process", "c", "--out", "o", "--radial-profile", "hat", "--shape-prior",
                                   "montecarlo", "--shape-prior-photons", "300"])
    assert (a.radial_profile, a.shape_prior, a.shape_prior_photons) == ("hat", "montecarlo", 300)
    assert build_parser().parse_args(["process", "c", "--out", "o"]).radial_profile == "vertex"
    prof = RadialProfile(((0.5, 2.0, 6.0),) * 3, ((0.9, 1.2, 1.5),) * 3, smooth=True)
    again = RadialProfile.from_stats(prof.stats())
    d = np.linspace(0.1, 20.0, 50)
    assert again.smooth and np.allclose(again(d, 1), prof(d, 1), rtol=1e-6)
    assert np.allclose(RadialProfile(prof.distance_mm, prof.factor)(d, 0)[[0, -1]], [0.9, 1.5])  # held beyond
