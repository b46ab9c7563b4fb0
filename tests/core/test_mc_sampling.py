"""Monte Carlo exit sampling (paper §8) is UNBIASED: for random entry points and test functions g on
the surface, the mean of weight * g(exit) matches the deterministic integral of the model's response
times g (quadrature over the triangles; the kernels' texel sums) within 4 standard errors; the pdf
integrates to 1; zero columns give zero weights, never NaN."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import trimesh

from grid_atlas import grid_plane_atlas
from disco_core.geometry.atlas import sample_atlas, surface_to_uv
from disco_core.geometry.mesh import make_mesh
from disco_core.model.bundle import Model
from disco_core.optics.dipole import Material
from disco_core.render.lightmap import texel_geometry
from disco_core.render.local import LocalOperator
from disco_core.render.mc_sampling import ExitSampler
from disco_core.simulate.material_field import MaterialField, Patch, Veins
from disco_core.simulate.truth_throughput import triangle_rule, truth_F

N_SAMPLES = 40000
Z_SIGMA = 4.0


def smooth_g(x):
    return 1.0 + 0.5 * np.sin(x[:, 0] / 4.0) * np.cos(x[:, 1] / 7.0 + 0.3) + 0.2 * np.tanh(x[:, 2] / 5.0)


def quadrature(mesh, level=4):
    """``(face (q,), bary (q, 3), weight (q,) mm^2)`` of a degree-5 rule on every face."""
    b, w = triangle_rule(level)
    F = mesh.n_faces
    return np.repeat(np.arange(F), len(b)), np.tile(b, (F, 1)), (mesh.face_areas[:, None] * w[None, :]).ravel()


def global_density(F, faces, cols, b, qf, qb):
    """The global term's radiosity per unit flux at points: sum_m beta_m sum_i b_i F[v_m, k_i] — from the
    model's F directly (the definition), not from the sampler."""
    c = np.einsum("i,ric->rc", b, np.asarray(F, np.float64)[:, cols])  # (N, 3) response column
    return np.einsum("qm,qmc->qc", qb, c[faces[qf]])


def check_unbiased(w, gx, exact, what):
    est = w * gx[:, None]
    mean, se = est.mean(axis=0), est.std(axis=0) / np.sqrt(len(est))
    assert np.all(np.abs(mean - exact) <= Z_SIGMA * se + 1e-12 * np.abs(exact)), (what, mean, exact, se)
    return se / np.maximum(np.abs(exact), 1e-300)


@pytest.fixture(scope="module")
def ball_model():
    s = trimesh.creation.icosphere(subdivisions=2, radius=12.0)  # 162 vertices
    mesh = make_mesh(np.asarray(s.vertices), np.asarray(s.faces), name="ball")
    field = MaterialField(base=Material.named("marble"),
                          veins=(Veins(Material.named("skin2"), np.array([0.0, 0.6, 0.8]), period_mm=9.0),),
                          patches=(Patch(np.array([0.0, -12.0, 0.0]), 5.0, np.array([0.3, 0.12, 0.05])),))
    N = mesh.n_vertices
    F = truth_F(mesh, field, np.arange(N))
    zero_face = 7
    F[:, mesh.faces[zero_face]] = 0.0  # three never-lit columns
    F[3, 5, 1] = np.nan  # a bad entry: treated as 0
    return Model(mesh, F.astype(np.float32), np.ones((N, N), bool), np.ones(N, bool), np.ones(N, np.float32), 1.3), zero_face


def test_global_estimator_is_unbiased(ball_model):
    model, zero_face = ball_model
    mesh = model.mesh
    sampler = ExitSampler.build(model)
    assert sampler.terms == ("global",) and sampler.cdf.dtype == np.float32
    F = np.nan_to_num(np.asarray(model.F, np.float64))
    qf, qb, qw = quadrature(mesh)
    qx = np.einsum("qm,qmk->qk", qb, mesh.vertices[mesh.faces[qf]])
    cent_z = mesh.vertices[mesh.faces].mean(axis=1)[:, 2]
    region = cent_z > 4.0  # an indicator of a set of faces: integrated exactly
    rng = np.random.default_rng(0)
    for f_e in (0, 101, 250):
        b_e = rng.dirichlet([1.0, 1.0, 1.0])
        cols = mesh.faces[f_e]
        dens = global_density(F, mesh.faces, cols, b_e, qf, qb)
        xf, xb, w, pdf = sampler.sample_exit(f_e, b_e, N_SAMPLES, rng, return_pdf=True)
        assert xf.shape == (N_SAMPLES,) and xb.shape == (N_SAMPLES, 3) and w.shape == (N_SAMPLES, 3)
        assert np.all(np.isfinite(w)) and np.all(pdf > 0) and np.allclose(xb.sum(axis=1), 1.0)
        xx = np.einsum("sm,smk->sk", xb, mesh.vertices[mesh.faces[xf]])
        rel_se = []
        for name, gx, exact in (
                ("one", np.ones(N_SAMPLES), (dens * qw[:, None]).sum(axis=0)),
                ("smooth", smooth_g(xx), (dens * (qw * smooth_g(qx))[:, None]).sum(axis=0)),
                ("region", region[xf].astype(float), (dens * (qw * region[qf])[:, None]).sum(axis=0))):
            rel_se.append(check_unbiased(w, gx, exact, (f_e, name)))
        # importance sampling: the total response is estimated to < 0.2 % with 40k samples
        assert np.max(rel_se[0]) < 2e-3
        # the pdf the estimator used is the sampler's density, and it integrates to 1
        assert np.allclose(pdf, sampler.global_pdf(f_e, b_e, xf, xb))
        p_q = sampler.global_pdf(f_e, b_e, qf, qb)
        assert (p_q * qw).sum() == pytest.approx(1.0, abs=1e-6)
        assert np.allclose(sampler.global_response(f_e, b_e, qf[:50], qb[:50]), dens[:50])
    # a face whose three columns are zero: no response, weights 0, no NaN
    xf, xb, w, pdf = sampler.sample_exit(zero_face, [0.2, 0.3, 0.5], 1000, rng, return_pdf=True)
    assert np.all(w == 0) and np.all(pdf == 0) and np.all((xf >= 0) & (xf < mesh.n_faces))
    # several entries at once: (m, n) shaped
    xf, xb, w = sampler.sample_exit(np.array([0, 101]), np.full((2, 3), 1 / 3), 64, rng)
    assert xf.shape == (2, 64) and xb.shape == (2, 64, 3) and w.shape == (2, 64, 3)
    assert sampler.nbytes == mesh.n_vertices ** 2 * 4


@pytest.fixture(scope="module")
def plane_model():
    mesh, atlas = grid_plane_atlas(20.0, 11, 0.25)  # 121 vertices, 2 mm edges, two charts, 0.25 mm texels
    N, S = mesh.n_vertices, atlas.size
    F = truth_F(mesh, MaterialField(Material.named("marble"), eta=1.3), np.arange(N)).astype(np.float32)
    p = np.array([-0.3, -3.0, 0.05, 0.05, 0.05, 0.4, 0.5, 0.6], np.float32)
    P = np.asarray(atlas.point, np.float64)
    T = (1.0 + 0.3 * np.sin(P[..., 0] / 3.0) * np.cos(P[..., 1] / 4.0))[..., None] * np.array([1.0, 0.9, 0.8])
    return Model(mesh, F, np.ones((N, N), bool), np.ones(N, bool), np.ones(N, np.float32), 1.3, atlas=atlas,
                 kernel_params=np.broadcast_to(p, (S, S, 8)).copy(), correction=np.ones((S, S, 3), np.float32),
                 kernel_flags=np.zeros((S, S), np.uint8), T_rho=T.astype(np.float32), kernel_size=7)


@pytest.mark.parametrize("split", ["window", "residual"])
def test_local_and_global_estimator_is_unbiased(plane_model, split):
    """Full model (kernels + F_far + T_rho), entry points in both charts and next to the seam."""
    model = plane_model
    if split == "residual":  # weak kernels: below the global term at their rim, so negative there
        kp = model.kernel_params.copy()
        kp[..., 2:] *= 0.1
        model = replace(model, kernel_params=kp)
    mesh, atlas = model.mesh, model.atlas
    sampler = ExitSampler.build(model, split=split)
    assert sampler.terms == ("local", "global")
    op = LocalOperator.build(model, split=split)  # the renderer's operator: the definition of the local term
    if split == "residual":
        assert op.stats["negative_fraction"] > 0  # the weight must carry the sign
    Pt, _, area = texel_geometry(atlas)
    dF = [m.toarray() for m in op.near_F]
    F_far = np.maximum(np.asarray(model.F, np.float64) - np.stack(dF, axis=-1), 0.0)
    if op.far_scale is not None:  # the column balance of the far part
        F_far *= op.far_scale[None]
    qf, qb, qw = quadrature(mesh, level=6)
    qx = np.einsum("qm,qmk->qk", qb, mesh.vertices[mesh.faces[qf]])
    T_q = sample_atlas(atlas, model.T_rho, surface_to_uv(atlas, qf, qb)).astype(np.float64)
    rng = np.random.default_rng(1)
    ids = np.asarray(op.texels)
    for x, y in ((-4.3, 2.2), (0.1, -1.7), (6.0, 5.5)):  # chart A, at the seam, chart B
        t = int(np.argmin(np.linalg.norm(Pt[:, :2] - [x, y], axis=1)))  # entry: a chart texel's point
        f_e, b_e = int(atlas.face.ravel()[ids[t]]), atlas.bary.reshape(-1, 3)[ids[t]].astype(np.float64)
        b_e = b_e / b_e.sum()
        K = np.stack([np.asarray(op.mats[c][:, t].todense()).ravel() for c in range(3)], axis=1)  # (n_chart, 3)
        dens = global_density(F_far, mesh.faces, mesh.faces[f_e], b_e, qf, qb) * T_q
        xf, xb, w, pdf = sampler.sample_exit(f_e, b_e, N_SAMPLES, rng, return_pdf=True)
        assert np.all(np.isfinite(w)) and np.all(pdf > 0)
        xx = np.einsum("sm,smk->sk", xb, mesh.vertices[mesh.faces[xf]])
        for name, g_t, g_q, g_x in (("one", np.ones(len(Pt)), np.ones(len(qx)), np.ones(len(xx))),
                                    ("smooth", smooth_g(Pt), smooth_g(qx), smooth_g(xx))):
            exact = (K * (area * g_t)[:, None]).sum(axis=0) + (dens * (qw * g_q)[:, None]).sum(axis=0)
            check_unbiased(w, g_x, exact, (split, x, y, name))
