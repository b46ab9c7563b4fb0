"""The virtual rig against ground truth: geometry (icosphere), the material field, the camera model."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from disco_core.capture.dataset import CaptureDataset
from disco_core.errors import InputError, SchemaError
from disco_core.geometry.frames import Camera, intrinsics, look_at, projector_looking_at, rot_z
from disco_core.geometry.mesh import interpolated_normals
from disco_core.geometry.raycast import first_hits, visible_from
from disco_core.optics.fresnel import fresnel_transmittance
from disco_core.simulate import effects as fx
from disco_core.simulate import rig
from disco_core.simulate.lit_image import rd_weighted_sum
from disco_core.simulate.rig import laser_grid, simulate_capture
from disco_core.simulate.scene import CameraModel, default_scene_path, load_scene

SCENE = """
schema_version = 1
name = "ball"
seed = 3
effects = {effects}

[mesh]
path = "{mesh}"
unit = "mm"

[material]
base = "{material}"
eta = 1.3
{extra}

[rig]
turntable_deg = {angles}
frame_storage = "float"
frame_compression = "none"

[rig.camera]
width = 64
height = 48
fov_x_deg = 30.0

[[rig.cameras]]
position = [120.0, -30.0, 20.0]
target = [0.0, 0.0, 0.0]
{cam2}

[rig.projector]
position = [130.0, 20.0, 30.0]
target = [0.0, 0.0, 0.0]
grid_step_mm = 4.0
beam_radius_mm = 1.0

[rig.lasers]
power_mw = [10.0, 8.0, 6.0]

[rig.camera_model]
full_scale = {full_scale}
read_noise = 1.0
photons_at_full_scale = 1e7

[rig.drift]
amplitude = 0.2
period_s = 30.0
"""

CAM2 = """[[rig.cameras]]
position = [60.0, 100.0, 60.0]
target = [0.0, 0.0, 0.0]"""


@pytest.fixture(scope="module")
def ball_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("ball")
    trimesh.creation.icosphere(subdivisions=2, radius=15.0).export(d / "ball.ply")
    return d


def make_scene(d: Path, effects=(), angles=(0.0, 90.0), cam2=False, full_scale=20.0, material="marble",
               extra="", name="scene.toml"):
    text = SCENE.format(effects=json.dumps(list(effects)), mesh="ball.ply", angles=json.dumps(list(angles)),
                        cam2=CAM2 if cam2 else "", full_scale=full_scale, material=material, extra=extra)
    p = d / name
    p.write_text(text)
    return load_scene(p)


def run(scene, d: Path, tag: str, **kw):
    out = d / tag
    stats = simulate_capture(scene, out, **kw)
    return CaptureDataset(out), Path(str(out) + ".truth"), stats


def expected_radiance(scene, view, laser_hit, fresnel: bool):
    """Ground truth of paper Eq. 1 at every pixel, from the geometry and the material field alone."""
    cam = view.camera
    o, d = cam.all_pixel_rays()
    hit, face, pt, bary = first_hits(scene.mesh, o, d)
    n = interpolated_normals(scene.mesh, np.where(hit, face, 0), bary)
    ft_o = fresnel_transmittance(np.clip(-np.einsum("ij,ij->i", d, n), 0, 1), scene.material.eta) if fresnel else np.ones(len(d))
    ld = laser_hit - view.projector.position
    ld /= np.linalg.norm(ld)
    _, lf, _, lb = first_hits(scene.mesh, view.projector.position[None], ld[None])
    ft_i = (fresnel_transmittance(-ld @ interpolated_normals(scene.mesh, lf, lb)[0], scene.material.eta)
            if fresnel else 1.0)
    rd = scene.material.rd_cross(laser_hit[None], pt[hit])[0]  # (m, 3)
    L = np.zeros((len(d), 3))
    L[hit] = ft_o[hit, None] / np.pi * rd * ft_i * scene.laser_power_mw[None, :]
    return L.reshape(cam.height, cam.width, 3), hit.reshape(cam.height, cam.width)


# ------------------------------------------------------------------------------------------ radiometry

@pytest.mark.parametrize("per_colour", [False, True])
def test_frames_equal_eq1_at_every_pixel_without_noise(ball_dir, monkeypatch, per_colour):
    if per_colour:  # the bounded-memory path: response evaluated per colour and batch
        monkeypatch.setattr(rig, "_RESPONSE_BYTES", 0)
    scene = make_scene(ball_dir, effects=["fresnel"],
                       extra='[[material.veins]]\nmaterial = "skin1"\ndirection = [1.0, 0.3, 0.0]\nperiod_mm = 9.0'
                             '\n[[material.cracks]]\npoint = [0.0, 0.0, 5.0]\nnormal = [0.0, 0.2, 1.0]\nradius_mm = 12.0')
    ds, truth, stats = run(scene, ball_dir, f"eq1_{per_colour}")
    assert stats["noise_draws"] == 0
    vpr = ds.manifest.value_per_radiance
    assert ds.manifest.eta == 1.3 and list(ds.manifest.white_balance) == [1, 1, 1]
    hits = np.load(truth / "laser_hits_v001.npy")
    v = ds.views[1]
    for j in (0, len(v.lasers) // 2, len(v.lasers) - 1):
        L, obj = expected_radiance(scene, v, hits[j], fresnel=True)
        # the truth hit point is where the grid ray of this laser meets the mesh
        o, d = v.projector.rays(ds.manifest.laser_grid[v.lasers[j]][None])
        assert np.allclose(first_hits(scene.mesh, o, d)[2][0], hits[j], atol=1e-9)
        for c, color in enumerate("rgb"):
            f = ds.read_frames(1, color, [v.lasers[j]])[0]
            assert np.all(f[~obj] == 0)
            far = obj & (L[..., c] > 1e-8 * L[..., c].max())
            assert far.sum() > 100
            np.testing.assert_allclose(f[far], vpr * L[..., c][far], rtol=2e-4)


def test_peak_is_at_the_projected_hit_point(ball_dir):
    scene = make_scene(ball_dir, effects=["fresnel", "beam_footprint"])
    ds, truth, _ = run(scene, ball_dir, "peak")
    for vi, v in enumerate(ds.views):
        hits = np.load(truth / f"laser_hits_v{vi:03d}.npy")
        faces = np.load(truth / f"laser_faces_v{vi:03d}.npy")
        assert hits.shape == (len(v.lasers), 3) and faces.shape == (len(v.lasers),)
        assert np.all(np.abs(np.linalg.norm(hits, axis=1) - 14.8) < 0.25)  # on the (faceted) sphere
        vis = visible_from(scene.mesh, hits, v.camera.center, scene.mesh.face_normals[faces])
        uv, _ = v.camera.project(hits)
        fr = ds.read_frames(vi, "g", v.lasers)
        peak = np.array([np.unravel_index(np.argmax(f), f.shape)[::-1] for f in fr])
        # where camera and laser see the surface frontally; at grazing angles the glow's peak shifts
        n = scene.mesh.face_normals[faces]
        front = vis.copy()
        for eye in (v.camera.center, v.projector.position):
            to = eye - hits
            front &= np.einsum("ij,ij->i", n, to / np.linalg.norm(to, axis=1, keepdims=True)) > 0.6
        err = np.linalg.norm(peak - uv, axis=1)
        assert front.sum() >= 5 and np.all(err[front] < 1.0), err[front]
        assert np.median(err[vis]) < 0.8


# ------------------------------------------------------------------------------------------ geometry

def test_view_pose_convention_round_trip(ball_dir):
    scene = make_scene(ball_dir, angles=(0.0, 30.0, 200.0), cam2=True)
    ds, truth, _ = run(scene, ball_dir, "poses", max_views=6)
    rng = np.random.default_rng(1)
    x = rng.normal(0, 10, (20, 3))
    cs = scene.cameras
    K = intrinsics(64, 48, 30.0)
    lab_proj = projector_looking_at(scene.projector_position, scene.projector_target)
    for vi, v in enumerate(ds.views):
        ci, ang = v.camera_index, np.radians(v.turntable_deg)
        assert (ci, v.turntable_deg) == (vi // 3, scene.turntable_deg[vi % 3])
        R, t = look_at(cs[ci].position, cs[ci].target)
        lab_cam = Camera(K, R, t, 64, 48)
        uv_w, dep_w = v.camera.project(x)
        uv_l, dep_l = lab_cam.project(x @ rot_z(ang).T)
        assert np.allclose(uv_w, uv_l) and np.allclose(dep_w, dep_l)
        # the laser hits, turned into the lab, lie on the lab-fixed projector rays
        hits = np.load(truth / f"laser_hits_v{vi:03d}.npy")
        o, d = lab_proj.rays(ds.manifest.laser_grid[v.lasers])
        p = hits @ rot_z(ang).T - o
        assert np.allclose(np.cross(p, d), 0.0, atol=1e-6)
    # the same lab-fixed grid for every view; different angles light different object points
    assert not np.array_equal(np.load(truth / "laser_hits_v000.npy")[:3], np.load(truth / "laser_hits_v001.npy")[:3])


def test_laser_grid_spacing_on_the_object(ball_dir):
    scene = make_scene(ball_dir)
    g = laser_grid(scene)
    proj = projector_looking_at(scene.projector_position, scene.projector_target)
    o, d = proj.rays(g)
    hit, _, p, _ = first_hits(scene.mesh, o, d)
    n = int(np.sqrt(len(g)))
    assert n * n == len(g) and hit.sum() > 20 and not hit.reshape(n, n)[[0, -1]].any()  # covers the sphere
    # neighbours along theta_x facing the projector: spacing ~ grid_step_mm
    P, H = p.reshape(n, n, 3), hit.reshape(n, n)
    c = n // 2
    assert H[c, c] and H[c, c + 1]
    assert abs(np.linalg.norm(P[c, c + 1] - P[c, c]) - 4.0) < 0.6


# ------------------------------------------------------------------------------------------ dataset

def test_journal_order_and_manifest(ball_dir):
    scene = make_scene(ball_dir, effects=["fresnel"], cam2=True)
    ds, truth, stats = run(scene, ball_dir, "order")
    j = [e for e in ds.journal() if "seq" in e]
    assert stats["frames"] == len(j) == sum(3 * len(v.lasers) for v in ds.views)
    assert [(v.camera_index, v.turntable_deg) for v in ds.views] == [(0, 0.0), (0, 90.0), (1, 0.0), (1, 90.0)]
    key = [(e["view"], "rgb".index(e["color"]), e["laser"]) for e in j]
    assert key == sorted(key) and [e["seq"] for e in j] == list(range(len(j)))
    t = np.array([e["t_s"] for e in j])
    assert np.all(np.diff(t) > 0)
    lit = [e for e in ds.journal() if e.get("event") == "lit"]
    assert [e["view"] for e in lit] == [0, 1, 2, 3]
    ds.verify()
    m = ds.manifest.raw
    assert m["acquisition_order"] == "camera > turntable > color > laser"
    assert [l["power_mw"] for l in m["lasers"]] == [10.0, 8.0, 6.0]
    assert m["frame_storage"] == {"dtype": "float", "compression": "none"} and m["beam_radius_mm"] == 1.0
    assert np.array_equal(ds.views[0].lasers, ds.views[2].lasers)  # same angle, same captured lasers
    img = ds.lit_image(0)
    _, obj = expected_radiance(scene, ds.views[0], np.load(truth / "laser_hits_v000.npy")[0], False)
    assert np.all(img[~obj] == 0) and (img[obj].max(-1) > 0).mean() > 0.8
    info = json.loads((truth / "truth.json").read_text())
    assert info["seed"] == 3 and "drift" not in info and (truth / "scene.toml").is_file()
    assert not (ds.root / "truth.json").exists()


def test_truth_folder_outside_capture_and_fresh_output(ball_dir):
    scene = make_scene(ball_dir)
    with pytest.raises(InputError):
        simulate_capture(scene, ball_dir / "x", truth_out=ball_dir / "x" / "truth")
    (ball_dir / "busy").mkdir()
    (ball_dir / "busy" / "f").write_text("")
    with pytest.raises(InputError):
        simulate_capture(scene, ball_dir / "busy")


def test_same_scene_gives_byte_identical_frames(ball_dir):
    scene = make_scene(ball_dir, effects=["fresnel", "beam_footprint", "shot_noise", "read_noise", "dynamic_range"])
    a, _, sa = run(scene, ball_dir, "det_a", max_views=1)
    b, _, _ = run(scene, ball_dir, "det_b", max_views=1)
    assert sa["noise_draws"] > 0
    ja, jb = a.journal(), b.journal()
    assert [e["crc32"] for e in ja] == [e["crc32"] for e in jb]
    f = a.frame_path(0, "b", int(a.views[0].lasers[3]))
    assert f.read_bytes() == b.frame_path(0, "b", int(a.views[0].lasers[3])).read_bytes()


# ------------------------------------------------------------------------------------------ effects

def test_dynamic_range_clips_and_quantises(ball_dir):
    scene = make_scene(ball_dir, effects=["dynamic_range"], full_scale=0.2)
    ds, truth, stats = run(scene, ball_dir, "dr", max_views=1)
    assert stats["noise_draws"] == 0
    m = scene.camera_model
    v = ds.views[0]
    f = ds.read_frames(0, "r", v.lasers[:10]).astype(np.float64)
    L = np.stack([expected_radiance(scene, v, h, False)[0][..., 0]
                  for h in np.load(truth / "laser_hits_v000.npy")[:10]])
    assert f.max() == pytest.approx(m.value_at_full_scale) and (L > m.full_scale).any()
    assert np.all(f[L >= m.full_scale] == np.float32(m.value_at_full_scale))
    x = f / m.value_per_radiance / m.floor  # in units of the floor
    low = (L < 1000 * m.floor) & (L > 0)
    assert low.sum() > 50 and np.allclose(x[low], np.rint(x[low]), atol=1e-3)  # uniform steps of the floor
    np.testing.assert_allclose(x[low], np.rint(L[low] / m.floor), atol=1e-3)
    mid = (L > 4096 * m.floor) & (L < m.full_scale)
    rel = np.abs(x[mid] * m.floor / L[mid] - 1)
    assert mid.sum() > 50 and rel.max() <= 2.0**-11 * 1.01 and rel.max() > 2.0**-14  # 10-bit mantissa


def test_quantiser_and_noise_models():
    m = CameraModel(full_scale=1.0, dynamic_range_db=120.0, read_noise=2.0, photons_at_full_scale=1e6)
    q = fx.quantise_lars(np.array([-1.0, 0.4e-6, 0.6e-6, 2.0, 1.3e-3 + 1e-9]), m.floor, m.full_scale)
    assert np.allclose(q[:4], [0.0, 0.0, 1e-6, 1.0]) and abs(q[4] / 1.3e-3 - 1) < 2.0**-10
    rng = np.random.default_rng(0)
    L = np.full(200000, 0.01)
    shot, n = fx.apply_camera(L, m, ("shot_noise",), rng)
    assert n == L.size
    assert abs(shot.mean() / 0.01 - 1) < 1e-3 and shot.std() == pytest.approx(np.sqrt(0.01 / 1e6), rel=0.02)
    read, _ = fx.apply_camera(np.zeros(200000), m, ("read_noise",), rng)
    assert read.std() == pytest.approx(2.0 * m.floor, rel=0.02)
    state = rng.bit_generator.state
    same, n0 = fx.apply_camera(L, m, ("fresnel", "dynamic_range"), rng)
    assert n0 == 0 and rng.bit_generator.state == state  # unlisted noise consumes nothing


def test_laser_drift_follows_the_recorded_curve(ball_dir):
    base = make_scene(ball_dir, effects=["fresnel"], name="nodrift.toml")
    drift = make_scene(ball_dir, effects=["fresnel", "laser_drift"], name="drift.toml")
    a, _, _ = run(base, ball_dir, "nodrift", max_views=2)
    b, truth, _ = run(drift, ball_dir, "drift", max_views=2)
    info = json.loads((truth / "truth.json").read_text())["drift"]
    curves = {l["name"]: l for l in info["lasers"]}
    assert len({round(l["phase"], 6) for l in info["lasers"]}) == 3
    ratios = []
    for e in b.journal():
        if "seq" not in e or e["seq"] % 7:
            continue
        fa = a.read_frames(e["view"], e["color"], [e["laser"]])[0]
        fb = b.read_frames(e["view"], e["color"], [e["laser"]])[0]
        c = curves[e["color"]]
        expect = 1 + 0.2 * np.sin(2 * np.pi * e["t_s"] / 30.0 + c["phase"])
        assert np.interp(e["t_s"], info["t_s"], c["factor"]) == pytest.approx(expect, abs=2e-3)
        ok = fa > 1e-3 * fa.max()
        np.testing.assert_allclose(fb[ok] / fa[ok], expect, rtol=1e-4)
        ratios.append(expect)
    assert np.ptp(ratios) > 0.2  # the drift really changed the intensities


def test_specular_glints_sit_at_the_hit_point(ball_dir):
    base = make_scene(ball_dir, effects=["fresnel"], angles=[0.0], name="nospec.toml")
    spec = make_scene(ball_dir, effects=["fresnel", "specular"], angles=[0.0], name="spec.toml")
    a, truth, _ = run(base, ball_dir, "nospec")
    b, _, _ = run(spec, ball_dir, "spec")
    v = a.views[0]
    hits = np.load(truth / "laser_hits_v000.npy")
    uv, _ = v.camera.project(hits)
    fa, fb = a.read_frames(0, "r", v.lasers), b.read_frames(0, "r", v.lasers)
    extra = fb - fa
    assert np.all(extra >= -1e-6 * fa.max())
    glinting = extra.reshape(len(extra), -1).max(1) > 0.1 * fa.reshape(len(fa), -1).max(1)
    assert glinting.any() and not glinting.all()
    yy, xx = np.mgrid[0:48, 0:64]
    for j in np.flatnonzero(glinting):
        w = extra[j]
        c = np.array([(w * xx).sum(), (w * yy).sum()]) / w.sum()
        assert np.linalg.norm(c - uv[j]) < 1.0  # the glint is centred on the projected hit point
    # the mirror geometry: glints where the mirror direction of the laser points at the camera
    n = hits / np.linalg.norm(hits, axis=1, keepdims=True)
    d = hits - v.projector.position
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    mirror = d - 2 * np.einsum("ij,ij->i", d, n)[:, None] * n
    to_cam = v.camera.center - hits
    to_cam /= np.linalg.norm(to_cam, axis=1, keepdims=True)
    ang = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", mirror, to_cam), -1, 1)))
    assert ang[glinting].max() < ang[~glinting].min() + 2.0


def test_interreflection_zero_on_convex_and_positive_on_concave(tmp_path, ball_dir):
    scene = make_scene(ball_dir, effects=["interreflection"], angles=[0.0])
    ir = fx.Interreflection.build(scene, n_samples=400)
    assert np.all(ir.transfer == 0)  # a convex object never sees itself
    trimesh.creation.torus(major_radius=14.0, minor_radius=5.0, major_sections=48,
                           minor_sections=24).export(tmp_path / "ball.ply")
    no = make_scene(tmp_path, effects=[], angles=[0.0], name="a.toml")
    yes = make_scene(tmp_path, effects=["interreflection"], angles=[0.0], name="b.toml")
    ir = fx.Interreflection.build(yes, n_samples=600)
    assert (ir.transfer > 0).mean() > 0.01 and np.allclose(ir.transfer, ir.transfer.T)
    a, _, _ = run(no, tmp_path, "no")
    b, _, _ = run(yes, tmp_path, "yes")
    v = a.views[0]
    fa, fb = a.read_frames(0, "g", v.lasers), b.read_frames(0, "g", v.lasers)
    extra = fb - fa
    assert np.all(extra >= -1e-5 * fa.max()) and extra.max() > 0
    assert extra.sum() < 0.2 * fa.sum()  # one bounce is a small part of the light


def test_beam_subrays_land_on_the_beam_radius():
    d = np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]])
    sub, w = fx.beam_subrays(d, np.array([100.0, 50.0]), 1.5)
    assert sub.shape == (2, 7, 3) and w.sum() == pytest.approx(1.0)
    for k, D in enumerate([100.0, 50.0]):
        p = sub[k] * (D / (sub[k] @ d[k]))[:, None]  # points on the plane normal to the beam at distance D
        r = np.linalg.norm(p - D * d[k], axis=1)
        assert r[0] == pytest.approx(0.0, abs=1e-9) and np.allclose(r[1:], 1.5)
    # second moment of the rule = that of a Gaussian with 1/e^2 radius 1.5 (E r^2 = w^2 / 2)
    assert (w[1:] * 1.5**2).sum() == pytest.approx(1.5**2 / 2)
    for one, w1 in (fx.central_ray(d), fx.beam_subrays(d, np.array([100.0, 50.0]), 0.0)):
        assert one.shape == (2, 1, 3) and w1.tolist() == [1.0] and np.array_equal(one[:, 0], d)


def test_fast_response_matches_the_material_field():
    scene = load_scene(default_scene_path())  # veins, a painted patch and a neck crack
    rng = np.random.default_rng(2)
    v = scene.mesh.vertices
    xi = v[rng.integers(0, len(v), 60)].reshape(20, 3, 3)
    wi = rng.uniform(0.1, 1.0, (20, 3, 3))
    xo = v[rng.integers(0, len(v), 900)]
    f = scene.material
    ref = (f.rd_cross(xi.reshape(-1, 3), xo).reshape(20, 3, 900, 3) * wi[:, :, None, :]).sum(1)
    got = rd_weighted_sum(f, xi, wi, f.params(xi.reshape(-1, 3)), xo, f.params(xo))
    np.testing.assert_allclose(got, ref, rtol=2e-5, atol=1e-7 * ref.max())


# ------------------------------------------------------------------------------------------ scene file

def test_unknown_effect_is_a_schema_error_naming_the_file(ball_dir):
    with pytest.raises(SchemaError, match="bad.toml.*unknown effects"):
        make_scene(ball_dir, effects=["fresnel", "bloom"], name="bad.toml")


def test_bad_scene_values_are_schema_errors(ball_dir):
    p = ball_dir / "bad2.toml"
    p.write_text(SCENE.format(effects="[]", mesh="ball.ply", angles="[]", cam2="", full_scale=20.0,
                              material="marble", extra=""))
    with pytest.raises(SchemaError, match="bad2.toml.*turntable_deg"):
        load_scene(p)
    p.write_text(SCENE.format(effects="[]", mesh="ball.ply", angles="[0]", cam2="", full_scale=20.0,
                              material="jade", extra=""))
    with pytest.raises(SchemaError, match="unknown material"):
        load_scene(p)


def test_camera_without_position_is_a_schema_error(ball_dir):
    p = ball_dir / "nopos.toml"
    text = SCENE.format(effects="[]", mesh="ball.ply", angles="[0]", cam2="", full_scale=20.0, material="marble",
                        extra="").replace("position = [120.0, -30.0, 20.0]\n", "")
    p.write_text(text)
    with pytest.raises(SchemaError, match=r"nopos.toml.*rig.cameras\[0\].position"):
        load_scene(p)
