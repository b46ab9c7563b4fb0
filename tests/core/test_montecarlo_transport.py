"""Transport checks of the Monte Carlo truth (simulate/montecarlo): energy conservation on a closed mesh,
reciprocity of surface-to-surface transport, the camera-connection estimator against the escape tally,
and light tracing against camera-side path tracing. Noise: standard errors from independent batches;
each check allows 4 standard errors."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from disco_core.geometry.frames import Camera, intrinsics, look_at
from disco_core.geometry.mesh import make_mesh
from disco_core.simulate.montecarlo.backward import render_backward
from disco_core.simulate.montecarlo.boundary import MeshBoundary, SlabBoundary
from disco_core.simulate.montecarlo.camera import CameraHooks
from disco_core.simulate.montecarlo.images import render_forward
from disco_core.simulate.montecarlo.medium import Medium
from disco_core.simulate.montecarlo.sources import RaySource
from disco_core.simulate.montecarlo.walk import Hooks, walk
from disco_core.specs import LightSpec


@pytest.fixture(scope="module")
def ball():
    s = trimesh.creation.icosphere(subdivisions=3, radius=8.0)
    return MeshBoundary(make_mesh(s.vertices, s.faces, "ball"))


def _cam(pos, target=(0.0, 0.0, 0.0), size=32, fov=30.0, up=(0.0, 0.0, 1.0)):
    R, t = look_at(pos, target, up)
    return Camera(intrinsics(size, size, fov), R, t, size, size)


def test_energy_is_conserved_on_a_closed_mesh(ball):
    med = Medium(1.0, 0.05, 0.5, 1.3)
    nb, n = 10, 40_000
    entered = np.zeros(nb)

    class Src(RaySource):
        def emit(self, k, rng):
            p = super().emit(k, rng)
            if p is not None and len(p):
                entered[:] += np.bincount(p.src, weights=p.w, minlength=nb)
            return p

    def sample(k, rng):
        d = rng.normal(size=(k, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        o = -30.0 * d + rng.normal(scale=2.0, size=(k, 3))
        return o, d, np.ones(k), rng.integers(0, nb, k)

    st = walk(Src(sample, n, ball, med), med, ball, np.random.default_rng(1), Hooks(), nb)
    assert st.leaked == 0 and st.truncated == 0
    frac = (st.escaped + st.absorbed) / entered
    mean, se = frac.mean(), frac.std(ddof=1) / np.sqrt(nb)
    assert abs(mean - 1.0) < max(4 * se, 1e-3), (mean, se)
    assert 0.3 < st.escaped.sum() / entered.sum() < 0.95


def test_reciprocity_of_surface_to_surface_transport(ball):
    """A narrow spot at P aimed at A, seen by a camera at C summed over a cone around B, equals the swap
    (spot at C aimed at B, camera at P summed over the same cone around A): S(A -> B) = S(B -> A)."""
    med = Medium(1.2, 0.04, 0.3, 1.3)
    P, C = np.array([60.0, 0.0, 10.0]), np.array([10.0, 60.0, -5.0])
    A, B = np.array([8.0, 0.0, 1.0]), np.array([1.0, 8.0, -0.5])
    cone = 4.0

    def measure(src, aim, at, look, seed):
        light = LightSpec("s", "spot", np.ones(3), position=src, target=aim, cone_deg=cone, blend=0.0)
        cam = _cam(at, look, size=48, fov=2.2 * cone)
        m, se, _ = render_forward(ball, med, cam, light, 100_000, np.random.default_rng(seed), n_batches=10)
        o, d = cam.all_pixel_rays()
        axis = (look - at) / np.linalg.norm(look - at)
        inside = d @ axis > np.cos(np.radians(cone))
        omega = (d @ cam.R[2]) ** 3 / (cam.K[0, 0] * cam.K[1, 1])
        return float((m * omega)[inside].sum()), float(np.sqrt(((se * omega)[inside] ** 2).sum()))

    e1, s1 = measure(P, A, C, B, 1)
    e2, s2 = measure(C, B, P, A, 2)
    assert e1 > 0 and e2 > 0
    assert abs(e1 - e2) < 4 * np.hypot(s1, s2), (e1, s1, e2, s2)


def test_camera_connections_match_the_escape_tally():
    """Half-space with a dielectric boundary under uniform normal light: the exitance from the escapes
    in a disk equals 2 pi ∫ L(mu) mu dmu over the radiance the camera connections see from the disk
    (Gauss-Legendre in mu over 5 camera angles)."""
    b = SlabBoundary(np.inf)
    med = Medium(1.0, 0.1, 0.5, 1.3)
    half, n, R0 = 12.0, 60_000, 3.0
    mu, wq = np.polynomial.legendre.leggauss(5)
    mu, wq = 0.5 * (mu + 1.0), 0.5 * wq
    cams = []
    for m in mu:
        th = np.arccos(m)
        cams.append(_cam(300.0 * np.array([np.sin(th), 0.0, np.cos(th)]), up=(0.0, 1.0, 0.0), size=25, fov=2.5))
    nb = 8

    def sample(k, rng):
        xy = (rng.random((k, 2)) * 2 - 1) * half
        return (np.column_stack([xy, np.ones(k)]), np.tile([0.0, 0.0, -1.0], (k, 1)),
                np.full(k, (2 * half) ** 2 / n * nb), rng.integers(0, nb, k))

    class Esc(Hooks):
        def __init__(self):
            self.m = np.zeros(nb)

        def escape(self, src, y, d, w, face, rng):
            sel = (face == 0) & (np.hypot(y[:, 0], y[:, 1]) < R0)
            self.m += np.bincount(src[sel], weights=w[sel], minlength=nb)

    class Both(Hooks):
        def __init__(self, a, e):
            self.a, self.e = a, e

        def scatter(self, *args):
            self.a.scatter(*args)

        def escape(self, *args):
            self.e.escape(*args)

    ch, es = CameraHooks(b, med, cams, nb), Esc()
    walk(RaySource(sample, n, b, med), med, b, np.random.default_rng(3), Both(ch, es), nb)
    M_esc = es.m / (np.pi * R0 ** 2)
    L = np.zeros((nb, len(cams)))
    for j, cam in enumerate(cams):
        o, d = cam.all_pixel_rays()
        y = o + (-o[:, 2] / d[:, 2])[:, None] * d
        sel = np.hypot(y[:, 0], y[:, 1]) < 0.8 * R0
        L[:, j] = ch.images[:, j, sel].mean(axis=1)
    M_cam = 2.0 * np.pi * (L * (wq * mu)[None, :]).sum(axis=1)
    d = M_cam - M_esc
    assert abs(d.mean()) < 4 * d.std(ddof=1) / np.sqrt(nb) + 0.01 * M_esc.mean(), (M_cam.mean(), M_esc.mean())


@pytest.mark.parametrize("kind", ["spot", "environment", "directional"])
def test_light_tracing_equals_camera_path_tracing(ball, kind):
    med = Medium(1.0, 0.05, 0.3, 1.3)
    cam = _cam([0.0, -50.0, 15.0], size=24, fov=25.0)
    light = {"spot": LightSpec("l", "spot", np.full(3, 800.0), position=np.array([30.0, -30.0, 25.0]),
                               target=np.zeros(3), cone_deg=12.0, blend=0.3),
             "environment": LightSpec("l", "environment", np.full(3, 0.3), lobe_direction=np.array([0.0, 0.0, 1.0]),
                                      lobe_sharpness=2.0),
             "directional": LightSpec("l", "directional", np.ones(3), direction=np.array([-0.4, 0.6, -0.7]) /
                                      np.linalg.norm([-0.4, 0.6, -0.7]))}[kind]
    mf, sf, _ = render_forward(ball, med, cam, light, 25_000, np.random.default_rng(1))
    mb, sb, _ = render_backward(ball, med, cam, [light], 12, np.random.default_rng(2))
    tf, tb = mf.sum(), mb[0].sum()
    ef, eb = np.sqrt((sf ** 2).sum()), np.sqrt((sb[0] ** 2).sum())
    assert tf > 0 and tb > 0
    assert abs(tf - tb) < 4 * np.hypot(ef, eb), (tf, ef, tb, eb)


def test_seeded_images_are_identical(ball):
    med = Medium(1.0, 0.05, 0.3, 1.3)
    cam = _cam([0.0, -50.0, 15.0], size=16, fov=25.0)
    light = LightSpec("p", "point", np.full(3, 500.0), position=np.array([30.0, -30.0, 25.0]))
    a = render_forward(ball, med, cam, light, 3000, np.random.default_rng(9))[0]
    b = render_forward(ball, med, cam, light, 3000, np.random.default_rng(9))[0]
    c = render_forward(ball, med, cam, light, 3000, np.random.default_rng(10))[0]
    assert np.array_equal(a, b) and not np.array_equal(a, c)
