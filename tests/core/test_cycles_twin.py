"""The Cycles twin's Principled inputs (Cycles' own formulas, forward and inverse) and the comparison
writer (PNG bytes, metrics on known images, the truth lookup)."""
from __future__ import annotations

import json
import zlib

import numpy as np
import pytest

from disco_core.errors import InputError
from disco_core.optics.dipole import JENSEN_2001, dipole_total_reflectance
from disco_core.render.blender_compare import (coverage_mask, side_by_side, truth_scene_path, write_comparison,
                                               write_png)
from disco_core.render.cycles_twin import (cycles_medium, rw_base_color, rw_single_scattering_albedo,
                                           twin_parameters)


def test_cycles_albedo_curve_at_known_points_and_its_inverse():
    # Chiang et al. 2016 at g = 0: alpha(0) = 0, increasing up to Cycles' clamp (reached at A ~ 0.92)
    A = np.linspace(0.0, 1.0, 101)
    a = rw_single_scattering_albedo(A)
    sat = a >= 0.999999
    assert a[0] == 0.0 and np.all(np.diff(a[~sat]) > 0) and 0.9 < A[sat].min() < 0.96 and sat[-1]
    A = np.array([0.05, 0.3, 0.8, 0.9])
    np.testing.assert_allclose(rw_base_color(rw_single_scattering_albedo(A)), A, atol=1e-9)


@pytest.mark.parametrize("name", ["marble", "skimmilk", "skin1"])
def test_cycles_walks_exactly_the_fitted_medium(name):
    m = JENSEN_2001[name]
    sa, ss = np.array(m["sigma_a"]), np.array(m["sigma_s_prime"])
    p = twin_parameters(sa, ss, 1.3, 1000.0, "medium")
    sigma_t, alpha = cycles_medium(p)  # what Cycles makes of the inputs
    np.testing.assert_allclose(sigma_t, sa + ss, rtol=1e-12)
    np.testing.assert_allclose(alpha, ss / (sa + ss), rtol=1e-8)
    # the radius is 4 pi x diffusion length x sqrt(3 (1 - alpha')): both forms agree
    np.testing.assert_allclose(p.radius_mm, 4 * np.pi * p.diffusion_length_mm * np.sqrt(3 * (1 - ss / (sa + ss))),
                               rtol=1e-12)
    assert p.scale == 1e-3 and p.ior == 1.3 and np.all((p.base_color > 0) & (p.base_color <= 1))
    assert json.dumps(p.as_dict())
    with pytest.raises(InputError):
        twin_parameters([0.0, 0.1, 0.1], ss, 1.3, 1000.0)
    with pytest.raises(InputError, match="mapping"):
        twin_parameters(sa, ss, 1.3, 1000.0, "closest")


@pytest.mark.parametrize("name", ["marble", "skimmilk", "skin1", "apple"])
def test_the_appearance_twin_keeps_the_fitted_albedo_and_diffusion_length(name):
    m = JENSEN_2001[name]
    sa, ss = np.array(m["sigma_a"]), np.array(m["sigma_s_prime"])
    p = twin_parameters(sa, ss, 1.3, 25.4)  # an inch scene
    np.testing.assert_allclose(p.base_color, dipole_total_reflectance(ss, sa, 1.3), rtol=1e-12)
    sigma_t, alpha = cycles_medium(p)
    sigma_tr = sigma_t * np.sqrt(3.0 * (1.0 - alpha))  # of the medium Cycles walks
    np.testing.assert_allclose(1.0 / sigma_tr, 1.0 / np.sqrt(3.0 * sa * (sa + ss)), rtol=1e-9)
    assert p.scale == pytest.approx(1 / 25.4)


def test_png_is_valid_and_holds_the_pixels(tmp_path):
    img = np.arange(5 * 7 * 3, dtype=np.uint8).reshape(5, 7, 3)
    data = write_png(tmp_path / "a.png", img).read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    n = int.from_bytes(data[33:37], "big")
    assert data[37:41] == b"IDAT"
    raw = np.frombuffer(zlib.decompress(data[41:41 + n]), np.uint8).reshape(5, 1 + 21)
    assert np.all(raw[:, 0] == 0) and np.array_equal(raw[:, 1:].reshape(5, 7, 3), img)


def test_comparison_scores_known_images(tmp_path):
    H, W = 12, 16
    truth = np.ones((H, W, 3), np.float32)
    relit = truth * 1.1  # 10 % bright everywhere
    twin = truth.copy()
    twin[:, :8] *= 0.8
    mask = np.ones((H, W), bool)
    mask[0] = False
    rep = write_comparison(tmp_path, {"relit": relit, "twin": twin, "truth": truth}, mask, "test", {"a": np.ones(2)})
    m = rep["metrics"]
    assert m["relit_vs_truth"]["rel_rmse"] == pytest.approx(0.1, rel=1e-5)
    assert m["relit_vs_truth"]["mean_ratio"] == pytest.approx(1.1, rel=1e-5)
    assert m["twin_vs_truth"]["rel_rmse"] == pytest.approx(np.sqrt(0.5 * 0.04), rel=1e-5)
    assert m["relit_vs_twin"]["n_pixels"] == (H - 1) * W
    assert rep["reference"] == "truth"
    for f in ("relit.exr", "twin.png", "side_by_side.png", "compare.json"):
        assert (tmp_path / f).is_file()
    assert json.loads((tmp_path / "compare.json").read_text())["info"]["a"] == [1.0, 1.0]
    tiles = side_by_side([[np.zeros((4, 5, 3), np.uint8)] * 3, [np.zeros((4, 5, 3), np.uint8)]])
    assert tiles.shape == (10, 19, 3)
    alpha = np.full((H, W), 0.5, np.float32)
    alpha[3:] = 1.0
    assert coverage_mask([alpha, mask]).sum() == (H - 3) * W


def test_truth_scene_is_found_beside_the_capture(tmp_path):
    cap = tmp_path / "capture"
    (tmp_path / "capture.truth").mkdir()
    assert truth_scene_path(tmp_path / "m.disco", {"provenance": {"capture": str(cap)}}) is None
    (tmp_path / "capture.truth" / "truth.json").write_text(json.dumps({"scene_file": "scene.toml"}))
    assert truth_scene_path(tmp_path / "m.disco", {"provenance": {"capture": str(cap)}}) is None
    (tmp_path / "capture.truth" / "scene.toml").write_text("")
    assert truth_scene_path(tmp_path / "m.disco", {"provenance": {"capture": str(cap)}}) == \
        tmp_path / "capture.truth" / "scene.toml"
    assert truth_scene_path(tmp_path / "m.disco", {}) is None
