"""The texture atlas of the hierarchical model (paper §3.1, §7, §7.2): the light map, the local filter
kernels, the correction texture and the detail texture all live on it.

The paper uses "a texture atlas with a border and with a low guaranteed upper limit for texture
stretch (on the order of 2)" (§7, Figure 7) and lets "each boundary texel link ... to a corresponding
non-boundary texel in a different map of the atlas that is used instead of the boundary texel during
filtering" (§7.2). Here:

- :func:`build_atlas` charts and packs the mesh with xatlas in a subprocess (:mod:`.atlas_build`,
  stretch bounded by splitting charts further, measured after Sander et al. 2001; where even that
  cannot meet the bound, the best atlas found with ``info["stretch_warning"]``, or
  :class:`~disco_core.errors.MeshError` with ``strict_stretch``), then gives every texel its meaning
  (:mod:`.atlas_raster`): a **chart texel** (centre inside a chart triangle) owns a surface point
  (face, barycentrics, point, interpolated vertex normal) and an area; a **gutter texel** (not in a
  chart, within ``gutter`` texels of one, chessboard distance) is the nearest chart's uv map
  extrapolated across the seam: the surface point found by walking from that chart's nearest
  triangle, unfolded, to the texel's extrapolated position; it links to the chart texel (of whatever
  chart) containing that point and copies its face/bary/point/normal. Empty texels are -1/0.
- :func:`texel_graph` — the 4-neighbour :class:`~disco_core.process.filtering.FilterGraph` over chart
  texels with gutter neighbours replaced by their links (§7.2), edge lengths the 3D distances;
- :func:`fill_gutter` (link copy, or the seamless "smooth" fill), :func:`sample_atlas` (bilinear,
  gutter-aware) and its precomputable :func:`sampling_matrix`, :func:`surface_to_uv`,
  :func:`texel_of_surface`.

Texel areas (a departure, stated): a chart texel owns ``ratio_f x k_c`` mm^2, with ``ratio_f`` its
face's 3D area per uv texel area and ``k_c`` one factor per chart that makes the chart's texels sum
to the chart's 3D area (the texel centres inside a chart cover its uv area only up to a boundary
discretisation error; ``k_c`` is within a few per cent of 1, see ``info``). So the areas sum to the
mesh area exactly and vary smoothly inside a chart. A chart too small to contain a texel centre
claims the texel under its largest face's centroid.

Seamless sampling (beyond the paper): a link is a whole texel, so the link copy is off by up to a
texel at a seam and bilinear sampling across it is only first-order accurate. ``seam_uv`` keeps each
gutter texel's exact surface point and :attr:`Atlas.seam_operator` reconstructs the texture there;
``sample_atlas`` uses it by default, filtering and kernel redirection use the links (docs/atlas.md).

Conventions (CONTRACTS3 §1): texel (row i, col j) has its centre at uv ``((j + 0.5) / S, (i + 0.5) / S)``;
flat index ``i * S + j``; uv in [0, 1]; mm; float32 storage.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import scipy.sparse as sp
from scipy import ndimage
from scipy.sparse import csgraph

from ..constants import ATLAS_SEAM_ITERATIONS as SEAM_ITERATIONS
from ..constants import ATLAS_SEAM_PRUNE as SEAM_PRUNE
from ..errors import InputError, SchemaError
from .atlas_build import texture_stretch, unwrap
from .atlas_raster import _bary2, chart_texel_at, gutter_links, rasterise
from .mesh import Mesh, interpolated_normals

_ARRAYS = {  # name -> (dtype, trailing shape after (S, S)); None = not an (S, S) texture
    "uv": (np.float32, None), "uv_faces": (np.int32, None), "vmap": (np.int32, None),
    "face": (np.int32, ()), "bary": (np.float32, (3,)), "point": (np.float32, (3,)),
    "normal": (np.float32, (3,)), "chart_texel": (np.bool_, ()), "gutter_texel": (np.bool_, ()),
    "link": (np.int32, ()), "area": (np.float32, ()), "chart": (np.int32, ()),
}


@dataclass(frozen=True, eq=False)
class Atlas:
    """A square texture atlas with gutters and seam links (fields as CONTRACTS3 §1)."""

    size: int
    gutter: int
    uv: np.ndarray  # (Va, 2) float32 in [0, 1]
    uv_faces: np.ndarray  # (F, 3) int32 rows of uv, mesh face order
    vmap: np.ndarray  # (Va,) int32 mesh vertex of each atlas vertex
    face: np.ndarray  # (S, S) int32, -1 empty
    bary: np.ndarray  # (S, S, 3) float32
    point: np.ndarray  # (S, S, 3) float32 mm
    normal: np.ndarray  # (S, S, 3) float32 unit (0 on empty texels)
    chart_texel: np.ndarray  # (S, S) bool
    gutter_texel: np.ndarray  # (S, S) bool
    link: np.ndarray  # (S, S) int32 flat chart-texel index, itself for chart texels, -1 empty
    area: np.ndarray  # (S, S) float32 mm^2 on chart texels, 0 elsewhere
    chart: np.ndarray  # (S, S) int32 chart id (a gutter texel: the chart it borders), -1 empty
    stretch: dict  # {"l2", "linf_max", "linf_p99", "shrink_max"} (Sander et al. 2001, normalised)
    face_stretch: np.ndarray | None = None  # (F, 2) float32 [L2, Linf] per face
    info: dict = field(default_factory=dict)  # build statistics (floats)
    seam_uv: np.ndarray | None = None  # (S, S, 2) float32 uv of the exact surface point of each texel
    #                                    (gutter: across the seam; chart: its own centre; empty: 0)

    @property
    def n_chart(self) -> int:
        """Number of chart texels."""
        return int(np.count_nonzero(self.chart_texel))

    @property
    def texel_mm(self) -> float:
        """Mean edge length in mm of a chart texel, ``sqrt(surface area / chart texels)``."""
        return float(np.sqrt(float(self.area.sum(dtype=np.float64)) / max(self.n_chart, 1)))

    @cached_property
    def face_chart(self) -> np.ndarray:
        """``(F,) int64`` chart id of every mesh face (connected components of the uv mesh)."""
        return _face_charts(self.uv_faces, len(self.uv))

    @cached_property
    def nearest_chart(self) -> np.ndarray:
        """``(S, S) int64`` flat index of the nearest chart texel (Euclidean, texel units)."""
        _, (ni, nj) = ndimage.distance_transform_edt(~self.chart_texel, return_indices=True)
        return (ni * self.size + nj).astype(np.int64)

    @cached_property
    def seam_operator(self) -> sp.csr_matrix:
        """``(n_gutter, S*S)`` CSR: the values of the gutter texels (in ``gutter_texel`` flat order) as
        weights of chart texels, such that every gutter value is the bilinear reconstruction of the
        texture at the gutter texel's exact surface point (``seam_uv``). Bilinear taps there can be
        gutter texels themselves (the point lies near the other chart's border), so the operator is
        the fixed point ``P = M_c + M_g P`` (started from the links, iterated, pruned). Without
        ``seam_uv`` it is the link copy."""
        S = self.size
        g = np.flatnonzero(self.gutter_texel.ravel())
        link = self.link.ravel().astype(np.int64)
        P = sp.csr_matrix((np.ones(len(g)), (np.arange(len(g)), link[g])), shape=(len(g), S * S))
        if self.seam_uv is None or not len(g):
            return P
        idx, w = bilinear_taps(self.seam_uv.reshape(-1, 2)[g], S, (self.chart_texel | self.gutter_texel).ravel())
        ok = w.sum(1) > 1e-12
        w = np.where(ok[:, None], w / np.maximum(w.sum(1, keepdims=True), 1e-12), 0.0)
        pos = np.full(S * S, -1, np.int64)
        pos[g] = np.arange(len(g))
        isg = pos[idx] >= 0
        rows = np.repeat(np.arange(len(g)), 4).reshape(-1, 4)
        Mc = sp.csr_matrix(((w * ~isg).ravel(), (rows.ravel(), idx.ravel())), shape=(len(g), S * S))
        Mg = sp.csr_matrix(((w * isg).ravel(), (rows.ravel(), np.maximum(pos[idx], 0).ravel())),
                           shape=(len(g), len(g)))
        keep = sp.diags((~ok).astype(np.float64))  # rows without taps keep the link copy
        for _ in range(SEAM_ITERATIONS):
            P = (Mc + Mg @ P + keep @ P).tocsr()
            P.data[P.data < SEAM_PRUNE] = 0.0
            P.eliminate_zeros()
        rs = np.asarray(P.sum(1)).ravel()
        return sp.csr_matrix(sp.diags(1.0 / np.maximum(rs, 1e-12)) @ P)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays for the model bundle: the fields, ``size``/``gutter`` as 0-d int64,
        ``stretch_<key>`` and ``info_<key>`` as 0-d float64, ``face_stretch`` when present."""
        d = {k: np.ascontiguousarray(getattr(self, k), dtype=dt) for k, (dt, _) in _ARRAYS.items()}
        d["size"], d["gutter"] = np.asarray(self.size, np.int64), np.asarray(self.gutter, np.int64)
        if self.face_stretch is not None:
            d["face_stretch"] = np.asarray(self.face_stretch, np.float32)
        if self.seam_uv is not None:
            d["seam_uv"] = np.asarray(self.seam_uv, np.float32)
        for pre, dic in (("stretch_", self.stretch), ("info_", self.info)):
            for k, v in dic.items():
                if isinstance(v, (int, float, np.integer, np.floating)) and np.isfinite(v):
                    d[pre + k] = np.asarray(float(v), np.float64)
        return d

    @staticmethod
    def from_arrays(d: dict[str, np.ndarray]) -> "Atlas":
        """Inverse of :meth:`to_arrays`; raises :class:`SchemaError` on missing or inconsistent arrays."""
        where = "atlas arrays"
        missing = [k for k in list(_ARRAYS) + ["size", "gutter"] if k not in d]
        if missing:
            raise SchemaError(f"missing atlas arrays {missing}", where, "re-run `disco process`")
        S = int(np.asarray(d["size"]))
        kw = {"size": S, "gutter": int(np.asarray(d["gutter"]))}
        for k, (dt, tail) in _ARRAYS.items():
            a = np.asarray(d[k])
            if tail is not None and a.shape != (S, S) + tail:
                raise SchemaError(f"atlas '{k}' has shape {a.shape}, expected {(S, S) + tail}", where,
                                  "re-run `disco process`")
            if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
                raise SchemaError(f"atlas '{k}' holds NaN or Inf", where, "re-run `disco process`")
            kw[k] = np.ascontiguousarray(a, dtype=dt)
        if kw["uv"].ndim != 2 or kw["uv"].shape[1] != 2 or kw["uv_faces"].ndim != 2 \
                or kw["uv_faces"].shape[1] != 3 or kw["vmap"].shape != (len(kw["uv"]),):
            raise SchemaError("atlas uv / uv_faces / vmap have inconsistent shapes", where)
        uvf = kw["uv_faces"]
        if uvf.size and (uvf.min() < 0 or uvf.max() >= len(kw["uv"])):
            raise SchemaError(f"atlas uv_faces index outside the {len(kw['uv'])} uv vertices", where,
                              "re-run `disco process`")
        if kw["vmap"].size and kw["vmap"].min() < 0:
            raise SchemaError("atlas vmap holds negative vertex indices", where, "re-run `disco process`")
        link = kw["link"]
        if link.min() < -1 or link.max() >= S * S or not kw["chart_texel"].ravel()[link[link >= 0]].all():
            raise SchemaError("atlas links point outside the chart texels", where, "re-run `disco process`")
        fs = d.get("face_stretch")
        kw["face_stretch"] = None if fs is None else np.asarray(fs, np.float32)
        su = d.get("seam_uv")
        if su is not None and (np.shape(su) != (S, S, 2) or not np.all(np.isfinite(su))):
            raise SchemaError(f"atlas 'seam_uv' has shape {np.shape(su)}, expected {(S, S, 2)}", where)
        kw["seam_uv"] = None if su is None else np.asarray(su, np.float32)
        kw["stretch"] = {k[8:]: float(np.asarray(v)) for k, v in d.items() if k.startswith("stretch_")}
        kw["info"] = {k[5:]: float(np.asarray(v)) for k, v in d.items() if k.startswith("info_")}
        msg = stretch_warning(kw["info"], kw["stretch"].get("linf_max", 1.0))
        if msg:
            kw["info"]["stretch_warning"] = msg
        return Atlas(**kw)


# ----------------------------------------------------------------------------------------------- build

def _face_charts(uv_faces: np.ndarray, n_uv: int) -> np.ndarray:
    f = np.asarray(uv_faces, np.int64)
    g = sp.coo_matrix((np.ones(2 * len(f)), (np.r_[f[:, 0], f[:, 0]], np.r_[f[:, 1], f[:, 2]])),
                      shape=(n_uv, n_uv))
    _, lab = csgraph.connected_components(g, directed=False)
    return lab[f[:, 0]].astype(np.int64)


def bilinear_taps(uv: np.ndarray, S: int, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(idx (n, 4) int64 flat texels, w (n, 4) float64)`` bilinear taps of ``uv (n, 2)`` (clipped to
    [0, 1]); taps on texels where ``valid (S*S,)`` is False get weight 0 (weights not renormalised)."""
    q = np.clip(np.asarray(uv, np.float64), 0.0, 1.0) * S - 0.5
    base = np.floor(q).astype(np.int64)
    fr = q - base
    idx, w = np.empty((len(q), 4), np.int64), np.empty((len(q), 4))
    for c, (di, dj) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
        i, j = np.clip(base[:, 1] + di, 0, S - 1), np.clip(base[:, 0] + dj, 0, S - 1)
        idx[:, c] = i * S + j
        w[:, c] = (fr[:, 1] if di else 1 - fr[:, 1]) * (fr[:, 0] if dj else 1 - fr[:, 0])
    return idx, np.where(valid[idx], w, 0.0)


def _claim_lost_charts(face, bary, tri, a_uv, fch, ctrue, S):
    """Charts without a texel centre claim the texel under their largest face's centroid (in place).
    Returns ``(texels, areas)`` of charts whose texel was already taken: their area goes there."""
    nch = len(ctrue)
    has = np.zeros(nch, bool)
    has[fch[face[face >= 0]]] = True
    if has.all():
        return np.zeros(0, np.int64), np.zeros(0)
    lost = np.flatnonzero(~has)
    order = np.lexsort((a_uv, fch))  # by chart, largest face last
    last = np.r_[np.flatnonzero(np.diff(fch[order])), len(order) - 1]
    big = order[last][lost]  # chart ids are 0..nch-1, each with faces
    r = np.clip(np.rint(tri[big].mean(1)).astype(np.int64), 0, S - 1)
    fl = r[:, 1] * S + r[:, 0]
    take = np.zeros(len(fl), bool)
    take[np.unique(fl, return_index=True)[1]] = True
    take &= face[fl] < 0
    b = np.clip(_bary2(r.astype(np.float64), tri[big]), 0.0, None)
    face[fl[take]], bary[fl[take]] = big[take], b[take] / b[take].sum(1, keepdims=True)
    return fl[~take], ctrue[lost[~take]]


def build_atlas(mesh: Mesh, size: int = 512, gutter: int = 5, max_stretch: float = 2.0,
                timeout_s: float = 300.0, strict_stretch: bool = False) -> Atlas:
    """Chart, pack and rasterise ``mesh`` into a ``size`` x ``size`` atlas with ``gutter``-texel borders.

    xatlas runs in a subprocess (a crash or a hang raises :class:`~disco_core.errors.MeshError`, the
    caller survives); its L-infinity stretch is bounded by ``max_stretch``: charts are split further
    until it holds (:mod:`.atlas_worker`). Where even that cannot meet it, the best atlas found is
    returned and ``info["stretch_warning"]`` says so (``info["stretch_ok"] == 0``); with
    ``strict_stretch`` a :class:`~disco_core.errors.MeshError` is raised instead. See the module
    docstring.
    """
    S, G = int(size), int(gutter)
    un = unwrap(mesh, S, G, max_stretch, timeout_s, strict_stretch=strict_stretch)
    V, faces = mesh.vertices, np.asarray(mesh.faces, np.int64)
    uvf = un.uv_faces.astype(np.int64)
    X = un.uv.astype(np.float64) * S - 0.5
    face, bary = rasterise(X, uvf, S)
    face, bary = face.ravel(), bary.reshape(-1, 3)
    fch = _face_charts(uvf, len(X))
    nch = int(fch.max()) + 1
    tri = X[uvf]
    det = (tri[:, 1, 0] - tri[:, 0, 0]) * (tri[:, 2, 1] - tri[:, 0, 1]) \
        - (tri[:, 2, 0] - tri[:, 0, 0]) * (tri[:, 1, 1] - tri[:, 0, 1])
    a_uv, a3 = 0.5 * np.abs(det), mesh.face_areas
    ctrue = np.bincount(fch, a3, nch)
    extra_fl, extra_a = _claim_lost_charts(face, bary, tri, a_uv, fch, ctrue, S)
    chart_texel = face >= 0
    ct = np.flatnonzero(chart_texel)
    # areas: the face's mm^2 per uv texel x one factor per chart (exact chart sums)
    area = np.zeros(S * S)
    area[ct] = np.where(a_uv > 0, a3 / np.maximum(a_uv, 1e-300), 0.0)[face[ct]]
    csum = np.bincount(fch[face[ct]], area[ct], nch)
    k = np.where(csum > 0, ctrue / np.maximum(csum, 1e-300), 0.0)
    area[ct] *= k[fch[face[ct]]]
    np.add.at(area, extra_fl, extra_a)
    chart = np.full(S * S, -1, np.int64)
    chart[ct] = fch[face[ct]]
    point, normal = np.zeros((S * S, 3)), np.zeros((S * S, 3))
    point[ct] = np.einsum("nk,nkd->nd", bary[ct], V[faces[face[ct]]])
    normal[ct] = interpolated_normals(mesh, face[ct], bary[ct])
    # gutters: extrapolate the nearest chart triangle, walk across the seam, link
    cmask = chart_texel.reshape(S, S)
    _, (ni, nj) = ndimage.distance_transform_edt(~cmask, return_indices=True)
    nearest = (ni * S + nj).ravel()
    cheb, (ci, cj) = ndimage.distance_transform_cdt(~cmask, metric="chessboard", return_indices=True)
    cheb = cheb.ravel()
    gt = np.flatnonzero(~chart_texel & (cheb <= G))
    link = np.full(S * S, -1, np.int64)
    link[ct] = ct
    seam_uv = np.zeros((S * S, 2))
    seam_uv[ct] = (np.column_stack([ct % S, ct // S]) + 0.5) / S
    info = {}
    if len(gt):
        fstar, lk, gf, gb = gutter_links(mesh, X, uvf, tri, face, chart, fch, nearest, gt)
        link[gt] = lk
        face[gt], bary[gt], point[gt], normal[gt] = face[lk], bary[lk], point[lk], normal[lk]
        chart[gt] = fch[fstar]
        seam_uv[gt] = np.einsum("nk,nkd->nd", gb, un.uv[uvf[gf]].astype(np.float64))
        err = np.linalg.norm(np.einsum("nk,nkd->nd", gb, V[faces[gf]]) - point[lk], axis=1)
        info.update(link_err_mm_max=float(err.max()), link_err_mm_p99=float(np.percentile(err, 99)))
    gutter_texel = np.zeros(S * S, bool)
    gutter_texel[gt] = True
    per_face, summary = texture_stretch(V[un.vmap], un.uv, uvf)
    # smallest chessboard gap between texels of two different charts (>= 2 G - 1 wanted)
    lab, dist = chart[(ci * S + cj).ravel()].reshape(S, S), cheb.reshape(S, S)
    gaps = np.r_[(dist[:, 1:] + dist[:, :-1] + 1)[lab[:, 1:] != lab[:, :-1]],
                 (dist[1:] + dist[:-1] + 1)[lab[1:] != lab[:-1]]]
    texel_mm = float(np.sqrt(a3.sum() / max(len(ct), 1)))
    kc = k[csum > 0]
    info.update({
        "charts": float(nch), "chart_texels": float(len(ct)), "gutter_texels": float(len(gt)),
        "used_fraction": len(ct) / float(S * S), "texel_mm": texel_mm,
        "texels_per_mm_xatlas": float(un.info.get("texels_per_mm", 0.0)),
        "area_scale_min": float(kc.min(initial=1.0)), "area_scale_max": float(kc.max(initial=1.0)),
        "area_scale_mean_dev": float(np.sum(ctrue[csum > 0] * np.abs(kc - 1.0)) / max(a3.sum(), 1e-300)),
        "chart_gap_min": float(gaps.min(initial=2 * S)), "seconds_xatlas": float(un.info["seconds_xatlas"]),
        "max_cost": float(un.info.get("max_cost", 0.0)), "charts_sharing_a_texel": float(len(extra_fl)),
    })
    info.update(_stretch_info(per_face[:, 1], a3, float(max_stretch), un.info))
    if "link_err_mm_max" in info:
        info["link_err_texels_p99"] = info["link_err_mm_p99"] / max(texel_mm, 1e-12)
    sh = (S, S)
    return Atlas(
        size=S, gutter=G, uv=un.uv.astype(np.float32), uv_faces=un.uv_faces.astype(np.int32),
        vmap=un.vmap.astype(np.int32), face=face.reshape(sh).astype(np.int32),
        bary=bary.reshape(sh + (3,)).astype(np.float32), point=point.reshape(sh + (3,)).astype(np.float32),
        normal=normal.reshape(sh + (3,)).astype(np.float32), chart_texel=chart_texel.reshape(sh),
        gutter_texel=gutter_texel.reshape(sh), link=link.reshape(sh).astype(np.int32),
        area=area.reshape(sh).astype(np.float32), chart=chart.reshape(sh).astype(np.int32),
        stretch=summary, face_stretch=per_face.astype(np.float32), info=info,
        seam_uv=seam_uv.reshape(sh + (2,)).astype(np.float32))


def _stretch_info(linf: np.ndarray, a3: np.ndarray, bound: float, worker: dict) -> dict:
    """The stretch bound's part of ``info``: the bound, whether it holds, what is over it, what the
    retry ladder did, and the warning text when it does not hold."""
    over = linf > bound
    d = {"stretch_bound": bound, "stretch_ok": float(not over.any()), "faces_over_bound": float(over.sum()),
         "area_over_bound_fraction": float(a3[over].sum() / max(float(a3.sum()), 1e-300)),
         "chart_tries": float(worker.get("chart_tries", 0)), "chart_rung": float(worker.get("rung", 0)),
         "split_faces": float(worker.get("split_faces", 0)), "split_rounds": float(worker.get("split_rounds", 0)),
         "split_footprint": float(worker.get("split_footprint", 0.0)),
         "pack_tries": float(worker.get("pack_tries", 0))}
    d.update({k: float(worker[k]) for k in ("seconds_charting", "seconds_packing", "seconds_splitting") if k in worker})
    msg = stretch_warning(d, float(linf.max(initial=1.0)))
    if msg:
        d["stretch_warning"] = msg
    return d


def stretch_warning(info: dict, linf_max: float) -> str:
    """The warning for an atlas whose stretch misses its bound (``""`` when it holds), from the
    numbers in ``info`` (so an atlas read back from its arrays says the same)."""
    if info.get("stretch_ok", 1.0) or "stretch_bound" not in info:
        return ""
    return (f"texture stretch {linf_max:.2f} exceeds max_stretch {info['stretch_bound']:g} at "
            f"{int(info.get('faces_over_bound', 0))} faces ({100 * info.get('area_over_bound_fraction', 0):.2g} % "
            f"of the surface) after {int(info.get('chart_tries', 0))} chart settings and "
            f"{int(info.get('split_faces', 0))} faces split into charts of their own: the local term and "
            f"the detail texture are coarser there (paper §7 asks for a bound of about 2) — use a larger "
            f"atlas or remesh the surface for the bound, or strict_stretch to refuse such an atlas")


# --------------------------------------------------------------------------------------------- use it

def texel_graph(atlas: Atlas):
    """``(FilterGraph, ids (n,) int64)``: the 4-neighbour graph over chart texels (node ``i`` is the
    chart texel of flat index ``ids[i]``); a neighbour that is a gutter texel is replaced by its link
    (§7.2); edge length = 3D distance between the texel points (mm)."""
    from ..process.filtering import FilterGraph

    S = atlas.size
    ids = np.flatnonzero(atlas.chart_texel.ravel())
    node = np.full(S * S, -1, np.int64)
    node[ids] = np.arange(len(ids))
    link, pts = atlas.link.ravel().astype(np.int64), atlas.point.reshape(-1, 3).astype(np.float64)
    i, j = ids // S, ids % S
    ea, eb = [], []
    for di, dj in ((0, 1), (1, 0), (0, -1), (-1, 0)):
        ii, jj = i + di, j + dj
        ok = (ii >= 0) & (ii < S) & (jj >= 0) & (jj < S)
        tgt = link[np.where(ok, ii * S + jj, 0)]
        ok &= tgt >= 0
        ea.append(ids[ok])
        eb.append(tgt[ok])
    ea, eb = np.concatenate(ea), np.concatenate(eb)
    lengths = np.linalg.norm(pts[ea] - pts[eb], axis=1)
    return FilterGraph.from_edges(len(ids), np.column_stack([node[ea], node[eb]]), lengths), ids


def fill_gutter(atlas: Atlas, texture: np.ndarray, mode: str = "link") -> np.ndarray:
    """``texture (S, S[, C])`` with its gutter texels filled (a copy, same dtype); chart and empty
    texels unchanged, only chart texels are read.

    ``mode="link"``: every gutter texel copies its link (§7.2; CONTRACTS3). ``mode="smooth"``: every
    gutter texel gets the bilinear reconstruction of the texture at its exact surface point across
    the seam (:attr:`Atlas.seam_operator`), so bilinear sampling is as smooth across a seam as inside
    a chart (the link copy is off by up to a texel there)."""
    t = np.asarray(texture)
    S = atlas.size
    if t.shape[:2] != (S, S):
        raise InputError(f"texture has shape {t.shape}, expected ({S}, {S}[, C])", "fill_gutter")
    if mode not in ("link", "smooth"):
        raise InputError(f"unknown gutter fill mode {mode!r}", "fill_gutter", "use 'link' or 'smooth'")
    out = t.copy()
    flat = out.reshape(S * S, -1)
    g = np.flatnonzero(atlas.gutter_texel.ravel())
    if mode == "link":
        flat[g] = flat[atlas.link.ravel()[g]]
    else:
        flat[g] = (atlas.seam_operator @ np.asarray(flat, np.float64)).astype(flat.dtype)
    return out


def sampling_matrix(atlas: Atlas, uv: np.ndarray, seams: str = "smooth") -> sp.csr_matrix:
    """``(P, S*S)`` CSR float64 with ``sample_atlas(atlas, T, uv) == M @ T.reshape(S*S, C)``; its
    columns are chart texels only. Build it once for fixed ``uv (P, 2)`` (a camera's pixels) and
    relight every frame with one sparse product."""
    if seams not in ("link", "smooth"):
        raise InputError(f"unknown seam mode {seams!r}", "sample_atlas", "use 'link' or 'smooth'")
    S = atlas.size
    q = np.clip(np.asarray(uv, np.float64).reshape(-1, 2), 0.0, 1.0)
    n = len(q)
    idx, w = bilinear_taps(q, S, (atlas.chart_texel | atlas.gutter_texel).ravel())
    den = w.sum(1)
    w = w / np.maximum(den, 1e-12)[:, None]
    lost = np.flatnonzero(den <= 1e-12)  # four empty taps: the nearest chart texel
    if len(lost):
        r = np.clip(np.rint(q[lost] * S - 0.5).astype(np.int64), 0, S - 1)
        idx[lost, 0], w[lost] = atlas.nearest_chart.ravel()[r[:, 1] * S + r[:, 0]], [1.0, 0.0, 0.0, 0.0]
    rows = np.repeat(np.arange(n), 4)
    gpos = np.full(S * S, -1, np.int64)
    g = np.flatnonzero(atlas.gutter_texel.ravel())
    gpos[g] = np.arange(len(g))
    isg = gpos[idx] >= 0
    Wc = sp.csr_matrix(((w * ~isg).ravel(), (rows, idx.ravel())), shape=(n, S * S))
    Wg = sp.csr_matrix(((w * isg).ravel(), (rows, np.maximum(gpos[idx], 0).ravel())), shape=(n, len(g)))
    if seams == "smooth":
        P = atlas.seam_operator
    else:
        P = sp.csr_matrix((np.ones(len(g)), (np.arange(len(g)), atlas.link.ravel()[g].astype(np.int64))),
                          shape=(len(g), S * S))
    M = (Wc + Wg @ P).tocsr()
    M.eliminate_zeros()
    return M


def sample_atlas(atlas: Atlas, texture: np.ndarray, uv: np.ndarray, seams: str = "smooth") -> np.ndarray:
    """``(P, C) float32`` bilinear samples of ``texture (S, S, C)`` (or ``(S, S)``) at ``uv (P, 2)``
    (clipped to [0, 1]).

    Gutter-aware: only the chart texels of ``texture`` are read; gutter taps take the values of
    :func:`fill_gutter` with ``mode=seams`` (``"smooth"``: seamless, ``"link"``: the link copy), empty
    taps get no weight; a point with four empty taps takes the nearest chart texel's value.
    For many frames at the same ``uv`` use :func:`sampling_matrix` once."""
    t = np.asarray(texture)
    S = atlas.size
    if t.ndim == 2:
        t = t[..., None]
    if t.shape[:2] != (S, S):
        raise InputError(f"texture has shape {np.shape(texture)}, expected ({S}, {S}, C)", "sample_atlas")
    flat = t.reshape(S * S, -1)
    ct = atlas.chart_texel.ravel()
    vals = np.zeros(flat.shape)
    vals[ct] = np.nan_to_num(np.asarray(flat[ct], np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    return np.asarray(sampling_matrix(atlas, uv, seams) @ vals, np.float32)


def surface_to_uv(atlas: Atlas, face, bary) -> np.ndarray:
    """``(P, 2) float32`` atlas uv of surface points given by ``face (P,)`` and ``bary (P, 3)``."""
    f = np.asarray(face, np.int64)
    return np.einsum("nk,nkd->nd", np.asarray(bary, np.float64),
                     atlas.uv[atlas.uv_faces[f]].astype(np.float64)).astype(np.float32)


def texel_of_surface(atlas: Atlas, face, bary) -> np.ndarray:
    """``(P,) int64`` flat index of the chart texel standing for each surface point (``face (P,)``,
    ``bary (P, 3)``): the nearest chart texel of the point's own chart around its uv."""
    S = atlas.size
    X = atlas.uv.astype(np.float64) * S - 0.5
    return chart_texel_at(X, atlas.uv_faces.astype(np.int64), atlas.chart_texel, atlas.chart,
                           atlas.face_chart, atlas.nearest_chart, S, np.asarray(face, np.int64),
                           np.asarray(bary, np.float64))
