"""Model import through the installed extension: a synthetic bundle with a real atlas (xatlas) and known
textures, compared array for array with what disco_core's load_bundle reads from it."""
from __future__ import annotations

import numpy as np
import pytest

import bpy

from disco_core.model.bundle import load_bundle


def _get(coll, key, n, width, dtype=np.float32):
    out = np.empty(n * width, dtype)
    coll.foreach_get(key, out)
    return out.reshape(n, width) if width > 1 else out


def _image(img):
    w, h = img.size
    out = np.empty(w * h * 4, np.float32)
    img.pixels.foreach_get(out)
    return out.reshape(h, w, 4)


def test_import_matches_the_bundle(disco, pebble_bundle):
    bundle = pebble_bundle
    bpy.context.scene.unit_settings.scale_length = 1.0  # metres
    assert bpy.ops.disco.import_model(directory=str(bundle)) == {"FINISHED"}
    obj = bpy.context.view_layer.objects.active
    model = load_bundle(bundle)
    mesh, atlas = model.mesh, model.atlas
    n, m = mesh.n_vertices, mesh.n_faces
    me = obj.data
    assert obj.name == "pebble" and obj.disco.role == "MODEL" and obj.disco.bundle_path == str(bundle.resolve())
    # geometry: local coordinates are the bundle's mm; the placement makes them metres in the world
    assert np.array_equal(_get(me.vertices, "co", n, 3), mesh.vertices.astype(np.float32))
    assert len(me.polygons) == m
    assert np.all(_get(me.polygons, "loop_total", m, 1, np.int32) == 3)
    assert np.array_equal(_get(me.polygons, "loop_start", m, 1, np.int32), 3 * np.arange(m))
    assert np.array_equal(_get(me.loops, "vertex_index", 3 * m, 1, np.int32).reshape(m, 3), mesh.faces)
    assert np.allclose(np.array(obj.matrix_world), np.diag([1e-3, 1e-3, 1e-3, 1.0]))
    # atlas uv per face corner
    uv = _get(me.uv_layers["atlas"].uv, "vector", 3 * m, 2)
    assert np.array_equal(uv, atlas.uv[atlas.uv_faces.reshape(-1)])
    assert me.uv_layers.active.name == "atlas"
    # per-vertex data
    obs = np.asarray(model.observed, bool)
    for name, truth in (("disco_observed", obs.mean(1)), ("disco_observed_in", obs.mean(0)),
                        ("disco_lit", model.lit.astype(np.float32)), ("disco_confidence", model.confidence)):
        got = _get(me.attributes[name].data, "value", n, 1)
        assert np.allclose(got, truth, rtol=1e-6, atol=0), name
        assert me.attributes[name].domain == "POINT"
    # textures: packed float images holding the bundle's arrays exactly
    S = atlas.size
    imgs = {k: bpy.data.images[f"pebble.{k}"] for k in
            ("T_rho", "correction", "kernel_params_a", "kernel_params_b", "kernel_flags")}
    for k, img in imgs.items():
        assert img.is_float and img.packed_file is not None and tuple(img.size) == (S, S), k
        assert img.colorspace_settings.is_data, k
    px = {k: _image(v) for k, v in imgs.items()}
    assert np.array_equal(px["T_rho"][..., :3], model.T_rho) and np.all(px["T_rho"][..., 3] == 1)
    assert np.array_equal(px["correction"][..., :3], model.correction)
    assert np.array_equal(np.concatenate([px["kernel_params_a"], px["kernel_params_b"]], -1), model.kernel_params)
    assert np.array_equal(px["kernel_flags"][..., 0], model.kernel_flags.astype(np.float32))
    # Blender's uv lookup reads texel (i, j) at uv ((j + .5) / S, (i + .5) / S): row 0 is v = 0, no flip
    i, j = 9, 40
    assert np.array_equal(px["T_rho"][i, j, :3], model.T_rho[i, j])
    # F stays in the bundle, referenced by path (memory-mapped when relighting)
    assert (bundle / "F.npy").is_file() and obj.disco.bundle_path == str(bundle.resolve())


def test_import_errors_become_reports(disco, tmp_path):
    (tmp_path / "empty.disco").mkdir()
    with pytest.raises(RuntimeError, match="model.json"):
        bpy.ops.disco.import_model(directory=str(tmp_path / "empty.disco"))
    assert not [o for o in bpy.context.scene.objects if o.disco.role == "MODEL"]
