"""The scan plan (paper §4, Figure 3): TOML round trip, the same grid / views / laser positions / frame times
as the virtual rig's direct capture of the scene, the acquisition order, validation."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from disco_core.errors import SchemaError
from disco_core.rig.plan import load_plan, plan_from_dict, plan_from_scene
from disco_core.rig.soak import SOAK_SCENE
from disco_core.simulate.rig import _schedule, laser_grid, view_poses
from disco_core.simulate.scene import load_scene


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    d = tmp_path_factory.mktemp("plan")
    trimesh.creation.icosphere(subdivisions=2, radius=12.0).export(d / "pebble.ply")
    text = SOAK_SCENE.format(angles=[0.0, 90.0, 200.0], w=40, h=32).replace(
        "[rig.projector]",
        "[[rig.cameras]]\nposition = [-20.0, 90.0, 40.0]\ntarget = [0.0, 0.0, 0.0]\n\n[rig.projector]")
    (d / "scene.toml").write_text(text)
    return load_scene(d / "scene.toml")


def test_plan_from_scene_is_the_virtual_rigs_capture(scene, tmp_path):
    plan = plan_from_scene(scene)
    path = plan.write(tmp_path / "plan.toml")
    again = load_plan(path)
    grid = laser_grid(scene)
    assert np.array_equal(again.grid, grid)                       # bit for bit, from the small grid spec
    assert "center_rad" in again.grid_spec
    poses = view_poses(scene)
    assert [(v.camera_index, v.turntable_deg) for v in again.views] == [(p[0], p[2]) for p in poses]
    # the laser positions per view are those whose beam hits the object (as simulate_capture keeps)
    from disco_core.geometry.raycast import first_hits
    for v, (_, _, _, _, proj) in zip(again.views, poses):
        hit = first_hits(scene.mesh, *proj.rays(grid))[0]
        assert np.array_equal(v.lasers, np.flatnonzero(hit))
    assert again.fingerprint() == plan.fingerprint()
    m = again.mesh()
    assert np.array_equal(m.vertices, scene.mesh.vertices) and np.array_equal(m.faces, scene.mesh.faces)
    # Figure 3 order and the nominal times of simulate_capture's schedule
    items = again.items()
    frame_t = _schedule(poses, [len(v.lasers) for v in again.views])[0]
    for v in again.views:
        its = [i for i in items if i.view == v.index]
        assert its[0].kind == "lit" and [i.color for i in its[1:]] == sum(([c] * len(v.lasers) for c in "rgb"), [])
        for ci, c in enumerate("rgb"):
            t = [i.t_nominal for i in its if i.color == c]
            assert np.array_equal(t, frame_t[v.index][ci])
            assert [i.laser for i in its if i.color == c] == v.lasers.tolist()
    assert [i.view for i in items] == sorted(i.view for i in items)   # views in order, never revisited


def test_reference_revisits_and_estimate(scene):
    plan = plan_from_scene(scene, reference_every=5)
    items = plan.items()
    v0 = plan.views[0]
    red = [i for i in items if i.view == 0 and i.color == "r"]
    kinds = "".join("R" if i.kind == "ref" else "f" for i in red)
    k = len(v0.lasers)
    assert kinds.startswith("Rfffff") and kinds.endswith("R") and kinds.count("f") == k
    assert kinds.count("R") == -(-k // 5) + 1
    refs = {i.laser for i in items if i.kind == "ref" and i.view == 0}
    assert refs == {plan.reference_spot(v0)} and plan.reference_spot(v0) in v0.lasers
    assert [i.n for i in red if i.kind == "ref"] == list(range(kinds.count("R")))
    assert len({i.key for i in items}) == len(items)                   # every capture has its own key
    est = plan.estimate()
    assert est["frames"] == 3 * sum(len(v.lasers) for v in plan.views)
    assert est["reference_frames"] == sum(1 for i in items if i.kind == "ref")
    # 15 frames/s, 5 s warm-up per colour, turntable and camera moves
    assert est["duration_s"] > est["frames"] / 15.0 + 3 * 5.0 * len(plan.views)
    assert est["disk_bytes_approx"] > 0


def _minimal(tmp_path):
    trimesh.creation.box(extents=(10, 10, 10)).export(tmp_path / "box.ply")
    return {"format": "disco-plan", "schema_version": 1, "object": {"mesh": "box.ply"},
            "projector": {"position": [200.0, 0.0, 0.0]},
            "grid": {"center_rad": [0.0, 0.0], "step_rad": 0.01, "n": [5, 3]},
            "cameras": [{"width": 64, "height": 48, "fov_x_deg": 20.0, "position": [0.0, -200.0, 0.0]}],
            "views": [{"camera": 0, "turntable_deg": 0.0}, {"camera": 0, "turntable_deg": 90.0, "lasers": [0, 4]}]}


def test_hand_written_plan_and_its_errors(tmp_path):
    d = _minimal(tmp_path)
    plan = plan_from_dict(d, "plan.toml", tmp_path)
    assert plan.grid.shape == (15, 2) and np.allclose(plan.grid[:5, 0], 0.01 * np.arange(-2, 3))
    assert plan.grid[0, 1] == pytest.approx(-0.01) and len(plan.views[0].lasers) == 15
    assert plan.views[1].lasers.tolist() == [0, 4] and plan.pacing.fps == 15.0
    text = plan.to_toml()
    assert "fps = 15.0" in text
    bad = [({"views": [{"camera": 3}]}, "cameras"), ({"grid": {"step_rad": 0.1}}, "center_rad"),
           ({"pacing": {"fsp": 10}}, "unknown keys"), ({"lasers": {"colors": ["r", "g"]}}, "r, g and b"),
           ({"views": [{"lasers": [0, 99]}]}, "outside the grid"), ({"storage": {"dtype": "int8"}}, "dtype"),
           ({"format": "disco-rig"}, "format"), ({"reference": {"laser": 15}}, "reference.laser")]
    for patch, msg in bad:
        with pytest.raises(SchemaError, match=msg):
            plan_from_dict({**d, **patch}, "plan.toml", tmp_path)
    with pytest.raises(Exception, match="not found"):
        load_plan(tmp_path / "missing.toml")
