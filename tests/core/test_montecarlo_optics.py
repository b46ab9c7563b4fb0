"""The Monte Carlo engine's own optics (simulate/montecarlo/optics.py, connect.py's planar refraction):
Fresnel against closed forms, Snell, HG normalisation and mean cosine, the refraction point and the
generalised geometry term against finite differences."""
from __future__ import annotations

import numpy as np
import pytest

from disco_core.simulate.montecarlo.connect import generalized_geometry, plane_refraction
from disco_core.simulate.montecarlo.optics import (fresnel_dielectric, hg_cos, hg_phase, hg_sample, onb, refract,
                                                   uniform_sphere)


def test_fresnel_closed_forms():
    eta = 1.5
    assert fresnel_dielectric(np.array([1.0]), eta)[0] == pytest.approx(((eta - 1) / (eta + 1)) ** 2, abs=1e-15)
    assert fresnel_dielectric(np.array([0.0]), eta)[0] == pytest.approx(1.0)
    # Brewster angle: r_p = 0, R = r_s^2 / 2
    tb = np.arctan(eta)
    ci, ct = np.cos(tb), np.cos(np.arcsin(np.sin(tb) / eta))
    rs = (ci - eta * ct) / (ci + eta * ct)
    assert fresnel_dielectric(np.array([ci]), eta)[0] == pytest.approx(0.5 * rs * rs, rel=1e-12)
    # inside -> outside: total internal reflection beyond the critical angle, reciprocity below it
    crit = np.arcsin(1 / eta)
    assert fresnel_dielectric(np.cos([crit + 1e-3, 1.2]), 1 / eta) == pytest.approx([1.0, 1.0])
    th_i = np.linspace(0, crit - 1e-3, 20)
    th_o = np.arcsin(eta * np.sin(th_i))
    assert fresnel_dielectric(np.cos(th_i), 1 / eta) == pytest.approx(fresnel_dielectric(np.cos(th_o), eta), abs=1e-12)
    assert np.all(fresnel_dielectric(np.linspace(0, 1, 11), 1.0) == 0)  # index-matched: no reflection


def test_refract_snell_and_tir():
    rng = np.random.default_rng(0)
    d = uniform_sphere(1000, rng)
    n = np.tile([0.0, 0.0, 1.0], (1000, 1))
    d[:, 2] = -np.abs(d[:, 2])
    t, ok = refract(d, n, 1.3)
    assert ok.all()
    s_i = np.linalg.norm(np.cross(d, n), axis=1)
    s_t = np.linalg.norm(np.cross(t, n), axis=1)
    assert s_i == pytest.approx(1.3 * s_t, abs=1e-12)
    assert np.all(t[:, 2] < 0)
    t2, ok2 = refract(-t, n, 1 / 1.3)  # back out: the reverse path
    assert ok2.all() and t2 == pytest.approx(-d, abs=1e-9)
    _, ok3 = refract(np.array([[np.sin(1.2), 0, np.cos(1.2)]]), n[:1], 1 / 1.3)
    assert not ok3[0]


def test_hg_normalised_and_mean_cosine():
    for g in (0.0, 0.3, 0.75, -0.5, 0.9):
        mu = np.linspace(-1, 1, 200001)
        integral = 2 * np.pi * np.trapezoid(hg_phase(g, mu), mu) if hasattr(np, "trapezoid") else \
            2 * np.pi * np.trapz(hg_phase(g, mu), mu)
        assert integral == pytest.approx(1.0, rel=1e-4)
        c = hg_cos(g, np.random.default_rng(1).random(400_000))
        assert c.mean() == pytest.approx(g, abs=4e-3)
    d = hg_sample(np.tile([0.0, 0.6, 0.8], (200_000, 1)), 0.5, np.random.default_rng(2))
    assert np.linalg.norm(d, axis=1) == pytest.approx(1.0, abs=1e-12)
    assert (d @ [0.0, 0.6, 0.8]).mean() == pytest.approx(0.5, abs=5e-3)
    u, v = onb(uniform_sphere(100, np.random.default_rng(3)))
    assert np.abs(np.einsum("ij,ij->i", u, v)).max() < 1e-12


def test_plane_refraction_obeys_snell_and_geometry_term():
    rng = np.random.default_rng(4)
    m = 200
    x = np.column_stack([rng.normal(size=(m, 2)), -rng.uniform(0.05, 3.0, m)])
    c = np.column_stack([rng.normal(scale=50, size=(m, 2)), rng.uniform(20, 300, m)])
    p0, n = np.zeros((m, 3)), np.tile([0.0, 0.0, 1.0], (m, 1))
    for eta in (1.0, 1.3, 1.5):
        y, ok, *_ = plane_refraction(x, c, p0, n, eta)
        assert ok.all() and np.abs(y[:, 2]).max() < 1e-12
        ti = (y - x) / np.linalg.norm(y - x, axis=1, keepdims=True)
        to = (c - y) / np.linalg.norm(c - y, axis=1, keepdims=True)
        s_i, s_o = np.hypot(ti[:, 0], ti[:, 1]), np.hypot(to[:, 0], to[:, 1])
        assert eta * s_i == pytest.approx(s_o, abs=1e-9)
        # coplanar: the refraction point lies in the plane of x, c and the normal
        assert np.abs(np.einsum("ij,ij->i", np.cross(ti, to), n)).max() < 1e-9
    # G = d(omega_in) / d(A_perp at c), by finite differences of the solved inner directions
    eta, h = 1.3, 1e-3
    y, *_ = plane_refraction(x, c, p0, n, eta)
    l_i, l_o = np.linalg.norm(y - x, axis=1), np.linalg.norm(c - y, axis=1)
    to = (c - y) / l_o[:, None]
    cos_i, cos_o = -(x[:, 2]) / l_i, to[:, 2]
    G = generalized_geometry(l_i, l_o, cos_i, cos_o, eta)
    a = np.cross(to, [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = np.cross(to, a)
    t0 = (y - x) / l_i[:, None]
    ts = []
    for e in (a, b):
        yy, *_ = plane_refraction(x, c + h * e, p0, n, eta)
        ts.append((yy - x) / np.linalg.norm(yy - x, axis=1, keepdims=True) - t0)
    dw = np.linalg.norm(np.cross(ts[0], ts[1]), axis=1)
    assert dw / h**2 == pytest.approx(G, rel=2e-3)


def test_the_engine_imports_no_render_and_no_optics_code():
    """The truth shares no light, Fresnel or shading code with the model: no module of the Monte Carlo
    package imports disco_core.render or disco_core.optics (it reads material *numbers* through
    simulate.material_field, which the diffusion truth owns)."""
    import ast
    from pathlib import Path

    import disco_core.simulate.montecarlo as pkg

    bad = []
    base = ["disco_core", "simulate", "montecarlo"]
    for f in sorted(Path(pkg.__file__).parent.glob("*.py")):
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom):
                root = base[:len(base) - node.level + 1] if node.level else []
                mods = [".".join(root + ([node.module] if node.module else []))]
                mods += [m + "." + a.name for m in mods for a in node.names]
            elif isinstance(node, ast.Import):
                mods = [a.name for a in node.names]
            else:
                continue
            for m in mods:
                if m.startswith(("disco_core.render", "disco_core.optics")):
                    bad.append((f.name, m))
    assert bad == []
