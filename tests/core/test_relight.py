"""Relighting with F against ground truth: a model whose F is the true hat-averaged throughput must
reproduce the truth renderer (validates the Galerkin convention and the renderer together)."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from disco_core.errors import InputError
from disco_core.geometry.frames import Camera, intrinsics, look_at
from disco_core.geometry.mesh import make_mesh
from disco_core.model.bundle import Model, load_bundle, write_bundle
from disco_core.optics.dipole import Material, dipole_total_reflectance
from disco_core.optics.fresnel import fresnel_transmittance
from disco_core.render.image import (camera_from_spec, load_camera, render_model_image, tonemap, write_exr_image,
                                     write_preview)
from disco_core.render.relight import apply_F, radiance_towards, relight_vertices
from disco_core.capture.exr import read_rgb
from disco_core.simulate.material_field import MaterialField, Veins
from disco_core.specs import CameraSpec, LightSpec
from disco_core.simulate.truth_render import truth_image
from disco_core.simulate.truth_throughput import truth_F

MARBLE = Material.named("marble")


def make_model(mesh, field, eta=1.3) -> Model:
    N = mesh.n_vertices
    F = truth_F(mesh, field, np.arange(N)).astype(np.float32)
    return Model(mesh, F, np.ones((N, N), bool), np.ones(N, bool), np.ones(N, np.float32), eta)


@pytest.fixture(scope="module")
def sphere_model():
    tm = trimesh.creation.icosphere(3, radius=12.0)  # 642 vertices, edges ~1.8 mm
    mesh = make_mesh(tm.vertices, tm.faces, "ico")
    field = MaterialField(MARBLE, veins=(Veins(Material.named("skin2"), np.array([0.6, 0.8, 0.0]),
                                               period_mm=14.0, width_mm=4.0, strength=0.8),))
    return make_model(mesh, field), field


@pytest.fixture(scope="module")
def slab_model():
    n, size = 15, 70.0
    g = np.linspace(-size / 2, size / 2, n)
    xx, yy = np.meshgrid(g, g)
    v = np.column_stack([xx.ravel(), yy.ravel(), np.zeros(n * n)])
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    mesh = make_mesh(v, np.r_[np.column_stack([a, b, d]), np.column_stack([a, d, c])], "slab")
    return make_model(mesh, MaterialField(MARBLE)), int(i[n // 2, n // 2])


def test_relit_model_with_true_F_matches_the_truth_renderer(sphere_model):
    model, field = sphere_model
    R, t = look_at([60.0, -40.0, 30.0], [0, 0, 0])
    cam = Camera(intrinsics(48, 48, 30.0), R, t, 48, 48)
    d = np.array([-0.5, 0.3, -0.8])
    lights = [LightSpec("sun", "directional", np.array([1.0, 0.8, 0.6]), direction=d / np.linalg.norm(d)),
              LightSpec("pt", "point", np.full(3, 3000.0), position=np.array([50.0, -30.0, 40.0]))]
    B = relight_vertices(model, lights)
    img, mask = render_model_image(model, B, cam)
    timg, tmask = truth_image(model.mesh, field, lights, cam, n_samples=12000)
    assert B.dtype == np.float32 and img.shape == (2, 48, 48, 3) and mask.sum() > 600
    m = mask & tmask
    assert m.sum() >= 0.98 * mask.sum()
    for i in range(len(lights)):
        diff = img[i][m] - timg[i][m]
        rel = np.sqrt(np.mean(diff**2)) / np.sqrt(np.mean(timg[i][m] ** 2))
        ratio = img[i][m].mean() / timg[i][m].mean()
        # measured: rel 2.0 % / 1.8 %, mean ratio 0.992 / 0.991 (Gouraud and vertex normals vs flat truth)
        assert rel < 0.05 and abs(ratio - 1) < 0.03, (lights[i].name, rel, ratio)
    # the same scene as a smooth object (interpolated normals, as the model is shaded)
    simg, _ = truth_image(model.mesh, field, lights, cam, n_samples=12000, smooth_normals=True)
    for i in range(len(lights)):
        rel = np.sqrt(np.mean((img[i][m] - simg[i][m]) ** 2)) / np.sqrt(np.mean(simg[i][m] ** 2))
        assert rel < 0.04, (lights[i].name, rel)  # measured: 1.4 % / 1.6 %
    single, mask1 = render_model_image(model, B[0], cam)
    np.testing.assert_array_equal(single, img[0])
    assert np.all(img[:, ~mask] == 0)


def test_slab_radiosity_is_the_total_reflectance(slab_model):
    """Head-on uniform light on a homogeneous slab: B = E Ft R_total at the centre (partition of unity
    of the hat functions), L = Ft_o B / pi; without Fresnel B = E R_total."""
    model, centre = slab_model
    E0 = np.array([1.0, 2.0, 3.0])
    light = LightSpec("sun", "directional", E0, direction=np.array([0, 0, -1.0]))
    ft = fresnel_transmittance(1.0, 1.3)
    Rt = dipole_total_reflectance(MARBLE.sigma_s_prime, MARBLE.sigma_a, 1.3)
    B = relight_vertices(model, light)[0]
    np.testing.assert_allclose(B[centre], E0 * ft * Rt, rtol=5e-3)
    B1 = relight_vertices(model, light, fresnel=False)[0]
    np.testing.assert_allclose(B1[centre], E0 * Rt, rtol=5e-3)
    L = radiance_towards(model, B, [0.0, 0.0, 200.0])
    np.testing.assert_allclose(L[centre], ft * B[centre] / np.pi, rtol=1e-3)
    assert np.all(radiance_towards(model, B, [0.0, 0.0, -200.0]) == 0)  # seen from below: faces away


def test_memory_mapped_half_precision_bundle_relights_the_same(slab_model, tmp_path):
    model, centre = slab_model
    light = LightSpec("sun", "directional", np.ones(3), direction=np.array([0.2, 0.0, -1.0]) / np.hypot(0.2, 1))
    ref = relight_vertices(model, light)
    write_bundle(tmp_path / "slab.disco", model, f_dtype="float16")
    m16 = load_bundle(tmp_path / "slab.disco")
    assert isinstance(m16.F, np.memmap) and m16.F.dtype == np.float16
    B16 = relight_vertices(m16, light)
    np.testing.assert_allclose(B16, ref, rtol=2e-3, atol=1e-6 * ref.max())
    phi = np.random.default_rng(0).random((2, model.mesh.n_vertices, 3))
    with pytest.raises(InputError):
        apply_F(model.F, phi[:, :5])


def test_camera_files_exr_and_png(tmp_path):
    p = tmp_path / "cam.toml"
    p.write_text("[camera]\nposition = [0, -100, 0]\ntarget = [0, 0, 0]\nwidth = 32\nheight = 24\nfov_x_deg = 40\n")
    cam = load_camera(p)
    assert (cam.width, cam.height) == (32, 24)
    np.testing.assert_allclose(cam.center, [0, -100, 0], atol=1e-9)
    uv, depth = cam.project(np.array([[0.0, 0.0, 0.0]]))
    np.testing.assert_allclose(uv[0], [15.5, 11.5], atol=1e-9)
    assert depth[0] == pytest.approx(100.0)
    same = camera_from_spec(CameraSpec(np.array([0, -100.0, 0]), np.zeros(3), 32, 24, 40.0))
    np.testing.assert_allclose(same.K, cam.K)
    bad = tmp_path / "bad_cam.toml"
    bad.write_text("[camera]\nposition = [0, -100, 0]\nwidth = 32\n")
    with pytest.raises(InputError, match="bad_cam.toml"):
        load_camera(bad)
    img = np.zeros((24, 32, 3), np.float32)
    img[5:10, 5:10] = [0.5, 0.25, 2.0]
    write_exr_image(tmp_path / "x.exr", img)
    np.testing.assert_array_equal(read_rgb(tmp_path / "x.exr"), img)
    mask = img.max(-1) > 0
    ex = write_preview(tmp_path / "x.png", img, mask)
    assert ex == pytest.approx(0.5) and (tmp_path / "x.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rgb8, _ = tonemap(img, mask, exposure=0.5)
    assert rgb8.dtype == np.uint8 and tuple(rgb8[6, 6]) == (137, 99, 255) and tuple(rgb8[0, 0]) == (0, 0, 0)
