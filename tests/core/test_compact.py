"""The compact F (model/compact.py): an H-matrix that reads like the dense (N, N, 3) array.

Checked against the dense F it was made from: products, rows, columns and entries; the error bound the
tolerance sets; the cluster tree; the bundle round trip (and that a rewrite leaves no stale storage);
damaged compact files refused."""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from disco_core.errors import SchemaError
from disco_core.geometry.mesh import make_mesh
from disco_core.model.bundle import Model, load_bundle, write_bundle
from disco_core.model.compact import CompactF, balanced_ranges, build_cluster_tree, compress_F
from disco_core.render.fphi import fphi
from disco_core.render.relight import column_sums


@pytest.fixture(scope="module")
def sphere_F():
    """642 vertices on a 20 mm sphere with a smooth heterogeneous F: exp(-d / 3 mm) falloff, a per-vertex
    gain that varies over the surface (reciprocal: g_r g_k), weights per channel."""
    tm = trimesh.creation.icosphere(3, radius=20.0)
    mesh = make_mesh(tm.vertices, tm.faces, "ico")
    v = mesh.vertices
    d = np.linalg.norm(v[:, None] - v[None], axis=2)
    g = 1.0 + 0.5 * np.sin(v[:, 0] / 6.0) * np.cos(v[:, 2] / 9.0)
    base = np.exp(-d / 3.0) / (2 * np.pi * 9.0) * g[:, None] * g[None, :]
    F = np.stack([base, 0.7 * base ** 1.1, 0.4 * base ** 1.2], axis=-1).astype(np.float32)
    return mesh, F


def _rel(a, b):
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def test_cluster_tree_is_balanced_and_its_ranges_follow_from_N():
    pts = np.random.default_rng(0).random((1000, 3)) * [100, 30, 10]
    t = build_cluster_tree(pts, 32)
    assert np.array_equal(np.sort(t.perm), np.arange(1000))
    starts, sizes = balanced_ranges(1000, t.n_levels)
    for lv in range(t.n_levels):
        assert np.array_equal(t.starts[lv], starts[lv]) and np.array_equal(t.sizes[lv], sizes[lv])
        assert sizes[lv].max() - sizes[lv].min() <= 1 and sizes[lv].sum() == 1000
    assert t.sizes[-1].max() <= 32
    assert t.radii[-1].max() < 0.5 * t.radii[0][0]  # leaves are compact in space


@pytest.mark.parametrize("tol", [1e-2, 1e-3])
def test_compact_F_meets_its_tolerance_and_reads_like_the_dense_array(sphere_F, tol):
    mesh, F = sphere_F
    C = compress_F(F, 2.0, mesh.vertices, tol=tol)
    ref = 2.0 * F.astype(np.float64)
    N = mesh.n_vertices
    assert C.shape == (N, N, 3) and C.ndim == 3
    full = np.asarray(C)
    # Frobenius error per channel within the tolerance (+ the float16 storage, ~3e-4)
    for c in range(3):
        assert _rel(full[..., c], ref[..., c]) < tol + 5e-4
    rng = np.random.default_rng(1)
    phi = rng.random((3, N, 3))
    want = np.einsum("rkc,lkc->lrc", ref, phi)
    assert _rel(C.matvec(phi), want) < 2 * tol + 5e-4
    np.testing.assert_allclose(fphi(C, phi, 0.5), 0.5 * C.matvec(phi))  # the relighting path uses it
    x = rng.random((1, N, 3))
    assert np.isclose((C.matvec(phi[:1]) * x).sum(), (C.rmatvec(x) * phi[:1]).sum(), rtol=1e-6)  # adjoint
    # rows, columns, entries, channel picks: the same numbers as the full array
    np.testing.assert_allclose(C[10:20], full[10:20], rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(C[7], full[7], rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(C[:, [3, 500]], full[:, [3, 500]], rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(C[:, 5, 1], full[:, 5, 1], rtol=1e-4, atol=1e-7)
    r, k = rng.integers(0, N, 200), rng.integers(0, N, 200)
    np.testing.assert_allclose(C[r, k], full[r, k], rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(C[r, k, 2], full[r, k, 2], rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(C[::64], full[::64], rtol=1e-5, atol=1e-9)
    # column sums (total reflectance per entry vertex) by one transposed product
    model = Model(mesh, C, np.ones((N, N), bool), np.ones(N, bool), np.ones(N, np.float32), 1.3)
    dense = Model(mesh, F, np.ones((N, N), bool), np.ones(N, bool), np.ones(N, np.float32), 1.3, F_scale=2.0)
    assert _rel(column_sums(model), column_sums(dense)) < 2 * tol + 5e-4


def test_compact_F_is_much_smaller_than_dense(sphere_F):
    mesh, F = sphere_F
    C = compress_F(F, 1.0, mesh.vertices)
    assert C.nbytes < F.nbytes / 5  # 642 vertices: the near field weighs most; larger meshes gain more
    assert any(bk["rank"] >= 1 for bk in C.lowrank) and len(C.near_pairs) > 0


def test_non_finite_F_is_refused(sphere_F):
    mesh, F = sphere_F
    G = F.copy()
    G[3, 4, 1] = np.nan
    with pytest.raises(Exception, match="NaN"):
        compress_F(G, 1.0, mesh.vertices)


def test_bundle_round_trip_and_no_stale_storage(sphere_F, tmp_path):
    mesh, F = sphere_F
    N = mesh.n_vertices
    obs = np.random.default_rng(2).random((N, N)) < 0.3
    model = Model(mesh, F, obs, np.ones(N, bool), np.ones(N, np.float32), 1.3, F_scale=1.5)
    p = write_bundle(tmp_path / "m.disco", model, "float32")
    write_bundle(p, model, "compact")
    assert not (p / "F.npy").exists() and not (p / "observed.npy").exists()
    assert len(list(p.glob("F.compact-*"))) == 1
    m = load_bundle(p)
    assert isinstance(m.F, CompactF) and m.F_scale == 1.0 and np.array_equal(m.observed, obs)
    phi = np.random.default_rng(3).random((2, N, 3))
    assert _rel(fphi(m.F, phi, m.F_scale), fphi(F, phi, 1.5)) < 0.01
    write_bundle(p, m, "compact")  # a compact model written again: its own arrays, one folder left
    assert len(list(p.glob("F.compact-*"))) == 1
    np.testing.assert_allclose(fphi(load_bundle(p).F, phi), fphi(m.F, phi), rtol=1e-6)
    with pytest.raises(SchemaError, match="compact"):
        write_bundle(p, m, "float32")
    write_bundle(p, model, "float16")  # back to dense: the compact storage goes
    assert not list(p.glob("F.compact-*")) and not (p / "observed.bits.npy").exists()
    assert load_bundle(p).F.dtype == np.float16


def test_damaged_compact_bundle_is_refused(sphere_F, tmp_path):
    mesh, F = sphere_F
    N = mesh.n_vertices
    model = Model(mesh, F, np.ones((N, N), bool), np.ones(N, bool), np.ones(N, np.float32), 1.3)
    p = write_bundle(tmp_path / "m.disco", model, "compact")
    meta = json.loads((p / "model.json").read_text())
    folder = p / meta["F"]["files"]["perm"].split("/")[0]
    perm = np.load(folder / "perm.npy")
    np.save(folder / "perm.npy", np.zeros_like(perm))
    with pytest.raises(SchemaError, match="permutation"):
        load_bundle(p)
    np.save(folder / "perm.npy", perm)
    near = np.load(folder / "near.npy")
    bad = near.copy()
    bad[0, 0, 0, 0] = np.inf
    np.save(folder / "near.npy", bad)
    with pytest.raises(SchemaError, match="NaN or Inf"):
        load_bundle(p)
    np.save(folder / "near.npy", near[:, :-1])
    with pytest.raises(SchemaError, match="shape"):
        load_bundle(p)
    np.save(folder / "near.npy", near)
    meta["F"]["near_scale"] = -1.0
    (p / "model.json").write_text(json.dumps(meta))
    with pytest.raises(SchemaError, match="scale"):
        load_bundle(p)


def test_building_from_a_memory_map_on_disk_gives_the_same_compact_F(sphere_F, tmp_path):
    mesh, F = sphere_F
    np.save(tmp_path / "F.npy", F)
    Fm = np.load(tmp_path / "F.npy", mmap_mode="r")
    a = compress_F(F, 1.0, mesh.vertices)
    b = compress_F(Fm, 1.0, mesh.vertices, workdir=tmp_path, max_memory_bytes=0)  # the permuted copy on disk
    assert not list(tmp_path.glob("disco-compact-*"))  # its scratch folder is gone
    assert np.array_equal(a.near, b.near) and np.array_equal(a.tree.perm, b.tree.perm)
    assert [(x["level"], x["rank"]) for x in a.lowrank] == [(x["level"], x["rank"]) for x in b.lowrank]
    phi = np.random.default_rng(4).random((1, mesh.n_vertices, 3))
    np.testing.assert_array_equal(a.matvec(phi), b.matvec(phi))
