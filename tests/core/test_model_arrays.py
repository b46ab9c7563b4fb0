"""disco_core.model.arrays: a bundle re-laid out for a 3D application, values unchanged."""
from __future__ import annotations

import numpy as np
import pytest

from disco_core.geometry.atlas import build_atlas
from disco_core.model.arrays import load_model_arrays, model_arrays
from disco_core.model.bundle import Model, write_bundle


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    import trimesh

    from disco_core.geometry.mesh import make_mesh

    s = trimesh.creation.icosphere(subdivisions=2, radius=12.0)
    mesh = make_mesh(np.asarray(s.vertices), np.asarray(s.faces), "ball")
    atlas = build_atlas(mesh, size=64, gutter=3)
    n, S = mesh.n_vertices, atlas.size
    rng = np.random.default_rng(3)
    obs = np.zeros((n, n), bool)
    obs[: n // 2, :] = True  # rows of the first half fully measured ...
    obs[n // 2:, : n // 4] = True  # ... the others on their first quarter of columns
    model = Model(mesh, rng.random((n, n, 3)).astype(np.float32), obs, np.arange(n) % 3 > 0,
                  rng.random(n).astype(np.float32), 1.4, atlas=atlas,
                  T_rho=rng.random((S, S, 3)).astype(np.float32) + 0.5,
                  kernel_params=rng.random((S, S, 8)).astype(np.float32),
                  kernel_flags=rng.integers(0, 64, (S, S)).astype(np.uint8),
                  correction=rng.random((S, S, 3)).astype(np.float32) + 0.2, kernel_size=7)
    path = write_bundle(tmp_path_factory.mktemp("b") / "ball.disco", model, "float16")
    return path, model


def test_arrays_are_the_bundle_relaid_out(bundle):
    path, model = bundle
    a = load_model_arrays(path)
    n = model.mesh.n_vertices
    assert a.name == "ball" and a.path == path.resolve()
    assert np.array_equal(a.vertices, model.mesh.vertices.astype(np.float32))
    assert a.faces.dtype == np.int32 and np.array_equal(a.faces, model.mesh.faces)
    at = model.atlas
    f, k = 17, 2
    assert np.array_equal(a.corner_uv[3 * f + k], at.uv[at.uv_faces[f, k]])
    assert a.corner_uv.shape == (3 * model.mesh.n_faces, 2)
    pa = a.point_attributes
    assert np.allclose(pa["observed"][: n // 2], 1.0) and np.allclose(pa["observed"][n // 2:], (n // 4) / n)
    assert np.allclose(pa["observed_in"][: n // 4], 1.0) and np.allclose(pa["observed_in"][n // 4:], (n // 2) / n)
    assert np.array_equal(pa["lit"], (np.arange(n) % 3 > 0).astype(np.float32))
    assert np.array_equal(pa["confidence"], model.confidence)
    im = a.images
    assert set(im) == {"T_rho", "correction", "kernel_params_a", "kernel_params_b", "kernel_flags"}
    assert all(v.shape == (64, 64, 4) and v.dtype == np.float32 for v in im.values())
    assert np.array_equal(im["T_rho"][..., :3], model.T_rho) and np.all(im["T_rho"][..., 3] == 1)
    assert np.array_equal(np.concatenate([im["kernel_params_a"], im["kernel_params_b"]], -1), model.kernel_params)
    assert np.array_equal(im["kernel_flags"][..., 0], model.kernel_flags.astype(np.float32))
    assert np.all(im["kernel_flags"][..., 1:3] == 0)
    assert a.info["F_dtype"] == "float16" and a.info["F_shape"] == [n, n, 3] and a.info["has_local"]
    assert a.info["atlas_size"] == 64 and a.info["kernel_size"] == 7 and a.info["eta"] == 1.4


def test_a_global_term_only_model_has_no_uv_and_no_images(bundle):
    _, model = bundle
    plain = Model(model.mesh, model.F, model.observed, model.lit, model.confidence, 1.3)
    a = model_arrays(plain, "plain")
    assert a.corner_uv is None and a.images == {} and set(a.point_attributes) == {"observed", "observed_in",
                                                                                   "lit", "confidence"}
