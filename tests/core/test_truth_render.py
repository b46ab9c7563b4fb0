"""The ground-truth renderer (simulate.truth_render) and the true F (simulate.truth_throughput) against
closed forms and the material field's own R_d."""
from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from disco_core.geometry.frames import Camera, intrinsics, look_at
from disco_core.geometry.mesh import make_mesh
from disco_core.optics.dipole import Material, dipole_total_reflectance
from disco_core.optics.fresnel import fresnel_transmittance
from disco_core.simulate.material_field import Crack, MaterialField, Patch, Veins
from disco_core.simulate.scene import LightSpec
from disco_core.simulate.truth_render import crack_factor, dipole_kernel, subdivision_bary, surface_samples, truth_image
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
