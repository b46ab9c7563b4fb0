"""The compiled walk (simulate/montecarlo/kernel.py, bvh.py, fast.py) against the numpy reference: the BVH
hits what Embree hits, both kernels give the same walk statistics and images within their standard
errors, a seed gives identical results whatever the thread count, and what the kernel cannot do runs on
the numpy path and says so. (The published values, energy, reciprocity, light-vs-camera tracing and the
Mitsuba cross-check of the other test_montecarlo_* files run on the default kernel, numba.)"""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from disco_core.geometry.frames import Camera, intrinsics, look_at
from disco_core.geometry.mesh import make_mesh
from disco_core.simulate.montecarlo import fast
from disco_core.simulate.montecarlo.backward import render_backward
from disco_core.simulate.montecarlo.boundary import MeshBoundary
from disco_core.simulate.montecarlo.bvh import build_bvh, bvh_cast_many
from disco_core.simulate.montecarlo.images import render_forward
from disco_core.simulate.montecarlo.medium import Medium
from disco_core.simulate.montecarlo.sources import RaySource
from disco_core.simulate.montecarlo.validate import slab_tallies
from disco_core.simulate.montecarlo.walk import Hooks, walk
from disco_core.specs import LightSpec

pytest.importorskip("numba")


@pytest.fixture(scope="module")
def ball():
    s = trimesh.creation.icosphere(subdivisions=3, radius=8.0)
    return MeshBoundary(make_mesh(s.vertices, s.faces, "ball"))


def _cam(pos, target=(0.0, 0.0, 0.0), size=24, fov=25.0):
    R, t = look_at(pos, target)
    return Camera(intrinsics(size, size, fov), R, t, size, size)


def test_bvh_hits_what_embree_hits():
    """Random rays from inside and outside a bumpy closed mesh: the same facet and distance as Embree
    (float32) wherever the hit is not within float32 rounding of an edge."""
    s = trimesh.creation.icosphere(subdivisions=4, radius=20.0)
    v = s.vertices * (1.0 + 0.1 * np.sin(3 * s.vertices[:, :1] / 20.0))
    b = MeshBoundary(make_mesh(v, s.faces, "bumpy"))
    bvh = build_bvh(b.vertices, b.faces, b.center)
    rng = np.random.default_rng(0)
    n = 20000
    o = np.concatenate([rng.uniform(-15, 15, (n // 2, 3)), rng.normal(size=(n // 2, 3)) * 60.0])
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    tmax = np.where(rng.random(n) < 0.3, rng.uniform(0.1, 30.0, n), np.inf)
    t, f = bvh_cast_many(*bvh, o - b.center, d, tmax)
    h = b.intersect(o, d, tmax)
    assert np.array_equal(f >= 0, h.hit)
    same = f == h.face
    assert same.mean() > 0.999, same.mean()
    assert np.allclose(t[same & h.hit], h.t[same & h.hit], rtol=1e-5, atol=1e-4)
    # where the facets differ the hit is on their shared border (both at the same distance)
    diff = ~same
    assert np.allclose(t[diff], h.t[diff], rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("eta", [1.0, 1.3])
def test_both_kernels_give_the_same_walk_statistics(ball, eta):
    """Escaped and absorbed fractions on a closed mesh agree within 4 standard errors; energy is conserved
    and nothing leaks on the compiled path."""
    med = Medium(1.0, 0.05, 0.5, eta)
    nb, n = 10, 30_000

    def sample(k, rng):
        d = rng.normal(size=(k, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return -30.0 * d + rng.normal(scale=2.0, size=(k, 3)), d, np.ones(k), rng.integers(0, nb, k)

    out = {}
    for kern in ("numba", "numpy"):
        st = walk(RaySource(sample, n, ball, med), med, ball, np.random.default_rng(4), Hooks(), nb, kernel=kern)
        assert st.kernel == kern and st.leaked == 0 and st.truncated == 0
        out[kern] = (st.escaped / (st.escaped + st.absorbed), st.escaped + st.absorbed)
    a, b = out["numba"][0], out["numpy"][0]
    se = np.hypot(a.std(ddof=1), b.std(ddof=1)) / np.sqrt(nb)
    assert abs(a.mean() - b.mean()) < 4 * se, (a.mean(), b.mean(), se)


def test_both_kernels_give_the_same_laser_frames_and_images(ball):
    """Light tracing with camera connections (spot light, eta 1.3, HG 0.3): totals within 4 combined
    standard errors and per-pixel z-scores of unit spread."""
    med = Medium(1.0, 0.05, 0.3, 1.3)
    cam = _cam([0.0, -50.0, 15.0])
    light = LightSpec("l", "spot", np.full(3, 800.0), position=np.array([30.0, -30.0, 25.0]), target=np.zeros(3),
                      cone_deg=12.0, blend=0.3)
    m1, s1, st1 = render_forward(ball, med, cam, light, 40_000, np.random.default_rng(1), kernel="numba")
    m2, s2, st2 = render_forward(ball, med, cam, light, 20_000, np.random.default_rng(2), kernel="numpy")
    assert st1.kernel == "numba" and st2.kernel == "numpy"
    tot = np.hypot(np.sqrt((s1 ** 2).sum()), np.sqrt((s2 ** 2).sum()))
    assert abs(m1.sum() - m2.sum()) < 4 * tot, (m1.sum(), m2.sum(), tot)
    sel = (m1 > 0.05 * m1.max()) & (m2 > 0) & (s1 > 0) & (s2 > 0)
    z = (m1[sel] - m2[sel]) / np.hypot(s1[sel], s2[sel])
    assert sel.sum() > 50 and abs(z.mean()) < 0.5 and np.sqrt(np.mean(z ** 2)) < 1.6, (z.mean(), z.std())


@pytest.mark.parametrize("kind", ["point", "spot", "projector", "directional", "environment"])
def test_both_kernels_give_the_same_truth_images(ball, kind):
    med = Medium(1.0, 0.05, 0.3, 1.3)
    cam = _cam([0.0, -50.0, 15.0], size=16)
    light = {"point": LightSpec("l", "point", np.full(3, 500.0), position=np.array([30.0, -30.0, 25.0])),
             "spot": LightSpec("l", "spot", np.full(3, 800.0), position=np.array([30.0, -30.0, 25.0]),
                               target=np.zeros(3), cone_deg=12.0, blend=0.3),
             "projector": LightSpec("l", "projector", np.full(3, 800.0), position=np.array([30.0, -30.0, 25.0]),
                                    target=np.zeros(3), fov_deg=25.0, up=np.array([0.0, 0.0, 1.0]), pattern="edge",
                                    pattern_params={"angle_deg": 30.0, "offset": 0.1}),
             "directional": LightSpec("l", "directional", np.ones(3),
                                      direction=np.array([-0.4, 0.6, -0.7]) / np.linalg.norm([-0.4, 0.6, -0.7])),
             "environment": LightSpec("l", "environment", np.full(3, 0.3), lobe_direction=np.array([0.0, 0.0, 1.0]),
                                      lobe_sharpness=2.0)}[kind]
    m1, s1, st1 = render_backward(ball, med, cam, [light], 16, np.random.default_rng(1), kernel="numba")
    m2, s2, st2 = render_backward(ball, med, cam, [light], 8, np.random.default_rng(2), kernel="numpy")
    assert st1.kernel == "numba" and st2.kernel == "numpy" and st1.leaked == 0
    tot = np.hypot(np.sqrt((s1 ** 2).sum()), np.sqrt((s2 ** 2).sum()))
    assert m1.sum() > 0 and abs(m1.sum() - m2.sum()) < 4 * tot, (m1.sum(), m2.sum(), tot)


def test_a_seed_gives_identical_results_on_any_thread_count(ball, monkeypatch):
    med = Medium(1.0, 0.05, 0.3, 1.3)
    cam = _cam([0.0, -50.0, 15.0], size=16)
    light = LightSpec("p", "point", np.full(3, 500.0), position=np.array([30.0, -30.0, 25.0]))
    a = render_forward(ball, med, cam, light, 3000, np.random.default_rng(9))[0]
    monkeypatch.setattr(fast, "threads", lambda: 1)
    b = render_forward(ball, med, cam, light, 3000, np.random.default_rng(9))[0]
    c = render_forward(ball, med, cam, light, 3000, np.random.default_rng(10))[0]
    assert np.array_equal(a, b) and not np.array_equal(a, c) and a.sum() > 0


def test_published_slab_value_on_the_numpy_reference():
    """The reference path still reproduces MCML (the default kernel's run is test_montecarlo_validation)."""
    r = slab_tallies(9.0, 1.0, 0.75, 0.2, 1.0, n_photons=300_000, seed=1, n_batches=20, kernel="numpy")
    assert r["stats"].kernel == "numpy"
    assert abs(r["R_d"].mean - 0.09739) < 4 * r["R_d"].se and abs(r["T_t"].mean - 0.66096) < 4 * r["T_t"].se


def test_what_the_kernel_cannot_do_runs_on_numpy_and_says_so(ball):
    med = Medium(1.0, 0.05, 0.3, 1.3)

    class Mine(Hooks):
        def __init__(self):
            self.n = 0

        def escape(self, src, y, d, w, face, rng):
            self.n += len(src)

    def sample(k, rng):
        return np.tile([0.0, 0.0, 30.0], (k, 1)), np.tile([0.0, 0.0, -1.0], (k, 1)), np.ones(k), np.zeros(k, np.int64)

    h = Mine()
    st = walk(RaySource(sample, 200, ball, med), med, ball, np.random.default_rng(0), h, 1, kernel="numba")
    assert st.kernel == "numpy" and "Mine" in st.fallback and h.n > 0
    proj = LightSpec("p", "projector", np.full(3, 100.0), position=np.array([30.0, -30.0, 25.0]), target=np.zeros(3),
                     fov_deg=20.0, up=np.array([0.0, 0.0, 1.0]), pattern="checker")
    _, _, st = render_backward(ball, med, _cam([0.0, -50.0, 15.0], size=8), [proj], 1, np.random.default_rng(0))
    assert st.kernel == "numpy" and "projector" in st.fallback
    with pytest.raises(ValueError, match="kernel"):
        walk(RaySource(sample, 10, ball, med), med, ball, np.random.default_rng(0), Hooks(), 1, kernel="cuda")
