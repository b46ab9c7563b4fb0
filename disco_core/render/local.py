"""The local term as sparse operators on the atlas (paper §3.1, §7, §8 after Lensch et al. 2003).

"Spatially varying filter kernels K_(u,v) that are convolved with the light map model an object's
impulse response in the immediate vicinity of the incoming surface location" (§3.1). The kernel of
chart texel ``t`` (k x k texels, ``model.kernel_size``) at the texel ``u`` of offset ``o``:
``m_t(d) / C(u)`` with ``m_t`` the fitted fall-off (:func:`~disco_core.model.kernels.falloff`),
``d = |x_u - x_t|`` the 3D distance between the texel points and ``C`` the correction texture (§7.1).
Offsets that land on a gutter texel are redirected to its link (§7.2: the kernel crosses the seam
and its energy stays on the surface); an offset that reaches, through a link, a texel the box also
reaches directly is dropped (a radiosity is a density: the same texel twice would count it twice);
offsets off the atlas or on empty texels carry nothing (the gutter is >= the kernel radius + 1, so
this happens only at the surface's own boundary).

**Energy split (CONTRACTS3 §4 and a departure from it, see docs/rendering.md).** F estimates the
hat-averaged R_d *including its near peak*: the Gouraud-interpolated global term of an impulse
spreads the peak's energy over the vertex fans (~3 mm across on the cow), mostly outside a 7x7
kernel (0.6-1.2 mm). Subtracting the global term inside the footprint only (the contract's residual)
therefore still counts the peak twice: +27-37 % of an impulse's energy on a marble slab with 2 mm
edges and 0.25 mm texels (tests/core/test_local_operator.py's setting). So the near part that the
kernels carry is also taken out of F: with a radial window ``w_t(d)`` (1 up to ``rho0 = rho1 / 2``,
smoothstep to 0 at ``rho1_t`` = the distance to the nearest texel outside the box, so that every
texel with ``w > 0`` is in the box),

    dF[r, k, c] = (1 / A_k) sum_t b_k(t) area_t w_t(|x_r - x_t|) m_t,c(|x_r - x_t|) / C_c(x_r)

is the hat projection of the windowed kernels (the same Galerkin rule F follows), and the global
term uses ``F_far = max(F - dF, 0)`` (:attr:`LocalOperator.near_F`). Two splits of the kernel:

- ``"window"`` (the default): ``K_t(u) = w_t(d) m_t(d) / C(u)`` >= 0 and the global term adds
  ``T_rho G_far`` everywhere: the energy of an impulse is ``sum(w m) + energy(F_far)``, within 0.2 %
  of the dipole's on the slab, also for kernels that cross a seam;
- ``"residual"`` (CONTRACTS3 §4 with F_far): ``K_t(u) = m_t(d) / C(u) - T_rho(u) G_far,t(u)`` with
  ``G_far,t(u) = sum_j beta_j(u) sum_k F_far[j, k] b_k(t)`` (beta: u's barycentrics, b: t's; the
  (source face, target face) pairs are gathered once): the total inside the box is the measured near
  field exactly, but the far part inside the box (``(1 - w) m``, between rho0 and the box's edge) is
  counted by the kernel and again, smeared over the fans, by F_far: +2-4 % energy on the slab, for a
  sharp edge about as accurate as the window split (0.034-0.044 vs 0.037-0.054 rel. RMSE). Kept as
  an option; the window split conserves energy and its kernels are never negative.

**Column balance** (``balance=True``, the default; window split). A measured F's near entries are
blurred by the beam and the hat averaging (on the demo cow its diagonal is ~30 % below the truth's,
its column energies within 1 %), so at ~20 % of the near energy ``dF`` exceeds F's entry and the clamp
``F_far >= 0`` keeps energy the kernels carry as well: +1.4-3 % on the demo cow under smooth light.
The balance takes that excess from the far part of the same source vertex: the global term uses
``F_far diag(s)`` with, per vertex k and channel,

    s_k = clip((E_F,k - E_K,k) / (E_F,k - E_dF,k), 0, 1),    E_X,k = sum_r A_r X[r, k]

(``E_K,k``: the energy the kernels carry per unit flux entering in k's hat, the texel kernels' energies
averaged with hat and area weights), so that kernel + far part carry F's column energy. It is a
scaling of the global term's vertex flux (:meth:`LocalOperator.far_flux`), free at relight time.
Measured on the demo cow (docs/rendering.md): smooth 0.0455 -> 0.0423, shadow_edge 0.0531 ->
0.0524, back 0.233 -> 0.201. ``balance=False`` keeps the clamp alone (the contract's version).

Speed: the operator of each channel is one CSR matrix ``(n_chart, n_chart)`` float32 with int32
indices (targets as rows; the three share one sparsity pattern); ``apply`` is three sparse products
with all lights as columns. With the window split the box's corners (``d >= rho1``, where ``w = 0``)
are not stored: 45 of a 7x7 box's 49 entries remain. The alternative layout ``"exponentials"`` (the
two exponentials of m as two channel-independent matrices times the colour-weighted flux, divided by
C) was measured slower (29 vs 15 ms on the cow at 512^2 with 25 non-zeros per texel, CPU load ~7) and
is kept as an option. Building is vectorised over texels (loops over the k^2 offsets and fixed-size
chunks of entries only) and cached per model.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from ..constants import LOCAL_WINDOW_INNER, LOCAL_MAX_REACH
from ..errors import InputError
from ..model.kernels import ALPHA1, ALPHA2, C1, C2, C_CLAMP, N_PARAMS
from .lightmap import check_atlas, chart_position, chart_texels, object_cache, texel_geometry
from .relight import column_sums

SPLITS = ("window", "residual")
#: operator layouts: one matrix per channel, or (window split, fitted kernels only) the two exponentials
#: of m(d) as two channel-independent matrices applied to the colour-weighted flux
LAYOUTS = ("channels", "exponentials")
#: entries per chunk when evaluating kernel values (bounds temporaries to ~100 MB)
_CHUNK = 1 << 19


def kernel_size_of(model, kernel_size: int | None = None) -> int:
    """The kernel size to use: ``kernel_size`` or ``model.kernel_size``; 0 = no local term."""
    k = int(getattr(model, "kernel_size", 0) or 0) if kernel_size is None else int(kernel_size)
    if k < 0 or (k > 0 and (k % 2 == 0 or k < 3)):
        raise InputError(f"kernel size {k} is not an odd number >= 3 (or 0 for no local term)",
                         fix="use 5, 7 or 9")
    return k


def _texture(model, name: str, S: int, channels: int, default: float) -> np.ndarray:
    a = getattr(model, name, None)
    if a is None:
        return np.full((S * S, channels), default, np.float64)
    a = np.asarray(a, np.float64)
    if a.shape != (S, S, channels):
        raise InputError(f"model.{name} has shape {a.shape}, expected ({S}, {S}, {channels})",
                         fix="the textures must match the atlas; re-run `disco process`")
    return a.reshape(S * S, channels)


def _clean_correction(C: np.ndarray) -> np.ndarray:
    """C with non-finite or non-positive values set to 1 and the rest clamped to [1/C_CLAMP, C_CLAMP]."""
    ok = np.isfinite(C) & (C > 0)
    return np.clip(np.where(ok, C, 1.0), 1.0 / C_CLAMP, C_CLAMP)


def _finite(a) -> np.ndarray:
    a = np.asarray(a, np.float64)
    return np.where(np.isfinite(a), a, 0.0)


def window(d, rho1) -> np.ndarray:
    """Radial window ``w(d)``: 1 for ``d <= LOCAL_WINDOW_INNER * rho1``, smoothstep down to 0 at ``rho1``."""
    d = np.asarray(d, np.float64)
    rho1 = np.maximum(np.asarray(rho1, np.float64), 1e-9)
    rho0 = LOCAL_WINDOW_INNER * rho1
    s = np.clip((rho1 - d) / np.maximum(rho1 - rho0, 1e-12), 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


@dataclass(eq=False)
class LocalOperator:
    """Sparse local-term operators of one model (see the module docstring).

    ``mats`` (layout ``"channels"``): three CSR ``(n_chart, n_chart)`` float32 matrices with one
    sparsity pattern, ``mats[c][u, t]`` = radiosity at chart texel ``u`` (mW/mm^2) per mW entering at
    chart texel ``t``, channel c (layout ``"exponentials"``: the two windowed exponentials, see
    ``src_weights``/``dst_weights``). ``near_F``: three CSR ``(N, N)`` float32 matrices ``dF`` (mm^-2)
    to subtract from F. ``texels (n_chart,) int64`` flat indices of the chart texels (rows/columns).
    ``far_scale (N, 3) float64 | None``: the column balance ``s`` (None without it), applied to the global
    term's vertex flux by :meth:`far_flux`.
    ``stats``: counts (``nnz``, ``redirected``, ``off_atlas_offsets``, ``dropped_far``,
    ``negative_fraction``, ``near_F_clamped_fraction``, ``far_scale_median``, ``far_removed_fraction``)
    and ``build_s``.
    """

    size: int
    split: str
    texels: np.ndarray
    mats: tuple
    near_F: tuple
    stats: dict = field(default_factory=dict)
    layout: str = "channels"
    #: layout "exponentials": ``(c1, c2)`` (n_chart, 3) float32 source weights and ``1 / C`` (n_chart, 3)
    src_weights: tuple = ()
    dst_weights: np.ndarray | None = None
    far_scale: np.ndarray | None = None
    _inputs: tuple = field(default=(), repr=False)

    @classmethod
    def build(cls, model, kernel_size: int | None = None, split: str = "window",
              falloff_fn=None, layout: str = "channels", balance: bool = True) -> "LocalOperator":
        """Build (or fetch from the model's cache) the operators for ``model`` (atlas, kernel_params,
        correction, T_rho, F). Raises InputError for a model without atlas or kernels.

        ``falloff_fn(d (n,) mm, rows (n,) int64) -> (n, 3) mm^-2`` replaces ``falloff(d, params[rows])``
        (``rows``: source chart rows) — for kernels known in closed form (ground truth, baselines).
        ``layout``: see :data:`LAYOUTS` ("exponentials" falls back to "channels" where it does not apply).
        ``balance``: the column balance of the far part (module docstring; window split only)."""
        if split not in SPLITS:
            raise InputError(f"unknown split {split!r}", fix=f"use one of {SPLITS}")
        if layout not in LAYOUTS:
            raise InputError(f"unknown layout {layout!r}", fix=f"use one of {LAYOUTS}")
        if split != "window" or falloff_fn is not None:
            layout = "channels"
        k = kernel_size_of(model, kernel_size)
        if k == 0:
            raise InputError("the model has no local term (kernel_size 0)",
                             fix="render --terms global, or process with a kernel size (5, 7, 9)")
        atlas = check_atlas(model)
        if getattr(model, "kernel_params", None) is None and falloff_fn is None:
            raise InputError("the model has no kernel_params", fix="render --terms global")
        key = ("local", k, split, id(model.kernel_params), id(getattr(model, "correction", None)),
               id(getattr(model, "T_rho", None)), id(model.F), float(model.F_scale), id(atlas), id(falloff_fn), layout,
               bool(balance))
        cache = object_cache(model)
        if key not in cache:
            for old in [c for c in cache if isinstance(c, tuple) and c and c[0] == "local"]:
                del cache[old]  # one operator per model: a rebuilt one replaces it
            op = _build(model, atlas, k, split, falloff_fn, layout, balance)
            # the inputs stay referenced while cached, so their ids in the key cannot be reused
            op._inputs = (model.kernel_params, getattr(model, "correction", None), getattr(model, "T_rho", None),
                          model.F, atlas, falloff_fn)
            cache[key] = op
        return cache[key]

    @property
    def n_chart(self) -> int:
        return int(len(self.texels))

    def apply(self, flux) -> np.ndarray:
        """``flux (n_lights, n_chart, 3)`` mW per chart texel -> local radiosity ``(n_lights, n_chart, 3)``
        float32 mW/mm^2 at the chart texels."""
        phi = np.asarray(flux, np.float32)
        if phi.ndim == 2:
            phi = phi[None]
        if phi.ndim != 3 or phi.shape[1:] != (self.n_chart, 3):
            raise InputError(f"flux has shape {np.shape(flux)}, expected (n_lights, {self.n_chart}, 3)")
        nL = phi.shape[0]
        if self.layout == "exponentials":  # two products with the colour-weighted flux of all lights
            x = np.ascontiguousarray(phi.transpose(1, 0, 2))  # (n, nL, 3)
            y = self.mats[0] @ (x * self.src_weights[0][:, None, :]).reshape(self.n_chart, nL * 3)
            y += self.mats[1] @ (x * self.src_weights[1][:, None, :]).reshape(self.n_chart, nL * 3)
            y = y.reshape(self.n_chart, nL, 3) * self.dst_weights[:, None, :]
            return np.ascontiguousarray(y.transpose(1, 0, 2), dtype=np.float32)
        out = np.empty(phi.shape, np.float32)
        for c in range(3):  # three channels, one sparse product each (all lights at once)
            x = np.ascontiguousarray(phi[:, :, c].T)
            out[:, :, c] = (self.mats[c] @ x).T
        return out

    def far_flux(self, vertex_flux) -> np.ndarray:
        """The global term's vertex flux with the column balance: ``vertex_flux (n_lights, N, 3)`` times
        :attr:`far_scale`; the global term is then ``F far_flux - dF far_flux`` (:meth:`near_apply`)."""
        phi = np.asarray(vertex_flux, np.float64)
        return phi if self.far_scale is None else phi * self.far_scale[None]

    def near_apply(self, vertex_flux) -> np.ndarray:
        """``dF Phi``: ``vertex_flux (n_lights, N, 3)`` -> ``(n_lights, N, 3)`` float64 mW/mm^2, the part of
        ``F Phi`` the kernels carry (subtracted from the global term)."""
        phi = np.asarray(vertex_flux, np.float64)
        out = np.empty(phi.shape)
        for c in range(3):
            out[:, :, c] = (self.near_F[c] @ phi[:, :, c].T).T
        return out


def _box_entries(atlas, k: int):
    """Direct and redirected (source, target) chart-row pairs of the k x k boxes.

    Returns ``(src (n_chart, k*k) int32 with -1 = none, direct targets are rows by construction:
    column o of row u holds the source t with u = t + o)`` and the redirected pairs
    ``(red_t, red_u) int64``, plus counts. Gather form: row u, offset o -> source u - o.
    """
    S = int(atlas.size)
    r = k // 2
    ids = chart_texels(atlas)
    pos = chart_position(atlas)
    link = np.asarray(atlas.link).ravel().astype(np.int64)
    ui, uj = ids // S, ids % S
    offs = [(di, dj) for di in range(-r, r + 1) for dj in range(-r, r + 1)]
    src = np.full((len(ids), len(offs)), -1, np.int32)
    red_t, red_u = [], []
    n_off_atlas = 0
    for o, (di, dj) in enumerate(offs):  # the k^2 offsets; vectorised over texels
        # direct: target u (row), source t = u - o when that texel is a chart texel
        si, sj = ui - di, uj - dj
        inb = (si >= 0) & (si < S) & (sj >= 0) & (sj < S)
        t = np.where(inb, pos[np.where(inb, si * S + sj, 0)], -1)
        src[:, o] = t
        # redirected: source t (chart), the texel t + o is a gutter texel linked to a chart texel
        qi, qj = ui + di, uj + dj
        inb = (qi >= 0) & (qi < S) & (qj >= 0) & (qj < S)
        n_off_atlas += int(np.count_nonzero(~inb))
        q = np.where(inb, qi * S + qj, 0)
        lq = np.where(inb, link[q], -1)
        red = (lq >= 0) & (lq != q)
        if red.any():
            tt = np.flatnonzero(red)
            lu = lq[tt]
            # a link inside t's own box is reached directly already
            inside = (np.abs(lu // S - ui[tt]) <= r) & (np.abs(lu % S - uj[tt]) <= r)
            tt, lu = tt[~inside], lu[~inside]
            red_t.append(tt)
            red_u.append(pos[lu])
    if red_t:
        rt, ru = np.concatenate(red_t), np.concatenate(red_u)
        ok = ru >= 0
        key = np.unique(rt[ok] * len(ids) + ru[ok])
        rt, ru = key // len(ids), key % len(ids)
    else:
        rt = ru = np.zeros(0, np.int64)
    return src, rt, ru, n_off_atlas


def _ring_radius(atlas, k: int, P: np.ndarray, h: np.ndarray) -> np.ndarray:
    """``(n_chart,)``: the 3D distance from each chart texel to the nearest texel of the ring of
    Chebyshev radius ``k // 2`` around it (through links); ``(k // 2 - 0.5) h_t`` where the ring has no
    texel at all. With ``k`` = kernel size + 2 (the first ring outside the box) this is rho1: every
    texel closer than rho1 lies inside the box."""
    S = int(atlas.size)
    r = k // 2
    ids = chart_texels(atlas)
    pos = chart_position(atlas)
    link = np.asarray(atlas.link).ravel().astype(np.int64)
    ui, uj = ids // S, ids % S
    rho1 = np.full(len(ids), np.inf)
    for di in range(-r, r + 1):  # the ring's 8 r offsets; vectorised over texels
        for dj in range(-r, r + 1):
            if max(abs(di), abs(dj)) != r:
                continue
            qi, qj = ui + di, uj + dj
            inb = (qi >= 0) & (qi < S) & (qj >= 0) & (qj < S)
            lq = np.where(inb, link[np.where(inb, qi * S + qj, 0)], -1)
            u = np.where(lq >= 0, pos[np.maximum(lq, 0)], -1)
            ok = np.flatnonzero(u >= 0)
            d = np.linalg.norm(P[u[ok]] - P[ok], axis=1)
            rho1[ok] = np.minimum(rho1[ok], d)
    return np.where(np.isfinite(rho1), rho1, (r - 0.5) * h)


def _vertex_correction(model, atlas, C: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """``(N, 3)`` correction C at the mesh vertices (the chart texel standing for each vertex)."""
    from ..geometry.atlas import texel_of_surface

    mesh = model.mesh
    N = mesh.n_vertices
    faces = np.asarray(mesh.faces, np.int64)
    f_of_v = np.full(N, -1, np.int64)
    corner = np.zeros(N, np.int64)
    f_of_v[faces.ravel()] = np.repeat(np.arange(len(faces)), 3)  # some incident face of each vertex
    corner[faces.ravel()] = np.tile(np.arange(3), len(faces))
    out = np.ones((N, 3))
    has = f_of_v >= 0
    if has.any():
        bary = np.zeros((int(has.sum()), 3))
        bary[np.arange(len(bary)), corner[has]] = 1.0
        tx = texel_of_surface(atlas, f_of_v[has], bary)
        row = pos[np.clip(tx, 0, len(pos) - 1)]
        ok = (tx >= 0) & (row >= 0)
        vals = np.ones((len(tx), 3))
        vals[ok] = C[row[ok]]
        out[has] = vals
    return out


def _near_F(model, atlas, falloff_fn, C_chart, C_vertex, rho1, pos) -> tuple[tuple, dict]:
    """``dF`` per channel (CSR (N, N) float32), the hat projection of the windowed kernels, clamped
    to F's own entries (F_far >= 0); and stats."""
    mesh = model.mesh
    N = mesh.n_vertices
    P, _, area = texel_geometry(atlas)
    ids = chart_texels(atlas)
    face = np.asarray(atlas.face).ravel()[ids].astype(np.int64)
    bary = np.asarray(atlas.bary, np.float64).reshape(-1, 3)[ids]
    V = np.asarray(mesh.vertices, np.float64)
    reach = float(rho1.max(initial=0.0))
    dm = cKDTree(P).sparse_distance_matrix(cKDTree(V), reach, output_type="coo_matrix")
    t, rr, d = dm.row.astype(np.int64), dm.col.astype(np.int64), dm.data
    keep = d < rho1[t]
    t, rr, d = t[keep], rr[keep], d[keep]
    val = (window(d, rho1[t]) * area[t])[:, None] * _finite(falloff_fn(d, t)) / np.maximum(C_vertex[rr], 1e-12)
    A = np.maximum(mesh.vertex_areas, 1e-12)
    kv = np.asarray(mesh.faces, np.int64)[face[t]]  # (e, 3) entry vertices
    rows = np.repeat(rr, 3)
    cols = kv.ravel()
    wgt = (bary[t] / A[kv]).ravel()
    mats, clamped, total = [], 0.0, 0.0
    for c in range(3):
        M = sp.coo_matrix((wgt * np.repeat(val[:, c], 3), (rows, cols)), shape=(N, N)).tocsr()
        M.sum_duplicates()
        rr_c = np.repeat(np.arange(N), np.diff(M.indptr))
        Fv = np.asarray(model.F[rr_c, M.indices, c], np.float64) * float(model.F_scale) if M.nnz else np.zeros(0)
        total += float(M.data.sum())
        new = np.minimum(M.data, np.maximum(Fv, 0.0))
        clamped += float((M.data - new).sum())
        M.data = new.astype(np.float32)
        M.indices, M.indptr = M.indices.astype(np.int32), M.indptr.astype(np.int32)
        mats.append(M)
    return tuple(mats), {"near_F_nnz": int(mats[0].nnz), "near_F_clamped_fraction": clamped / max(total, 1e-300)}


def _far_blocks(model, mats_dF, pair_t: np.ndarray, pair_u: np.ndarray) -> np.ndarray:
    """``(n_pairs, 9, 3) float32``: ``F_far[v_j(f_u), v_k(f_t), c]`` for face pairs (f_t source, f_u target),
    element ``3 j + k``."""
    faces = np.asarray(model.mesh.faces, np.int64)
    vj = np.repeat(faces[pair_u], 3, axis=1)  # (p, 9): j = e // 3
    vk = np.tile(faces[pair_t], (1, 3))  # (p, 9): k = e % 3
    Fb = np.asarray(model.F[vj.ravel(), vk.ravel()], np.float64) * float(model.F_scale)  # (p*9, 3)
    for c in range(3):
        dF = np.asarray(mats_dF[c][vj.ravel(), vk.ravel()], np.float64).ravel()
        Fb[:, c] = np.maximum(Fb[:, c] - dF, 0.0)
    return Fb.reshape(len(pair_t), 9, 3).astype(np.float32)


def _far_balance(model, atlas, mats, near_F, area, layout, src_weights=(), dst_weights=None):
    """The column balance ``s (N, 3)`` of the module docstring and its stats."""
    from .lightmap import hat_matrix

    A = np.asarray(model.mesh.vertex_areas, np.float64)
    a = np.asarray(area, np.float64)
    if layout == "exponentials":  # K_c[u, t] = (M0[u, t] c1[t] + M1[u, t] c2[t]) / C_c[u]
        e = np.stack([np.asarray(src_weights[0][:, c], np.float64) * (mats[0].T @ (a * dst_weights[:, c]))
                      + np.asarray(src_weights[1][:, c], np.float64) * (mats[1].T @ (a * dst_weights[:, c]))
                      for c in range(3)], axis=1)
    else:
        e = np.stack([np.asarray(mats[c].T @ a, np.float64) for c in range(3)], axis=1)  # (n_chart, 3)
    H = hat_matrix(model.mesh, atlas)
    wsum = np.asarray(H @ a, np.float64)
    E_K = np.asarray(H @ (a[:, None] * e), np.float64) / np.maximum(wsum, 1e-300)[:, None]
    E_F = column_sums(model)
    E_dF = np.stack([np.asarray(A @ near_F[c], np.float64).ravel() for c in range(3)], axis=1)
    far = E_F - E_dF
    ok = (far > 1e-12 * max(float(np.abs(E_F).max(initial=0.0)), 1e-300)) & (wsum[:, None] > 0)
    s = np.where(ok, np.clip((E_F - E_K) / np.where(ok, far, 1.0), 0.0, 1.0), 1.0)
    s = np.where(np.isfinite(s), s, 1.0)
    removed = float(((1.0 - s) * np.maximum(far, 0.0)).sum()) / max(float(np.maximum(E_F, 0.0).sum()), 1e-300)
    return s, {"far_scale_median": [float(v) for v in np.median(s, axis=0)], "far_removed_fraction": removed}


def _build(model, atlas, k: int, split: str, falloff_fn=None, layout: str = "channels",
           balance: bool = True) -> LocalOperator:
    t0 = time.perf_counter()
    S = int(atlas.size)
    r = k // 2
    ids = chart_texels(atlas)
    pos = chart_position(atlas)
    n = len(ids)
    P, _, area = texel_geometry(atlas)
    if falloff_fn is None:
        params = np.asarray(model.kernel_params, np.float64)
        if params.shape != (S, S, N_PARAMS):
            raise InputError(f"kernel_params has shape {params.shape}, expected ({S}, {S}, {N_PARAMS})",
                             fix="the kernels must match the atlas; re-run `disco process`")
        kp = params.reshape(S * S, N_PARAMS)[ids]
        kp = np.where(np.isfinite(kp), kp, 0.0)  # falloff gives 0 for non-finite parameters too
        # model.kernels.falloff's formula and clipping, on per-texel float32 arrays (a (n, 8) gather
        # of float64 parameters per entry would cost most of the build)
        a1, a2 = (np.minimum(kp[:, i], 0.0).astype(np.float32) for i in (ALPHA1, ALPHA2))
        c1, c2 = (np.maximum(kp[:, i], 0.0).astype(np.float32) for i in (C1, C2))

        def exps(d, rows):
            d = np.asarray(d, np.float32)
            return np.exp(np.maximum(a1[rows] * d, -80.0)), np.exp(np.maximum(a2[rows] * d, -80.0))

        def falloff_fn(d, rows):
            e1, e2 = exps(d, rows)
            return c1[rows] * e1[:, None] + c2[rows] * e2[:, None]
    elif layout == "exponentials":
        raise InputError("the exponentials layout needs fitted kernel parameters")
    C = _clean_correction(_texture(model, "correction", S, 3, 1.0))[ids]
    T = _texture(model, "T_rho", S, 3, 1.0)[ids]
    T = np.where(np.isfinite(T) & (T > 0), T, 0.0)

    src, red_t, red_u, n_off_atlas = _box_entries(atlas, k)
    # entries sorted by target row u: direct ones (dense (n, k^2) layout, row-major) with the
    # redirected ones merged in after their row's direct entries (no global sort)
    valid = src >= 0
    rows_d = np.repeat(np.arange(n, dtype=np.int32), valid.sum(axis=1))
    cols_d = src[valid]
    ro = np.argsort(red_u, kind="stable")
    red_u, red_t = red_u[ro].astype(np.int32), red_t[ro].astype(np.int32)
    at = np.searchsorted(rows_d, red_u, side="right")
    rows = np.insert(rows_d, at, red_u)
    cols = np.insert(cols_d, at, red_t)
    del rows_d, cols_d, valid, src
    dist = np.empty(len(rows), np.float32)
    for a in range(0, len(rows), _CHUNK):  # chunks of entries
        b = a + _CHUNK
        dist[a:b] = np.linalg.norm(P[rows[a:b]] - P[cols[a:b]], axis=1)
    # a direct hit on another chart beyond the surface neighbourhood is not a neighbour (narrow gutter)
    h = np.sqrt(np.maximum(area, 1e-12))
    reach = (LOCAL_MAX_REACH * (r + 1) * h).astype(np.float32)
    near = (dist <= reach[cols]) | (dist <= reach[rows])
    n_far = int(len(near) - np.count_nonzero(near))
    if n_far:
        rows, cols, dist = rows[near], cols[near], dist[near]
    del near
    rho1 = _ring_radius(atlas, k + 2, P, h)  # the first ring outside the box
    n_box = int(len(cols))
    if split == "window":  # the window is 0 from rho1 on: the box's corners carry nothing (~half of it)
        inner = dist < rho1[cols]
        rows, cols, dist = rows[inner], cols[inner], dist[inner]
        del inner
    C_vertex = _vertex_correction(model, atlas, C, pos)
    near_F, nstats = _near_F(model, atlas, falloff_fn, C, C_vertex, rho1, pos)

    if split == "residual":
        faces_t = np.asarray(atlas.face).ravel()[ids].astype(np.int64)
        nF = model.mesh.n_faces
        ft, fu = faces_t[cols], faces_t[rows]
        Pm = sp.coo_matrix((np.ones(len(ft), np.float32), (ft, fu)), shape=(nF, nF)).tocsr()
        Pm.sum_duplicates()
        Pm.data = np.arange(1, Pm.nnz + 1, dtype=np.float64)  # pair id + 1
        pair = (np.asarray(Pm[ft, fu]).ravel() - 1).astype(np.int64)
        pr = np.repeat(np.arange(nF), np.diff(Pm.indptr))
        blocks = _far_blocks(model, near_F, pr, Pm.indices.astype(np.int64))
        bary = np.asarray(atlas.bary, np.float32).reshape(-1, 3)[ids]

    nv = 2 if layout == "exponentials" else 3
    vals = [np.empty(len(rows), np.float32) for _ in range(nv)]
    for a in range(0, len(rows), _CHUNK):  # chunks of entries
        sl = slice(a, a + _CHUNK)
        u, t, d = rows[sl], cols[sl], dist[sl]
        if layout == "exponentials":
            w = window(d, rho1[t]).astype(np.float32)
            e1, e2 = exps(d, t)
            vals[0][sl], vals[1][sl] = w * e1, w * e2
            continue
        m = _finite(falloff_fn(d, t)) / C[u]
        if split == "window":
            m *= window(d, rho1[t])[:, None]
        else:
            w9 = (bary[u][:, :, None] * bary[t][:, None, :]).reshape(len(u), 9)
            G = np.einsum("ne,nec->nc", w9, blocks[pair[sl]])
            m -= T[u] * G
        for c in range(3):
            vals[c][sl] = m[:, c]
    # CSR with targets as rows (the entries are sorted by row already), int32 indices
    indptr = np.zeros(n + 1, np.int64)
    np.cumsum(np.bincount(rows, minlength=n), out=indptr[1:])
    if indptr[-1] >= 2**31:
        raise InputError(f"the local operator would have {indptr[-1]} entries (more than int32 indices hold)",
                         fix="use a smaller atlas or kernel size")
    indptr = indptr.astype(np.int32)
    mats = tuple(sp.csr_matrix((v, cols, indptr), shape=(n, n)) for v in vals)
    neg = sum(int(np.count_nonzero(v < 0)) for v in vals) / max(3 * len(rows), 1)
    src_w, dst_w = ((c1, c2), (1.0 / C).astype(np.float32)) if layout == "exponentials" else ((), None)
    far_scale, bstats = None, {"far_scale_median": [1.0, 1.0, 1.0], "far_removed_fraction": 0.0}
    if balance and split == "window":
        far_scale, bstats = _far_balance(model, atlas, mats, near_F, area, layout, src_w, dst_w)
    stats = {"kernel_size": k, "split": split, "n_chart": n, "nnz": int(len(cols)), "box_entries": n_box,
             "redirected": int(len(red_t)), "off_atlas_offsets": n_off_atlas, "dropped_far": n_far,
             "negative_fraction": neg, "rho1_mm_median": float(np.median(rho1)) if n else 0.0,
             "balance": bool(far_scale is not None), **bstats, **nstats, "build_s": time.perf_counter() - t0}
    return LocalOperator(k, split, ids, mats, near_F, stats, layout, src_w, dst_w, far_scale)


__all__ = ["LocalOperator", "kernel_size_of", "window", "SPLITS", "LAYOUTS"]
