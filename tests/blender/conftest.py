"""Headless Blender fixtures (``bpy`` from PyPI, MolecularNodes' manner).

The tests install **the built extension zip** through Blender's own extension API into a temporary
Blender user folder, as a user would, and use it through its operators:

- before ``bpy`` starts, ``BLENDER_USER_RESOURCES`` points Blender's user folder (config, scripts,
  extensions) at a fresh temporary directory, so nothing of the machine's own Blender is read or
  written, and the folder is removed at the end;
- ``extension_zip`` builds the zip once per session with ``tools/build_extension.py --no-wheels``: the
  test environment already has the extension's dependencies installed (``make test``), so the zip
  carries none (``make extension`` builds the per-platform zips with their wheels);
- ``installed`` installs it with ``bpy.ops.extensions.package_install_files(repo="user_default")``
  and, at the end of the session, uninstalls it with ``bpy.ops.extensions.package_uninstall`` and
  checks its folder is gone;
- around every test, ``bpy.ops.wm.read_factory_settings(use_empty=True)`` (which also disables every
  add-on), and ``disco`` enables the installed extension for the test and, after it, disables it and
  checks that nothing is left registered (:func:`assert_clean`).

Without ``bpy`` the directory is not collected (``make test`` sets ``DISCO_REQUIRE_BPY=1``, which makes
a missing ``bpy`` an error instead).
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PKG_ID = "disco"
REPO = "user_default"
MODULE = f"bl_ext.{REPO}.{PKG_ID}"

if "bpy" in sys.modules:
    raise RuntimeError("bpy was imported before tests/blender/conftest.py could point Blender's user folder "
                       "at a temporary directory")
USER_DIR = tempfile.mkdtemp(prefix="disco-blender-user-")
os.environ["BLENDER_USER_RESOURCES"] = USER_DIR
try:
    import bpy  # noqa: E402
except ImportError:
    if os.environ.get("DISCO_REQUIRE_BPY") == "1":
        raise
    bpy = None
    collect_ignore_glob = ["test_*.py"]


def pytest_sessionfinish(session, exitstatus):
    shutil.rmtree(USER_DIR, ignore_errors=True)
    session.config._disco_exitstatus = int(exitstatus)


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    """bpy 4.2 as a Python module crashes at interpreter exit once an extension's UI classes have been
    registered and unregistered (``bpy_class_free`` from a SpaceType destructor after Python has finalised;
    gdb backtrace in docs/blender.md; 4.5 and later exit cleanly): end the process here, after pytest's
    summary, with pytest's own exit status."""
    if bpy is not None and tuple(bpy.app.version) < (4, 3, 0) and hasattr(config, "_disco_exitstatus"):
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(config._disco_exitstatus)


@pytest.fixture(scope="session")
def extension_zip(tmp_path_factory) -> Path:
    """The extension zip without wheels (the test environment has the dependencies), built once."""
    d = tmp_path_factory.mktemp("extension")
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "build_extension.py"), "--no-wheels", "--dist",
                        str(d / "dist"), "--build", str(d / "build")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    (z,) = (d / "dist").glob("disco-*-nowheels.zip")
    return z


def _repo_index() -> int:
    repos = bpy.context.preferences.extensions.repos
    return next(i for i, r in enumerate(repos) if r.module == REPO)


@pytest.fixture(scope="session")
def installed(extension_zip) -> Path:
    """Install the zip into the temporary user repository once; returns the installed folder."""
    assert bpy.utils.user_resource("EXTENSIONS").startswith(USER_DIR)
    r = bpy.ops.extensions.package_install_files(filepath=str(extension_zip), repo=REPO, enable_on_install=True)
    assert r == {"FINISHED"}
    folder = Path(bpy.context.preferences.extensions.repos[_repo_index()].directory) / PKG_ID
    assert (folder / "blender_manifest.toml").is_file() and MODULE in bpy.context.preferences.addons
    yield folder
    bpy.ops.wm.read_factory_settings(use_empty=True)
    assert bpy.ops.extensions.package_uninstall(repo_index=_repo_index(), pkg_id=PKG_ID) == {"FINISHED"}
    assert not folder.exists()
    assert_clean()


@pytest.fixture(autouse=True)
def factory_reset():
    """Factory settings (empty scene, default preferences: every add-on off) around each test."""
    if bpy is not None:
        bpy.ops.wm.read_factory_settings(use_empty=True)
    yield
    if bpy is not None:
        bpy.ops.wm.read_factory_settings(use_empty=True)


def material_tree(mat):
    """A new material's node tree on every supported Blender: in 4.x a tree exists once ``use_nodes`` is set;
    from 5.0 it always does and ``use_nodes`` is deprecated (the extension's ``compat.node_tree``)."""
    if mat.node_tree is None:
        mat.use_nodes = True
    return mat.node_tree


def slide(h=12, w=16, seed=4):
    """A random RGB slide ``(h, w, 3)`` in [0, 1): its orientation shows in any render of it."""
    import numpy as np

    return np.random.default_rng(seed).random((h, w, 3))


def white_material(name: str = "white"):
    """A material that is a white Diffuse BSDF (radiance = irradiance / pi): what Cycles checks are made on."""
    mat = bpy.data.materials.new(name)
    nt = material_tree(mat)
    for n in list(nt.nodes):
        nt.nodes.remove(n)
    d = nt.nodes.new("ShaderNodeBsdfDiffuse")
    d.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    nt.links.new(d.outputs[0], nt.nodes.new("ShaderNodeOutputMaterial").inputs["Surface"])
    return mat


def assert_clean() -> None:
    """Nothing of the extension is registered: classes, properties, operators, menu entries, handlers."""
    assert MODULE not in bpy.context.preferences.addons
    assert [n for n in dir(bpy.types) if n.startswith("DISCO_")] == []
    assert not hasattr(bpy.types.Scene, "disco") and not hasattr(bpy.types.Object, "disco")
    assert [n for n in dir(bpy.ops.disco) if not n.startswith("_")] == []
    for name in dir(bpy.app.handlers):
        handlers = getattr(bpy.app.handlers, name)
        if isinstance(handlers, list):
            assert not [h for h in handlers if getattr(h, "__module__", "").startswith(MODULE)], name
    draw = bpy.types.TOPBAR_MT_file_import._dyn_ui_initialize()
    assert not [f for f in draw if getattr(f, "__module__", "").startswith(MODULE)]


@pytest.fixture
def disco(installed):
    """The extension enabled for one test (its modules as a namespace); disabled and checked after."""
    assert bpy.ops.preferences.addon_enable(module=MODULE) == {"FINISHED"}
    assert MODULE in bpy.context.preferences.addons
    module = sys.modules[MODULE]
    classes = module.disco_addon.CLASSES
    yield module
    # materials go first, while the node type is registered: Blender 4.2's factory reset disables the
    # add-ons and only then frees the depsgraph's evaluated copies of node trees, whose DISCO Translucency
    # node then has no type and crashes it (fixed in later versions; docs/blender.md)
    for mat in list(bpy.data.materials):
        bpy.data.materials.remove(mat)
    bpy.context.view_layer.update()
    assert bpy.ops.preferences.addon_disable(module=MODULE) == {"FINISHED"}
    assert not [c.__name__ for c in classes if c.is_registered]
    assert_clean()


@pytest.fixture(scope="session")
def pebble_bundle(tmp_path_factory) -> Path:
    """A small bundle with a real atlas (xatlas) and known random textures: a pebble of 162 vertices."""
    import numpy as np
    import trimesh

    from disco_core.geometry.atlas import build_atlas
    from disco_core.geometry.mesh import make_mesh
    from disco_core.model.bundle import Model, write_bundle

    s = trimesh.creation.icosphere(subdivisions=2, radius=12.0)
    mesh = make_mesh(np.asarray(s.vertices) + [0.0, 0.0, 12.0], np.asarray(s.faces), "pebble")
    atlas = build_atlas(mesh, size=64, gutter=3)
    n, S = mesh.n_vertices, atlas.size
    rng = np.random.default_rng(5)
    model = Model(mesh, rng.random((n, n, 3)).astype(np.float32), rng.random((n, n)) > 0.4, rng.random(n) > 0.3,
                  rng.random(n).astype(np.float32) * 7, 1.3, atlas=atlas,
                  T_rho=rng.random((S, S, 3)).astype(np.float32) + 0.5,
                  kernel_params=rng.normal(size=(S, S, 8)).astype(np.float32),
                  kernel_flags=rng.integers(0, 128, (S, S)).astype(np.uint8),
                  correction=rng.random((S, S, 3)).astype(np.float32) + 0.1, kernel_size=5)
    return write_bundle(tmp_path_factory.mktemp("m") / "pebble.disco", model, "float16")
