"""Blender world <-> turntable mm (disco_core.geometry.blender_frames): round trips, and Blender's camera
model written out by hand (looks down local -Z, +Y up, focal length over the sensor width)."""
from __future__ import annotations

import numpy as np
import pytest

from disco_core.errors import InputError
from disco_core.geometry.blender_frames import TurntableFrame, mm_per_blender_unit, rigid_part
from disco_core.geometry.frames import Camera, intrinsics, look_at, projector_looking_at, rot_z


def _affine(R=np.eye(3), t=(0, 0, 0), s=(1, 1, 1)):
    m = np.eye(4)
    m[:3, :3] = np.asarray(R) @ np.diag(s)
    m[:3, 3] = t
    return m


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


TT = TurntableFrame(_affine(rot_z(0.4) @ _rx(0.1), (0.3, -0.2, 0.05), (2.0, 2.0, 2.0)), 1000.0)


def test_object_matrix_round_trip_and_units():
    obj = _affine(rot_z(-1.1) @ _rx(0.7), (0.12, 0.5, -0.3), (0.001, 0.002, 0.001))
    to_mm = TT.object_to_mm(obj)
    assert np.allclose(TT.object_from_mm(to_mm), obj)
    v = np.array([[1.0, 2.0, 3.0], [-4.0, 0.5, 9.0]])
    world = v * [0.001, 0.002, 0.001] @ (rot_z(-1.1) @ _rx(0.7)).T + [0.12, 0.5, -0.3]
    mm = TT.mesh_to_mm(v, obj)
    assert np.allclose(mm, TT.points_to_mm(world)) and np.allclose(TT.points_from_mm(mm), world)
    # the turntable's own scale (an empty's display size) is ignored; its origin is the frame's origin
    assert np.allclose(TT.points_to_mm([[0.3, -0.2, 0.05]]), 0.0)
    # distances scale with the unit only
    assert np.linalg.norm(mm[0] - mm[1]) == pytest.approx(1000.0 * np.linalg.norm(world[0] - world[1]))
    assert mm_per_blender_unit("scene", 0.001) == 1.0 and mm_per_blender_unit("cm") == 10.0
    with pytest.raises(InputError):
        mm_per_blender_unit("furlong")


def test_blender_camera_model_by_hand():
    """A Blender camera object: u = cx + f x/(-z), row = cy - f y/(-z) in its local frame (+Y up)."""
    R_obj = rot_z(0.3) @ _rx(1.2)  # some orientation of the camera object in Blender's world
    C_world = np.array([0.25, -0.1, 0.2])
    m = _affine(R_obj, C_world, (3.0, 3.0, 3.0))
    w, h, lens, sensor = 160, 120, 50.0, 36.0
    cam = TT.camera_from_blender(m, lens, sensor, w, h, shift_x=0.05, shift_y=-0.02)
    f = lens / sensor * w
    local = np.array([[0.02, 0.01, -0.3], [-0.05, 0.04, -0.5]])  # in front of it: local -Z
    X = C_world + local @ R_obj.T  # Blender world points
    p = (X - C_world) @ R_obj  # back to local coordinates (the object's scale plays no part)
    u = (w - 1) / 2 - 0.05 * w + f * p[:, 0] / -p[:, 2]
    row = (h - 1) / 2 - 0.02 * w - f * p[:, 1] / -p[:, 2]
    uv, depth = cam.project(TT.points_to_mm(X))
    assert np.allclose(uv, np.column_stack([u, row])) and np.all(depth > 0)
    back = TT.camera_to_blender(cam, sensor)
    R_back, t_back = rigid_part(back["matrix_world"])
    assert np.allclose(R_back, R_obj) and np.allclose(t_back, C_world)
    assert back["lens_mm"] == pytest.approx(lens) and back["shift_x"] == pytest.approx(0.05)
    assert back["shift_y"] == pytest.approx(-0.02)


def test_camera_and_projector_round_trips():
    cam = Camera(intrinsics(96, 128, 30.0), *look_at([120.0, -40, 60], [0, 0, 20]), 96, 128)  # portrait
    b = TT.camera_to_blender(cam, 24.0)
    again = TT.camera_from_blender(b["matrix_world"], b["lens_mm"], 24.0, 96, 128, shift_x=b["shift_x"],
                                   shift_y=b["shift_y"])
    assert np.allclose(again.K, cam.K) and np.allclose(again.R, cam.R) and np.allclose(again.t, cam.t, atol=1e-9)
    proj = projector_looking_at([150.0, 25, 135], [0, 0, 28])
    m = TT.projector_to_blender(proj)
    # the beam is the object's local -Z in Blender's world
    beam_world = -m[:3, 2] / np.linalg.norm(m[:3, 2])
    o, d = proj.rays(np.zeros((1, 2)))
    tip = TT.points_from_mm(o + 10.0 * d) - TT.points_from_mm(o)
    assert np.allclose(beam_world, tip[0] / np.linalg.norm(tip))
    p2 = TT.projector_from_blender(m)
    assert np.allclose(p2.position, proj.position) and np.allclose(p2.R, proj.R)


def test_sheared_or_mirrored_placements_are_refused():
    shear = np.eye(4)
    shear[0, 1] = 0.5
    with pytest.raises(InputError):
        TurntableFrame(shear)
    with pytest.raises(InputError):
        TT.camera_from_blender(_affine(s=(1, 1, -1)), 50, 36, 64, 48)
    with pytest.raises(InputError):
        TurntableFrame(np.eye(4), 0.0)
