"""The realism stage of the virtual rig (disco_core/simulate/realism.py): a capture that differs from its
truth the way a real scan does — a scanned mesh, calibrated intrinsics, poses and projector, eta off.

Every bound is against the truth the stage recorded (the simulator's exact manifest and mesh in the
truth folder), never against the stage's own output. The scene is the test pebble made asymmetric
(a sphere's rotation cannot be registered from its silhouette).
"""
from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh

from disco_core.calibrate.common import CalibrationError
from disco_core.capture.dataset import CaptureDataset
from disco_core.errors import SchemaError
from disco_core.geometry.frames import intrinsics
from disco_core.geometry.mesh import check_mesh, load_mesh, make_mesh
from disco_core.simulate import realism
from disco_core.simulate.realism_config import ScanMeshSpec, parse_realism, scene_realism
from disco_core.simulate.rig import simulate_capture
from disco_core.simulate.scan_mesh import closed_manifold_problem, scan_mesh, surface_distances
from disco_core.simulate.scene import load_scene

DATA = Path(__file__).resolve().parents[1] / "data"

REALISM = """
[realism]
eta_error = 0.03
intrinsics = "charuco"
poses = "silhouette"
projector = "calibrated"

[realism.charuco]
images = 10

[realism.scan_mesh]
edge_mm = 1.4
noise_mm = 0.03
"""

#: a [realism] table that turns nothing on
REALISM_OFF = """
[realism]
eta_error = 0.0
intrinsics = "exact"

[realism.charuco]
images = 10
"""


def asymmetric_pebble(path: Path) -> None:
    """The tests' pebble (icosphere, 642 vertices) stretched to 30 x 24 x 19 mm with a bump: no symmetry."""
    s = trimesh.creation.icosphere(subdivisions=3, radius=12.0)
    v0 = np.asarray(s.vertices)
    p = np.full(3, 12.0 / np.sqrt(3.0))
    v = v0 * np.array([1.25, 1.0, 0.8]) + np.asarray(s.vertex_normals) * (
        4.0 * np.exp(-np.sum((v0 - p) ** 2, axis=1) / 32.0))[:, None]
    trimesh.Trimesh(v, s.faces, process=False).export(path)


def _scene(folder: Path, extra: str = "", name: str = "scene.toml") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    if not (folder / "pebble.ply").is_file():
        asymmetric_pebble(folder / "pebble.ply")
    p = folder / name
    p.write_text((DATA / "pebble_scene.toml").read_text() + extra)
    return p


def _files(root: Path) -> dict:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def realistic(tmp_path_factory):
    """The pebble captured with realism on (through the command line, as a user runs it)."""
    from disco_core.cli import main

    d = tmp_path_factory.mktemp("realism")
    scene = _scene(d, REALISM)
    assert main(["--quiet", "simulate", str(scene), "--out", str(d / "capture")]) == 0
    truth = d / "capture.truth"
    return {"dir": d, "scene": scene, "capture": d / "capture", "truth": truth,
            "record": json.loads((truth / "truth.json").read_text())["realism"],
            "exact": json.loads((truth / "exact_manifest.json").read_text()),
            "manifest": json.loads((d / "capture" / "manifest.json").read_text())}


# ------------------------------------------------------------------------------------------ off: unchanged

def test_realism_off_is_byte_identical(tmp_path, realistic):
    """No [realism], a [realism] that turns nothing on, and the simulation part of a realistic scene
    (realism=False) write the same bytes; the realistic capture's frames are those frames too."""
    plain = _scene(tmp_path, "", "plain.toml")
    off = _scene(tmp_path, REALISM_OFF, "off.toml")
    assert scene_realism(load_scene(plain)) is None and scene_realism(load_scene(off)) is None
    simulate_capture(load_scene(plain), tmp_path / "a", max_views=2)
    simulate_capture(load_scene(off), tmp_path / "b", max_views=2)
    simulate_capture(load_scene(realistic["scene"]), tmp_path / "c", max_views=2, realism=False)
    a, b, c = _files(tmp_path / "a"), _files(tmp_path / "b"), _files(tmp_path / "c")
    assert a.keys() == b.keys() == c.keys() and "manifest.json" in a and any(k.startswith("frames/") for k in a)
    assert all(a[k] == b[k] == c[k] for k in a)
    truth_b = json.loads((tmp_path / "b.truth" / "truth.json").read_text())
    assert "realism" not in truth_b and not (tmp_path / "b.truth" / "truth_mesh.ply").exists()
    r = realistic["capture"]
    for k in a:
        if k.startswith(("frames/", "lit/")):
            assert (r / k).read_bytes() == a[k], k  # the stage never touches a frame


# ------------------------------------------------------------------------------------------ on: what differs

def test_intrinsics_are_calibrated_not_copied(realistic):
    rec, man, exact = realistic["record"]["intrinsics"], realistic["manifest"], realistic["exact"]
    K0 = np.asarray(exact["views"][0]["camera"]["K"])
    assert np.allclose(K0, intrinsics(80, 64, 22.0))
    K = np.asarray(man["views"][0]["camera"]["K"])
    assert all(np.allclose(v["camera"]["K"], K) for v in man["views"])  # one camera, one K
    f_err = np.abs(np.diag(K)[:2] / np.diag(K0)[:2] - 1)
    pp_err = np.abs(K[:2, 2] - K0[:2, 2])
    assert 1e-5 < f_err.max() < 0.01, f_err            # small but real: under 1 % of the focal length
    assert pp_err.max() < 0.5 and (pp_err.max() > 1e-4 or f_err.max() > 1e-4), pp_err
    assert np.allclose(rec["true_K"], K0) and np.allclose(rec["estimated_K"], K)
    assert rec["binning"] == 8 and rec["rms_px"] < 0.3 and rec["images_used"] >= 8


def test_poses_are_registered_from_a_perturbed_start(realistic):
    rec = realistic["record"]["poses"]
    assert rec["mode"] == "per camera position"
    start, reg = rec["start"], rec["registered"]
    assert np.allclose(start["position_mm"], 3.0, atol=0.05)  # the technician's start, 3 mm / 3 deg off
    assert 0.0 < reg["position_mm_max"] < 1.0, reg        # registered to well under a millimetre ...
    assert 0.0 < reg["rotation_deg_max"] < 1.5, reg       # ... and a degree or so: not exact
    assert reg["position_mm_max"] < 0.5 * start["position_mm_max"]
    assert 0.0 < reg["reprojection_px_median_all"] < 0.5 < start["reprojection_px_median_all"]  # where pixels land
    assert min(rec["iou"]) > 0.9
    man, exact = realistic["manifest"], realistic["exact"]
    for v, e in zip(man["views"], exact["views"]):
        assert not np.allclose(v["camera"]["t"], e["camera"]["t"])


def test_projector_and_eta(realistic):
    q, e = realistic["record"]["projector"], realistic["record"]["eta"]
    assert 0.0 < q["position_mm"] < 3.0 and q["rotation_deg"] < 1.5, q
    assert q["ray_at_hits_mm_median"] < 0.3 < q["start"]["ray_at_hits_mm_median"], q
    assert q["start"]["position_mm"] == pytest.approx(5.0, abs=1e-6)
    man, exact = realistic["manifest"], realistic["exact"]
    assert man["eta"] == pytest.approx(exact["eta"] * 1.03) and e["relative_error"] == 0.03
    assert not np.allclose(man["views"][0]["projector"]["position"], exact["views"][0]["projector"]["position"])
    steps = " | ".join(man["calibration"])
    for word in ("scan", "ChArUco", "silhouette registration", "projector pose from laser hits", "eta"):
        assert word in steps


def test_scan_mesh_is_a_valid_different_mesh(realistic):
    cap, truth = realistic["capture"], realistic["truth"]
    scan = load_mesh(cap / "mesh.ply")
    true = load_mesh(truth / "truth_mesh.ply")
    scene = load_scene(realistic["scene"])
    assert np.allclose(true.vertices, scene.mesh.vertices) and np.array_equal(true.faces, scene.mesh.faces)
    check_mesh(scan.vertices, scan.faces)
    assert closed_manifold_problem(scan.faces) is None
    assert scan.n_vertices != true.n_vertices
    m = realistic["record"]["mesh"]
    assert m["scan"]["vertices"] == scan.n_vertices and m["truth"]["vertices"] == true.n_vertices
    assert m["scan"]["median_edge_mm"] == pytest.approx(1.4, rel=0.15)
    assert 0.005 < m["distance"]["rms_mm"] < 0.1 and m["distance"]["hausdorff_mm"] < 0.5, m["distance"]


def test_truth_folder_records_everything(realistic):
    rec = realistic["record"]
    for k in ("config", "mesh", "intrinsics", "poses", "projector", "eta", "spot_coverage", "seconds", "summary"):
        assert k in rec, k
    assert rec["config"]["eta_error"] == 0.03 and rec["config"]["scan_mesh"]["edge_mm"] == 1.4
    assert len(rec["poses"]["registered"]["position_mm"]) == len(realistic["exact"]["views"])
    text = json.dumps(rec)
    assert "NaN" not in text and "Infinity" not in text
    assert (realistic["truth"] / "exact_manifest.json").is_file()
    assert not any(str(realistic["truth"]) in json.dumps(v) for v in realistic["manifest"].values())


def test_spot_coverage_report(realistic):
    from disco_core.plan.spot_coverage import format_spot_coverage, spot_coverage

    r = spot_coverage(realistic["capture"], detect=True)
    assert len(r["views"]) == 6
    for v in r["views"]:
        assert 0 < v["seen"] <= v["on_object"] <= v["recorded"]
        assert v["detected"] >= 0.8 * v["seen"]
    assert r["seen"] < r["on_object"]                      # the camera does not see every spot
    assert r["spacing_mm"] == pytest.approx(2.0, rel=0.25)  # the scene's 2 mm grid on the surface
    assert r["spacing_over_edge"] == pytest.approx(r["spacing_mm"] / r["mesh_median_edge_mm"])
    assert 0 < r["vertices_with_spot_fraction"] < 1
    assert r["on_object"] == realistic["record"]["spot_coverage"]["on_object"]
    assert len(format_spot_coverage(r)) == 3


@pytest.mark.slow
def test_processing_runs_without_the_truth(realistic, tmp_path):
    """``process_capture`` runs on the realistic capture with the truth folder out of reach."""
    from disco_core.model.bundle import load_bundle
    from disco_core.process.pipeline import ProcessOptions, process_capture

    cap = tmp_path / "capture"
    shutil.copytree(realistic["capture"], cap)  # no capture.truth beside this copy
    opts = ProcessOptions(detail=False)
    opts.local.kernel_size = 0
    process_capture(cap, tmp_path / "m.disco", opts)
    model = load_bundle(tmp_path / "m.disco")
    assert model.mesh.n_vertices == load_mesh(cap / "mesh.ply").n_vertices
    assert model.eta == pytest.approx(realistic["manifest"]["eta"])
    assert float(np.mean(model.lit)) > 0.3 and np.all(np.isfinite(np.asarray(model.F)))


@pytest.mark.slow
def test_process_and_evaluate_the_realistic_capture(realistic, tmp_path):
    """``disco process`` then ``disco evaluate`` on the realistic capture: the model is rendered with
    its scan mesh, the truth with the scene's mesh, scored where both see the object."""
    from disco_core.cli import main

    assert main(["--quiet", "process", str(realistic["capture"]), "--out", str(tmp_path / "m.disco"),
                 "--atlas-size", "128"]) == 0
    assert main(["--quiet", "evaluate", str(tmp_path / "m.disco"), "--scene", str(realistic["scene"]),
                 "--out", str(tmp_path / "eval")]) == 0
    m = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    for light in ("smooth", "side"):
        assert 500 < m[f"relight.{light}.n_pixels"]
        assert 0.0 < m[f"relight.{light}.rel_rmse"] < 0.3


def test_evaluation_scores_where_both_meshes_show_the_same_point(realistic):
    from disco_core.render.evaluate import same_surface_mask
    from disco_core.render.image import camera_from_spec, pixel_hits

    scene = load_scene(realistic["scene"])
    cam = camera_from_spec(scene.eval_camera)
    scan = load_mesh(realistic["capture"] / "mesh.ply")
    assert same_surface_mask(load_mesh(realistic["truth"] / "truth_mesh.ply"), scene.mesh, cam) is None
    m = same_surface_mask(scan, scene.mesh, cam)
    both = (pixel_hits(scan, cam)[0] & pixel_hits(scene.mesh, cam)[0]).reshape(m.shape)
    assert not (m & ~both).any() and 0 < both.sum() - m.sum() < 0.05 * both.sum()


# ------------------------------------------------------------------------------------------ failure

def test_a_failed_step_leaves_the_capture_exact(tmp_path, monkeypatch):
    scene = load_scene(_scene(tmp_path, REALISM))
    simulate_capture(scene, tmp_path / "cap", max_views=2, realism=False)
    before = _files(tmp_path / "cap")

    def fail(*a, **k):
        raise CalibrationError("the registered silhouette overlaps the image's by IoU 0.10 only", "view(s) [0]")

    import disco_core.calibrate.silhouette as sil

    monkeypatch.setattr(sil, "calibrate_pose", fail)
    spec = dataclasses.replace(scene_realism(scene), intrinsics="exact")  # the scan first, then the failure
    with pytest.raises(CalibrationError, match="realism stage failed.*left exact"):
        realism.apply_realism(scene, spec, tmp_path / "cap", tmp_path / "cap.truth")
    after = _files(tmp_path / "cap")
    assert after.keys() == before.keys() and all(after[k] == before[k] for k in before)


# ------------------------------------------------------------------------------------------ the parts

@pytest.mark.parametrize("table, key", [
    ("[realism]\nposes = \"laser\"\n", "realism.poses"),
    ("[realism]\nfoo = 1\n", "realism.foo"),
    ("[realism]\neta_error = 0.9\n", "realism.eta_error"),
    ("[realism]\neta_error = \"3 %\"\n", "realism.eta_error"),
    ("[realism.scan_mesh]\nedge_mm = 1.0\nvertices = 500\n", "edge_mm and vertices"),
    ("[realism.scan_mesh]\nnoise_mm = 0.1\n", "edge_mm and vertices"),
    ("[realism.scan_mesh]\nvertices = 500\nmethod = \"marching\"\n", "realism.scan_mesh.method"),
    ("[realism.charuco]\nboard = \"9x6\"\n[realism]\nintrinsics = \"charuco\"\n", "realism.charuco.board"),
    ("[realism.charuco]\ndistortion = 1\n", "realism.charuco.distortion"),
    ("[realism]\nscan_mesh = 3\n", "realism.scan_mesh"),
])
def test_schema_errors_name_the_file_and_key(table, key):
    import tomllib

    raw = tomllib.loads(table)
    with pytest.raises(SchemaError) as exc:
        parse_realism(raw, "scenes/x.toml")
    assert "scenes/x.toml" in str(exc.value) and key in str(exc.value)


def test_parse_defaults():
    r = parse_realism({"realism": {"scan_mesh": {"vertices": 900}}}, "x.toml", scene_seed=5)
    assert r.seed == 5 and r.scan_mesh.method == "isotropic" and r.scan_mesh.noise_mm == 0.0
    assert r.intrinsics == r.poses == r.projector == "exact" and r.eta_error == 0.0
    assert parse_realism({"realism": {}}, "x.toml") is None and parse_realism({}, "x.toml") is None


def _quality(mesh) -> float:
    """Fraction of triangles with an angle under 20 degrees."""
    t = mesh.vertices[mesh.faces]
    ang = []
    for i in range(3):
        u, w = t[:, (i + 1) % 3] - t[:, i], t[:, (i + 2) % 3] - t[:, i]
        c = np.einsum("ij,ij->i", u, w) / (np.linalg.norm(u, axis=1) * np.linalg.norm(w, axis=1))
        ang.append(np.degrees(np.arccos(np.clip(c, -1, 1))))
    return float(np.mean(np.min(ang, axis=0) < 20.0))


@pytest.mark.parametrize("shape", ["pebble", "torus"])
def test_scan_mesh_methods(tmp_path, shape):
    if shape == "pebble":
        asymmetric_pebble(tmp_path / "p.ply")
        truth = load_mesh(tmp_path / "p.ply")
    else:
        t = trimesh.creation.torus(20.0, 6.0, 48, 24)
        truth = make_mesh(t.vertices, t.faces, "torus")
    iso, info = scan_mesh(truth, ScanMeshSpec("isotropic", vertices=900), np.random.default_rng(0))
    dec, _ = scan_mesh(truth, ScanMeshSpec("decimate", vertices=900), np.random.default_rng(0))
    noisy, _ = scan_mesh(truth, ScanMeshSpec("isotropic", vertices=900, noise_mm=0.1, noise_correlation_mm=2.0),
                         np.random.default_rng(0))
    for m in (iso, dec, noisy):
        assert closed_manifold_problem(m.faces) is None and abs(m.n_vertices - 900) < 45
        assert m.n_vertices - len(m.edges) + m.n_faces == truth.n_vertices - len(truth.edges) + truth.n_faces
    assert info["method"] == "isotropic" and info["flips"] > 0
    assert _quality(iso) < 0.5 * _quality(dec) + 0.01      # remeshing removes the decimator's slivers
    d_iso = surface_distances(iso, truth, np.random.default_rng(1), 4000)
    d_noisy = surface_distances(noisy, truth, np.random.default_rng(1), 4000)
    assert d_iso["rms_mm"] < 0.1 and d_noisy["rms_mm"] > d_iso["rms_mm"] + 0.03
    n_iso, n_noisy = iso.vertex_normals, noisy.vertex_normals   # smooth noise: normals stay plausible
    assert np.median(np.einsum("ij,ij->i", n_iso, n_noisy)) > np.cos(np.radians(8.0))
    again, _ = scan_mesh(truth, ScanMeshSpec("isotropic", vertices=900, noise_mm=0.1, noise_correlation_mm=2.0),
                         np.random.default_rng(0))
    assert np.array_equal(again.vertices, noisy.vertices)
