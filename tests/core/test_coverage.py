"""Scan planning (disco_core.plan) against geometry truth: spherical caps, an occluder's analytic shadow,
the laser grid rays that hit a sphere, the paper's schedule, the measured bytes per frame."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from disco_core.constants import (ACQUISITION_FPS, PLAN_FRAME_BYTES_PER_PIXEL, PLAN_LIT_BYTES_PER_PIXEL,
                                  SIM_CAMERA_MOVE_S, SIM_LASER_WARMUP_S, SIM_TURNTABLE_MOVE_S)
from disco_core.errors import InputError
from disco_core.geometry.frames import Camera, intrinsics, look_at, projector_looking_at
from disco_core.geometry.mesh import make_mesh
from disco_core.plan.coverage import (RAMP, STATE_COLORS, ScanRig, compute_coverage, coverage_colors,
                                      coverage_state)
from disco_core.plan.estimate import build_plan, export_plan, frame_bytes, laser_grid_spec, plan_scan
from disco_core.plan.suggest import candidate_positions, suggest_cameras

R_SPHERE, CENTRE = 15.0, np.array([0.0, 0.0, 20.0])
COS80 = np.cos(np.radians(80.0))


def _sphere(radius=R_SPHERE, centre=CENTRE, subdivisions=4):
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(s.vertices) + centre, np.asarray(s.faces)


@pytest.fixture(scope="module")
def sphere():
    return make_mesh(*_sphere(), name="sphere")


def _camera(pos, target=CENTRE, w=96, h=96, fov=40.0):
    return Camera(intrinsics(w, h, fov), *look_at(pos, target), w, h)


def _rig(cams, angles=(0.0,), proj=(100.0, 0.0, 20.0), step=1.0):
    return ScanRig(tuple(cams), angles, projector_looking_at(np.asarray(proj, float), CENTRE), step)


def _cap_theta(D, R=R_SPHERE):
    """Polar angle (from the direction to a point at distance D) up to which the incidence is < 80 deg."""
    th = np.linspace(0.0, np.pi / 2, 200001)
    cos_i = (D * np.cos(th) - R) / np.sqrt(D * D + R * R - 2 * D * R * np.cos(th))
    return th[np.flatnonzero(cos_i >= COS80)[-1]]


def _polar(mesh, direction):
    u = (mesh.vertices - CENTRE) / R_SPHERE
    return np.arccos(np.clip(u @ (np.asarray(direction) / np.linalg.norm(direction)), -1, 1))


def test_sphere_lit_from_one_side_is_the_cap_of_80_degree_incidence(sphere):
    D = 85.0
    cov = compute_coverage(sphere, _rig([], proj=CENTRE + [D, 0, 0]))
    th = _cap_theta(D)
    assert cov.lit_fraction == pytest.approx((1 - np.cos(th)) / 2, abs=0.006)
    polar = _polar(sphere, [1, 0, 0])
    assert cov.lit[polar < th - 0.03].all() and not cov.lit[polar > th + 0.03].any()
    assert cov.seen_fraction == 0.0 and cov.both_fraction == 0.0


def test_two_turntable_poses_light_two_opposite_caps(sphere):
    D = 85.0
    cov = compute_coverage(sphere, _rig([], angles=(0.0, 180.0), proj=CENTRE + [D, 0, 0]))
    th = _cap_theta(D)
    assert th < np.pi / 2  # the caps do not overlap
    assert cov.lit_fraction == pytest.approx(1 - np.cos(th), abs=0.01)
    assert cov.lit_pose.shape == (2, sphere.n_vertices)
    # pose 180: the projector moved by Rz(-180) into the turntable frame, i.e. to -X
    polar = _polar(sphere, [-1, 0, 0])
    assert cov.lit_pose[1][polar < th - 0.03].all()
    assert np.array_equal(cov.lit_count, cov.lit_pose.sum(0))


def test_a_second_body_casts_its_analytic_shadow():
    v1, f1 = _sphere()
    occ_c, occ_r = CENTRE + [40.0, 3.0, 2.0], 5.0
    v2, f2 = _sphere(occ_r, occ_c, subdivisions=3)
    mesh = make_mesh(np.r_[v1, v2], np.r_[f1, f2 + len(v1)], "sphere+occluder")
    proj = CENTRE + np.array([100.0, 0.0, 0.0])
    cov = compute_coverage(mesh, _rig([], proj=proj))
    main = np.arange(len(v1))
    p = mesh.vertices[main]
    # truth: the segment vertex -> projector passes the occluder sphere at distance dmin from its centre
    d = proj - p
    s = np.clip(np.einsum("ij,ij->i", occ_c - p, d) / np.einsum("ij,ij->i", d, d), 0, 1)
    dmin = np.linalg.norm(p + s[:, None] * d - occ_c, axis=1)
    n = (p - CENTRE) / R_SPHERE
    cos_i = np.einsum("ij,ij->i", n, d) / np.linalg.norm(d, axis=1)
    truth = (cos_i >= COS80) & (dmin > occ_r)
    clear = (np.abs(dmin - occ_r) > 0.4) & (np.abs(cos_i - COS80) > 0.02)
    assert (~truth & (cos_i >= COS80)).sum() > 40  # a real shadow on the lit side
    assert np.array_equal(cov.lit[main][clear], truth[clear])


def test_seen_and_both_need_the_same_view(sphere):
    D = 85.0
    same = compute_coverage(sphere, _rig([_camera(CENTRE + [D, 0, 0], fov=60)], proj=CENTRE + [D, 0, 0]))
    th = _cap_theta(D)
    assert same.seen_fraction == pytest.approx((1 - np.cos(th)) / 2, abs=0.006)
    assert np.array_equal(same.both, same.lit) and np.array_equal(same.both, same.seen)
    # a camera opposite the projector sees only unlit surface; with two poses it sees the lit cap of the
    # other pose, but never in the view that lights it
    opp = compute_coverage(sphere, _rig([_camera(CENTRE - [D, 0, 0], fov=60)], angles=(0.0, 180.0),
                                        proj=CENTRE + [D, 0, 0]))
    assert opp.lit_fraction > 0.6 and opp.seen_fraction > 0.6
    both = opp.both
    # pose 0: lit at +X, camera at -X; pose 180: lit at -X, camera (turned) at +X: never both
    assert not both.any() and opp.both_fraction == 0.0
    assert opp.summary()["lit_not_both_fraction"] == pytest.approx(opp.lit_fraction)


def test_points_outside_the_image_or_behind_are_not_seen(sphere):
    away = _camera(CENTRE + [85.0, 0, 0], target=CENTRE + [200.0, 0, 0])
    assert not compute_coverage(sphere, _rig([away])).seen.any()
    # a narrow camera sees a disc around the view axis: every seen vertex projects inside the image
    narrow = _camera(CENTRE + [85.0, 0, 0], fov=6.0)
    cov = compute_coverage(sphere, _rig([narrow]))
    uv, _ = narrow.project(sphere.vertices[cov.seen])
    assert cov.seen.sum() > 10 and (uv >= -0.5).all() and (uv <= 95.5).all()
    assert cov.seen_fraction < 0.02


def test_grid_hits_on_a_sphere_match_the_tangent_cone(sphere):
    D = 120.0
    rig = _rig([_camera(CENTRE + [D, 10, 0]), _camera(CENTRE + [D, -30, 30])], proj=CENTRE + [D, 0, 0], step=1.5)
    plan = build_plan(sphere, rig)
    grid = plan.grid
    o, d = rig.projector.rays(grid)
    ang = np.arccos(np.clip((d @ (CENTRE - o[0])) / D, -1, 1))
    edge = np.arcsin(R_SPHERE / D)
    inside, outside = ang < edge - 2e-3, ang > edge + 2e-3
    hit = np.zeros(len(grid), bool)
    hit[plan.views[0].lasers] = True
    assert hit[inside].all() and not hit[outside].any()
    assert inside.sum() > 300
    est = plan_scan(sphere, rig).estimate
    assert est.frames == 2 * 3 * int(hit.sum())  # cameras x colours x hits
    assert est.lasers_per_pose == (int(hit.sum()),)
    assert est.laser_positions == len(grid)


def test_demo_grid_time_and_disk_follow_the_virtual_rig_and_the_paper():
    from disco_core.rig.plan import plan_from_scene
    from disco_core.simulate.rig import laser_grid
    from disco_core.simulate.scene import default_scene_path, load_scene

    scene = load_scene(default_scene_path())
    rig = ScanRig.from_scene(scene)
    grid, spec = laser_grid_spec(scene.mesh, rig.projector, rig.grid_step_mm, rig.projector_target)
    assert np.array_equal(grid, laser_grid(scene))  # bit for bit the virtual rig's grid
    rep = plan_scan(scene.mesh, rig, name=scene.name)
    ref = plan_from_scene(scene)
    assert [len(v.lasers) for v in rep.plan.views] == [len(v.lasers) for v in ref.views]
    est = rep.estimate
    # the paper's schedule (§4): 15 frames/s, a warm-up per colour, a pause per turntable and camera move
    nc, na = len(rig.cameras), len(rig.turntable_deg)
    k = np.array([len(v.lasers) for v in rep.plan.views])
    dt = 1.0 / ACQUISITION_FPS
    t = (k * 3 * dt).sum() + nc * na * (dt + 3 * SIM_LASER_WARMUP_S) \
        + (nc - 1) * SIM_CAMERA_MOVE_S + nc * (na - 1) * SIM_TURNTABLE_MOVE_S
    assert est.duration_s == pytest.approx(t, rel=1e-9)
    assert est.frames == 3 * k.sum() and est.views == nc * na == est.lit_images
    px = scene.camera.width * scene.camera.height
    assert frame_bytes(160, 128, "float", "zip") == pytest.approx(15.8e3)  # the measured number
    assert est.disk_bytes == pytest.approx(est.frames * PLAN_FRAME_BYTES_PER_PIXEL[("float", "zip")] * px
                                           + est.views * PLAN_LIT_BYTES_PER_PIXEL * px)
    assert est.warnings == ()
    s = rep.coverage.summary()
    assert 0.4 < s["both_fraction"] <= s["lit_fraction"] < 1.0  # the underside is never lit (scene notes)


def test_suggest_puts_the_camera_where_the_laser_is(sphere):
    D = 85.0
    rig = _rig([_camera(CENTRE - [D, 0, 0], fov=60)], proj=CENTRE + [D, 0, 0])
    cand = CENTRE + D * np.array([[-1.0, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [1, 0, 0], [0.7, 0.7, 0]])
    sug = suggest_cameras(sphere, rig, n=3, candidates=cand)
    th = _cap_theta(D)
    assert sug.both_before == 0.0
    assert np.allclose(sug.cameras[0].center, CENTRE + [D, 0, 0])
    assert sug.both_after == pytest.approx((1 - np.cos(th)) / 2, abs=0.006)
    # the lit cap is covered whole by the first: nothing left to gain, the greedy search stops
    assert len(sug.cameras) == 1 and sug.gains[0] == pytest.approx(sug.both_after)
    # default candidates around the object raise the coverage too, from the zone above the plate
    auto = suggest_cameras(sphere, rig, n=2)
    assert auto.both_after > 0.2 and len(auto.cameras) >= 1
    assert all(c.center[2] >= CENTRE[2] - 1e-6 for c in auto.cameras)
    pts = candidate_positions(CENTRE, 50.0, 40, (0.0, 60.0))
    el = np.degrees(np.arcsin((pts[:, 2] - CENTRE[2]) / 50.0))
    assert np.allclose(np.linalg.norm(pts - CENTRE, axis=1), 50.0) and el.min() >= 0 and el.max() <= 60


def test_exported_plan_loads_back_for_acquisition(sphere, tmp_path):
    from disco_core.rig.plan import load_plan

    rig = _rig([_camera(CENTRE + [85, 20, 10]), _camera(CENTRE + [40, -70, 40])], angles=(0, 90, 180, 270))
    rep = plan_scan(sphere, rig, name="ball")
    path = export_plan(tmp_path / "ball_plan.toml", rep)
    back = load_plan(path)
    assert np.array_equal(back.grid, rep.plan.grid)
    assert [list(v.lasers) for v in back.views] == [list(v.lasers) for v in rep.plan.views]
    assert np.allclose(back.cameras[1].R, rig.cameras[1].R) and np.allclose(back.cameras[1].t, rig.cameras[1].t)
    assert back.estimate()["frames"] == rep.estimate.frames
    assert back.duration_s() == pytest.approx(rep.estimate.duration_s)
    assert np.allclose(back.mesh().vertices, sphere.vertices, atol=1e-4)
    with pytest.raises(InputError):
        export_plan(tmp_path / "plan.txt", rep)


def test_heat_map_colours(sphere):
    rig = _rig([_camera(CENTRE + [85.0, 0, 0], fov=60), _camera(CENTRE + [0, 85.0, 0], fov=60)],
               proj=CENTRE + [85.0, 0, 0])
    cov = compute_coverage(sphere, rig)
    st = coverage_state(cov)
    assert set(np.unique(st)) <= {0, 1, 2, 3} and (st == 3).sum() == cov.both.sum()
    col = coverage_colors(cov)
    assert col.dtype == np.float32 and col.shape == (sphere.n_vertices, 4) and np.all(col[:, 3] == 1)
    assert np.allclose(col[st == 2, :3], STATE_COLORS[2]) and np.allclose(col[st == 0, :3], STATE_COLORS[0])
    c = coverage_colors(cov, "both_count")
    assert np.allclose(c[cov.both_count == 0, :3], RAMP[0])
    top = cov.both_count == 2  # both views of the single pose
    assert top.any() and np.allclose(c[top, :3], RAMP[-1])
    assert np.allclose(cov.face_values(sphere, cov.both)[:5], cov.both[sphere.faces[:5]].mean(1))
    with pytest.raises(InputError):
        coverage_colors(cov, "rainbow")


def test_bad_rigs_are_refused(sphere):
    with pytest.raises(InputError):
        ScanRig((), (), projector_looking_at([100.0, 0, 20], CENTRE))
    with pytest.raises(InputError):
        build_plan(sphere, _rig([_camera(CENTRE + [85.0, 0, 0])], proj=CENTRE + [5.0, 0, 0]))  # inside the sphere
    with pytest.raises(InputError):
        build_plan(sphere, _rig([]))  # no camera
    with pytest.raises(InputError):
        ScanRig((), (0.0,), projector_looking_at([100.0, 0, 20], CENTRE), storage="jpeg")


def test_default_rig_frames_the_object_from_above_the_plate(sphere):
    from disco_core.plan.suggest import default_rig

    rig = default_rig(sphere, 160, 120, turntable_steps=4, grid_step_mm=1.5)
    assert rig.turntable_deg == (0.0, 90.0, 180.0, 270.0) and len(rig.cameras) == 2
    for cam in rig.cameras:
        uv, depth = cam.project(sphere.vertices)  # the whole object inside every image
        assert (depth > 0).all() and (uv >= 0).all() and (uv[:, 0] <= 159).all() and (uv[:, 1] <= 119).all()
        assert cam.center[2] > CENTRE[2] and (cam.width, cam.height) == (160, 120)
    assert rig.projector.position[2] > CENTRE[2]
    assert plan_scan(sphere, rig).coverage.both_fraction > 0.5
