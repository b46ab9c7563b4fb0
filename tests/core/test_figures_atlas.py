"""The atlas figure (paper Figure 7 with links and stretch): it is written, and panel 1 marks the
gutters in the colour of the chart their link lands in."""
from __future__ import annotations

import numpy as np
import pytest

from disco_core.geometry.atlas import build_atlas
from disco_core.geometry.mesh import make_mesh
from disco_core.report.figures_atlas import MAX_PNG_BYTES, chart_colours, chart_image, figure_atlas


@pytest.fixture(scope="module")
def atlas():
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=2, radius=15.0)
    return build_atlas(make_mesh(np.asarray(s.vertices), np.asarray(s.faces), "sphere"), size=64)


def test_figure_atlas_writes_a_png(atlas, tmp_path):
    p = figure_atlas(tmp_path / "atlas.png", atlas)
    data = p.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) <= MAX_PNG_BYTES
    tex = np.random.default_rng(0).random((atlas.size, atlas.size))
    assert figure_atlas(tmp_path / "tex.png", atlas, texture=tex).is_file()


def test_chart_image_marks_gutters_with_the_links_chart(atlas):
    img = chart_image(atlas).reshape(-1, 3)
    col = chart_colours(int(atlas.chart.max()) + 1)
    g = np.flatnonzero(atlas.gutter_texel.ravel())
    want = 0.4 * col[atlas.chart.ravel()[atlas.link.ravel()[g]]] + 0.6
    assert np.allclose(img[g], want)
    empty = ~(atlas.chart_texel | atlas.gutter_texel).ravel()
    assert np.all(img[empty] == 0)
