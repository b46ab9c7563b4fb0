import numpy as np

from disco_core.geometry.frames import (Camera, blender_to_opencv_rotation, intrinsics, lab_to_world, look_at,
                                        opencv_to_blender_rotation, projector_lab_to_world, projector_looking_at,
                                        rot_z)


def test_look_at_projects_target_to_centre_and_up_is_up():
    R, t = look_at([100, 0, 50], [0, 0, 20])
    cam = Camera(intrinsics(64, 48, 40), R, t, 64, 48)
    uv, depth = cam.project(np.array([[0, 0, 20.0], [0, 0, 40.0]]))
    assert np.allclose(uv[0], [31.5, 23.5]) and depth[0] > 0
    assert uv[1, 1] < uv[0, 1]  # a higher point appears higher in the image (smaller row)
    assert np.allclose(cam.center, [100, 0, 50])


def test_pixel_rays_round_trip():
    R, t = look_at([50, 60, 70], [0, 0, 0])
    cam = Camera(intrinsics(80, 60, 50), R, t, 80, 60)
    uv = np.array([[3.2, 7.9], [40.0, 30.0], [79.0, 0.0]])
    o, d = cam.pixel_rays(uv)
    uv2, _ = cam.project(o + 33.0 * d)
    assert np.allclose(uv, uv2)


def test_turntable_round_trip():
    """A view camera sees a world point where the lab camera sees that point turned by the table."""
    R, t = look_at([120, -40, 60], [0, 0, 20])
    K = intrinsics(64, 48, 40)
    lab = Camera(K, R, t, 64, 48)
    a = np.radians(70)
    view = Camera(K, *lab_to_world(R, t, a), 64, 48)
    x = np.array([[5.0, -3.0, 12.0]])
    assert np.allclose(view.project(x)[0], lab.project(x @ rot_z(a).T)[0])
    p = projector_looking_at([150, 0, 50], [0, 0, 20])
    pw = projector_lab_to_world(p, a)
    o, d = pw.rays(np.array([[0.01, -0.02]]))
    o2, d2 = p.rays(np.array([[0.01, -0.02]]))
    assert np.allclose(o @ rot_z(a).T, o2) and np.allclose(d @ rot_z(a).T, d2)


def test_projector_inverse():
    p = projector_looking_at([150, 20, 50], [0, 0, 20])
    pts = np.array([[1.0, 2.0, 3.0], [-5, 4, 30]])
    o, d = p.rays(p.deflections_towards(pts))
    v = pts - o
    assert np.allclose(np.cross(v, d), 0, atol=1e-9)


def test_blender_opencv_round_trip():
    # Blender camera at rest looks down -Z with +Y up; OpenCV looks down +Z with +Y down
    R_bl = np.eye(3)
    R_cv = blender_to_opencv_rotation(R_bl)
    assert np.allclose(R_cv @ np.array([0, 0, -1.0]), [0, 0, 1])  # Blender's view axis is OpenCV's +Z
    assert np.allclose(R_cv @ np.array([0, 1.0, 0]), [0, -1, 0])
    Q = rot_z(0.3) @ np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0.0]])
    assert np.allclose(opencv_to_blender_rotation(blender_to_opencv_rotation(Q)), Q)
