"""``disco bench relight`` smoke test on a small sphere: the table has every step, sizes match the
known storage (4 vs 2 bytes per F entry), values are finite. No timing assertions."""
from __future__ import annotations

import dataclasses

import numpy as np
import trimesh

from disco_core.geometry.mesh import make_mesh
from disco_core.render.relight_bench import bench_relight, synthetic_F
from disco_core.simulate.scene import default_scene_path, load_scene


def test_bench_relight_small_sphere():
    tm = trimesh.creation.icosphere(2, radius=12.0)  # 162 vertices
    mesh = make_mesh(tm.vertices + [0.0, 0.0, 28.0], tm.faces, "ico")
    scene = dataclasses.replace(load_scene(default_scene_path()), mesh=mesh)
    rows = bench_relight(scene, reps=1)
    by = {r["step"]: r for r in rows}
    N = mesh.n_vertices
    for d, nbytes in (("float32", 4), ("float16", 2)):
        assert abs(by["F.npy on disk"][d] * 1e6 - N * N * 3 * nbytes) <= 256  # + the .npy header
    for step in ("irradiance + shadows (directional)", "irradiance + shadows (spot)", "irradiance + shadows (point)",
                 "B = F Phi (1 light)", "image 128x112", "image 256x224", "total per frame 256x224"):
        assert np.isfinite(by[step]["float32"]) and by[step]["float32"] > 0
        assert np.isfinite(by[step]["float16"]) and by[step]["float16"] > 0
    assert by["B max abs diff / max B, vs float32"]["float16"] < 1e-3  # half precision: 2^-11 relative


def test_synthetic_F_is_the_formula():
    tm = trimesh.creation.icosphere(1, radius=5.0)
    mesh = make_mesh(tm.vertices, tm.faces, "ico")
    F = synthetic_F(mesh, 5.0, (1.0, 0.5, 0.25))
    d = np.linalg.norm(mesh.vertices[:, None] - mesh.vertices[None], axis=2)
    want = np.exp(-d / 5.0) / (2 * np.pi * 25.0)
    np.testing.assert_allclose(F[:, :, 0], want, rtol=1e-6)
    np.testing.assert_allclose(F[:, :, 2], 0.25 * want, rtol=1e-6)


def test_bench_full_relight_small_sphere(tmp_path):
    from disco_core.render.relight_bench import bench_full_relight

    tm = trimesh.creation.icosphere(2, radius=12.0)  # 162 vertices
    mesh = make_mesh(tm.vertices + [0.0, 0.0, 28.0], tm.faces, "ico")
    scene = dataclasses.replace(load_scene(default_scene_path()), mesh=mesh)
    rows = bench_full_relight(scene, sizes=(64,), kernel_size=5, reps=1, figures=tmp_path)
    by = {r["step"]: r["64x64"] for r in rows}
    for step in ("light map + shadows (projector)", "local term (kernels x light map, 3 sparse products)",
                 "global term (F - dF) Phi", "image 128x112 (Gouraud x T_rho + local)",
                 "total per frame (projector light)"):
        assert np.isfinite(by[step]) and by[step] > 0, step
    assert by["local operator non-zeros per channel"] > 5 * by["chart texels"]  # 5x5 boxes: 9 texels inside w
    assert (tmp_path / "lightmap_64.png").stat().st_size > 1000


def test_bench_fphi_prints_one_line_per_dtype():
    import re

    from disco_core.render.relight_bench import bench_fphi

    tm = trimesh.creation.icosphere(2, radius=12.0)  # 162 vertices
    mesh = make_mesh(tm.vertices + [0.0, 0.0, 28.0], tm.faces, "ico")
    scene = dataclasses.replace(load_scene(default_scene_path()), mesh=mesh)
    res = bench_fphi(scene, light_counts=(1, 3), reps=2, bandwidth_bytes=1 << 22)
    assert [(r["F dtype"], r["lights"]) for r in res["rows"]] == [("float32", 1), ("float32", 3),
                                                                  ("float16", 1), ("float16", 3)]
    for r in res["rows"]:
        assert r["F MB"] * 1e6 == 162 * 162 * 3 * (4 if r["F dtype"] == "float32" else 2)
        assert np.isclose(r["ratio"], r["F Phi ms"] / r["limit ms"]) and r["limit ms"] > 0
    assert len(res["lines"]) == 2
    for line, dt in zip(res["lines"], ("float32", "float16")):
        assert re.fullmatch(dt + r" F·Phi: [\d.]+ ms, bandwidth limit [\d.]+ ms: [\d.]+x", line), line
