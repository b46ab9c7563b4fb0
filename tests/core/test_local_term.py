"""The second pass's local term (paper §7.1, §7.2) on the simulated pebble, against the ground truth."""
from __future__ import annotations

import json

import numpy as np
import pytest

from local_pebble import DETAIL_STRENGTH, beam_blurred_truth, gouraud, pebble_local

from disco_core.model.kernels import (FLAG_INTERPOLATED, FLAG_MEASURED, FLAG_UNSEEN, C_CLAMP, falloff)


@pytest.fixture(scope="module")
def pebble(tmp_path_factory):
    return pebble_local(tmp_path_factory)


@pytest.fixture(scope="module")
def resampled(pebble):
    from disco_core.process.resample import resample_capture

    return resample_capture(pebble["capture"])


def _chart(model):
    return np.flatnonzero(model.atlas.chart_texel.ravel())


def test_spot_table_is_the_accepted_frames(pebble, resampled):
    from disco_core.capture.dataset import CaptureDataset

    ds = CaptureDataset(pebble["capture"])
    res = resampled
    sp = res.spots
    assert len(sp["view"]) == res.stats["frames_accepted"] > 0
    # the hit points are the laser's true hits (the truth folder's, which processing never reads)
    for v in range(len(ds.views)):
        truth = np.load(pebble["dir"] / "capture.truth" / f"laser_hits_v{v:03d}.npy")
        rows = np.flatnonzero(sp["view"] == v)
        k = np.searchsorted(ds.views[v].lasers, sp["laser"][rows])
        assert np.allclose(sp["point"][rows], truth[k], atol=1e-3)
    # peaks lie where the hit projects (sub-pixel peak of the image)
    cam = ds.views[0].camera
    rows = np.flatnonzero(sp["view"] == 0)
    uv, _ = cam.project(sp["point"][rows])
    assert np.median(np.linalg.norm(uv - sp["peak_uv"][rows], axis=1)) < 0.5


def test_local_samples_are_in_the_units_of_F(pebble):
    """The example spot's samples 3-4.5 mm from the hit agree with the truth (same inversion of Eq. 1 as F's)
    and lie below F's Gouraud interpolation there by the hat averaging of F's entries."""
    m = pebble["model"]
    dg = m.diagnostics
    tex = dg["local_example_texel"].astype(np.int64)
    d, v, ok = dg["local_example_d"], dg["local_example_values"], dg["local_example_valid"].astype(bool)
    f = m.atlas.face.ravel()[tex]
    b = m.atlas.bary.reshape(-1, 3)[tex]
    # the spot's F column: light in at the hit's face, with its barycentrics
    mesh = m.mesh
    hit, face, bs = dg["local_example_point"], int(dg["local_example_face"]), dg["local_example_bary"]
    col = np.einsum("j,njc->nc", bs, np.asarray(m.F[:, mesh.faces[face], :], np.float64)) * m.F_scale
    t_int = gouraud(mesh, f, b, col)
    far = ok & (d > 3.0) & (d < 4.5)
    assert far.sum() > 50
    truth = pebble["scene"].material.rd_cross(hit[None], m.atlas.point.reshape(-1, 3)[tex][far].astype(float))[0]
    rt = np.median(v[far] / truth, axis=0)
    assert np.all((rt > 0.85) & (rt < 1.2)), rt
    # F holds hat averages of the fall-off (the prior's Galerkin entries): this close to the light point the
    # average of the convex fall-off over a hat at either end (1.8 mm edges) lies 30-50 % above its point
    # value, so the pass's samples lie below F's interpolation there, and never above it ...
    r = np.median(v[far] / t_int[far], axis=0)
    assert np.all((r > 0.6) & (r < 1.0)), r
    # ... farther out (T_rho's samples, > 4 mm, every frame) the pass's samples and F agree: away from the
    # painted patch the detail texture is 1
    ch = _chart(m)
    x = m.atlas.point.reshape(-1, 3)[ch].astype(float)
    away = np.linalg.norm(x - pebble["scene"].material.patches[0].center, axis=1) > 10
    med = np.median(m.T_rho.reshape(-1, 3)[ch][away], axis=0)
    assert np.all((med > 0.9) & (med < 1.08)), med


def test_kernels_match_the_true_near_field(pebble):
    """m(d) of measured (and of interpolated) texels against the truth blurred by the beam footprint."""
    m = pebble["model"]
    field = pebble["scene"].material
    P = m.kernel_params.reshape(-1, 8).astype(np.float64)
    fl = m.kernel_flags.ravel()
    ch = _chart(m)
    rng = np.random.default_rng(1)
    dists = np.array([0.5, 1.5, 2.0, 3.0, 4.0])
    for bit, n_pick, lo, hi in ((FLAG_MEASURED, 60, 0.8, 1.2), (FLAG_INTERPOLATED, 60, 0.75, 1.3)):
        cand = ch[(fl[ch] & bit) > 0]
        cand = cand[(fl[cand] & FLAG_UNSEEN) == 0]
        pick = rng.choice(cand, n_pick, replace=False)
        x = m.atlas.point.reshape(-1, 3)[pick].astype(float)
        n = m.atlas.normal.reshape(-1, 3)[pick].astype(float)
        truth = np.array([beam_blurred_truth(field, x[i], n[i], dists) for i in range(n_pick)])  # (k, d, 3)
        fit = falloff(dists[None, :], P[pick][:, None, :])
        ratio = np.median(fit / truth, axis=0)  # (d, 3)
        assert np.all((ratio[1:] > lo) & (ratio[1:] < hi)), (bit, ratio)
        # inside the beam the image's pixels (0.5 mm) cannot resolve the peak: looser
        assert np.all((ratio[0] > 0.6) & (ratio[0] < 1.4)), (bit, ratio[0])


def test_textures_are_finite_flagged_and_gutter_filled(pebble):
    m = pebble["model"]
    a = m.atlas
    for t in (m.kernel_params, m.correction, m.T_rho):
        assert np.all(np.isfinite(t))
    P = m.kernel_params.reshape(-1, 8)
    assert np.all(P[:, :2] <= 0) and np.all(P[:, 2:] >= 0)
    C = m.correction.reshape(-1, 3)
    assert np.all((C >= 1 / C_CLAMP - 1e-6) & (C <= C_CLAMP + 1e-6))
    ch = _chart(m)
    fl = m.kernel_flags.ravel()
    assert np.all(((fl[ch] & FLAG_MEASURED) > 0) ^ ((fl[ch] & FLAG_INTERPOLATED) > 0))
    st = pebble["stats"]["local"]["kernels"]
    assert 0.01 < st["kernel_measured_fraction"] < 0.2
    # texels no camera saw: flagged, and they still carry a usable (interpolated) kernel
    unseen = ch[(fl[ch] & FLAG_UNSEEN) > 0]
    assert unseen.size > 0 and np.all(P[unseen, 2:5].max(axis=1) > 0)
    # the unseen texels are the ones facing away from every camera: the pebble's bottom (z < 0) or far side
    assert np.mean(a.point.reshape(-1, 3)[unseen, 2]) < np.mean(a.point.reshape(-1, 3)[ch, 2])
    g = np.flatnonzero(a.gutter_texel.ravel())
    lk = a.link.ravel()[g]
    assert np.array_equal(P[g], P[lk]) and np.array_equal(m.T_rho.reshape(-1, 3)[g], m.T_rho.reshape(-1, 3)[lk])
    meta = json.loads((pebble["bundle"] / "model.json").read_text())
    assert meta["local"]["kernel_size"] == 7 and m.kernel_size == 7
    for f in ("figure8.png", "T_rho.png"):
        assert (pebble["bundle"] / "diagnostics" / f).stat().st_size > 5000


def test_kernel_interpolation_is_smooth_across_chart_seams(pebble):
    """§7.2 on the texel graph: neighbouring texels (links across seams included) have close parameters."""
    from disco_core.geometry.atlas import texel_graph

    m = pebble["model"]
    g, ids = texel_graph(m.atlas)
    P = m.kernel_params.reshape(-1, 8)[ids].astype(np.float64)
    la = np.log(np.maximum(P[:, 2:5], 1e-30))
    step = np.abs(la[g.a] - la[g.b]).max(axis=1)
    ia, ja = ids[g.a] % m.atlas.size, ids[g.a] // m.atlas.size
    ib, jb = ids[g.b] % m.atlas.size, ids[g.b] // m.atlas.size
    seam = (np.abs(ia - ib) + np.abs(ja - jb)) > 1  # an edge through a gutter link
    assert seam.sum() > 100
    assert np.median(step[seam]) < 0.1 and np.percentile(step[seam], 95) < 3 * max(np.percentile(step[~seam], 95), 0.02)


def test_no_spots_gives_default_kernels(pebble):
    from disco_core.process.local_term import LocalOptions, estimate_local
    from disco_core.process.resample import empty_spots

    m = pebble["model"]
    out = estimate_local(pebble["capture"], m.atlas, empty_spots(), np.asarray(m.F), LocalOptions(kernel_size=5))
    ch = _chart(m)
    fl = out.kernel_flags.ravel()[ch]
    assert np.all(fl & FLAG_UNSEEN) and np.all(fl & FLAG_INTERPOLATED)
    assert np.all(np.isfinite(out.kernel_params)) and np.all(out.correction == 1)
    assert np.allclose(out.T_rho.reshape(-1, 3)[ch], 1.0)


@pytest.mark.slow
def test_resume_skips_the_passes_and_global_only_is_the_backbone(pebble, tmp_path, monkeypatch):
    """A run killed while writing its bundle leaves a checkpoint of both passes, which is resumed (no
    resampling, no prior fit, no second pass); kernel_size=0 without T_rho resumes the same global term into
    the backbone's global-only bundle (no atlas), with the same F."""
    import shutil

    from disco_core.model.bundle import load_bundle
    from disco_core.process import pipeline
    from disco_core.process.local_term import LocalOptions
    from disco_core.process.pipeline import ProcessOptions, process_capture

    m = pebble["model"]
    runs = {"full": ProcessOptions(atlas_size=256, local=LocalOptions(detail_strength=DETAIL_STRENGTH)), "global": ProcessOptions(local=LocalOptions(kernel_size=0), detail=False)}

    def killed(*a, **k):
        raise KeyboardInterrupt("killed while writing the bundle")

    monkeypatch.setattr(pipeline, "write_bundle", killed)
    with pytest.raises(KeyboardInterrupt):
        process_capture(pebble["capture"], tmp_path / "full.disco", runs["full"])
    monkeypatch.undo()
    shutil.copytree(tmp_path / "full.disco.work", tmp_path / "global.disco.work")
    bundles = {}
    for name, opts in runs.items():
        out = tmp_path / f"{name}.disco"
        st = process_capture(pebble["capture"], out, opts)
        assert not {"resample", "prior_fit", "residual", "local_pass", "atlas"} & set(st["stages"])
        bundles[name] = b = load_bundle(out)
        if name == "full":
            assert b.kernel_params is not None and b.T_rho is not None and b.atlas.size == 256
        else:
            assert b.atlas is None and b.kernel_params is None and b.T_rho is None and b.kernel_size == 0
            assert json.loads((out / "model.json").read_text())["local"] is None
    assert np.array_equal(np.asarray(bundles["global"].F), np.asarray(bundles["full"].F))
    assert np.allclose(np.asarray(bundles["full"].F), np.asarray(m.F), rtol=1e-5, atol=1e-7)


def test_pool_kernels_takes_the_median_of_measured_texels_only():
    """Pooling (LocalOptions.kernel_pooling = "global"): the median of the MEASURED texels (alphas linear,
    c in log) replaces every texel's parameters; empty texels stay empty; nothing measured: unchanged."""
    from disco_core.model.kernels import FLAG_INTERPOLATED, FLAG_MEASURED
    from disco_core.process.local_term import pool_kernels

    S = 4
    params = np.zeros((S, S, 8), np.float32)
    flags = np.zeros((S, S), np.uint8)
    truth = np.array([-0.6, -4.0, 0.1, 0.08, 0.06, 0.5, 0.4, 0.3])
    for i, f in enumerate([0.5, 1.0, 2.0]):  # three measured texels around the truth (c x 0.5, 1, 2)
        params[0, i] = np.r_[truth[:2] * [1.0, 1.0 + 0.1 * (i - 1)], truth[2:] * f]
        flags[0, i] = FLAG_MEASURED
    params[1, 1] = np.r_[-5.0, -9.0, [9.0] * 6]  # an outlier that was interpolated, not measured
    flags[1, 1] = FLAG_INTERPOLATED
    out, med = pool_kernels(params, flags)
    assert np.allclose(med, truth, rtol=1e-6)
    assert np.allclose(out[1, 1], truth, rtol=1e-6) and np.allclose(out[0, 2], truth, rtol=1e-6)
    assert np.all(out[3, 3] == 0)  # an empty texel stays empty
    same, none = pool_kernels(params, np.zeros_like(flags))
    assert none == [] and np.array_equal(same, params)


def test_shrink_correction_is_a_power_in_log_and_never_breaks():
    """LocalOptions.correction_strength: C^s (1 = the paper's C, 0 = none); bad values become 1."""
    from disco_core.errors import InputError
    from disco_core.process.local_term import LocalOptions, shrink_correction

    C = np.array([[4.0, 0.25, 1.0], [0.0, np.nan, np.inf]], np.float32)
    np.testing.assert_allclose(shrink_correction(C, 0.5)[0], [2.0, 0.5, 1.0], rtol=1e-6)
    np.testing.assert_allclose(shrink_correction(C, 1.0)[0], C[0], rtol=1e-6)
    assert np.all(shrink_correction(C, 0.0) == 1) and np.all(shrink_correction(C, 0.5)[1] == 1)
    assert LocalOptions().correction_strength == 0.5
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(InputError, match="correction_strength"):
            LocalOptions(correction_strength=bad).check()
