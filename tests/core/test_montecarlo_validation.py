"""The Monte Carlo walk against published values (simulate/montecarlo/validate.py, the same walk code
that runs on meshes, here on the analytic slab boundary).

Noise: standard errors from 20 independent batches, stated in each assertion; the tests require the
published value within 1 % *and* within 4 standard errors.

- index-matched slab, mu_a = 10, mu_s = 90 cm^-1, g = 0.75, d = 0.02 cm: R_d = 0.09739, T_t = 0.66096
  (Prahl 1988; MCML, Wang, Jacques, Zheng 1995). 1e6 photons: SE(R_d) ~ 2.0e-4 (0.2 %), SE(T_t) ~ 3e-4.
- index-matched half-space, g = 0, albedo 0.9: R_d = 0.41495 (van de Hulst 1980; MCML Table 1).
  1e6 photons: SE ~ 2.7e-4 (0.07 %).
"""
from __future__ import annotations

import numpy as np
import pytest

from disco_core.simulate.montecarlo.validate import slab_tallies


def _check(est, ref, what):
    assert abs(est.mean - ref) < 0.01 * ref, f"{what}: {est} vs {ref} (more than 1 % off)"
    assert abs(est.mean - ref) < 4 * est.se, f"{what}: {est} vs {ref} (more than 4 standard errors off)"


def test_index_matched_slab_published_values():
    # mm: mu_s = 9, mu_a = 1 mm^-1, d = 0.2 mm
    r = slab_tallies(9.0, 1.0, 0.75, 0.2, 1.0, n_photons=1_000_000, seed=1, n_batches=20)
    _check(r["R_d"], 0.09739, "slab R_d")
    _check(r["T_t"], 0.66096, "slab T_t")
    assert r["R_d"].se < 3e-4 and r["T_t"].se < 4e-4
    total = r["R_d"].mean + r["T_t"].mean + r["A"].mean
    assert total == pytest.approx(1.0, abs=3 * np.sqrt(r["R_d"].se ** 2 + r["T_t"].se ** 2 + r["A"].se ** 2) + 1e-3)
    assert r["stats"].leaked == 0 and r["stats"].truncated == 0


def test_semi_infinite_published_value():
    r = slab_tallies(0.9, 0.1, 0.0, np.inf, 1.0, n_photons=1_000_000, seed=2, n_batches=20)
    _check(r["R_d"], 0.41495, "half-space R_d")
    assert r["T_t"].mean == 0.0


def test_seed_is_deterministic_and_batches_independent():
    a = slab_tallies(9.0, 1.0, 0.75, 0.2, 1.0, n_photons=20_000, seed=5)
    b = slab_tallies(9.0, 1.0, 0.75, 0.2, 1.0, n_photons=20_000, seed=5)
    c = slab_tallies(9.0, 1.0, 0.75, 0.2, 1.0, n_photons=20_000, seed=6)
    assert a["R_d"].mean == b["R_d"].mean and a["T_t"].mean == b["T_t"].mean
    assert a["R_d"].mean != c["R_d"].mean
    assert a["R_d"].se > 0
