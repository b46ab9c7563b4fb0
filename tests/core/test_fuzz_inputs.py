"""Property-based fuzzing of the files a person may hand the product: a valid capture manifest, model.json,
light file, camera file, scene file, rig file and scan plan, mutated at a random place (a value replaced by
junk of any JSON/TOML type, a key removed, an unknown key added), and an EXR frame's bytes and an ASCII PLY
mesh, damaged at a random place. Every case ends in one of two outcomes: a clean ``DiscoError``, or a load
whose result holds only finite, in-range values. A traceback (any other exception), a hang (the deadline)
or an out-of-range value that got through fails the case.

``make test`` runs ``FUZZ_EXAMPLES`` cases per file type (default 100); ``make fuzz`` runs 2,500 each
(22,500 in all) with ``DISCO_FUZZ_EXAMPLES``.
"""
from __future__ import annotations

import json
import math
import os
import shutil

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from disco_core.errors import DiscoError  # noqa: E402

FUZZ_EXAMPLES = int(os.environ.get("DISCO_FUZZ_EXAMPLES", "100"))
FUZZ = settings(max_examples=FUZZ_EXAMPLES, deadline=10_000, derandomize=FUZZ_EXAMPLES <= 100,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

JUNK = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-2**70, max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0, -1, 1e-300, 1e308, 64.5, 1e9, 16385]),
    st.text(max_size=8), st.sampled_from(["", "x" * 300, "a\0b", "../../etc", "/abs"]),
    st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=4),
    st.lists(st.lists(st.integers(-3, 3), max_size=3), max_size=3),
    st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
)


def _paths(doc, prefix=()):
    """Every (path, value) in a JSON-like document, containers included."""
    yield prefix, doc
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc[:3]):
            yield from _paths(v, prefix + (i,))


def mutate(data, doc):
    """A copy of ``doc`` changed at one drawn place."""
    doc = json.loads(json.dumps(doc))
    places = [p for p, _ in _paths(doc) if p]
    path = data.draw(st.sampled_from(places))
    parent = doc
    for k in path[:-1]:
        parent = parent[k]
    how = data.draw(st.sampled_from(["replace", "replace", "replace", "delete", "add"]))
    if how == "replace":
        parent[path[-1]] = data.draw(JUNK)
    elif how == "delete":
        del parent[path[-1]]
    elif isinstance(parent, dict):
        parent[data.draw(st.text(min_size=1, max_size=6))] = data.draw(JUNK)
    else:
        parent.append(data.draw(JUNK))
    return doc


def _finite(*xs) -> bool:
    return all(np.all(np.isfinite(np.asarray(x, np.float64))) for x in xs)


def _outcome(load, check):
    try:
        obj = load()
    except DiscoError:
        return "error"
    check(obj)  # a load that succeeded holds only finite, in-range values
    return "ok"


# ------------------------------------------------------------------------------ capture manifests

@pytest.fixture(scope="module")
def capture_template(tmp_path_factory, sphere_mesh_module):
    from test_capture_format import _tiny_dataset

    root = _tiny_dataset(tmp_path_factory.mktemp("fuzzcap") / "cap", sphere_mesh_module)
    return root, json.loads((root / "manifest.json").read_text())


@pytest.fixture(scope="module")
def sphere_mesh_module():
    import trimesh

    from disco_core.geometry.mesh import make_mesh

    m = trimesh.creation.icosphere(subdivisions=2, radius=10.0)
    return make_mesh(np.asarray(m.vertices), np.asarray(m.faces), name="sphere")


def _check_manifest(ds):
    m = ds.manifest
    assert 1.0 <= m.eta <= 3.0 and math.isfinite(m.value_per_radiance) and m.value_per_radiance > 0
    assert _finite(m.white_balance) and np.all(m.white_balance > 0) and 0 <= m.beam_radius_mm <= 50
    assert len(m.views) >= 1
    for v in m.views:
        c = v.camera
        assert 1 <= c.width <= 16384 and 1 <= c.height <= 16384 and c.K[0, 0] > 0 and c.K[1, 1] > 0
        assert _finite(c.K, c.R, c.t, v.projector.position, v.projector.R)
        assert np.abs(c.R.T @ c.R - np.eye(3)).max() < 1e-5 and np.abs(v.projector.R.T @ v.projector.R - np.eye(3)).max() < 1e-5
        assert v.lasers.size == 0 or (v.lasers.min() >= 0 and v.lasers.max() < len(m.laser_grid))
    for l in m.lasers:
        assert isinstance(l["power_mw"], (int, float)) and not isinstance(l["power_mw"], bool) and l["power_mw"] > 0


def _fuzz_folder(tmp_path_factory, template, doc, name: str, data, load, check) -> None:
    """Copy the folder ``template``, write the mutated ``doc`` as its ``name``, load it and check."""
    case = tmp_path_factory.mktemp("case", numbered=True) / template.name
    shutil.copytree(template, case)
    (case / name).write_text(json.dumps(mutate(data, doc)))
    _outcome(lambda: load(case), check)
    shutil.rmtree(case.parent, ignore_errors=True)


@FUZZ
@given(data=st.data())
def test_fuzzed_manifests(capture_template, tmp_path_factory, data):
    from disco_core.capture.dataset import CaptureDataset

    root, doc = capture_template
    _fuzz_folder(tmp_path_factory, root, doc, "manifest.json", data, CaptureDataset, _check_manifest)


# ------------------------------------------------------------------------------ model bundles

@pytest.fixture(scope="module")
def bundle_template(tmp_path_factory, sphere_mesh_module):
    from disco_core.model.bundle import Model, write_bundle

    N = sphere_mesh_module.n_vertices
    F = (np.random.default_rng(1).random((N, N, 3)) * 1e-3).astype(np.float32)
    p = write_bundle(tmp_path_factory.mktemp("fuzzb") / "m.disco",
                     Model(sphere_mesh_module, F, np.ones((N, N), bool), np.ones(N, bool), np.ones(N, np.float32),
                           1.3, meta={"name": "fuzz"}))
    return p, json.loads((p / "model.json").read_text())


def _check_model(m):
    assert 1.0 <= m.eta <= 3.0 and math.isfinite(m.F_scale) and m.F_scale > 0
    assert _finite(m.F) and float(np.min(m.F)) >= 0 and m.observed.dtype == bool


@FUZZ
@given(data=st.data())
def test_fuzzed_model_json(bundle_template, tmp_path_factory, data):
    from disco_core.model.bundle import load_bundle

    p, doc = bundle_template
    _fuzz_folder(tmp_path_factory, p, doc, "model.json", data, load_bundle, _check_model)


# ------------------------------------------------------------------------------ light and camera files

LIGHTS = {"lights": [
    {"name": "key", "type": "spot", "position": [150.0, 20.0, 90.0], "target": [0.0, 0.0, 20.0],
     "intensity": [1.0, 0.9, 0.8], "cone_deg": 25.0, "blend": 0.2},
    {"name": "sun", "type": "directional", "direction": [0.0, 0.3, -1.0], "irradiance": [0.5, 0.5, 0.5]},
    {"name": "bulb", "type": "point", "position": [-80.0, 40.0, 60.0], "intensity": [2.0, 2.0, 2.0]},
]}
CAMERA = {"camera": {"position": [150.0, 0.0, 40.0], "target": [0.0, 0.0, 20.0], "width": 64, "height": 48,
                     "fov_x_deg": 30.0}}


def _toml_value(v) -> str:
    """A TOML value (inline tables for dicts); ``ValueError`` where TOML cannot hold it (null)."""
    if v is None:
        raise ValueError
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        if isinstance(v, float) and math.isnan(v):
            return "nan"
        if isinstance(v, float) and math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise ValueError


def _toml(doc) -> str | None:
    """TOML of a JSON-like document, or None where TOML cannot hold it (null, mixed arrays)."""
    val = _toml_value

    lines = []
    try:
        for k, v in doc.items():
            if k == "lights" and isinstance(v, list) and all(isinstance(t, dict) for t in v):
                for t in v:
                    lines.append("[[lights]]")
                    lines += [f"{json.dumps(str(a))} = {val(b)}" for a, b in t.items()]
            elif isinstance(v, dict):
                lines.append(f"[{json.dumps(str(k))}]")
                lines += [f"{json.dumps(str(a))} = {val(b)}" for a, b in v.items()]
            else:
                lines.insert(0, f"{json.dumps(str(k))} = {val(v)}")
    except ValueError:
        return None
    return "\n".join(lines) + "\n"


def _check_lights(lights):
    from disco_core.specs.lights import LIGHT_TYPES, MAX_INTENSITY

    assert lights and len({l.name for l in lights}) == len(lights)
    for l in lights:
        assert l.type in LIGHT_TYPES and _finite(l.color) and np.all((l.color >= 0) & (l.color <= MAX_INTENSITY))
        for a in (l.position, l.target, l.direction):
            assert a is None or _finite(a)
        assert 0.1 <= l.cone_deg <= 89.9 and 0 <= l.blend <= 1


def _check_camera(cam):
    assert 8 <= cam.width <= 16384 and 8 <= cam.height <= 16384 and _finite(cam.K, cam.R, cam.t)
    assert cam.K[0, 0] > 0 and np.abs(cam.R.T @ cam.R - np.eye(3)).max() < 1e-6


def _fuzz_toml(tmp_path_factory, data, template: dict, name: str, load, check) -> None:
    """Write the mutated ``template`` as TOML (cases TOML cannot hold are skipped), load it and check."""
    text = _toml(mutate(data, template))
    hypothesis.assume(text is not None)
    p = tmp_path_factory.mktemp("tcase", numbered=True) / name
    p.write_text(text)
    _outcome(lambda: load(p), check)


@FUZZ
@given(data=st.data())
def test_fuzzed_light_files(tmp_path_factory, data):
    from disco_core.specs.lights import load_lights

    _fuzz_toml(tmp_path_factory, data, LIGHTS, "lights.toml", load_lights, _check_lights)


@FUZZ
@given(data=st.data())
def test_fuzzed_camera_files(tmp_path_factory, data):
    from disco_core.render.image import load_camera

    _fuzz_toml(tmp_path_factory, data, CAMERA, "camera.toml", load_camera, _check_camera)


# ------------------------------------------------------------------------------ scene files, EXR frames, meshes

def _toml_inline(doc) -> str | None:
    """TOML of a nested JSON-like document, one top-level key per line (tables inline), or None where TOML
    cannot hold it (null, a top level that is not a table)."""
    if not isinstance(doc, dict):
        return None
    try:
        return "".join(f"{json.dumps(str(k))} = {_toml_value(v)}\n" for k, v in doc.items())
    except ValueError:
        return None


def _check_scene(sc):
    assert 1.0 <= sc.material.eta <= 3.0 and _finite(sc.turntable_deg, sc.laser_power_mw)
    assert sc.cameras and all(_finite(c.position, c.target) and 8 <= c.width <= 16384 for c in sc.cameras)
    assert sc.mesh.n_vertices > 0 and _finite(sc.mesh.vertices)
    _check_lights(sc.eval_lights) if sc.eval_lights else None


@pytest.fixture(scope="module")
def scene_template():
    import tomllib
    from importlib.resources import files

    return tomllib.loads((files("disco_core.data") / "demo_scene.toml").read_text())


@FUZZ
@given(data=st.data())
def test_fuzzed_scene_files(scene_template, tmp_path_factory, data):
    from disco_core.simulate.scene import load_scene

    text = _toml_inline(mutate(data, scene_template))
    hypothesis.assume(text is not None)
    p = tmp_path_factory.mktemp("scase", numbered=True) / "scene.toml"
    p.write_text(text)
    _outcome(lambda: load_scene(p), _check_scene)


@pytest.fixture(scope="module")
def frame_template(tmp_path_factory):
    from disco_core.capture.exr import write_frame

    p = tmp_path_factory.mktemp("fuzzexr") / "f.exr"
    img = np.random.default_rng(3).random((12, 16)).astype(np.float32)
    write_frame(p, img, storage="half", compression="none")
    return p.read_bytes(), img


@FUZZ
@given(data=st.data())
def test_fuzzed_exr_frames(frame_template, tmp_path_factory, data):
    """An EXR frame's bytes flipped, cut or extended at a drawn place: a clean FrameError, or a frame of the
    right size and finite values (both the plain reader and OpenEXR's)."""
    from disco_core.capture.exr import read_frame, read_plain_frame

    raw = bytearray(frame_template[0])
    how = data.draw(st.sampled_from(["flip", "flip", "cut", "junk"]))
    at = data.draw(st.integers(0, len(raw) - 1))
    if how == "flip":
        for k in range(data.draw(st.integers(1, 8))):
            i = min(len(raw) - 1, at + k)
            raw[i] = data.draw(st.integers(0, 255))
    elif how == "cut":
        raw = raw[:at]
    else:
        raw[at:at] = data.draw(st.binary(min_size=1, max_size=16))
    p = tmp_path_factory.mktemp("ecase", numbered=True) / "f.exr"
    p.write_bytes(bytes(raw))

    def check(img):
        assert img is None or (img.shape == (12, 16) and _finite(img))

    _outcome(lambda: read_plain_frame(p), check)
    _outcome(lambda: read_frame(p, expect_shape=(12, 16)), check)


@FUZZ
@given(data=st.data())
def test_fuzzed_meshes(sphere_mesh_module, tmp_path_factory, data):
    """An ASCII PLY with a token replaced, a line dropped or the file cut: a clean MeshError, or a valid mesh
    (finite vertices, faces inside the vertex list)."""
    from disco_core.geometry.mesh import load_mesh

    m = sphere_mesh_module
    head = ["ply", "format ascii 1.0", f"element vertex {m.n_vertices}", "property float x", "property float y",
            "property float z", f"element face {m.n_faces}", "property list uchar int vertex_indices", "end_header"]
    lines = head + [f"{x:.6f} {y:.6f} {z:.6f}" for x, y, z in m.vertices] + [f"3 {a} {b} {c}" for a, b, c in m.faces]
    i = data.draw(st.integers(0, len(lines) - 1))
    how = data.draw(st.sampled_from(["token", "token", "drop", "cut"]))
    if how == "token":
        toks = lines[i].split(" ")
        j = data.draw(st.integers(0, len(toks) - 1))
        toks[j] = data.draw(st.sampled_from(["nan", "inf", "-1", "99999", "1e308", "x", "", "3.5"]))
        lines[i] = " ".join(toks)
    elif how == "drop":
        del lines[i]
    else:
        lines = lines[:i]
    p = tmp_path_factory.mktemp("mcase", numbered=True) / "m.ply"
    p.write_text("\n".join(lines) + "\n")

    def check(mesh):
        assert mesh.n_faces > 0 and _finite(mesh.vertices)
        assert mesh.faces.min() >= 0 and mesh.faces.max() < mesh.n_vertices

    _outcome(lambda: load_mesh(p), check)


# ------------------------------------------------------------------------------ rig files and scan plans

RIG = {"format": "disco-rig", "schema_version": 1, "name": "bench 1",
       "turntable": {"port": "socket://127.0.0.1:5001", "axis": "A", "invert": True, "travel_deg": [-370, 370],
                     "timeout_s": 2, "retries": 4},
       "projector": {"port": "socket://127.0.0.1:5000", "settle_timeout_s": 0.25, "limit_deg": 18.5},
       "camera": {"kind": "folder"}}


def _check_rig(cfg):
    for part in (cfg.turntable, cfg.projector):
        for k, v in vars(part).items():
            if isinstance(v, float):
                assert math.isfinite(v), k


@FUZZ
@given(data=st.data())
def test_fuzzed_rig_files(tmp_path_factory, data):
    from disco_core.rig import load_rig

    _fuzz_toml(tmp_path_factory, data, RIG, "rig.toml", load_rig, _check_rig)


@pytest.fixture(scope="module")
def plan_template(tmp_path_factory):
    import tomllib
    from importlib.resources import files

    from disco_core.rig.plan import plan_from_scene
    from disco_core.simulate.scene import load_scene

    d = tmp_path_factory.mktemp("fuzzplan")
    plan = plan_from_scene(load_scene(files("disco_core.data") / "demo_scene.toml"))
    doc = tomllib.loads(plan.write(d / "plan.toml").read_text())  # its mesh beside it: plan_mesh.ply
    for k in ("views", "cameras"):  # keep the mutations where the parser's checks are, not in 12 copies
        if isinstance(doc.get(k), list):
            doc[k] = doc[k][:2]
    return d, doc


def _check_plan(plan):
    assert plan.views and all(_finite(c.K, c.R, c.t) and c.K[0, 0] > 0 for c in plan.cameras)
    assert all(0 <= v.camera_index < len(plan.cameras) for v in plan.views)


@FUZZ
@given(data=st.data())
def test_fuzzed_scan_plans(plan_template, tmp_path_factory, data):
    from disco_core.rig.plan_toml import load_plan

    import tempfile

    d, doc = plan_template
    text = _toml_inline(mutate(data, doc))
    hypothesis.assume(text is not None)
    fd, name = tempfile.mkstemp(dir=d, prefix="case_", suffix=".toml")  # beside the plan's mesh
    os.close(fd)
    p = d / os.path.basename(name)
    p.write_text(text)
    _outcome(lambda: load_plan(p), _check_plan)
    p.unlink()
