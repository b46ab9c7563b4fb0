"""The built zip: contents, manifest validity (Blender's own validator), relative imports, and what the
installed extension registers (and removes again: the ``disco`` fixture checks after every test)."""
from __future__ import annotations

import ast
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import bpy

ROOT = Path(__file__).resolve().parents[2]
MODULE = "bl_ext.user_default.disco"
TOP = {"disco_core", "disco_addon", "operators"}


def test_zip_holds_the_extension_and_nothing_else(extension_zip):
    names = zipfile.ZipFile(extension_zip).namelist()
    tops = {n.split("/")[0] for n in names}
    assert tops == {"__init__.py", "blender_manifest.toml", "disco_core", "disco_addon", "operators"}
    assert not [n for n in names if "__pycache__" in n or n.endswith(".pyc")]
    assert "disco_core/data/spot.ply" in names and "disco_core/plan/coverage.py" in names
    man = tomllib.loads(zipfile.ZipFile(extension_zip).read("blender_manifest.toml").decode())
    assert man["id"] == "disco" and man["schema_version"] == "1.0.0" and man["blender_version_min"] == "4.2.0"
    assert "files" in man["permissions"] and "wheels" not in man  # --no-wheels
    # the repository's manifest never lists wheels: the build writes them
    assert "wheels" not in tomllib.loads((ROOT / "blender_manifest.toml").read_text())


def test_blender_validates_the_manifest(extension_zip):
    cli = Path(bpy.utils.system_resource("SCRIPTS")) / "addons_core" / "bl_pkg" / "cli" / "blender_ext.py"
    r = subprocess.run([sys.executable, str(cli), "validate", str(extension_zip)], capture_output=True, text=True)
    assert r.returncode == 0 and "Success" in r.stdout, r.stdout + r.stderr


def test_the_extension_imports_itself_relatively_only(extension_zip):
    """Inside Blender the package is bl_ext.<repo>.disco: an absolute `import disco_core` would find the
    test environment's copy here and nothing in a real Blender."""
    z = zipfile.ZipFile(extension_zip)
    bad = []
    for n in z.namelist():
        if n.endswith(".py"):
            for node in ast.walk(ast.parse(z.read(n), n)):
                mods = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                    [node.module] if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module else []
                bad += [f"{n}: {m}" for m in mods if m.split(".")[0] in TOP]
    assert bad == []


def test_enabled_extension_registers_its_ui(disco):
    assert disco.__name__ == MODULE
    for cls in ("DISCO_PT_scan_plan", "DISCO_PT_model", "DISCO_PT_relight", "DISCO_PT_compare"):
        assert hasattr(bpy.types, cls), cls
    assert bpy.types.Scene.bl_rna.properties["disco"].fixed_type.identifier == "DISCO_PG_scene"
    assert bpy.types.Object.bl_rna.properties["disco"].fixed_type.identifier == "DISCO_PG_object"
    assert all(c.is_registered for c in disco.disco_addon.CLASSES)
    assert bpy.types.DISCO_PT_scan_plan.bl_category == "DISCO"
    assert bpy.types.DISCO_PT_scan_plan.bl_space_type == "VIEW_3D" and bpy.types.DISCO_PT_model.bl_region_type == "UI"
    ops = set(dir(bpy.ops.disco))
    assert {"mark_target", "add_rig", "assign_role", "compute_coverage", "suggest_cameras", "export_plan",
            "import_model"} <= ops
    prefs = bpy.context.preferences.addons[MODULE].preferences
    assert (prefs.camera_width, prefs.camera_height) == (768, 496)
    assert bpy.context.scene.disco.turntable_steps == 6
    # the one tuple of classes is what is registered
    assert len(disco.disco_addon.CLASSES) == len({c.__name__ for c in disco.disco_addon.CLASSES})
    draw = bpy.types.TOPBAR_MT_file_import._dyn_ui_initialize()
    assert any(getattr(f, "__module__", "").startswith(MODULE) for f in draw)


def test_enable_disable_cycles_leave_nothing(disco):
    for _ in range(2):
        assert bpy.ops.preferences.addon_disable(module=MODULE) == {"FINISHED"}
        assert not hasattr(bpy.types.Scene, "disco")
        assert bpy.ops.preferences.addon_enable(module=MODULE) == {"FINISHED"}
        assert hasattr(bpy.types.Scene, "disco")


#: what the test environment has but a Blender with the extension's wheels does not (tools/build_extension.py)
NOT_IN_BLENDER = ("disco_core", "disco_addon", "operators", "matplotlib", "tqdm", "cv2", "xatlas",
                  "fast_simplification", "PIL", "numba", "llvmlite")
_RUN_WITHOUT = r'''
import importlib.abc, json, sys
BLOCK = set(sys.argv[3].split(","))
class _Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in BLOCK:
            raise ModuleNotFoundError(f"No module named {name!r} (not shipped with the extension)")
        return None
sys.meta_path.insert(0, _Block())
sys.path.insert(0, sys.argv[1])
import trimesh
import ext_disco  # the extension's root package: disco_addon, operators and disco_core, all relative
from ext_disco.disco_core.geometry.mesh import make_mesh
from ext_disco.disco_core.model.arrays import load_model_arrays
from ext_disco.disco_core.plan.estimate import write_scan_plan
from ext_disco.disco_core.plan.suggest import default_rig, suggest_cameras
s = trimesh.creation.icosphere(subdivisions=2, radius=12.0)
mesh = make_mesh(s.vertices + [0.0, 0.0, 12.0], s.faces)
rig = default_rig(mesh, 64, 48, 3, 2.0)
path, rep = write_scan_plan(sys.argv[1] + "/plan.toml", mesh, rig)
sug = suggest_cameras(mesh, rig, 1, n_candidates=8)
arrays = load_model_arrays(sys.argv[2])
import numpy as np
from ext_disco.disco_core.model.bundle import load_bundle, write_bundle
from ext_disco.disco_core.render.fphi import fphi, kernel_reads
model = load_bundle(sys.argv[2])
phi = np.ones((1, model.mesh.n_vertices, 3))
B = fphi(model.F, phi, model.F_scale)  # without numba: blocks of rows and BLAS
Bc = fphi(load_bundle(write_bundle(sys.argv[1] + "/compact.disco", model, "compact")).F, phi)
print(json.dumps({"frames": rep.estimate.frames, "both": rep.coverage.both_fraction, "both_after": sug.both_after,
                  "images": sorted(arrays.images), "blocked": sorted(m for m in BLOCK if m in sys.modules),
                  "compiled": bool(kernel_reads(model.F, 1)),
                  "compact_diff": float(np.abs(Bc - B).max() / np.abs(B).max())}))
'''


def test_the_extension_runs_on_its_own_dependencies(extension_zip, pebble_bundle, tmp_path):
    """The extension's disco_core calls (plan, export, suggestion, model import, F Phi of a dense and a compact
    F) in a Python where only Blender's own modules and the wheels the build ships can be imported."""
    import json
    import os

    zipfile.ZipFile(extension_zip).extractall(tmp_path / "ext_disco")
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"))
    r = subprocess.run([sys.executable, "-c", _RUN_WITHOUT, str(tmp_path), str(pebble_bundle),
                        ",".join(NOT_IN_BLENDER)], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["frames"] > 0 and 0.0 < out["both"] <= out["both_after"] <= 1.0
    assert out["images"] == ["T_rho", "correction", "kernel_flags", "kernel_params_a", "kernel_params_b"]
    assert out["blocked"] == [] and (tmp_path / "plan_mesh.ply").is_file()
    assert out["compiled"] is False and out["compact_diff"] < 0.01  # relit without numba, dense and compact


class _OperatorProps:
    """What ``layout.operator`` returns: setting a property the operator does not have fails."""

    def __init__(self, rna):
        object.__setattr__(self, "_rna", rna)

    def __setattr__(self, name, value):
        assert name in self._rna.properties, f"{self._rna.identifier} has no property {name!r}"


class _Layout:
    """A stand-in for bpy's UILayout that checks what a panel draws: every property exists on its data,
    every operator is registered."""

    def __init__(self, log):
        self.log = log

    def _sub(self, *a, **k):
        return _Layout(self.log)

    column = row = box = split = _sub

    def prop(self, data, name, **k):
        assert name in data.bl_rna.properties, name
        self.log.append(("prop", name))

    def operator(self, idname, **k):
        mod, _, op = idname.partition(".")
        assert op in dir(getattr(bpy.ops, mod)), idname
        self.log.append(("operator", idname))
        return _OperatorProps(getattr(getattr(bpy.ops, mod), op).get_rna_type())

    def operator_menu_enum(self, idname, prop, **k):
        self.operator(idname)
        self.log.append(("menu", prop))

    def label(self, **k):
        self.log.append(("label", k.get("text", "")))

    def separator(self, **k):
        pass


def test_panels_draw_existing_properties_and_operators(disco):
    scene = bpy.context.scene
    me = bpy.data.meshes.new("t")
    me.from_pydata([(0, 0, 0), (1, 0, 0), (0, 1, 0)], [], [(0, 1, 2)])
    obj = bpy.data.objects.new("t", me)
    scene.collection.objects.link(obj)
    scene.disco.target, scene.disco.has_results, scene.disco.warnings = obj, True, "a warning"
    obj.disco.role = "MODEL"
    bpy.context.view_layer.objects.active = obj
    drawn = {}
    for cls in (c for c in disco.disco_addon.CLASSES if issubclass(c, bpy.types.Panel)):
        log = []
        if not hasattr(cls, "poll") or cls.poll(bpy.context):
            cls.draw(type("P", (), {"layout": _Layout(log)})(), bpy.context)
        drawn[cls.__name__] = log
    assert ("operator", "disco.compute_coverage") in drawn["DISCO_PT_scan_plan"]
    assert ("label", "a warning") in drawn["DISCO_PT_scan_results"]
    assert ("operator", "disco.import_model") in drawn["DISCO_PT_model"]
    assert all(drawn[c.__name__] for c in disco.disco_addon.CLASSES if issubclass(c, bpy.types.Panel))


def test_platform_manifests_validate(tmp_path):
    """The `platforms` and `wheels` keys the build writes pass Blender's validator (with stand-in wheel
    files: the real ones come from the registry in `make extension`)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("build_extension", ROOT / "tools" / "build_extension.py")
    be = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(be)
    fake = [tmp_path / n for n in ("scipy-1.17.1-cp311-cp311-manylinux_2_27_x86_64.manylinux_2_28_x86_64.whl",
                                   "trimesh-5.2.5-py3-none-any.whl")]
    for f in fake:
        f.write_bytes(b"")
    folder = be.stage(tmp_path / "stage", "linux-x64", fake)
    man = tomllib.loads((folder / "blender_manifest.toml").read_text())
    assert man["platforms"] == ["linux-x64"] and man["wheels"] == [f"./wheels/{f.name}" for f in fake]
    assert man["permissions"]["files"]  # the tables after the inserted keys are intact
    z = be.zip_folder(folder, tmp_path / "disco-linux-x64.zip")
    assert sorted(n for n in zipfile.ZipFile(z).namelist() if n.startswith("wheels/")) == \
        sorted(f"wheels/{f.name}" for f in fake)
    cli = Path(bpy.utils.system_resource("SCRIPTS")) / "addons_core" / "bl_pkg" / "cli" / "blender_ext.py"
    r = subprocess.run([sys.executable, str(cli), "validate", str(z)], capture_output=True, text=True)
    assert r.returncode == 0 and "Success" in r.stdout, r.stdout + r.stderr


def _probe_wheel(folder: Path, py_tag: str) -> Path:
    """A minimal wheel of the module ``discoprobe`` whose value names the Python it was built for."""
    import base64
    import hashlib
    import sysconfig

    plat = sysconfig.get_platform().replace("-", "_").replace(".", "_")
    if plat.startswith("linux_"):
        plat = "manylinux_2_17_" + plat.partition("_")[2]
    name = f"discoprobe-1.0-{py_tag}-{py_tag}-{plat}.whl"
    files = {"discoprobe/__init__.py": f"BUILT_FOR = {py_tag!r}\n",
             "discoprobe-1.0.dist-info/METADATA": "Metadata-Version: 2.1\nName: discoprobe\nVersion: 1.0\n",
             "discoprobe-1.0.dist-info/WHEEL": f"Wheel-Version: 1.0\nGenerator: disco-test\nRoot-Is-Purelib: false\n"
                                               f"Tag: {py_tag}-{py_tag}-{plat}\n"}
    record = []
    for p, text in files.items():
        digest = base64.urlsafe_b64encode(hashlib.sha256(text.encode()).digest()).rstrip(b"=").decode()
        record.append(f"{p},sha256={digest},{len(text.encode())}")
    record.append("discoprobe-1.0.dist-info/RECORD,,")
    files["discoprobe-1.0.dist-info/RECORD"] = "\n".join(record) + "\n"
    with zipfile.ZipFile(folder / name, "w") as z:
        for p, text in files.items():
            z.writestr(p, text)
    return folder / name


def test_blender_installs_the_wheels_of_its_own_python(tmp_path):
    """One zip carries a cp311 and a cp313 wheel of the same module (as the platform zips carry scipy etc. for
    Blender 4.2-5.0 and for 5.1+): Blender installs and imports the one of the Python it embeds."""
    src = tmp_path / "probe_ext"
    (src / "wheels").mkdir(parents=True)
    wheels = [_probe_wheel(src / "wheels", t) for t in ("cp311", "cp313")]
    (src / "__init__.py").write_text("def register():\n    import discoprobe\n    global BUILT_FOR\n"
                                     "    BUILT_FOR = discoprobe.BUILT_FOR\n\ndef unregister():\n    pass\n")
    (src / "blender_manifest.toml").write_text(
        'schema_version = "1.0.0"\nid = "discoprobe_ext"\nversion = "1.0.0"\nname = "Probe"\n'
        'tagline = "Which wheel Blender picks"\nmaintainer = "disco tests"\ntype = "add-on"\n'
        'blender_version_min = "4.2.0"\nlicense = ["SPDX:MIT"]\n'
        "wheels = [" + ", ".join(f'"./wheels/{w.name}"' for w in wheels) + "]\n")
    z = tmp_path / "probe.zip"
    with zipfile.ZipFile(z, "w") as zf:
        for p in sorted(src.rglob("*")):
            if p.is_file():
                zf.write(p, p.relative_to(src).as_posix())
    REPO = "user_default"

    def _repo_index():
        return next(i for i, r in enumerate(bpy.context.preferences.extensions.repos) if r.module == REPO)

    assert bpy.ops.extensions.package_install_files(filepath=str(z), repo=REPO, enable_on_install=True) == {"FINISHED"}
    try:
        mod = sys.modules[f"bl_ext.{REPO}.discoprobe_ext"]
        want = f"cp{sys.version_info.major}{sys.version_info.minor}"
        assert mod.BUILT_FOR == want
        import discoprobe

        assert discoprobe.BUILT_FOR == want
    finally:
        bpy.ops.preferences.addon_disable(module=f"bl_ext.{REPO}.discoprobe_ext")
        assert bpy.ops.extensions.package_uninstall(repo_index=_repo_index(), pkg_id="discoprobe_ext") == {"FINISHED"}
        sys.modules.pop("discoprobe", None)
