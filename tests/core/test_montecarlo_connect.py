"""The refraction-path search of the Monte Carlo truth's connections (simulate/montecarlo/connect.py
``find_exits`` and its compiled twin in kernel_connect.py): every refraction point a brute-force solve over all
facets finds is found, weighted by what it contributes (Fresnel, the generalised geometry term, the
transmittance). Inside a thin curved limb the fixed-point facet search with its one-ring and a verifying
ray limited to the refraction point missed 5 % of that weight on the thin-limbed validation figure (a
refraction point on a plane's extension inside the object, a cycle between two facets, a second solution
a few facets away) and with it a growing share of the light a camera sees a few millimetres from a laser
spot. Both search levels are held: the one-ring (the default) and the complete search with the ball."""
from __future__ import annotations

import numpy as np
import pytest

from disco_core.geometry.mesh import make_mesh
from disco_core.simulate.montecarlo.bench import interior_points
from disco_core.simulate.montecarlo.boundary import MeshBoundary
from disco_core.simulate.montecarlo.connect import find_exits, generalized_geometry, plane_refraction
from disco_core.simulate.montecarlo.constants import BARY_SLACK, SURFACE_EPS_MM
from disco_core.simulate.montecarlo.medium import Medium
from disco_core.simulate.montecarlo.optics import fresnel_dielectric

ETA, SIGMA_T = 1.4, 0.8
CAMERA = np.array([70.0, -175.0, 75.0])  # a capture camera of the validation rig


@pytest.fixture(scope="module")
def limb():
    """The thin-limbed validation figure (70 mm, legs about 5 mm across, facets about 0.7 mm)."""
    from importlib.resources import files

    from disco_core.geometry.mesh import load_mesh

    return MeshBoundary(load_mesh(files("disco_core.data") / "figure.ply", unit="mm"))


def _points(b: MeshBoundary, n: int = 200, seed: int = 0) -> np.ndarray:
    return interior_points(b, n, np.random.default_rng(seed))


def _weight(b: MeshBoundary, x, face, y) -> np.ndarray:
    """What each refraction point contributes (phase function and scattering aside)."""
    _, nf = b.facet_planes(face)
    t = y - x
    li = np.linalg.norm(t, axis=1)
    t /= li[:, None]
    o = CAMERA - y
    lo = np.linalg.norm(o, axis=1)
    o /= lo[:, None]
    ci, co = np.einsum("ij,ij->i", t, nf), np.einsum("ij,ij->i", o, nf)
    good = (ci > 0) & (co > 0) & ~b.intersect(y + nf * SURFACE_EPS_MM, o, lo).hit
    w = (1 - fresnel_dielectric(np.clip(ci, 1e-9, 1.0), 1.0 / ETA)) * generalized_geometry(li, lo, ci, co, ETA)
    return np.where(good, w * np.exp(-SIGMA_T * li), 0.0)


def _brute(b: MeshBoundary, x: np.ndarray) -> np.ndarray:
    """Per point the summed weight of every verified refraction point on any facet."""
    out = np.zeros(len(x))
    faces = np.arange(b.n_faces)
    p0, nf = b.facet_planes(faces)
    for i, xi in enumerate(x):
        y, ok, *_ = plane_refraction(np.tile(xi, (len(faces), 1)), np.tile(CAMERA, (len(faces), 1)), p0, nf, ETA)
        ok &= b.in_facet(faces, y, BARY_SLACK)
        f = faces[ok]
        u = y[ok] - xi
        L = np.linalg.norm(u, axis=1)
        first = b.intersect(np.tile(xi, (len(f), 1)), u / L[:, None], L + 10 * SURFACE_EPS_MM).face == f
        out[i] = _weight(b, np.tile(xi, (first.sum(), 1)), f[first], y[ok][first]).sum()
    return out


@pytest.fixture(scope="module")
def truth(limb):
    x = _points(limb)
    return x, _brute(limb, x)


def test_numpy_search_finds_every_refraction_point(limb, truth):
    x, wb = truth
    row, face, y = find_exits(limb, Medium(1.0, 0.01, 0.0, ETA), x, np.tile(CAMERA, (len(x), 1)))
    wf = np.bincount(row, _weight(limb, x[row], face, y), minlength=len(x))
    assert wb.sum() > 0 and np.all(wf <= wb * (1 + 1e-4) + 1e-12)  # nothing the brute force rejects
    assert wf.sum() / wb.sum() > 0.998, wf.sum() / wb.sum()  # the ball of at most 3 mm (measured 0.9989)


def test_compiled_search_finds_every_refraction_point(limb, truth):
    pytest.importorskip("numba")
    from disco_core.simulate.montecarlo import fast, kernel

    x, wb = truth
    g = fast.kgeom(limb)
    stk = np.empty(2 * kernel.STACK + kernel.BALL_FACETS, np.int64)
    sol_f, sol_y = np.empty(kernel.MAXSOL, np.int64), np.empty((kernel.MAXSOL, 3))
    wf = np.zeros(len(x))
    for i, xi in enumerate(x):
        ns = kernel.find_exits(g.gp, g.nodes, g.info, g.tris, g.prim, stk, g.fac, g.nbp, g.nbi, ETA, *xi, *CAMERA,
                               2, sol_f, sol_y)
        wf[i] = _weight(limb, np.tile(xi, (ns, 1)), sol_f[:ns].copy(), sol_y[:ns].copy()).sum()
    assert np.all(wf <= wb * (1 + 1e-4) + 1e-12)
    assert wf.sum() / wb.sum() > 0.998, wf.sum() / wb.sum()  # measured 0.9988


# ------------------------------------------------------------------------------ a directional light
ELL = -np.array([-110.0, -90.0, 110.0]) / np.linalg.norm([-110.0, -90.0, 110.0])  # travelling towards the object


def _inner(b: MeshBoundary, face):
    """Unit direction from x towards the exit of a light refracted on ``face``, its outer cosine."""
    from disco_core.simulate.montecarlo.optics import refract

    _, nf = b.facet_planes(face)
    t_in, _ = refract(np.broadcast_to(ELL, nf.shape).copy(), nf, ETA)
    return -t_in, nf, -(nf @ ELL)


def _weight_dir(b: MeshBoundary, x, face, y) -> np.ndarray:
    u, nf, cos_o = _inner(b, face)
    cos_i = np.einsum("ij,ij->i", u, nf)
    vis = ~b.intersect(y + nf * SURFACE_EPS_MM, np.broadcast_to(-ELL, y.shape).copy()).hit
    w = cos_o / np.maximum(cos_i, 1e-12) * (1 - fresnel_dielectric(np.clip(cos_o, 1e-9, 1.0), ETA))
    return np.where(vis & (cos_i > 0) & (cos_o > 0), w * np.exp(-SIGMA_T * np.linalg.norm(y - x, axis=1)), 0.0)


def _brute_dir(b: MeshBoundary, x: np.ndarray) -> np.ndarray:
    out = np.zeros(len(x))
    faces = np.arange(b.n_faces)
    u, nf, cos_o = _inner(b, faces)
    p0, _ = b.facet_planes(faces)
    den = np.einsum("ij,ij->i", u, nf)
    for i, xi in enumerate(x):
        s = np.where(den > 0, np.einsum("ij,ij->i", p0 - xi, nf) / np.where(den > 0, den, 1.0), -1.0)
        y = xi + s[:, None] * u
        ok = (cos_o > 0) & (s > 0) & b.in_facet(faces, y, BARY_SLACK)
        f = faces[ok]
        first = b.intersect(np.tile(xi, (len(f), 1)), u[ok], s[ok] + 10 * SURFACE_EPS_MM).face == f
        out[i] = _weight_dir(b, np.tile(xi, (first.sum(), 1)), f[first], y[ok][first]).sum()
    return out


@pytest.fixture(scope="module")
def truth_dir(limb):
    x = _points(limb, seed=1)
    return x, _brute_dir(limb, x)


def test_directional_search_finds_every_refraction_point(limb, truth_dir):
    from disco_core.simulate.montecarlo.connect import connect_directional

    x, wb = truth_dir
    con = connect_directional(limb, Medium(1.0, 0.01, 0.0, ETA), x, np.tile(ELL, (len(x), 1)), 0.0, ELL,
                              np.random.default_rng(0))
    wf = np.bincount(con.row, _weight_dir(limb, x[con.row], con.face, con.y), minlength=len(x))
    assert wb.sum() > 0 and np.all(wf <= wb * (1 + 1e-4) + 1e-12)
    assert wf.sum() / wb.sum() > 0.996, wf.sum() / wb.sum()  # the ball of at most 3 mm (measured 0.9969)
    pytest.importorskip("numba")
    from disco_core.simulate.montecarlo import fast, kernel

    g, m = fast.kgeom(limb), fast.kmed(Medium(1.0, 0.01, 0.0, ETA))
    stk = np.empty(2 * kernel.STACK + kernel.BALL_FACETS, np.int64)
    sol_f, sol_y, sol_v = np.empty(kernel.MAXSOL, np.int64), np.empty((kernel.MAXSOL, 3)), np.empty(kernel.MAXSOL)
    st = np.array([kernel.seed_stream(np.uint64(1), np.uint64(0))], np.uint64)
    wk = np.zeros(len(x))
    for i, xi in enumerate(x):
        nv = kernel.connect_directional(g.gp, g.nodes, g.info, g.tris, g.prim, stk, g.fac, g.nbp, g.nbi, m.mp, m.veins,
                                        m.patches, m.cracks, *xi, *ELL, *ELL, True, st, sol_f, sol_y, sol_v)
        wk[i] = _weight_dir(limb, np.tile(xi, (nv, 1)), sol_f[:nv].copy(), sol_y[:nv].copy()).sum()
    assert wk.sum() / wb.sum() > 0.996, wk.sum() / wb.sum()  # the ball of at most 3 mm (measured: 0.9973)
