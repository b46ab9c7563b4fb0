"""Cross-check of the Monte Carlo truth against Mitsuba 3 (its stock ``volpath`` integrator, scalar_rgb):
a homogeneous HG medium inside a closed mesh with an index-matched boundary (Mitsuba: a ``null`` BSDF
with an interior medium), under a directional light and a uniform environment, seen by a perspective
camera with a box pixel filter (both render the mean radiance over each pixel's footprint). Images agree
within the noise of both (standard errors from independent seeds / batches). Skipped without mitsuba
(a test-only dependency)."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

mi = pytest.importorskip("mitsuba")

from disco_core.geometry.frames import Camera, intrinsics, look_at  # noqa: E402
from disco_core.geometry.mesh import make_mesh  # noqa: E402
from disco_core.simulate.montecarlo.backward import render_backward  # noqa: E402
from disco_core.simulate.montecarlo.boundary import MeshBoundary  # noqa: E402
from disco_core.simulate.montecarlo.camera import coverage  # noqa: E402
from disco_core.simulate.montecarlo.medium import Medium  # noqa: E402
from disco_core.specs import LightSpec  # noqa: E402

W = H = 32
EYE, TARGET = [0.0, -50.0, 15.0], [0.0, 0.0, 0.0]
SIGMA_S, SIGMA_A, G = 1.0, 0.05, 0.3
DIRECTION = np.array([-0.4, 0.6, -0.7]) / np.linalg.norm([-0.4, 0.6, -0.7])


def _mitsuba(ply, emitter, seeds, spp):
    mi.set_variant("scalar_rgb")
    out = []
    for seed in seeds:
        scene = mi.load_dict({
            "type": "scene",
            "integrator": {"type": "volpath", "max_depth": -1, "rr_depth": 1000},
            "sensor": {"type": "perspective", "fov": 30.0, "fov_axis": "x",
                       "to_world": mi.ScalarTransform4f().look_at(origin=EYE, target=TARGET, up=[0, 0, 1]),
                       "film": {"type": "hdrfilm", "width": W, "height": H, "rfilter": {"type": "box"},
                                "pixel_format": "rgb"},
                       "sampler": {"type": "independent", "sample_count": spp, "seed": seed}},
            "ball": {"type": "ply", "filename": str(ply), "bsdf": {"type": "null"},
                     "interior": {"type": "homogeneous", "sigma_t": SIGMA_S + SIGMA_A,
                                  "albedo": SIGMA_S / (SIGMA_S + SIGMA_A), "phase": {"type": "hg", "g": G}}},
            "light": emitter})
        out.append(np.array(mi.render(scene))[..., 0].astype(np.float64))
    return np.stack(out)


@pytest.fixture(scope="module")
def ball(tmp_path_factory):
    d = tmp_path_factory.mktemp("mitsuba")
    s = trimesh.creation.icosphere(subdivisions=3, radius=8.0)
    s.export(d / "ball.ply")
    t = trimesh.load(d / "ball.ply", process=False)  # exactly the triangles Mitsuba reads
    return d / "ball.ply", MeshBoundary(make_mesh(np.asarray(t.vertices), np.asarray(t.faces), "ball"))


@pytest.mark.parametrize("kind", ["directional", "environment"])
def test_matches_mitsuba_volpath(ball, kind):
    ply, b = ball
    if kind == "directional":
        emitter = {"type": "directional", "direction": DIRECTION.tolist(), "irradiance": 1.0}
        light = LightSpec("d", "directional", np.ones(3), direction=DIRECTION)
    else:
        emitter = {"type": "constant", "radiance": 0.2}
        light = LightSpec("e", "environment", np.full(3, 0.2))
    ref = _mitsuba(ply, emitter, range(8), 32)  # 8 independent renders of 32 spp
    ref_mean, ref_se = ref.mean(0), ref.std(0, ddof=1) / np.sqrt(len(ref))
    R, t = look_at(EYE, TARGET)
    cam = Camera(intrinsics(W, H, 30.0), R, t, W, H)
    med = Medium(SIGMA_S, SIGMA_A, G, 1.0)  # index-matched: eta = 1
    m, se, st = render_backward(b, med, cam, [light], 128, np.random.default_rng(0), n_batches=8)
    mine, mine_se = m[0].reshape(H, W), se[0].reshape(H, W)
    assert st.leaked == 0
    # pixels the object covers fully (Mitsuba's image also holds the background's environment)
    full = coverage(b, cam) >= 1.0
    # totals within 4 combined standard errors
    tot_se = np.hypot(np.sqrt((ref_se[full] ** 2).sum()), np.sqrt((mine_se[full] ** 2).sum()))
    assert abs(mine[full].sum() - ref_mean[full].sum()) < 4 * tot_se, (mine[full].sum(), ref_mean[full].sum(), tot_se)
    # per pixel: the differences are the noise of both (z-scores of unit spread, no outliers)
    sel = full & (ref_mean > 0.05 * ref_mean[full].max()) & (mine > 0)
    z = (mine[sel] - ref_mean[sel]) / np.hypot(ref_se[sel], mine_se[sel])
    assert abs(z.mean()) < 4.0 / np.sqrt(sel.sum()) + 0.25 and np.sqrt(np.mean(z ** 2)) < 1.6, (z.mean(), z.std())
