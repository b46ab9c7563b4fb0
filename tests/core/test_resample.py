"""Resampling into F (paper §6.1) against ground truth.

Synthetic captures are rendered here from a known :class:`MaterialField`: a sphere, one camera, a
projector aimed at known surface points; every pixel's value is Eq. 1 evaluated at the pixel's own
surface point. F must reproduce the truth: the confidence- and barycentric-weighted mean of the
true R_d(x_s, x_r) over the spots s whose triangle holds vertex k. These tests pin the paper's point
look-up (``sampling="bilinear"``), whose truth is the value at x_r; the default hat projection is tested
against its own truth (the hat average over the fan) in ``test_hat_sampling``.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from disco_core.capture.dataset import CaptureDataset, CaptureWriter, View
from disco_core.geometry.frames import Camera, intrinsics, look_at, projector_looking_at
from disco_core.geometry.mesh import interpolated_normals, make_mesh
from disco_core.geometry.raycast import barycentric, first_hits
from disco_core.optics.dipole import Material
from disco_core.optics.fresnel import fresnel_transmittance
from disco_core.process.resample import ResampleOptions, resample_capture
from disco_core.process.resample_bench import bench_resampling
from disco_core.simulate.material_field import MaterialField, Patch, Veins

ETA, VPR = 1.3, 50.0
POWER = np.array([10.0, 8.0, 12.0])
WB = np.array([1.0, 1.25, 0.8])
CAM_POS = np.array([90.0, 0.0, 0.0])
PROJ_POS = np.array([25.0, 85.0, 12.0])
W, H = 160, 128


@pytest.fixture(scope="module")
def sphere():
    s = trimesh.creation.icosphere(subdivisions=3, radius=15.0)
    return make_mesh(np.asarray(s.vertices), np.asarray(s.faces), "sphere")


@pytest.fixture(scope="module")
def field():
    """Marble with a soft painted patch and weak veins: heterogeneous, smooth at the pixel scale."""
    return MaterialField(Material.named("marble"),
                         veins=(Veins(Material.named("skin2"), np.array([0.0, 0.6, 0.8]), period_mm=30.0,
                                      width_mm=6.0, warp_mm=0.0, strength=0.15),),
                         patches=(Patch(np.array([12.0, 6.0, 6.0]), 6.0, np.array([0.6, 0.45, 0.3]), 4.0),),
                         eta=ETA)


def _camera():
    R, t = look_at(CAM_POS, [0.0, 0.0, 0.0])
    return Camera(intrinsics(W, H, 30.0), R, t, W, H)


#: the synthetic frames hold no glints: no specular rejection in the accuracy tests (tested separately)
NO_SPEC = dict(specular_reject_deg=0.0)


def render_capture(root, mesh, field, targets, noise=0.0, storage="float", seed=0, glint=0.0, clip=False):
    """Write a one-view capture whose lasers aim at ``targets (k, 3)``; returns the truth per laser.

    ``noise``: Gaussian read noise (frame units), clipped at 0 afterwards when ``clip`` (a camera without
    a black-level offset: the LARS model of the virtual rig). ``glint``: add a Gaussian glint (sigma 1 px, ``glint`` times the frame's peak) at the spot of every
    laser whose mirror direction lies within 10 degrees of the camera."""
    cam = _camera()
    proj = projector_looking_at(PROJ_POS, [0.0, 0.0, 0.0])
    grid = proj.deflections_towards(targets)
    o, d = cam.all_pixel_rays()
    hit, face, xp, bp = first_hits(mesh, o, d)
    pix = np.flatnonzero(hit)
    # the smooth surface's shading normals (the project's convention) at every pixel and laser hit
    cos_o = np.clip(-np.einsum("ij,ij->i", d[pix], interpolated_normals(mesh, face[pix], bp[pix])), 0, 1)
    ft_o = fresnel_transmittance(cos_o, ETA)
    ro, rd = proj.rays(grid)
    lh, lf, lp, lb = first_hits(mesh, ro, rd)
    assert lh.all()
    ln = interpolated_normals(mesh, lf, lb)
    cos_i = np.clip(-np.einsum("ij,ij->i", rd, ln), 0, 1)
    ft_i = fresnel_transmittance(cos_i, ETA)
    rd_true = field.rd_cross(lp, xp[pix])  # (k, m, 3)
    mirror = rd + 2 * cos_i[:, None] * ln
    to_c = CAM_POS - lp
    shiny = np.einsum("ij,ij->i", mirror, to_c / np.linalg.norm(to_c, axis=1)[:, None]) > np.cos(np.radians(10))
    guv, _ = cam.project(lp)
    vv, uu = np.mgrid[0:H, 0:W]
    rng = np.random.default_rng(seed)
    wr = CaptureWriter(root, storage, "none")
    wr.write_static(mesh, grid)
    lit = wr.write_lit(0, np.zeros((H, W, 3), np.float32))
    for c, name in enumerate("rgb"):
        for j in range(len(grid)):
            img = np.zeros(H * W)
            img[pix] = VPR * ft_o / np.pi * rd_true[j, :, c] * ft_i[j] * POWER[c] / WB[c]
            if glint and shiny[j]:
                g = np.exp(-0.5 * ((uu - guv[j, 0]) ** 2 + (vv - guv[j, 1]) ** 2)).ravel()
                img += glint * img.max() * g
            if noise:
                img += rng.normal(0.0, noise, img.shape)
            if clip:
                np.maximum(img, 0.0, out=img)
            wr.write_frame(0, name, j, img.reshape(H, W).astype(np.float32), t_s=0.0)
    view = View(0, 0, 0.0, cam, proj, np.arange(len(grid), dtype=np.int64), lit)
    wr.write_manifest({"units": "mm", "mesh": "mesh.ply", "laser_grid": "laser_grid.npy",
                       "lasers": [{"name": n, "wavelength_nm": w, "power_mw": float(p)}
                                  for n, w, p in zip("rgb", (635, 532, 476), POWER)],
                       "views": [view.to_dict()], "eta": ETA, "value_per_radiance": VPR,
                       "white_balance": WB.tolist(), "beam_radius_mm": 0.0,
                       "frame_storage": {"dtype": storage, "compression": "none"}})
    wr.close()
    return {"point": lp, "face": lf, "bary": barycentric(mesh, lf, lp), "cos_i": cos_i, "shiny": shiny,
            "ft_i": ft_i}


def _truth_F(mesh, field, truth, sel, rows):
    """The weighted mean of the true R_d over the spots ``sel`` (weights cos_i * b_j), (len(rows), N, 3)."""
    N = mesh.n_vertices
    Wm = np.zeros((len(sel), N))
    fv = mesh.faces[truth["face"][sel]]
    w = truth["cos_i"][sel, None] * truth["bary"][sel]
    np.add.at(Wm, (np.repeat(np.arange(len(sel)), 3), fv.ravel()), w.ravel())
    rd = field.rd_cross(truth["point"][sel], mesh.vertices[rows])  # (s, R, 3)
    den = Wm.sum(0)
    num = np.einsum("sk,src->rkc", Wm, rd)
    return np.where(den[None, :, None] > 0, num / np.maximum(den, 1e-300)[None, :, None], 0.0), den > 0


@pytest.fixture(scope="module")
def scene_targets(sphere):
    """Face centroids seen well by camera and projector, plus hidden and grazing spots."""
    V, F = sphere.vertices, sphere.faces
    cen = V[F].mean(1)
    fn = sphere.face_normals

    def cosd(pos):
        to = pos - cen
        return np.einsum("ij,ij->i", fn, to / np.linalg.norm(to, axis=1)[:, None])

    cc, cp = cosd(CAM_POS), cosd(PROJ_POS)
    rng = np.random.default_rng(5)
    good = rng.choice(np.flatnonzero((cc > 0.45) & (cp > 0.45)), 40, replace=False)
    hidden_c = np.flatnonzero((cp > 0.3) & (cc < -0.25))
    # hidden spots far from every good face
    dist = np.linalg.norm(cen[hidden_c][:, None] - cen[good][None], axis=2).min(1)
    hidden = hidden_c[dist > 6.0][:4]
    grazing = np.flatnonzero((cp > 0.05) & (cp < 0.13) & (cc > 0.4))[:2]
    faces = np.concatenate([good, hidden, grazing])
    kinds = np.array(["good"] * len(good) + ["hidden"] * len(hidden) + ["grazing"] * len(grazing))
    assert len(hidden) >= 2 and len(grazing) >= 1
    return cen[faces], kinds


@pytest.fixture(scope="module")
def capture(tmp_path_factory, sphere, field, scene_targets):
    root = tmp_path_factory.mktemp("cap") / "capture"
    pts, kinds = scene_targets
    truth = render_capture(root, sphere, field, pts)
    return root, truth, kinds


@pytest.fixture(scope="module")
def resampled(capture):
    root, _, _ = capture
    return resample_capture(CaptureDataset(root), ResampleOptions(sampling="bilinear", batch=16,
                                                                  specular_reject_deg=0.0))


def test_recovers_true_rd_far_from_the_spot(capture, resampled, sphere, field):
    root, truth, kinds = capture
    res = resampled
    good = np.flatnonzero(kinds == "good")
    rows = np.flatnonzero(res.observed.any(1))
    Ft, has = _truth_F(sphere, field, truth, good, rows)
    cols = np.flatnonzero(has)
    assert np.array_equal(np.flatnonzero(res.lit), cols)  # exactly the good spots' vertices are lit
    obs = res.observed[np.ix_(rows, cols)]
    d = np.linalg.norm(sphere.vertices[rows][:, None] - sphere.vertices[cols][None], axis=2)
    far = obs & (d > 3.0)
    assert far.sum() > 5000
    got = res.F[np.ix_(rows, cols)][far]
    tru = Ft[:, cols][far]
    rel = np.abs(got / tru - 1)
    # measured: median 0.3 %, p99 1.4 %, max 4 % (log-space look-up on surface-exact stencils, sub-pixel hits)
    assert np.median(rel) < 0.01
    assert np.percentile(rel, 99) < 0.03
    # across the dynamic range: the weakest decade of observed values is recovered as well as the strongest
    span = tru.max() / tru.min()
    assert span > 1e6, span
    weak = tru < tru.min() * 10
    assert np.median(rel[weak]) < 0.02


def test_hits_rejections_and_stats(capture, resampled):
    root, truth, kinds = capture
    st = resampled.stats
    n = len(kinds)
    assert st["frames_read"] == 3 * n
    # hidden spots are rejected (not visible or inconsistent with the projector), grazing ones too
    n_hidden = int((kinds == "hidden").sum())
    assert st["rejected_not_visible"] + st["rejected_hit_mismatch"] == 3 * n_hidden
    assert st["rejected_grazing"] == 3 * int((kinds == "grazing").sum())
    assert st["frames_accepted"] == 3 * int((kinds == "good").sum())
    # camera-derived hit points against the true hits (= the projector's prediction here)
    assert st["hit_error_p95_mm"] < 0.5
    assert st["hit_error_mean_mm"] < 0.25
    for k in ("decode_s", "process_s", "precompute_s", "finish_s"):
        assert st[k] >= 0
    res = resampled
    for a in (res.F, res.weight, res.row_confidence):
        assert np.all(np.isfinite(a))
    assert res.F.dtype == np.float32 and res.F.shape == (642, 642, 3)
    assert res.weight.shape == (642, 642) and res.observed.dtype == bool
    assert np.all(res.F >= 0)
    assert np.array_equal(res.observed, res.weight > 0)


def test_hidden_spots_used_when_asked(capture, sphere, field):
    root, truth, kinds = capture
    res = resample_capture(CaptureDataset(root), ResampleOptions(sampling="bilinear", use_hidden_spots=True,
                                                                 **NO_SPEC))
    hid = np.flatnonzero(kinds == "hidden")
    assert res.stats["hidden_used"] == 3 * len(hid)
    hv = np.unique(sphere.faces[truth["face"][hid]])
    assert res.lit[hv].all()
    sel = np.flatnonzero(kinds != "grazing")
    rows = np.flatnonzero(res.observed.any(1))
    Ft, _ = _truth_F(sphere, field, truth, sel, rows)
    obs = res.observed[np.ix_(rows, hv)]
    rel = np.abs(res.F[np.ix_(rows, hv)][obs] / Ft[:, hv][obs] - 1)
    assert obs.sum() > 100 and np.median(rel) < 0.01


@pytest.mark.parametrize("where", ["vertex", "edge", "grazing"])
def test_single_spot_barycentrics_and_confidences(tmp_path, sphere, field, where):
    """One laser spot on a vertex, on an edge midpoint, or at an oblique angle: F's column(s) hold the true
    R_d from the spot, the weights are conf_view * cos_i * b_j."""
    V = sphere.vertices
    n = V / 15.0

    def cosv(pos):
        to = pos - V
        return np.einsum("ij,ij->i", n, to / np.linalg.norm(to, axis=1, keepdims=True))

    cc, cp = cosv(CAM_POS), cosv(PROJ_POS)
    if where == "vertex":
        k = int(np.flatnonzero((cc > 0.6) & (cp > 0.6))[0])
        target, expect = V[k], {k: 1.0}
    elif where == "edge":
        ok = (cc > 0.6) & (cp > 0.6)
        e = sphere.edges[ok[sphere.edges].all(1)][0]
        target, expect = V[e].mean(0), {int(e[0]): 0.5, int(e[1]): 0.5}
    else:
        k = int(np.flatnonzero((cp > 0.3) & (cp < 0.4) & (cc > 0.6))[0])
        f = int(np.flatnonzero((sphere.faces == k).any(1))[0])
        target = V[sphere.faces[f]].mean(0)
        expect = {int(j): 1.0 / 3.0 for j in sphere.faces[f]}
    truth = render_capture(tmp_path / "c", sphere, field, target[None])
    res = resample_capture(CaptureDataset(tmp_path / "c"), ResampleOptions(sampling="bilinear", hit_source="projector",
                                                                           **NO_SPEC))
    assert res.stats["frames_accepted"] == 3
    assert sorted(np.flatnonzero(res.lit).tolist()) == sorted(expect)
    from disco_core.process.precompute import precompute_view

    ds = CaptureDataset(tmp_path / "c")
    pre = precompute_view(ds, ds.views[0], sphere)
    rows = pre.idx
    rd = field.rd_cross(truth["point"], V[rows])[0]  # (R, 3)
    far = np.linalg.norm(V[rows] - truth["point"][0], axis=1) > 3.0
    cos_i = truth["cos_i"][0]  # the shading normal is unique even on a vertex or an edge
    for j, b in expect.items():
        assert np.allclose(res.weight[rows, j], pre.conf[rows] * cos_i * b, rtol=1e-4)
        rel = np.abs(res.F[rows, j][far] / rd[far] - 1)
        assert np.median(rel) < 0.01 and np.percentile(rel, 99) < 0.03


def test_noise_keeps_f_finite_non_negative_and_unbiased(tmp_path, sphere, field, scene_targets):
    pts, kinds = scene_targets
    good = np.flatnonzero(kinds == "good")
    sigma = 2e-5
    truth = render_capture(tmp_path / "n", sphere, field, pts[good], noise=sigma, seed=3)
    res = resample_capture(CaptureDataset(tmp_path / "n"), ResampleOptions(sampling="bilinear", noise_floor=sigma,
                                                                           **NO_SPEC))
    assert np.all(np.isfinite(res.F)) and np.all(res.F >= 0)
    assert res.stats["frames_accepted"] == 3 * len(good)
    rows = np.flatnonzero(res.observed.any(1))
    Ft, has = _truth_F(sphere, field, truth, np.arange(len(good)), rows)
    cols = np.flatnonzero(has)
    obs = res.observed[np.ix_(rows, cols)]
    d = np.linalg.norm(sphere.vertices[rows][:, None] - sphere.vertices[cols][None], axis=2)
    tru, got = Ft[:, cols], res.F[np.ix_(rows, cols)]
    # frame value of the true signal; where it is far above the noise the estimate is still accurate
    value = tru.min(-1) * VPR * POWER.min() / WB.max() / np.pi * 0.8  # a lower bound of the frame value
    strong = obs & (d > 3.0) & (value > 100 * sigma)
    assert strong.sum() > 1000
    assert np.median(np.abs(got[strong] / tru[strong] - 1)) < 0.02
    # where the signal is below the noise, F is clamped at 0 but stays observed
    assert (res.observed & (res.F.min(axis=2) == 0)).any()


def test_clipped_read_noise_is_censored_not_averaged(tmp_path, sphere, field, scene_targets):
    """Read noise clipped at 0 (the virtual rig's camera) is rectified: ``E[max(0, n)] = 0.4 sigma``. Far from
    the spot, where R_d is orders of magnitude below the noise, the paper's plain mean (``censor=False``)
    reads that bias as signal; censored, those entries are observed zeros, which hole filling holds at its
    floor instead of the noise. Entries above the noise keep their unbiased means. Against the true R_d."""
    from disco_core.process.holefill import fill_holes

    pts, kinds = scene_targets
    good = np.flatnonzero(kinds == "good")
    sigma = 2e-3  # frame units
    truth = render_capture(tmp_path / "c", sphere, field, pts[good], noise=sigma, seed=4, clip=True)
    ds = CaptureDataset(tmp_path / "c")
    on = resample_capture(ds, ResampleOptions(sampling="bilinear", **NO_SPEC))
    off = resample_capture(ds, ResampleOptions(sampling="bilinear", censor=False, **NO_SPEC))
    assert off.censored is None and on.censored.shape == on.observed.shape
    assert on.stats["noise_sigma_median"] == pytest.approx(sigma, rel=0.1)  # from the clipped background
    rows = np.flatnonzero(on.observed.any(1))
    Ft, has = _truth_F(sphere, field, truth, np.arange(len(good)), rows)
    cols = np.flatnonzero(has)
    tru = Ft[:, cols]
    obs = on.observed[np.ix_(rows, cols)]
    assert np.array_equal(obs, off.observed[np.ix_(rows, cols)])
    # one sample's noise in R_d units, sigma pi wb / (vpr F_t,o F_t,i P): bounds over the transmittances
    s_lo = (sigma * np.pi * WB / (VPR * POWER)).min()
    s_hi = s_lo / 0.6
    d = np.linalg.norm(sphere.vertices[rows][:, None] - sphere.vertices[cols][None], axis=2)
    below = obs[..., None] & (tru < 0.02 * s_lo)  # per channel
    above = (obs & (d > 3.0))[..., None] & (tru > 10 * s_hi)
    assert below.sum() > 1000 and above.sum() > 1000
    got_on, got_off = on.F[np.ix_(rows, cols)], off.F[np.ix_(rows, cols)]
    # the plain mean reads the rectified noise: measured median 52x the truth, mean 0.53 s_lo
    assert np.median(got_off[below] / tru[below]) > 30 and got_off[below].mean() > 0.1 * s_lo
    # censored: zeros (measured: all of them); an entry is flagged when all three channels are
    assert np.mean(got_on[below] == 0) > 0.99
    assert np.array_equal(on.censored, on.observed & (on.F == 0).all(axis=2))
    assert on.censored.any()
    # above the noise nothing changes, and the means are unbiased (measured: median |error| 1.1 %, mean 0.3 %)
    assert np.all(got_on[above] > 0) and np.array_equal(got_on[above], got_off[above])
    rel = got_on[above] / tru[above] - 1
    assert np.median(np.abs(rel)) < 0.02 and abs(np.mean(rel)) < 0.01
    # hole filling holds the censored entries at its floor: far below the noise (not NaN, not the noise;
    # measured p99 8e-5 s_lo)
    filled = fill_holes(on.F, on.observed, on.lit, sphere, weight=on.weight).F[np.ix_(rows, cols)]
    assert np.all(np.isfinite(filled))
    assert np.percentile(filled[below], 99) < 0.02 * s_lo
    # the far field's flux (observed entries beyond 12 mm, where most of the truth is below the noise here):
    # censored, no noise is added and what is above the threshold is kept (measured 0.13 of the truth, the
    # truth above 3 sigmas 0.12); the plain mean adds the rectified noise (measured 1.7x the truth)
    far = (obs & (d > 12.0))[..., None] & np.ones(3, bool)
    flux = lambda F, m=far: float(F[m].sum())
    strong = far & (tru > 3.0 * s_hi)
    assert 0.9 * flux(tru, strong) < flux(filled) < 1.05 * flux(tru)
    assert flux(got_off) > 1.5 * flux(tru)


def test_noise_sigma_from_clipped_and_symmetric_backgrounds():
    from disco_core.process.sampling import estimate_sigma

    rng = np.random.default_rng(0)
    n = rng.normal(0.0, 0.01, (16, 40, 50)).astype(np.float32)
    bg = np.arange(0, 2000, 3)
    assert estimate_sigma(n, bg) == pytest.approx(0.01, rel=0.03)
    assert estimate_sigma(np.maximum(n, 0), bg) == pytest.approx(0.01, rel=0.03)  # the camera clips at 0
    assert estimate_sigma(n, bg[:10]) == 0.0


def test_glints_are_rejected_near_the_spot(tmp_path, sphere, field):
    """A glint (the laser's mirror reflection reaching the camera) spoils the samples next to the spot:
    with the default rejection F there is right; without it, it is far too high."""
    x = np.array([15.0, 0.0, 0.0])
    for _ in range(50):  # the sphere point whose mirror direction points at the camera
        nrm = (CAM_POS - x) / np.linalg.norm(CAM_POS - x) + (PROJ_POS - x) / np.linalg.norm(PROJ_POS - x)
        x = 15.0 * nrm / np.linalg.norm(nrm)
    targets = np.vstack([x, x + np.array([0.0, 0.0, 0.8])])
    truth = render_capture(tmp_path / "g", sphere, field, targets, glint=50.0)
    assert truth["shiny"].all()
    rows_near = np.flatnonzero(np.linalg.norm(sphere.vertices - x, axis=1) < 2.5)
    out = {}
    for deg in (25.0, 0.0):
        res = resample_capture(CaptureDataset(tmp_path / "g"),
                               ResampleOptions(sampling="bilinear", specular_reject_deg=deg, specular_radius_mm=4.0))
        rows = np.flatnonzero(res.observed.any(1))
        Ft, has = _truth_F(sphere, field, truth, np.arange(2), rows)
        obs = res.observed[np.ix_(rows, np.flatnonzero(has))]
        out[deg] = (res, rows, Ft[:, has], obs)
    res, rows, Ft, obs = out[25.0]
    assert res.stats["specular_frames"] == 6 and res.stats["samples_rejected_specular"] > 0
    near = np.isin(rows, rows_near)
    assert not obs[near].any()  # rejected near the spot
    rel = np.abs(res.F[np.ix_(rows, np.flatnonzero(res.lit))][obs] / Ft[obs] - 1)
    assert np.median(rel) < 0.01
    res0, rows0, Ft0, obs0 = out[0.0]
    near0 = np.isin(rows0, rows_near)
    spoiled = res0.F[np.ix_(rows0, np.flatnonzero(res0.lit))][near0] / Ft0[near0]
    assert spoiled.max() > 3.0  # the glint makes the entries next to the spot several times too high


def test_batching_and_memory_mapping_do_not_change_f(capture, resampled, tmp_path):
    root, _, _ = capture
    res = resample_capture(CaptureDataset(root), ResampleOptions(sampling="bilinear", batch=256, **NO_SPEC),
                           workdir=tmp_path / "work")
    assert (tmp_path / "work" / "F.npy").is_file()
    assert np.allclose(res.F, resampled.F, rtol=1e-5, atol=0)
    assert np.allclose(res.weight, resampled.weight, rtol=1e-5, atol=0)
    assert np.array_equal(res.lit, resampled.lit)


def test_bench_and_options(capture):
    root, _, _ = capture
    b = bench_resampling(CaptureDataset(root))
    assert b["frames"] == b["stats"]["frames_read"]
    assert b["ratio"] > 0 and b["decode_fps"] > 0
    with pytest.raises(Exception, match="hit_source"):
        resample_capture(CaptureDataset(root), ResampleOptions(sampling="bilinear", hit_source="oracle"))
    calls = []
    resample_capture(CaptureDataset(root), ResampleOptions(sampling="bilinear", batch=32),
                     progress=lambda i, n: calls.append((i, n)))
    assert calls[-1][0] == calls[-1][1] == b["frames"]
    m = json.loads((root / "manifest.json").read_text())
    assert m["white_balance"] == WB.tolist()


SMALL_SCENE = """
schema_version = 1
name = "cow-small"
seed = 3
effects = ["fresnel", "specular"]
[mesh]
path = "package:spot.ply"
unit = "m"
up = "y"
target_size_mm = 60.0
center = true
[material]
base = "marble"
eta = 1.3
[[material.patches]]
center = [14.0, -8.0, 24.0]
radius_mm = 6.0
transmission = [0.30, 0.12, 0.05]
edge_mm = 3.0
[rig]
turntable_deg = [0.0]
[rig.camera]
width = 160
height = 128
fov_x_deg = 34.0
[[rig.cameras]]
position = [170.0, -60.0, 55.0]
target = [0.0, 0.0, 28.0]
[rig.projector]
position = [190.0, 25.0, 80.0]
target = [0.0, 0.0, 28.0]
grid_step_mm = 3.5
beam_radius_mm = 1.0
"""


def test_simulated_capture_matches_the_material_field(tmp_path):
    """The virtual rig (one view of the demo cow, 423 half-float frames with glints): observed F
    entries 5-20 mm off the diagonal against ``scene.material.rd_cross`` at the true laser hits.

    Measured (this scene): median |error| 0.3 %, p90 2-3 % with the paper's peak back-projection (p99
    16-28 %: hit errors up to ~1.5 mm at grazing views); with the projector's rays p90 1.3-1.8 %, p99 2.5-5 %.
    """
    from disco_core.geometry.raycast import visible_from
    from disco_core.simulate.rig import simulate_capture
    from disco_core.simulate.scene import load_scene

    (tmp_path / "s.toml").write_text(SMALL_SCENE)
    scene = load_scene(tmp_path / "s.toml")
    simulate_capture(scene, tmp_path / "cap")
    ds = CaptureDataset(tmp_path / "cap")
    mesh = ds.mesh
    hits = np.load(tmp_path / "cap.truth" / "laser_hits_v000.npy")
    faces = np.load(tmp_path / "cap.truth" / "laser_faces_v000.npy")
    view = ds.views[0]
    bary = barycentric(mesh, faces, hits)
    nrm = interpolated_normals(mesh, faces, bary)
    to_p = view.projector.position - hits
    cos_i = np.einsum("ij,ij->i", nrm, to_p / np.linalg.norm(to_p, axis=1)[:, None])
    seen = visible_from(mesh, hits, view.camera.center, normals=nrm) & (cos_i > np.cos(np.radians(80)))
    truth = {"point": hits, "face": faces, "bary": bary, "cos_i": cos_i}
    for source, p90_max, p99_max in (("peak", 0.05, 0.5), ("projector", 0.03, 0.08)):
        res = resample_capture(ds, ResampleOptions(sampling="bilinear", hit_source=source))
        assert res.stats["frames_read"] == 3 * len(hits)
        assert res.stats["frames_accepted"] > 0.85 * 3 * seen.sum()
        rows, cols = np.flatnonzero(res.observed.any(1)), np.flatnonzero(res.lit)
        Ft, _ = _truth_F(mesh, scene.material, truth, np.flatnonzero(seen), rows)
        Ft = Ft[:, cols]
        d = np.linalg.norm(mesh.vertices[rows][:, None] - mesh.vertices[cols][None], axis=2)
        value = Ft * scene.camera_model.value_per_radiance * 10.0 * 0.8 / np.pi  # frame value (lower bound)
        m = res.observed[np.ix_(rows, cols)][..., None] & ((d > 5) & (d < 20))[..., None] & (value > 1e-2)
        rel = np.abs(res.F[np.ix_(rows, cols)][m] / Ft[m] - 1)
        assert m.sum() > 20000
        assert np.median(rel) < 0.01
        assert np.percentile(rel, 90) < p90_max and np.percentile(rel, 99) < p99_max
        assert np.all(np.isfinite(res.F)) and np.all(res.F >= 0)
