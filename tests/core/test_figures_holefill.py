"""Hole-filling figures (§6.2) on a small marble ball: the column case against the material field's
truth, the files and their sizes."""
from __future__ import annotations

import json

import numpy as np
import trimesh
from PIL import Image

from disco_core.geometry.mesh import make_mesh
from disco_core.optics.dipole import Material
from disco_core.process.holefill_bench import (QUICK_ITERATIONS, bench_holefill, column_case, column_mean_baseline,
                                               log_rmse, pick_column, truth_matrix)
from disco_core.report.figures_holefill import MAX_PNG_BYTES, write_holefill_figures
from disco_core.simulate.material_field import MaterialField


def test_holefill_figures_on_a_ball(tmp_path):
    s = trimesh.creation.icosphere(subdivisions=2, radius=15.0)
    mesh = make_mesh(np.asarray(s.vertices), np.asarray(s.faces), name="ball")
    field = MaterialField(Material.named("marble"))
    F_true = truth_matrix(field, mesh.vertices)
    N = mesh.n_vertices
    x, z = mesh.vertices[:, 0], mesh.vertices[:, 2]
    lit = z > -10.0
    observed = np.ones((N, N), bool)
    observed[:, ~lit] = False
    observed[np.ix_(x > 3.0, lit & (x < -3.0))] = False  # one side unseen while the other is lit
    observed[np.ix_(lit & (x < -3.0), x > 3.0)] = False
    F = np.where(observed[..., None], F_true, 0.0).astype(np.float32)
    problem = (mesh, F_true, F, observed, lit)
    results = {}
    rows = bench_holefill(iterations=(5, 40), problem=problem, contiguous=False,
                          on_result=lambda solver, its, res: results.setdefault((solver, its), res))
    assert set(results) == {("explicit", 5), ("explicit", 40), ("direct", 0)}
    direct = results[("direct", 0)]
    case = column_case(problem, direct)
    k = case.k
    assert k == pick_column(mesh, observed, lit) and lit[k]
    assert 0.2 < case.missing.mean() < 0.6
    np.testing.assert_array_equal(case.missing, ~observed[:, k])
    # the column's arrays are the truth and the fill of that column, not copies of each other
    np.testing.assert_allclose(case.truth, F_true[:, k])
    np.testing.assert_array_equal(case.after, direct.F[:, k])
    assert np.all(case.before[case.missing] == 0)
    only_k = np.zeros((N, N), bool)
    only_k[:, k] = case.missing
    e_col = log_rmse(direct.F, F_true, only_k)
    e_base = log_rmse(column_mean_baseline(F, observed), F_true, only_k)
    assert e_col < 0.7 and e_col < 0.4 * e_base  # measured 0.54, column-mean baseline 1.77
    paths = write_holefill_figures(rows, tmp_path, case)
    assert [p.name for p in paths] == ["holefill_tradeoff.png", "holefill_column.png"]
    for p in paths:
        assert p.stat().st_size < MAX_PNG_BYTES
        with Image.open(p) as im:
            assert im.format == "PNG" and im.size[0] > 400
    saved = json.loads((tmp_path / "holefill_tradeoff.json").read_text())["rows"]
    assert [r["solver"] for r in saved] == ["column_mean", "explicit", "explicit", "direct"]
    # without a column only the trade-off figure is written
    assert [p.name for p in write_holefill_figures(rows, tmp_path / "t")] == ["holefill_tradeoff.png"]
    assert len(QUICK_ITERATIONS) == 3 and max(QUICK_ITERATIONS) <= 400
