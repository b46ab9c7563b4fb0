"""The ground-truth renderer (simulate.truth_render, truth_near) and the true F (simulate.truth_throughput)
against closed forms, direct integrals of the dipole and the material field's own R_d."""
from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from disco_core.geometry.frames import Camera, intrinsics, look_at
from disco_core.geometry.mesh import make_mesh
from disco_core.optics.dipole import Material, dipole_rd, dipole_total_reflectance
from disco_core.optics.fresnel import fresnel_transmittance
from disco_core.simulate.material_field import Crack, MaterialField, Patch, Veins
from disco_core.specs.lights import LightSpec
from disco_core.simulate.truth_near import near_grid, near_term
from disco_core.simulate.truth_render import (crack_factor, dipole_kernel, subdivision_bary, surface_samples, truth_image,
                                              truth_radiance_at)
from disco_core.simulate.truth_throughput import triangle_rule, truth_F

from conftest import grid_plane

MARBLE = Material.named("marble")


def icosphere(sub=3, radius=12.0):
    tm = trimesh.creation.icosphere(sub, radius=radius)
    return make_mesh(tm.vertices, tm.faces, "ico")


def rich_field():
    """Veins, a painted patch and a crack: every kind of heterogeneity of the demo scene."""
    return MaterialField(
        MARBLE,
        veins=(Veins(Material.named("skin2"), np.array([0.6, 0.8, 0.0]), period_mm=14.0, width_mm=4.0, strength=0.8),),
        patches=(Patch(np.array([0.0, -12.0, 0.0]), 5.0, np.array([0.3, 0.12, 0.05]), 1.5),),
        cracks=(Crack(np.array([0.0, 0.0, 6.0]), np.array([0.0, 0.3, 1.0]) / np.hypot(0.3, 1.0), 8.0, 0.03),))


def down_camera(size=33, height=100.0, fov=10.0):
    R, t = look_at([0, 0, height], [0, 0, 0], up=(0, 1, 0))
    return Camera(intrinsics(size, size, fov), R, t, size, size)


def test_subdivision_quadrature_is_exact_for_linear_functions():
    for m in (1, 2, 3, 5):
        b = subdivision_bary(m)
        assert b.shape == (m * m, 3) and np.all(b > 0)
        np.testing.assert_allclose(b.mean(axis=0), [1 / 3] * 3, atol=1e-14)  # centroid rule: exact for linear
    for m in (1, 2):  # Dunavant's rule: exact for polynomials of degree 5 (integral of b1^p b2^q = 2 p! q! / (p+q+2)!)
        b, w = triangle_rule(m)
        assert b.shape == (7 * m * m, 3) and np.all(b > 0) and w.sum() == pytest.approx(1.0, abs=1e-14)
        for p, q in ((0, 0), (1, 0), (2, 3), (4, 1), (0, 5)):
            exact = 2.0 * math.factorial(p) * math.factorial(q) / math.factorial(p + q + 2)
            assert np.sum(w * b[:, 1] ** p * b[:, 2] ** q) == pytest.approx(exact, rel=1e-12)
    mesh = icosphere()
    s = surface_samples(mesh, 5000)
    assert 0.6 * 5000 < len(s.points) < 1.6 * 5000
    np.testing.assert_allclose(s.weights.sum(), mesh.face_areas.sum(), rtol=1e-12)


def test_kernel_and_crack_match_the_material_field():
    mesh = icosphere(2)
    field = rich_field()
    x = mesh.vertices
    ref = field.rd_cross(x[:40], x)  # (40, N, 3): light in at x[:40], out at x
    K = dipole_kernel(field, x, field.params(x), x[:40], field.params(x[:40]))  # (3, N, 40)
    np.testing.assert_allclose(K.transpose(2, 1, 0), ref, rtol=1e-4)
    cf = crack_factor(field, x, x[:40])
    np.testing.assert_array_equal(cf, field.crack_factor(x[:40], x).T.astype(np.float32))
    assert (cf < 1).any()


def test_flat_slab_under_uniform_light_gives_the_total_reflectance():
    """A 80 mm marble slab lit head-on: away from the edges L = Ft^2 / pi * E * R_total (analytic)."""
    plane = grid_plane()
    light = LightSpec("sun", "directional", np.array([1.0, 2.0, 0.5]), direction=np.array([0, 0, -1.0]))
    img, mask = truth_image(plane, MaterialField(MARBLE), [light], down_camera(), n_samples=4000)
    assert mask.all()
    ft = fresnel_transmittance(1.0, 1.3)
    expected = ft * ft / np.pi * light.color * dipole_total_reflectance(MARBLE.sigma_s_prime, MARBLE.sigma_a, 1.3)
    np.testing.assert_allclose(img[0].reshape(-1, 3), np.broadcast_to(expected, (mask.size, 3)), rtol=6e-3)
    # no Fresnel effect: both factors are 1
    img1, _ = truth_image(plane, MaterialField(MARBLE), [light], down_camera(9), fresnel=False, n_samples=4000)
    np.testing.assert_allclose(img1[0, 4, 4], expected / ft**2, rtol=6e-3)


def test_truth_image_converges_with_sample_density():
    mesh = icosphere()
    field = rich_field()
    R, t = look_at([45.0, -35.0, 25.0], [0, 0, 0])
    cam = Camera(intrinsics(40, 40, 32.0), R, t, 40, 40)
    lights = [LightSpec("spot", "spot", np.full(3, 3000.0), position=np.array([40.0, -40.0, 30.0]),
                        target=np.zeros(3), cone_deg=12.0, blend=0.4),
              LightSpec("back", "point", np.full(3, 3000.0), position=np.array([-20.0, 40.0, 10.0]))]
    lo, mask = truth_image(mesh, field, lights, cam, n_samples=3000)
    hi, mask2 = truth_image(mesh, field, lights, cam, n_samples=12000)
    assert (mask == mask2).all() and mask.sum() > 300
    for i in range(len(lights)):
        d = lo[i][mask] - hi[i][mask]
        rel = np.sqrt(np.mean(d**2)) / np.sqrt(np.mean(hi[i][mask] ** 2))
        assert rel < 0.06, (lights[i].name, rel)  # measured: spot 0.9 %, back light 3.2 %
    assert np.all(np.isfinite(hi)) and hi.min() >= 0 and hi[:, ~mask].max() == 0


@pytest.mark.parametrize("kind", ["homogeneous", "veins", "cracks"])
def test_truth_F_matches_a_dense_quadrature_of_the_field(kind):
    """F[r, k] = hat-weighted average of R_d over k's fan, computed independently with rd_cross."""
    mesh = icosphere(2)
    field = rich_field()
    cracks = kind == "cracks"
    if kind == "veins":
        field = MaterialField(field.base, field.veins, field.patches, (), field.eta)
    elif kind == "homogeneous":
        field = MaterialField(field.base, eta=field.eta)
    cols = np.array([0, 7, 100])
    F = truth_F(mesh, field, cols)
    assert F.shape == (mesh.n_vertices, 3, 3)
    m = 24
    b = subdivision_bary(m)
    ref = np.zeros_like(F)
    for i, k in enumerate(cols):  # loop over three test columns only
        fan, corner = np.nonzero(mesh.faces == k)
        tri = mesh.vertices[mesh.faces[fan]]
        pts = np.einsum("qj,fjk->fqk", b, tri).reshape(-1, 3)
        w = (mesh.face_areas[fan][:, None] / (m * m) * b[:, corner].T).ravel()  # hat x sub-area
        ref[:, i] = np.einsum("q,qrc->rc", w, field.rd_cross(pts, mesh.vertices)) / mesh.vertex_areas[k]
    rel = np.abs(F / ref - 1)
    # measured: median 1.2e-4, max 0.28 % without the crack; with it median 2.4e-4, 0.2 % of the
    # entries above 5 %, max 5.6 % (the 16-point centroid rule this replaced: 1.1e-3 / 1.1 %, and
    # 1.8 % of the entries above 5 %, max 20 %); the reference is itself a 576-point centroid rule
    assert np.median(rel) < 5e-4
    if not cracks:
        assert rel.max() < 0.006
    else:  # the crack makes R_d discontinuous inside some fans: those entries converge slowly
        assert np.mean(rel > 0.05) < 0.01 and rel.max() < 0.15
    # the diagonal is each column's peak
    assert np.all(F[cols, np.arange(3)] >= F.max(axis=0) * 0.999)


# ------------------------------------------------------------------------------ a sharp shadow edge

EDGE_H = 200.0  # projector height above the slab (mm)


def half_plane_radiance(s, normal, tangent, I, edge=0.0, along=0.0, eta=1.3, half=40.0, n_pan=120, n_q=8, n_phi=64):
    """Exact radiance (to ~1e-6) at ``x_o = (edge + s) normal + along tangent``, at distance ``s`` (signed,
    > 0 lit) from the edge ``x . normal = edge`` of a lit half-plane on a flat homogeneous marble square
    ``|x|, |y| < half`` lit by a point source at height EDGE_H above the origin:
    ``Ft(1)/pi ∫_lit R_d(|x - x_o|) I cos/d^2 Ft(cos) dA`` in polar coordinates around x_o —
    for each ring the lit arc ``cos(phi) > -s/r`` exactly (Gauss-Legendre in phi), rings by composite
    Gauss-Legendre in ``t`` with ``r = |s| + (R - |s|) t^2`` (the arc's square-root kink at ``r = |s|``
    becomes smooth) and likewise on ``[0, |s|]``."""
    g, gw = np.polynomial.legendre.leggauss(n_q)
    gp, gpw = np.polynomial.legendre.leggauss(n_phi)
    a, R = abs(s), 1.5 * half
    e = np.linspace(0.0, 1.0, n_pan + 1)
    t = (0.5 * np.diff(e)[:, None] * (g + 1) + e[:-1, None]).ravel()
    wt = (0.5 * np.diff(e)[:, None] * gw).ravel()
    r = np.concatenate([a * t**2, a + (R - a) * t**2])
    w = np.concatenate([wt * 2 * a * t, wt * 2 * (R - a) * t])
    ph0 = np.where(r <= a, np.pi if s > 0 else 0.0, np.arccos(np.clip(-s / np.maximum(r, 1e-300), -1, 1)))
    ph, wp = ph0[:, None] * gp[None], ph0[:, None] * gpw[None]
    xo = (edge + s) * normal + along * tangent
    x = xo + r[:, None, None] * (np.cos(ph)[..., None] * normal + np.sin(ph)[..., None] * tangent)
    inside = (np.abs(x[..., 0]) < half) & (np.abs(x[..., 1]) < half)
    d = np.sqrt(EDGE_H**2 + (x**2).sum(-1))
    e_in = ((EDGE_H / d**3) * fresnel_transmittance(EDGE_H / d, eta) * inside * wp).sum(axis=1)  # per ring
    rd = dipole_rd(r[:, None], MARBLE.sigma_s_prime, MARBLE.sigma_a, eta)
    return fresnel_transmittance(1.0, eta) / np.pi * I * ((w * e_in * r)[:, None] * rd).sum(axis=0)


@pytest.mark.parametrize("angle, offset, along", [(25.0, 0.0, 0.0), (45.0, 0.004, -5.1), (-63.0, 0.02, 1.7)])
def test_sharp_shadow_edge_matches_the_half_plane_integral(angle, offset, along):
    """A projector's exact edge (at an angle to the mesh's grid) on a flat marble slab: the rendered
    profile across the edge against a direct 2D integral of the dipole over the lit half-plane. The
    default truth (near-field quadrature, edge-split samples) is within 1.5 % of the lit plateau; the
    old flat near part (the disk lit like x_o) is off by 13-18 % right at the edge — the test sees
    the effect it guards."""
    plane = grid_plane(80.0, 41)  # 3200 triangles
    a = np.radians(angle)
    nrm, tan_ = np.array([np.cos(a), np.sin(a), 0.0]), np.array([-np.sin(a), np.cos(a), 0.0])
    I = np.array([4000.0, 4000.0, 4000.0])
    light = LightSpec("edge", "projector", I, position=np.array([0.0, 0.0, EDGE_H]), target=np.zeros(3),
                      up=np.array([0.0, 1.0, 0.0]), fov_deg=30.0, pattern="edge",
                      pattern_params={"angle_deg": angle, "offset": offset, "aspect": 1.0})
    edge = offset * EDGE_H * np.tan(np.radians(15.0))  # the edge's distance from the origin on the slab
    s = np.linspace(-3.0, 3.0, 25)
    ref = np.array([half_plane_radiance(x, nrm, tan_, I, edge, along) for x in s])  # (25, 3)
    pts = (edge + s)[:, None] * nrm[None] + along * tan_
    up = np.tile([0.0, 0.0, 1.0], (len(s), 1))
    field = MaterialField(MARBLE)
    plateau = ref.max(axis=0)
    quad = truth_radiance_at(plane, field, [light], pts, up, up, n_samples=20000)[0]
    flat = truth_radiance_at(plane, field, [light], pts, up, up, n_samples=20000, near_field="flat", edge_refine=1)[0]
    err_q = np.abs(quad - ref) / plateau
    err_f = np.abs(flat - ref) / plateau
    # measured (these three edges): default max 0.55 / 0.97 / 0.53 % of the plateau, RMS 0.35 % on
    # average; flat near part, unsplit samples: max 17 / 14 / 18 %, RMS 3.3 %
    assert err_q.max() < 0.015, err_q.max()
    assert np.sqrt(np.mean(err_q**2)) < 0.007
    bright = ref > 0.25 * plateau
    assert np.all(np.abs(quad[bright] / ref[bright] - 1) < 0.03)
    assert err_f.max() > 0.1 and err_f.max() > 5 * err_q.max()
    near_edge = np.abs(s) < 1.0
    assert err_f[near_edge].max() > 2 * err_f[~near_edge].max()  # the flat rule fails at the edge


def test_half_plane_reference_far_from_the_edge():
    """The reference integral itself: far on the lit side it is the uniform slab's closed form."""
    nrm, tan_ = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    I = np.array([4000.0, 4000.0, 4000.0])
    far = half_plane_radiance(25.0, nrm, tan_, I, half=200.0)
    d = np.hypot(EDGE_H, 25.0)
    uniform = (fresnel_transmittance(1.0, 1.3) / np.pi * I * EDGE_H / d**3 * fresnel_transmittance(EDGE_H / d, 1.3)
               * dipole_total_reflectance(MARBLE.sigma_s_prime, MARBLE.sigma_a, 1.3))
    np.testing.assert_allclose(far, uniform, rtol=0.01)  # E varies by ~1 % over the kernel's reach


def test_near_grid_weights_sum_to_the_closed_form():
    field = rich_field()
    rng = np.random.default_rng(2)
    x = rng.normal(0, 8, (50, 3))
    n = rng.normal(0, 1, (50, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    po = field.params(x)
    pts, w = near_grid(field, x, n, po, 1.2, (8, 16))
    assert pts.shape == (50, 128, 3) and w.shape == (50, 128, 3) and np.all(w >= 0)
    np.testing.assert_allclose(w.sum(axis=1), near_term(field, x, po, 1.2), rtol=1e-12)
    off = pts - x[:, None]
    np.testing.assert_allclose(np.einsum("pgk,pk->pg", off, n), 0, atol=1e-12)  # on the tangent plane
    assert np.linalg.norm(off, axis=2).max() < 1.2
    # a linear irradiance across the disk integrates to its value at the centre (odd terms cancel)
    lin = 1.0 + off @ np.array([0.3, -0.2, 0.1])
    np.testing.assert_allclose(np.einsum("pgc,pg->pc", w, lin), w.sum(axis=1), rtol=1e-10)
