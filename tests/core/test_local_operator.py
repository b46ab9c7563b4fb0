"""The local term's sparse operators (paper §7, §8; CONTRACTS3 §4): kernels from known geometry and
the true dipole on a flat two-chart atlas — energy of relit impulses against the dipole's integral,
inside a chart, across the seam (links) and at the atlas corner; entries against the kernel contract;
hard cases (unseen texels, bad corrections) finite."""
from __future__ import annotations

import numpy as np
import pytest

from grid_atlas import exact_kernel, grid_plane_atlas, plane_integral, texel_of
from disco_core.errors import InputError
from disco_core.model.bundle import Model
from disco_core.model.kernels import FLAG_UNSEEN, falloff
from disco_core.optics.dipole import Material, dipole_rd, dipole_rd_disk
from disco_core.render.lightmap import chart_position, hat_matrix, texel_geometry
from disco_core.render.local import LocalOperator, window
from disco_core.simulate.material_field import MaterialField
from disco_core.simulate.truth_throughput import truth_F

MARBLE = Material.named("marble")
H_MM = 0.25


def rd(r) -> np.ndarray:
    """The true R_d of the plane's marble at distances ``r (n,)`` -> (n, 3) mm^-2."""
    return dipole_rd(np.asarray(r, float)[:, None], MARBLE.sigma_s_prime, MARBLE.sigma_a, 1.3)


def plane_model(corner=False, with_F=True):
    mesh, atlas = grid_plane_atlas(40.0, 21, H_MM, corner=corner)
    N, S = mesh.n_vertices, atlas.size
    F = (truth_F(mesh, MaterialField(MARBLE, eta=1.3), np.arange(N)).astype(np.float32) if with_F
         else np.zeros((N, N, 3), np.float32))
    p = np.array([-0.3, -3.0, 0.05, 0.05, 0.05, 0.4, 0.5, 0.6], np.float32)
    return Model(mesh, F, np.ones((N, N), bool), np.ones(N, bool), np.ones(N, np.float32), 1.3, atlas=atlas,
                 kernel_params=np.broadcast_to(p, (S, S, 8)).copy(), correction=np.ones((S, S, 3), np.float32),
                 kernel_flags=np.zeros((S, S), np.uint8), kernel_size=7)


@pytest.fixture(scope="module")
def plane():
    return plane_model()


@pytest.fixture(scope="module")
def kernel():
    return exact_kernel(H_MM, MARBLE)


def impulse(model, op, flat_texel):
    """``(total, local)`` exitant power (3,) of one mW entering at a chart texel: local term plus the
    Gouraud-interpolated F_far = F - dF of its hat-projected flux, over all chart texels."""
    atlas = model.atlas
    pos = chart_position(atlas)
    _, _, area = texel_geometry(atlas)
    phi = np.zeros((1, op.n_chart, 3))
    phi[0, pos[flat_texel]] = 1.0
    loc = op.apply(phi)[0].astype(np.float64)
    H = hat_matrix(model.mesh, atlas)
    vphi = op.far_flux((H @ phi[0])[None])[0]  # the global term's flux, column-balanced
    B = np.einsum("rkc,kc->rc", np.asarray(model.F, np.float64), vphi) - op.near_apply(vphi[None])[0]
    glob = H.T @ B
    return (area[:, None] * (loc + glob)).sum(0), (area[:, None] * loc).sum(0)


def dipole_energy(model, t) -> np.ndarray:
    """The dipole's R_d integrated over the plane around chart texel ``t`` (3,)."""
    P = model.atlas.point.reshape(-1, 3).astype(float)
    R = 20.0 - np.abs(P[t][:2]).max()  # the disk inside the plane: closed form; the rest numerically
    return plane_integral(P[t], 40.0, rd, 0.1, disk=(R, dipole_rd_disk(R, MARBLE.sigma_s_prime, MARBLE.sigma_a, 1.3)))


def test_impulse_energy_is_the_dipoles_inside_and_across_the_seam(plane, kernel):
    op = LocalOperator.build(plane, falloff_fn=kernel)
    assert op.stats["redirected"] > 0 and op.stats["near_F_clamped_fraction"] < 1e-3
    P = plane.atlas.point.reshape(-1, 3).astype(float)
    totals, locals_ = {}, {}
    for name, (x, y) in {"interior": (-7.1, 3.3), "seam A": (-0.1, 3.3), "seam B": (0.1, -5.4),
                         "seam A, 2 texels": (-0.4, -2.2)}.items():
        t = texel_of(plane.atlas, x, y)
        tot, loc = impulse(plane, op, t)
        truth = dipole_energy(plane, t)
        # measured: 1.001-1.002 of the dipole's integral over the plane (vs 1.27-1.37 with the full F)
        np.testing.assert_allclose(tot, truth, rtol=0.006, err_msg=name)
        totals[name], locals_[name] = tot, loc
    # kernels that cross the seam through the links carry what an interior kernel carries
    for name in ("seam A", "seam B", "seam A, 2 texels"):
        np.testing.assert_allclose(locals_[name], locals_["interior"], rtol=1e-4, err_msg=name)


def test_the_column_balance_keeps_a_blurred_F_from_counting_energy_twice(plane, kernel):
    """A measured F's near entries are blurred (beam, hat averaging) while its column energies are right.
    Where the kernels' projection dF exceeds such an entry the clamp F_far >= 0 keeps energy the kernels
    carry too; the balance takes it from the same column's far part, so a relit impulse carries the
    truth's (the dipole's) energy again."""
    F = np.asarray(plane.F, np.float64)
    V, A = plane.mesh.vertices, plane.mesh.vertex_areas
    G = np.exp(-((V[:, None] - V[None]) ** 2).sum(-1) / (2 * 1.5 ** 2))  # a 1.5 mm receiver blur
    Fb = np.einsum("rj,jkc->rkc", G / G.sum(1, keepdims=True), F)
    Fb *= (np.einsum("r,rkc->kc", A, F) / np.einsum("r,rkc->kc", A, Fb))[None]  # the column energies kept
    m = Model(plane.mesh, Fb.astype(np.float32), plane.observed, plane.lit, plane.confidence, 1.3,
              atlas=plane.atlas, kernel_params=plane.kernel_params, correction=plane.correction, kernel_size=7)
    bal = LocalOperator.build(m, falloff_fn=kernel)
    clamp = LocalOperator.build(m, falloff_fn=kernel, balance=False)
    assert bal.stats["near_F_clamped_fraction"] > 0.05 and bal.stats["far_removed_fraction"] > 0.0
    assert np.all((bal.far_scale >= 0) & (bal.far_scale <= 1)) and clamp.far_scale is None
    for x, y in ((-7.1, 3.3), (-0.1, 3.3), (6.3, -4.2)):
        t = texel_of(plane.atlas, x, y)
        truth = dipole_energy(plane, t)
        tot_b, _ = impulse(m, bal, t)
        tot_c, _ = impulse(m, clamp, t)
        # measured: 0.9995-0.9999 of the dipole's energy with the balance, 1.10-1.17 with the clamp alone
        np.testing.assert_allclose(tot_b, truth, rtol=0.003, err_msg=str((x, y)))
        assert np.all(tot_c > 1.05 * truth), ((x, y), tot_c / truth)


def test_kernels_at_the_atlas_corner_lose_no_energy(kernel):
    model = plane_model(corner=True, with_F=False)
    op = LocalOperator.build(model, falloff_fn=kernel)
    assert op.stats["off_atlas_offsets"] > 0
    P = model.atlas.point.reshape(-1, 3).astype(float)
    for (i, j) in ((0, 0), (0, 5), (2, 1)):  # texels in the atlas corner: their boxes run off the atlas
        t = i * model.atlas.size + j
        assert model.atlas.chart_texel.ravel()[t]
        _, loc = impulse(model, op, t)
        # the windowed dipole integrated over the part of the plane it covers (the plane ends there
        # too: the off-atlas offsets stand for no surface); rho1 = 4 texels = 1 mm (the first ring outside the box)
        truth = plane_integral(P[t], 40.0, lambda r: window(r, 4 * H_MM)[:, None] * rd(r), step=0.005,
                               radius=4 * H_MM)
        np.testing.assert_allclose(loc, truth, rtol=0.02, err_msg=str((i, j)))  # measured: < 1 %
    assert all(np.all(np.isfinite(m.data)) for m in op.mats)


def test_entries_follow_the_kernel_contract(plane):
    """``K_t(u) = w_t(d) m_t(d) / C(u)`` with d the 3D distance of the known texel points, also
    through the seam's links; a uniform flux gives a seamless local radiosity."""
    rng = np.random.default_rng(3)
    S = plane.atlas.size
    params = plane.kernel_params.copy()
    params[..., 2:] *= rng.uniform(0.5, 2.0, (S, S, 6)).astype(np.float32)
    C = rng.uniform(0.5, 2.0, (S, S, 3)).astype(np.float32)
    m = Model(plane.mesh, plane.F, plane.observed, plane.lit, plane.confidence, 1.3, atlas=plane.atlas,
              kernel_params=params, correction=C, kernel_size=7)
    op = LocalOperator.build(m)
    pos = chart_position(plane.atlas)
    for (xs, ys), (xu, yu) in (((-5.1, 2.1), (-4.4, 2.6)), ((-0.1, 7.3), (0.4, 7.6)), ((0.2, -1.1), (-0.6, -1.1))):
        t, u = texel_of(plane.atlas, xs, ys), texel_of(plane.atlas, xu, yu)
        pt, pu = (plane.atlas.point.reshape(-1, 3)[q].astype(float) for q in (t, u))
        d = np.linalg.norm(pu - pt)
        want = window(d, 4 * H_MM) * falloff(d, params.reshape(-1, 8)[t]) / C.reshape(-1, 3)[u]
        got = [op.mats[c][pos[u], pos[t]] for c in range(3)]
        np.testing.assert_allclose(got, want, rtol=1e-4, err_msg=str(((xs, ys), (xu, yu))))
    # the two-exponential layout is the same operator
    ex = LocalOperator.build(m, layout="exponentials")
    phi = rng.random((2, op.n_chart, 3)).astype(np.float32)
    np.testing.assert_allclose(ex.apply(phi), op.apply(phi), rtol=1e-4, atol=1e-6)
    # uniform flux, uniform kernels: the same radiosity on both sides of the seam as inside
    uni = LocalOperator.build(plane)
    out = uni.apply(np.ones((1, uni.n_chart, 3), np.float32))[0]
    row = lambda x: pos[texel_of(plane.atlas, x, 4.1)]  # noqa: E731
    for x in (-0.1, 0.1, -0.6, 0.6):
        np.testing.assert_allclose(out[row(x)], out[row(-8.0)], rtol=1e-5)


def test_residual_split_gives_the_measured_near_field_in_the_box(plane, kernel):
    op = LocalOperator.build(plane, split="residual", falloff_fn=kernel)
    atlas = plane.atlas
    pos = chart_position(atlas)
    t = texel_of(atlas, -6.1, 1.3)
    phi = np.zeros((1, op.n_chart, 3))
    phi[0, pos[t]] = 1.0
    H = hat_matrix(plane.mesh, atlas)
    vphi = H @ phi[0]
    B = np.einsum("rkc,kc->rc", np.asarray(plane.F, np.float64), vphi) - op.near_apply(vphi[None])[0]
    total = op.apply(phi)[0] + H.T @ B
    P = atlas.point.reshape(-1, 3).astype(float)
    for dx, dy in ((0.0, 0.0), (0.5, 0.25), (-0.75, 0.75)):
        u = texel_of(atlas, -6.1 + dx, 1.3 + dy)
        d = np.linalg.norm(P[u] - P[t])
        np.testing.assert_allclose(total[pos[u]], kernel(np.array([d]), None)[0], rtol=1e-4)


def test_hard_cases_stay_finite(plane):
    S = plane.atlas.size
    params = plane.kernel_params.copy()
    flags = np.zeros((S, S), np.uint8)
    params[20:40, 20:40] = np.nan  # never seen: no kernel
    flags[20:40, 20:40] = FLAG_UNSEEN
    params[50:60, 50:60, :2] = 5.0  # a growing exponent: clipped to 0
    C = np.ones((S, S, 3), np.float32)
    C[60:70, 60:70] = 0.0
    C[70:80, 70:80] = np.inf
    T = np.ones((S, S, 3), np.float32)
    T[80:90, 80:90] = np.nan
    m = Model(plane.mesh, plane.F, plane.observed, plane.lit, plane.confidence, 1.3, atlas=plane.atlas,
              kernel_params=params, kernel_flags=flags, correction=C, T_rho=T, kernel_size=5)
    for split in ("window", "residual"):
        op = LocalOperator.build(m, split=split)
        assert op.stats["kernel_size"] == 5
        out = op.apply(np.ones((1, op.n_chart, 3), np.float32))
        assert np.all(np.isfinite(out)) and all(np.all(np.isfinite(x.data)) for x in op.mats + op.near_F)
    with pytest.raises(InputError, match="odd"):
        LocalOperator.build(plane, kernel_size=6)
    with pytest.raises(InputError, match="no local term"):
        LocalOperator.build(plane, kernel_size=0)
    with pytest.raises(InputError, match="no texture atlas"):
        LocalOperator.build(Model(plane.mesh, plane.F, plane.observed, plane.lit, plane.confidence, 1.3,
                                  kernel_size=7))
    bad = Model(plane.mesh, plane.F, plane.observed, plane.lit, plane.confidence, 1.3, atlas=plane.atlas,
                kernel_params=np.zeros((S, S, 3), np.float32), kernel_size=7)
    with pytest.raises(InputError, match="kernel_params has shape"):
        LocalOperator.build(bad)
