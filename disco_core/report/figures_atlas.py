"""PNG figure of the texture atlas (the paper's Figure 7: "an example texture atlas of size 512x512
pixel with borders"), with what the paper does not draw: the seam links and the stretch.

:func:`figure_atlas` draws three panels of one :class:`~disco_core.geometry.atlas.Atlas`:

1. **charts and gutters** — every chart texel in its chart's colour (shaded by the normal's z, so the
   shape shows); every gutter texel in the PALE colour of the chart its link lands in. A border drawn
   in a neighbour's colour is a seam crossing to that neighbour; a border in its own chart's pale
   colour continues inside the same chart (or stops at an open boundary). Empty texels are black.
2. **texture stretch** — the Sander et al. (2001) L-infinity stretch of each chart texel's face
   (1 = the mean texel size; the bound is ``max_stretch``), gutters grey;
3. **texture with gutters filled** — ``texture (S, S, 3)`` if given, else the interpolated normals as
   RGB (``0.5 + 0.5 n``), after :func:`~disco_core.geometry.atlas.fill_gutter`: across a good seam the
   border continues its chart's pattern smoothly.

matplotlib (Agg, selected inside the function); the file is written atomically, re-encoded with a
palette when over ``MAX_PNG_BYTES``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..geometry.atlas import Atlas, fill_gutter
from .figures import save_figure

MAX_PNG_BYTES = 300_000  # texture-heavy panels; palette re-encoding bands the normal map
DPI = 100


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def chart_colours(n: int, seed: int = 3) -> np.ndarray:
    """``(n, 3)`` float distinct-ish saturated colours (golden-angle hues, shuffled)."""
    import matplotlib.colors as mcolors

    h = (np.arange(n) * 0.6180339887) % 1.0
    rng = np.random.default_rng(seed)
    s = 0.55 + 0.35 * rng.random(n)
    v = 0.75 + 0.2 * rng.random(n)
    return mcolors.hsv_to_rgb(np.column_stack([h, s, v]))


def chart_image(atlas: Atlas) -> np.ndarray:
    """``(S, S, 3)`` float RGB of panel 1 (charts, gutters in the pale colour of their link's chart)."""
    S = atlas.size
    col = chart_colours(int(atlas.chart.max()) + 1 if atlas.chart.max() >= 0 else 1)
    img = np.zeros((S * S, 3))
    ct = np.flatnonzero(atlas.chart_texel.ravel())
    shade = 0.7 + 0.3 * np.abs(atlas.normal.reshape(-1, 3)[ct, 2])
    img[ct] = col[atlas.chart.ravel()[ct]] * shade[:, None]
    gt = np.flatnonzero(atlas.gutter_texel.ravel())
    lc = atlas.chart.ravel()[atlas.link.ravel()[gt]]
    img[gt] = 0.4 * col[lc] + 0.6
    return img.reshape(S, S, 3)


def figure_atlas(path: str | Path, atlas: Atlas, texture: np.ndarray | None = None, title: str = "") -> Path:
    """Write the three-panel atlas figure (see the module docstring) to ``path``; returns it."""
    plt = _plt()
    S = atlas.size
    fig, ax = plt.subplots(1, 3, figsize=(15.5, 5.6))
    ax[0].imshow(chart_image(atlas), interpolation="nearest")
    ax[0].set_title("charts (shaded) and gutters (pale: colour of the link's chart)", fontsize=9)
    st = np.full((S, S), np.nan)
    if atlas.face_stretch is not None:
        m = atlas.chart_texel
        st[m] = atlas.face_stretch[atlas.face[m], 1]
    bg = np.zeros((S, S, 3))
    bg[atlas.gutter_texel] = 0.55
    ax[1].imshow(bg, interpolation="nearest")
    vmax = max(2.0, float(np.nanmax(st)) if np.isfinite(st).any() else 2.0)
    im = ax[1].imshow(np.ma.masked_invalid(st), cmap="viridis", vmin=1.0, vmax=vmax, interpolation="nearest")
    fig.colorbar(im, ax=ax[1], fraction=0.046, pad=0.02, label="L-infinity stretch of the face")
    ax[1].set_title(f"texture stretch (Sander 2001): L2 {atlas.stretch.get('l2', 0):.3f}, "
                    f"Linf max {atlas.stretch.get('linf_max', 0):.2f}", fontsize=9)
    if texture is None:
        tex = np.where(atlas.chart_texel[..., None], 0.5 + 0.5 * atlas.normal, 0.0)
        name = "interpolated normals (0.5 + 0.5 n)"
    else:
        tex = np.asarray(texture, np.float64)
        tex = tex if tex.ndim == 3 else np.repeat(tex[..., None], 3, axis=2)
        lo, hi = np.percentile(tex[atlas.chart_texel], [1, 99]) if atlas.chart_texel.any() else (0.0, 1.0)
        tex = np.clip((tex - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
        name = "texture"
    tex = np.where((atlas.chart_texel | atlas.gutter_texel)[..., None], fill_gutter(atlas, tex), 0.0)
    ax[2].imshow(np.clip(tex[..., :3], 0.0, 1.0), interpolation="nearest")
    ax[2].set_title(f"{name}, gutters filled from their links", fontsize=9)
    for a in ax:
        a.set_xticks([])
        a.set_yticks([])
    info = atlas.info
    fig.suptitle(title or (f"atlas {S}x{S}, gutter {atlas.gutter}: {int(info.get('charts', 0))} charts, "
                           f"texel {info.get('texel_mm', atlas.texel_mm):.2f} mm, "
                           f"{100 * info.get('used_fraction', 0):.0f}% of texels in charts"), fontsize=11)
    return save_figure(fig, path, DPI, MAX_PNG_BYTES)


def write_demo_atlas_figure(path: str | Path, size: int = 256, gutter: int = 5) -> dict:
    """Build the atlas of the demo scene's mesh (``disco_core/data/demo_scene.toml``) and draw it to
    ``path``; returns the atlas's ``stretch`` and ``info`` (what ``docs/atlas.md`` quotes)."""
    from ..geometry.atlas import build_atlas
    from ..simulate.scene import default_scene_path, load_scene

    mesh = load_scene(default_scene_path()).mesh
    atlas = build_atlas(mesh, size=size, gutter=gutter)
    figure_atlas(path, atlas)
    return {"stretch": dict(atlas.stretch), "info": dict(atlas.info)}
