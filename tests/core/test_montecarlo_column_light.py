"""The light of one column of F from the Monte Carlo truth (disco_core/simulate/montecarlo/column_light.py):
against a published value, and its boundary conversion against the dipole on a half-space."""
from __future__ import annotations

import numpy as np
import trimesh

from disco_core.geometry.mesh import make_mesh
from disco_core.simulate.montecarlo.column_light import boundary_factor, column_light
from disco_core.simulate.montecarlo.medium import Medium


def _block():
    """A 400 mm cube: a half-space for a millimetre-scale walk; the beams enter at the top face's centre."""
    box = trimesh.creation.box((400.0, 400.0, 400.0))
    return make_mesh(np.asarray(box.vertices), np.asarray(box.faces)), np.array([[0.0, 0.0, 200.0]]), np.array([[0.0, 0.0, 1.0]])


def test_index_matched_half_space_gives_the_published_reflectance():
    """g = 0, albedo 0.9, no boundary: the total diffuse reflectance of a pencil beam is 0.41495 (the
    issue's reference value, van de Hulst's tables); 20,000 photons give it within 2 % (noise ~0.8 %)."""
    mesh, p, n = _block()
    media = [Medium(0.9, 0.1, 0.0, 1.0, c) for c in range(3)]
    tot = column_light(mesh, media, p, n, photons=20_000, seed=1)
    assert boundary_factor(1.0) == 1.0
    assert np.all(np.abs(tot[0] / 0.41495 - 1) < 0.02), tot


def test_a_refractive_half_space_holds_the_dipoles_light():
    """η 1.35 and a red skin (diffusion length 4.8 mm): the boundary conversion (F_t(0), F_dr,ext) makes
    the walk's escape a total diffuse reflectance as F holds it, which the dipole approximates — within
    15 % (measured: 1.09x the dipole's 0.606, the diffusion approximation's own error near the source)."""
    from disco_core.optics.dipole import dipole_total_reflectance

    mesh, p, n = _block()
    media = [Medium(1.09, 0.013, 0.0, 1.35, c) for c in range(3)]
    tot = column_light(mesh, media, p, n, photons=6000, seed=2)
    ref = float(dipole_total_reflectance(np.array([1.09]), np.array([0.013]), 1.35)[0])
    assert np.all(np.abs(tot[0] / ref - 1) < 0.15), (tot, ref)
    assert 0.8 < boundary_factor(1.35) < 0.95
