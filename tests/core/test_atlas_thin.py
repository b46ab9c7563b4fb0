"""The texture atlas on thin parts (paper §7: "a low guaranteed upper limit for texture stretch (on the
order of 2)"): the shipped thin-limbed figure, on which xatlas alone meets no stretch bound of 2, gets an
atlas at 256 and 512 that meets it (charts split further) or says where it does not; strict mode refuses;
the atlas keeps every invariant the other atlas tests check; ``disco process`` completes on a small
capture of the figure and reports a missed bound on the command line.

Ground truth is geometry: the mesh's own area and faces, chessboard distances, the texel graph's
connectivity against the mesh's.
"""
from __future__ import annotations

import json
import shutil
from functools import partial
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage
from scipy.sparse import csgraph

from disco_core.errors import MeshError
from disco_core.geometry import atlas as atlas_mod
from disco_core.geometry.atlas import Atlas, build_atlas, texel_graph, texel_of_surface
from disco_core.geometry.mesh import check_mesh, load_mesh, make_mesh

DATA = Path(__file__).resolve().parents[1] / "data"


@pytest.fixture(scope="module")
def figure():
    return load_mesh(resources.files("disco_core.data") / "figure.ply")


@pytest.fixture(scope="module")
def small_figure(figure):
    """The figure decimated to 800 vertices (thin legs kept), for the quick and the end-to-end checks."""
    import fast_simplification

    v, f = fast_simplification.simplify(figure.vertices, figure.faces, target_reduction=1 - 800 / figure.n_vertices)
    return make_mesh(v, f, "figure_small")


@pytest.fixture(scope="module", params=[256, 512])
def figure_atlas(request, figure):
    return build_atlas(figure, size=request.param, gutter=5)


def _check_invariants(mesh, a: Atlas) -> None:
    """What every atlas keeps, however many charts it has (the same checks test_atlas.py makes)."""
    S, G = a.size, a.gutter
    for k in ("uv", "bary", "point", "normal", "area", "face_stretch", "seam_uv"):
        assert np.all(np.isfinite(getattr(a, k))), k
    # areas: the mesh's area exactly, on chart texels only
    assert a.area.sum(dtype=np.float64) == pytest.approx(mesh.face_areas.sum(), rel=1e-3)
    assert np.all(a.area[~a.chart_texel] == 0) and np.all(a.area[a.chart_texel] > 0)
    # every chart owns a texel, or shares the one under its largest face (too small for a texel centre)
    n_charts = int(a.face_chart.max()) + 1
    assert a.info["charts"] == n_charts
    assert len(np.unique(a.chart[a.chart_texel])) + a.info["charts_sharing_a_texel"] == n_charts
    # every face has a chart texel standing for it, near it on the surface
    t = texel_of_surface(a, np.arange(mesh.n_faces), np.full((mesh.n_faces, 3), 1.0 / 3.0))
    assert a.chart_texel.ravel()[t].all()
    d = np.linalg.norm(a.point.reshape(-1, 3)[t] - mesh.vertices[mesh.faces].mean(1), axis=1) / a.texel_mm
    assert np.percentile(d, 99) <= 1.0 and d.max() <= 2.0 * a.info["stretch_bound"]
    # gutters: exactly the chessboard band, links are chart texels, charts far enough apart for the kernels
    band = (~a.chart_texel) & (ndimage.distance_transform_cdt(~a.chart_texel, metric="chessboard") <= G)
    assert np.array_equal(band, a.gutter_texel)
    assert a.chart_texel.ravel()[a.link[a.gutter_texel]].all()
    assert np.all(a.link[~(a.chart_texel | a.gutter_texel)] == -1)
    assert a.info["chart_gap_min"] >= 2 * G - 1
    assert a.info["link_err_texels_p99"] <= 1.5
    # the texel graph (filtering, §7.2) is as connected as the mesh: the small charts are linked in
    g, _ = texel_graph(a)
    assert csgraph.connected_components(g.W, directed=False)[0] == len(np.unique(mesh.components))
    assert g.length.max() <= 4.0 * a.texel_mm
    assert S * S == a.chart_texel.size


# --------------------------------------------------------------------------------------------- the mesh

def test_figure_is_a_closed_thin_limbed_figure(figure):
    check_mesh(figure.vertices, figure.faces, "figure")
    tm = figure.trimesh
    assert tm.is_watertight and tm.is_winding_consistent and tm.volume > 0  # closed, outward
    assert figure.n_vertices - len(tm.edges_unique) + figure.n_faces == 2  # genus 0
    assert 5000 <= figure.n_vertices <= 10000 and len(np.unique(figure.components)) == 1
    assert 65.0 <= figure.extents.max() <= 75.0
    # four legs about 5 mm thick: the slice 6-10 mm above the feet is four separate, thin pieces
    v = figure.vertices
    z0 = v[:, 2].min()
    leg = v[(v[:, 2] > z0 + 6.0) & (v[:, 2] < z0 + 10.0)]
    quadrant = (leg[:, 0] > np.median(v[:, 0])).astype(int) * 2 + (leg[:, 1] > np.median(v[:, 1]))
    assert set(quadrant) == {0, 1, 2, 3}
    for q in range(4):
        width = np.ptp(leg[quadrant == q][:, :2], axis=0)
        assert np.all((width > 3.5) & (width < 6.5)), (q, width)


# --------------------------------------------------------------------------------------------- the atlas

def test_figure_atlas_meets_the_bound_or_says_so(figure, figure_atlas):
    a = figure_atlas
    assert a.info["stretch_bound"] == 2.0
    if a.info["stretch_ok"]:
        assert a.stretch["linf_max"] <= 2.0 and float(a.face_stretch[:, 1].max()) <= 2.0
        assert "stretch_warning" not in a.info
    else:
        assert "exceeds max_stretch 2" in a.info["stretch_warning"]
        assert a.info["faces_over_bound"] == np.count_nonzero(a.face_stretch[:, 1] > 2.0) > 0
    assert 1.0 <= a.stretch["l2"] <= 1.05
    # the splitting is cheap: a few tiny charts, a small share of the atlas
    assert a.info["split_footprint"] <= 0.05 and a.info["used_fraction"] > 0.2


def test_figure_atlas_keeps_the_invariants(figure, figure_atlas):
    _check_invariants(figure, figure_atlas)


def test_a_bound_out_of_reach_warns_and_keeps_the_invariants(small_figure):
    a = build_atlas(small_figure, size=128, gutter=5, max_stretch=1.1)
    assert a.info["stretch_ok"] == 0 and a.info["split_faces"] > 0  # the splitting ran out of budget
    w = a.info["stretch_warning"]
    assert "exceeds max_stretch 1.1" in w and "coarser" in w and "strict_stretch" in w
    assert a.info["faces_over_bound"] == np.count_nonzero(a.face_stretch[:, 1] > 1.1)
    _check_invariants(small_figure, a)
    # the warning survives the bundle's plain arrays
    assert Atlas.from_arrays(a.to_arrays()).info["stretch_warning"] == w


def test_strict_stretch_raises_naming_the_fix(small_figure):
    with pytest.raises(MeshError, match=r"exceeds max_stretch 1\.1 .*split.* — leave strict_stretch off "
                                        r"\(disco process without --atlas-strict-stretch\)"):
        build_atlas(small_figure, size=128, gutter=5, max_stretch=1.1, strict_stretch=True)


# ------------------------------------------------------------------------------------------ end to end

@pytest.mark.slow
def test_disco_process_completes_on_the_figure_and_warns(small_figure, tmp_path, monkeypatch, capsys):
    """The whole pipeline on an atlas of thin parts with split charts: a bound out of reach (1.1, forced
    into the pipeline's build_atlas) must not stop it, and the CLI says so."""
    from disco_core.cli import build_parser, main
    from disco_core.model.bundle import load_bundle

    small_figure.trimesh.export(tmp_path / "figure_small.ply")
    shutil.copy(DATA / "figure_scene.toml", tmp_path / "scene.toml")
    assert main(["--quiet", "simulate", str(tmp_path / "scene.toml"), "--out", str(tmp_path / "capture")]) == 0
    monkeypatch.setattr(atlas_mod, "build_atlas", partial(atlas_mod.build_atlas, max_stretch=1.1))
    capsys.readouterr()
    out = tmp_path / "figure.disco"
    assert main(["--quiet", "process", str(tmp_path / "capture"), "--out", str(out), "--atlas-size", "256",
                 "--detail-strength", "0.5"]) == 0  # the detail texture lives on the split charts too
    assert "warning: texture stretch" in capsys.readouterr().err
    st = json.loads((out / "model.json").read_text())["statistics"]["atlas"]
    assert st["stretch_ok"] is False and st["split_faces"] > 0 and "coarser" in st["stretch_warning"]
    m = load_bundle(out)
    assert m.atlas.info["stretch_warning"] == st["stretch_warning"]
    for k in ("T_rho", "kernel_params", "correction"):
        assert np.all(np.isfinite(np.asarray(getattr(m, k)))), k
    assert np.asarray(m.T_rho)[m.atlas.chart_texel].min() > 0
    args = build_parser().parse_args(["process", "c", "--out", "o", "--atlas-strict-stretch"])
    assert args.atlas_strict_stretch is True


def test_no_budget_for_splitting_still_fits_the_atlas(small_figure):
    from disco_core.geometry.atlas_build import unwrap

    u = unwrap(small_figure, size=128, gutter=5, max_stretch=1.1, split_budget=0.0)
    assert not u.info["stretch_ok"] and u.info["split_faces"] == 0 and u.info["faces_over"] > 0
    assert u.info["packed_side"] <= 128 and u.uv.min() >= 0.0 and u.uv.max() <= 1.0
    assert u.info["packed_side"] >= 128 * 0.97  # packed to size, not left at the probe's scale
