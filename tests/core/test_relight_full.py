"""Full relighting (paper §3.1, §8 after Lensch et al. 2003): light map, local kernels and the global
term combined, against the ground-truth renderer on a flat marble slab under a slide projector's sharp
edge; the backbone fallback; hard cases (lights off, a light inside the object, unseen texels)."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from grid_atlas import exact_kernel, grid_plane_atlas, locate
from disco_core.errors import InputError
from disco_core.geometry.atlas import build_atlas
from disco_core.geometry.frames import Camera, intrinsics, look_at
from disco_core.geometry.mesh import make_mesh
from disco_core.model.bundle import Model
from disco_core.model.kernels import FLAG_UNSEEN
from disco_core.optics.dipole import Material
from disco_core.optics.fresnel import fresnel_transmittance
from disco_core.render.image import radiosity_at, render_model_image
from disco_core.render.local import LocalOperator
from disco_core.render.relight import Relit, parse_terms, relight_full, relight_vertices
from disco_core.simulate.material_field import MaterialField
from disco_core.specs.lights import LightSpec
from disco_core.simulate.truth_render import truth_image, truth_radiance_at
from disco_core.simulate.truth_throughput import truth_F

MARBLE = Material.named("marble")
H_MM = 0.25


def edge_projector(angle_deg=0.0, offset=0.0):
    return LightSpec("edge", "projector", np.full(3, 2.0e4), position=np.array([0.0, 0.0, 100.0]),
                     target=np.zeros(3), up=np.array([0.0, 1.0, 0.0]), fov_deg=40.0, pattern="edge",
                     pattern_params={"angle_deg": angle_deg, "offset": offset})


@pytest.fixture(scope="module")
def slab():
    """The 40 mm marble plane (2 mm edges) with its true F, a 0.25 mm two-chart atlas and the exact
    (box-averaged dipole) 7x7 kernels."""
    mesh, atlas = grid_plane_atlas(40.0, 21, H_MM)
    field = MaterialField(MARBLE, eta=1.3)
    N, S = mesh.n_vertices, atlas.size
    F = truth_F(mesh, field, np.arange(N)).astype(np.float32)
    p = np.array([-0.3, -3.0, 0.05, 0.05, 0.05, 0.4, 0.5, 0.6], np.float32)
    model = Model(mesh, F, np.ones((N, N), bool), np.ones(N, bool), np.ones(N, np.float32), 1.3, atlas=atlas,
                  kernel_params=np.broadcast_to(p, (S, S, 8)).copy(), correction=np.ones((S, S, 3), np.float32),
                  T_rho=np.ones((S, S, 3), np.float32), kernel_flags=np.zeros((S, S), np.uint8), kernel_size=7)
    op = LocalOperator.build(model, falloff_fn=exact_kernel(H_MM, MARBLE))
    return model, field, op


def rel_rmse(a, b) -> float:
    return float(np.sqrt(np.mean((a - b) ** 2)) / np.sqrt(np.mean(b**2)))


def test_sharp_edge_is_closer_to_the_truth_with_the_local_term(slab):
    model, field, op = slab
    xs = np.linspace(-6.0, 6.0, 121)
    ys = np.full_like(xs, 3.37)
    P = np.column_stack([xs, ys, np.zeros_like(xs)])
    n = np.tile([0.0, 0.0, 1.0], (len(xs), 1))
    lights = [edge_projector(), edge_projector(30.0, 0.05)]
    truth = truth_radiance_at(model.mesh, field, lights, P, n, n, eta=1.3)
    f, b = locate(xs, ys, 40.0, 21)
    ft = fresnel_transmittance(np.ones(1), 1.3)[0] / np.pi
    full = relight_full(model, lights, operator=op)
    glob = relight_full(model, lights, terms=("global",))
    local = relight_full(model, lights, terms="local", operator=op)
    assert full.terms == ("local", "global") and glob.terms == ("global",) and local.terms == ("local",)
    assert glob.local_texels is None and not local.global_vertex.any()
    for i in range(len(lights)):
        e_full = rel_rmse(radiosity_at(model, full, f, b)[i] * ft, truth[i])
        e_glob = rel_rmse(radiosity_at(model, glob, f, b)[i] * ft, truth[i])
        # measured: 0.037 / 0.054 with the local term against 0.102 / 0.134 for the global term alone
        assert e_full < 0.065 and e_full < 0.6 * e_glob, (i, e_full, e_glob)
        # the two terms add up: full = local (exact kernels, windowed) + global (F - dF)
        parts = radiosity_at(model, local, f, b)[i] + radiosity_at(
            model, Relit(full.global_vertex, None, None, ("global",), model.atlas), f, b)[i]
        np.testing.assert_allclose(radiosity_at(model, full, f, b)[i], parts, rtol=1e-5, atol=1e-9)


def test_image_of_the_full_model_against_the_truth_image(slab):
    model, field, op = slab
    R, t = look_at([0.0, -30.0, 90.0], [0.0, 0.0, 0.0], up=[0.0, 1.0, 0.0])
    cam = Camera(intrinsics(40, 32, 14.0), R, t, 40, 32)
    lights = [edge_projector(20.0, 0.02)]
    timg, tmask = truth_image(model.mesh, field, lights, cam, eta=1.3, smooth_normals=True)
    full = relight_full(model, lights, operator=op)
    img, mask = render_model_image(model, full, cam)
    gimg, _ = render_model_image(model, relight_full(model, lights, terms=("global",)), cam)
    m = mask & tmask
    assert img.shape == (1, 32, 40, 3) and m.sum() > 0.95 * mask.size
    e_full, e_glob = rel_rmse(img[0][m], timg[0][m]), rel_rmse(gimg[0][m], timg[0][m])
    assert e_full < 0.05 and e_full < 0.6 * e_glob, (e_full, e_glob)  # measured: 0.034 vs 0.083
    # T_rho modulates the global term only: halving it on chart B halves the global part there
    half = model.T_rho.copy()
    half[model.atlas.chart == 1] = 0.5
    gl = Relit(full.global_vertex, None, None, ("global",), model.atlas)
    g_half = Relit(full.global_vertex, None, half, ("global",), model.atlas)
    f, b = locate(np.array([-3.0, 3.0]), np.array([1.0, 1.0]), 40.0, 21)
    np.testing.assert_allclose(radiosity_at(model, g_half, f, b)[0] / radiosity_at(model, gl, f, b)[0],
                               [[1.0] * 3, [0.5] * 3], rtol=1e-5)


def test_a_model_without_atlas_renders_as_before(slab):
    model, _, _ = slab
    v1 = Model(model.mesh, model.F, model.observed, model.lit, model.confidence, 1.3)
    lights = [edge_projector(), LightSpec("sun", "directional", np.ones(3), direction=np.array([0.0, 0.3, -1.0]))]
    r = relight_full(v1, lights)
    assert r.terms == ("global",) and r.atlas is None and r.local_texels is None
    np.testing.assert_array_equal(r.global_vertex, relight_vertices(v1, lights))
    R, t = look_at([0.0, -30.0, 90.0], [0.0, 0.0, 0.0], up=[0.0, 1.0, 0.0])
    cam = Camera(intrinsics(24, 20, 20.0), R, t, 24, 20)
    np.testing.assert_array_equal(render_model_image(v1, r, cam)[0], render_model_image(v1, r.global_vertex, cam)[0])
    with pytest.raises(InputError, match="no local term"):
        relight_full(v1, lights, terms=("local",))
    for bad in ("", "local,specular", ()):
        with pytest.raises(InputError):
            parse_terms(bad)
    assert parse_terms("global, local") == ("local", "global")


def test_hard_cases(slab):
    model, _, op = slab
    off = [LightSpec("off", "point", np.zeros(3), position=np.array([0.0, 0.0, 50.0])),
           LightSpec("dark", "directional", np.zeros(3), direction=np.array([0.0, 0.0, -1.0]))]
    r = relight_full(model, off, operator=op)
    assert r.global_vertex.shape == (2, model.mesh.n_vertices, 3)
    assert not r.global_vertex.any() and not r.local_texels.any()
    s = r.summed()
    assert s.n_lights == 1 and not s.global_vertex.any()
    # never-seen texels (no kernel, flagged) and a NaN detail texture: finite, zero kernel there
    S = model.atlas.size
    params, flags = model.kernel_params.copy(), np.zeros((S, S), np.uint8)
    params[30:60, 30:60] = np.nan
    flags[30:60, 30:60] = FLAG_UNSEEN
    T = model.T_rho.copy()
    T[30:40, 100:120] = np.nan
    m = Model(model.mesh, model.F, model.observed, model.lit, model.confidence, 1.3, atlas=model.atlas,
              kernel_params=params, kernel_flags=flags, correction=model.correction, T_rho=T, kernel_size=7)
    r = relight_full(m, [edge_projector()])
    assert np.all(np.isfinite(r.local_texels)) and np.all(np.isfinite(r.T_rho)) and r.local_texels.any()
    assert not r.local_texels[0, 40:50, 40:50].any()  # sources there have no kernel; nothing reaches inside


def test_a_light_inside_the_object_is_refused():
    tm = trimesh.creation.icosphere(2, radius=12.0)
    mesh = make_mesh(tm.vertices, tm.faces, "ball")
    N = mesh.n_vertices
    atlas = build_atlas(mesh, 64)
    S = atlas.size
    p = np.array([-0.3, -3.0, 0.05, 0.05, 0.05, 0.4, 0.5, 0.6], np.float32)
    model = Model(mesh, np.zeros((N, N, 3), np.float32), np.ones((N, N), bool), np.ones(N, bool),
                  np.ones(N, np.float32), 1.3, atlas=atlas, kernel_params=np.broadcast_to(p, (S, S, 8)).copy(),
                  kernel_size=5)
    inside = LightSpec("inside", "point", np.full(3, 100.0), position=np.array([1.0, 2.0, 0.5]))
    with pytest.raises(InputError, match="inside the object"):
        relight_full(model, [inside])
    r = relight_full(model, [LightSpec("pt", "point", np.full(3, 100.0), position=np.array([0.0, 0.0, 40.0]))])
    assert r.local_texels.shape == (1, S, S, 3) and np.all(np.isfinite(r.local_texels)) and r.local_texels.any()


def test_disco_render_terms_on_a_v2_bundle(slab, tmp_path, capsys):
    import json

    from disco_core.capture.exr import read_rgb
    from disco_core.cli import main
    from disco_core.model.bundle import write_bundle

    model, _, _ = slab
    bundle = write_bundle(tmp_path / "slab.disco", model)
    (tmp_path / "edge.toml").write_text(
        'name = "edge"\ntype = "projector"\nposition = [0.0, 0.0, 100.0]\ntarget = [0.0, 0.0, 0.0]\n'
        'up = [0.0, 1.0, 0.0]\nfov_deg = 40.0\nintensity = [20000.0, 20000.0, 20000.0]\npattern = "edge"\n'
        'angle_deg = 0.0\noffset = 0.0\n')
    (tmp_path / "view.toml").write_text('[camera]\nposition = [0.0, -30.0, 90.0]\ntarget = [0.0, 0.0, 0.0]\n'
                                        'width = 24\nheight = 20\nfov_x_deg = 16.0\n')
    imgs = {}
    for terms in ("local,global", "global", "local"):
        out = tmp_path / f"{terms.replace(',', '_')}.exr"
        argv = ["render", str(bundle), "--light", str(tmp_path / "edge.toml"), "--camera", str(tmp_path / "view.toml"),
                "--out", str(out), "--terms", terms]
        assert main(argv) == 0
        stats = json.loads(capsys.readouterr().out)
        assert stats["terms"] == terms and out.with_suffix(".png").is_file()
        imgs[terms] = read_rgb(out)
        assert np.all(np.isfinite(imgs[terms])) and imgs[terms].max() > 0
    # the local term adds to a global term that gave up the kernels' near part (F - dF): the full image
    # is brighter than the local one and differs from the global-only one by the local share only
    full, glob, loc = (imgs[k].astype(np.float64) for k in ("local,global", "global", "local"))
    assert np.all(full >= loc - 1e-6)
    assert abs(full.sum() / glob.sum() - 1.0) < 0.05  # same energy, redistributed (measured: ~1 %)
    assert main(["render", str(bundle), "--light", str(tmp_path / "edge.toml"), "--camera",
                 str(tmp_path / "view.toml"), "--out", str(tmp_path / "x.exr"), "--terms", "detail"]) == 2
    assert "--terms" in capsys.readouterr().err


def test_point_flux_is_the_backbones_global_term(slab):
    """``global_flux="point"`` gives exactly the backbone's per-vertex relight; a bad choice is refused."""
    from disco_core.errors import InputError
    from disco_core.render.relight import relight_vertices

    model, _, _ = slab
    lights = [edge_projector()]
    got = relight_full(model, lights, terms=("global",), global_flux="point").global_vertex
    np.testing.assert_allclose(got, relight_vertices(model, lights), rtol=1e-5, atol=1e-9)
    with pytest.raises(InputError, match="global_flux"):
        relight_full(model, lights, global_flux="vertex")
