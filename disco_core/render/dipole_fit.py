"""The homogeneous-dipole baseline: the best homogeneous material for a measured model (paper §2.1,
§3; Jensen et al. 2001 measured exactly this — sigma_a and sigma_s' of a homogeneous slab).

A user of a measurement tool asks "how much better is the measured, heterogeneous model than a
homogeneous material fitted to the same data?". :func:`fit_dipole` answers the first half: it fits
``sigma_a`` and ``sigma_s'`` per channel (eta from the model) to the model's *observed* entries of F.
Relighting the fit *exactly* (the ground-truth renderer :func:`~disco_core.simulate.truth_render.truth_image`
with the fit's homogeneous :class:`~disco_core.simulate.material_field.MaterialField`,
:func:`relight_dipole`) is then the best a homogeneous dipole material can do: no discretisation of
its own, so every difference to the truth is the cost of assuming homogeneity.

**Like with like.** ``F[r, k]`` is the hat-weighted average of R_d(x, x_r) over vertex k's triangle
fan (the Galerkin convention of §6). The prediction for an entry is therefore the same average of
the dipole, written as a radial integral ``F[r, k] = ∫ w_rk(rho) R_d(rho) d rho``: the weights
``w_rk`` (the hat-weighted distribution of the distance from x_r over the fan, R_d linear between
the ~570 radii of a geometric grid, 2 um spacing at 0 growing by 1 %) depend on the mesh only and
are built once (:func:`radial_weights`); a parameter set then costs one dipole evaluation on the
grid and a sparse product. The fan integral per face: a polar rule graded towards the corner where
x_r is a corner of the face (the diagonal and the one-ring: exact for any z_r, however far below
the edge length), the 100-point centroid rule where x_r is within 2 longest edges of the face, and
Dunavant's 7-point rule elsewhere — within 0.15 % of a converged quadrature (tested against
:func:`~disco_core.simulate.truth_throughput.truth_F`). The total reflectance of a column,
``sum_r A_r F[r, k]``, is the same kind of linear map of R_d (:func:`column_sum_weights`).

**The fit** (per channel, independent): parameters ``a = ln(1 - alpha')`` and ``b = ln(1/sigma_tr)``
(albedo and diffusion length; ``sigma_t = sigma_tr / sqrt(3 (1 - alpha'))``, ``sigma_s' = alpha' sigma_t``,
``sigma_a = (1 - alpha') sigma_t``). Residuals are ``ln F_model - ln F_measured`` on a random subset
of observed entries stratified by distance (equal numbers per distance bin: the near peak and the
far tail both count), robust (``soft_l1``) least squares from the best points of a grid. With
``match_energy`` (default) the albedo is tied to the diffusion length so that the fit returns
exactly the measured energy — the mean over a few lit columns of ``sum_r A_r F[r, k]`` over each
column's *observed* rows, against the dipole's same sums (whatever hole filling put in the other
rows does not enter) — and only b is fitted to the shape. A homogeneous material cannot match a
heterogeneous object's fall-off and brightness at once; matching the brightness gives the better
images (demo cow: rel. RMSE 0.17 / 0.16 / 0.14 against 0.18 / 0.18 / 0.16 with both parameters
free, under the smooth, spot_flank and back lights). ``match_energy=False`` fits (a, b) to the
entries alone: the far-field amplitude ~ alpha' (z_r + z_v) ∝ 1/sigma_t and the decay sigma_tr fix
both even where the mesh cannot resolve z_r. Two passes: entries are first selected on their *measured* value
(above ``DIPOLE_FIT_MIN_REL`` x the median observed diagonal: the measurement is meaningful
there), then on the first fit's *predicted* value (a selection independent of the noise, so the
tail near the threshold is not biased upwards) and refitted.

**Check.** :class:`DipoleFit` reports the matched energy (``energy_observed_*``), the total diffuse
reflectance over all rows of the model's F and of the fit on the same mesh (``total_reflectance_F``,
``total_reflectance_mesh``: these agree when hole filling is consistent with the observed rows) and
the half-space ``dipole_total_reflectance`` (a closed, curved object returns a little more: light
leaving far away is counted on the mesh, not lost in a plane).

Departures: all selected entries weigh alike in log space (the bundle stores no per-entry noise);
a bundle's ``observed`` mask counts censored entries (at the noise floor) as observed, and the
threshold keeps them out; F is assumed hole-filled (as every bundle's is) only for the reported
``total_reflectance_F``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.optimize import brentq, least_squares

from ..constants import DIPOLE_FIT_MIN_REL, EPS_DIV
from ..errors import InputError, ProcessingError
from ..geometry.mesh import Mesh
from ..model.bundle import Model
from ..optics.dipole import Material, dipole_rd, dipole_total_reflectance
from ..simulate.material_field import MaterialField
from ..simulate.truth_render import subdivision_bary
from ..simulate.truth_throughput import triangle_rule
from .relight import column_sums

#: radial grid: first spacing (mm) and geometric growth of the spacing
GRID_H0_MM = 0.002
GRID_GROWTH = 0.01
#: entries whose row point is within this many longest edges of a fan face use the fine rule
NEAR_FACTOR = 2.0
#: the fine rule: centroids of the NEAR_LEVEL^2 sub-triangles (truth_F uses 14; 10 is within 0.15 %)
NEAR_LEVEL = 10
#: ... and beyond this many, the 3-point degree-2 rule (R_d is smooth on the face's scale there)
FAR_FACTOR = 5.0
STRANG3_BARY = np.array([[2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3]])
#: the polar rule around a corner: Gauss-Legendre panels (POLAR_S points each) in the radial parameter
#: s, graded towards the corner where R_d peaks within z_r, x POLAR_T points in the angle t
POLAR_PANELS = (0.0, 1e-3, 1e-2, 0.1, 0.4, 1.0)
POLAR_S, POLAR_T = 6, 10
#: bounds of the fit parameters: 1 - alpha' and the diffusion length 1/sigma_tr (mm)
ONE_MINUS_ALBEDO_RANGE = (1e-6, 0.95)
DIFFUSION_LENGTH_RANGE_MM = (0.05, 500.0)
#: the robust loss's scale (natural-log units: ~20 % residuals count fully)
LOSS_SCALE_LOG = 0.2
#: (quadrature point, entry) pairs per block when building the radial weights
_POINT_BLOCK = 1 << 20


def _radial_grid(rho_max: float) -> np.ndarray:
    """``(G,)`` radii 0 = g_0 < g_1 < ... >= rho_max: spacing ``GRID_H0_MM + GRID_GROWTH * rho``."""
    q, h0 = GRID_GROWTH, GRID_H0_MM
    n = int(np.ceil(np.log1p(q * max(rho_max, h0) / h0) / np.log1p(q))) + 2
    return h0 * np.expm1(np.arange(n) * np.log1p(q)) / q


def _fans(mesh: Mesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertex -> incident faces as CSR: ``(indptr (N+1,), face (3F,), corner (3F,))``."""
    flat = mesh.faces.ravel()
    order = np.argsort(flat, kind="stable")
    indptr = np.zeros(mesh.n_vertices + 1, np.int64)
    indptr[1:] = np.cumsum(np.bincount(flat, minlength=mesh.n_vertices))
    return indptr, order // 3, order % 3


def polar_rule(m: int) -> tuple[np.ndarray, np.ndarray]:
    """A rule for integrands peaked at corner ``m`` of a triangle: ``(bary (q, 3), weights (q,))``,
    weights summing to 1 (multiply by the area). The point ``x = x_m + s ((1 - t) e_1 + t e_2)``
    (``dA = 2 area s ds dt``) with graded Gauss-Legendre panels in s: exact in the limit of any
    radial peak width, as the diagonal of F needs when z_r is far below the mesh's edges."""
    gs, ws = np.polynomial.legendre.leggauss(POLAR_S)
    gt, wt = np.polynomial.legendre.leggauss(POLAR_T)
    lo, hi = np.asarray(POLAR_PANELS[:-1]), np.asarray(POLAR_PANELS[1:])
    s = (0.5 * (hi - lo)[:, None] * (gs[None, :] + 1.0) + lo[:, None]).ravel()
    w_s = (0.5 * (hi - lo)[:, None] * ws[None, :]).ravel()
    t, w_t = 0.5 * (gt + 1.0), 0.5 * wt
    S, T = np.meshgrid(s, t, indexing="ij")
    w = (2.0 * S * w_s[:, None] * w_t[None, :]).ravel()
    bary = np.zeros((S.size, 3))
    bary[:, m] = 1.0 - S.ravel()
    bary[:, (m + 1) % 3] = (S * (1.0 - T)).ravel()
    bary[:, (m + 2) % 3] = (S * T).ravel()
    return bary, w


def _radial_blocks(mesh: Mesh, rows: np.ndarray, cols: np.ndarray, grid: np.ndarray):
    """Yield ``(entry (q,), node (q,), weight (q,))`` blocks: entry ``e`` puts ``weight`` on grid node
    ``node`` (see :func:`radial_weights`; repeated (entry, node) pairs add up)."""
    X = mesh.vertices
    indptr, fan_face, fan_corner = _fans(mesh)
    deg = indptr[cols + 1] - indptr[cols]
    e = np.repeat(np.arange(len(rows)), deg)  # one (entry, fan face) pair per element
    start = np.repeat(indptr[cols] - np.r_[0, np.cumsum(deg)[:-1]], deg)
    slot = start + np.arange(len(e))
    f, j = fan_face[slot], fan_corner[slot]
    tri = X[mesh.faces[f]]  # (p, 3, 3)
    xr = X[rows[e]]
    longest = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(axis=1)
    corner_of = np.where(mesh.faces[f] == rows[e][:, None])  # (pair, corner) where x_r is a corner of f
    corner = np.full(len(e), -1, np.int64)
    corner[corner_of[0]] = corner_of[1]
    dist = np.linalg.norm(tri.mean(axis=1) - xr, axis=1)
    near = (corner < 0) & (dist < NEAR_FACTOR * longest)
    far = (corner < 0) & (dist >= FAR_FACTOR * longest)
    scale = mesh.face_areas[f] / mesh.vertex_areas[cols[e]]  # area_f / A_k
    G = len(grid)
    bq, wq = triangle_rule(1)
    bn = subdivision_bary(NEAR_LEVEL)
    rules = [((corner < 0) & ~near & ~far, (bq, wq)), (near, (bn, np.full(len(bn), 1.0 / len(bn)))),
             (far, (STRANG3_BARY, np.full(3, 1.0 / 3.0)))]
    rules += [(corner == m, polar_rule(m)) for m in range(3)]  # x_r is corner m of the face
    for sel, (b, w) in rules:
        idx = np.flatnonzero(sel)
        step = max(1, _POINT_BLOCK // len(b))
        for p0 in range(0, len(idx), step):  # blocks of (entry, face) pairs, vectorised inside
            ii = idx[p0:p0 + step]
            pts = np.einsum("qj,pjk->pqk", b, tri[ii])
            rho = np.linalg.norm(pts - xr[ii, None, :], axis=2)  # (p, q)
            wt = scale[ii, None] * w[None, :] * b[:, j[ii]].T  # hat_k x rule weight x area_f / A_k
            g = np.clip(np.searchsorted(grid, rho, side="right") - 1, 0, G - 2)
            t = np.clip((rho - grid[g]) / (grid[g + 1] - grid[g]), 0.0, 1.0)
            er = np.broadcast_to(e[ii, None], rho.shape).ravel()
            g, t, wt = g.ravel(), t.ravel(), wt.ravel()
            yield np.r_[er, er], np.r_[g, g + 1], np.r_[wt * (1.0 - t), wt * t]


def _check_entries(mesh: Mesh, rows, cols) -> tuple[np.ndarray, np.ndarray]:
    rows = np.asarray(rows, np.int64).ravel()
    cols = np.asarray(cols, np.int64).ravel()
    N = mesh.n_vertices
    bad = rows.size and (min(rows.min(), cols.min()) < 0 or max(rows.max(), cols.max()) >= N)
    if rows.shape != cols.shape or bad:
        raise InputError(f"rows/cols must be equal-length vertex indices in [0, {N})")
    return rows, cols


def default_grid(mesh: Mesh) -> np.ndarray:
    """The radial grid covering every distance between two points of ``mesh``'s fans."""
    diameter = float(np.linalg.norm(np.ptp(mesh.vertices, axis=0)))
    return _radial_grid(diameter + 2.0 * float(mesh.edge_lengths.max()) + 1.0)


def radial_weights(mesh: Mesh, rows, cols, grid: np.ndarray | None = None) -> tuple[sp.csr_matrix, np.ndarray]:
    """Radial weights of entries ``(rows[e], cols[e])``: ``(W (n, G) csr float64, grid (G,) mm)`` with
    ``F[r, k] ≈ W[e] @ R_d(grid)`` for any radial R_d (the hat-weighted fan average of §6, R_d
    interpolated linearly between the radii). The weights of an entry sum to 1 (the hat average of
    a constant is that constant). ``grid`` defaults to :func:`default_grid`."""
    rows, cols = _check_entries(mesh, rows, cols)
    grid = default_grid(mesh) if grid is None else np.asarray(grid, np.float64)
    shape = (len(rows), len(grid))
    parts = [sp.coo_matrix((w, (e, g)), shape=shape).tocsr().tocoo()  # duplicates summed per block
             for e, g, w in _radial_blocks(mesh, rows, cols, grid)]
    if not parts:
        return sp.csr_matrix(shape), grid
    W = sp.coo_matrix((np.concatenate([p.data for p in parts]),
                       (np.concatenate([p.row for p in parts]), np.concatenate([p.col for p in parts]))), shape=shape)
    return W.tocsr(), grid


def column_sum_weights(mesh: Mesh, cols, grid: np.ndarray | None = None, row_mask=None):
    """``(E (len(cols), G) float64, grid)``: ``sum_r A_r F[r, k] ≈ E[i] @ R_d(grid)`` for ``k = cols[i]``
    (the total diffuse reflectance of column k on the mesh, as a linear map of a radial R_d).
    With ``row_mask (len(cols), N) bool``: ``(E, E_masked, grid)``, the second summing over the rows
    the mask marks only (one pass for both)."""
    cols = np.asarray(cols, np.int64).ravel()
    N = mesh.n_vertices
    rows, cc = _check_entries(mesh, np.tile(np.arange(N), len(cols)), np.repeat(cols, N))
    grid = default_grid(mesh) if grid is None else np.asarray(grid, np.float64)
    G = len(grid)
    A = np.broadcast_to(mesh.vertex_areas, (len(cols), N)).ravel()
    Am = None if row_mask is None else A * np.asarray(row_mask, bool).reshape(len(cols), N).ravel()
    E = np.zeros(len(cols) * G)
    Em = np.zeros(len(cols) * G)
    for e, g, w in _radial_blocks(mesh, rows, cc, grid):  # accumulate without building W
        idx = (e // N) * G + g
        E += np.bincount(idx, weights=w * A[e], minlength=len(E))
        if Am is not None:
            Em += np.bincount(idx, weights=w * Am[e], minlength=len(E))
    E = E.reshape(len(cols), G)
    return (E, grid) if Am is None else (E, Em.reshape(len(cols), G), grid)


def coefficients(a, b) -> tuple[np.ndarray, np.ndarray]:
    """``(sigma_s', sigma_a)`` mm^-1 from ``a = ln(1 - alpha')``, ``b = ln(1 / sigma_tr)`` (broadcast)."""
    one_minus = np.exp(np.asarray(a, float))
    s_tr = np.exp(-np.asarray(b, float))
    s_t = s_tr / np.sqrt(3.0 * one_minus)
    return (1.0 - one_minus) * s_t, one_minus * s_t


def parameters(sigma_s_prime, sigma_a) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`coefficients`: ``(a, b)``."""
    ss, sa = np.asarray(sigma_s_prime, float), np.asarray(sigma_a, float)
    st = ss + sa
    return np.log(sa / st), -0.5 * np.log(3.0 * sa * st)


@dataclass(frozen=True, eq=False)
class DipoleFit:
    """A fitted homogeneous material. Arrays are ``(3,)`` per channel R, G, B.

    ``log_rmse``: RMS of the natural-log residuals over the ``n_entries`` entries of the final fit;
    ``energy_observed_F`` / ``energy_observed_fit``: mean over ``n_check_columns`` lit columns of
    ``sum_r A_r F[r, k]`` over the column's observed rows, for the measured F / for the fitted dipole
    on the same mesh (equal when the fit matched the energy);
    ``total_reflectance_F`` / ``total_reflectance_mesh``: the same over all rows (the model's F with
    its hole-filled entries / the fitted dipole);
    ``total_reflectance_halfspace``: the fit's ``dipole_total_reflectance`` (a flat half-space).
    ``material_field``: the homogeneous field to relight with (:func:`relight_dipole`)."""

    sigma_a: np.ndarray
    sigma_s_prime: np.ndarray
    eta: float
    log_rmse: np.ndarray
    n_entries: np.ndarray
    energy_observed_F: np.ndarray
    energy_observed_fit: np.ndarray
    total_reflectance_F: np.ndarray
    total_reflectance_mesh: np.ndarray
    total_reflectance_halfspace: np.ndarray
    n_check_columns: int
    seconds: float
    material_field: MaterialField = field(repr=False)

    @property
    def material(self) -> Material:
        return self.material_field.base

    @property
    def diffusion_length_mm(self) -> np.ndarray:
        """``1 / sigma_tr`` (mm) per channel."""
        return 1.0 / np.sqrt(3.0 * self.sigma_a * (self.sigma_a + self.sigma_s_prime))

    def metrics(self, prefix: str = "dipole") -> dict:
        """Flat dotted keys (``dipole.sigma_a.r``, ...) of plain floats/ints, for ``metrics.json``."""
        out: dict = {f"{prefix}.eta": float(self.eta), f"{prefix}.seconds_fit": float(self.seconds),
                     f"{prefix}.n_check_columns": int(self.n_check_columns)}
        for name in ("sigma_a", "sigma_s_prime", "log_rmse", "n_entries", "energy_observed_F",
                     "energy_observed_fit", "total_reflectance_F",
                     "total_reflectance_mesh", "total_reflectance_halfspace", "diffusion_length_mm"):
            v = np.asarray(getattr(self, name))
            for c, ch in enumerate("rgb"):
                out[f"{prefix}.{name}.{ch}"] = int(v[c]) if v.dtype.kind in "iu" else float(v[c])
        return out


def _stratified_entries(mesh: Mesh, observed, n_per_bin: int, n_bins: int, rng
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Observed ``(rows, cols, distance)``: the diagonal, the one-ring and random pairs, then at most
    ``n_per_bin`` per distance bin (bin 0: the diagonal; the others log-spaced)."""
    N = mesh.n_vertices
    X = mesh.vertices
    ed = mesh.edges
    n_rand = min(N * N, max(20 * n_per_bin * n_bins, 4 * N))
    rr, kk = rng.integers(0, N, n_rand), rng.integers(0, N, n_rand)
    r = np.r_[np.arange(N), ed[:, 0], ed[:, 1], rr]
    k = np.r_[np.arange(N), ed[:, 1], ed[:, 0], kk]
    key = np.unique(r * N + k)
    r, k = key // N, key % N
    keep = np.asarray(observed[r, k], bool)
    r, k = r[keep], k[keep]
    d = np.linalg.norm(X[r] - X[k], axis=1)
    dmax = max(float(d.max(initial=0.0)), 1e-6)
    dmin = 0.5 * float(np.min(mesh.edge_lengths))
    edges = np.r_[0.0, np.geomspace(dmin, dmax * 1.0001, n_bins)]
    b = np.searchsorted(edges, d, side="right")  # 1: diagonal (d < dmin), ...
    order = rng.permutation(len(r))
    b_o = b[order]
    srt = np.argsort(b_o, kind="stable")
    bs = b_o[srt]
    rank = np.arange(len(bs)) - np.searchsorted(bs, bs, side="left")  # position inside its bin
    pick = order[srt[rank < n_per_bin]]
    return r[pick], k[pick], d[pick]


def _robust_cost(res: np.ndarray, scale: float = LOSS_SCALE_LOG) -> np.ndarray:
    """soft_l1 cost summed over the first axis (least_squares' definition, times scale^2)."""
    z = (res / scale) ** 2
    return (2.0 * (np.sqrt(1.0 + z) - 1.0)).sum(axis=0)


def _bounds() -> tuple[np.ndarray, np.ndarray]:
    lo = np.log([ONE_MINUS_ALBEDO_RANGE[0], DIFFUSION_LENGTH_RANGE_MM[0]])
    hi = np.log([ONE_MINUS_ALBEDO_RANGE[1], DIFFUSION_LENGTH_RANGE_MM[1]])
    return lo, hi


def _albedo_for_energy(e_row: np.ndarray, target: float, b: float, grid: np.ndarray, eta: float) -> float:
    """``a = ln(1 - alpha')`` at which the fit's mean column sum ``e_row @ R_d`` equals ``target``, for the
    diffusion length ``e^b``; clamped to the bounds where no albedo reaches it. The column sum
    falls monotonically with ``1 - alpha'``."""
    lo, hi = _bounds()
    lt = np.log(max(target, EPS_DIV))
    f = lambda a: float(np.log(max(e_row @ dipole_rd(grid, *coefficients(a, b), eta), EPS_DIV)) - lt)
    f_lo, f_hi = f(lo[0]), f(hi[0])
    if f_lo <= 0:
        return float(lo[0])
    if f_hi >= 0:
        return float(hi[0])
    return float(brentq(f, lo[0], hi[0], xtol=1e-10))


def _fit_channel(W: sp.csr_matrix, grid: np.ndarray, meas: np.ndarray, eta: float, e_row: np.ndarray | None = None,
                 e_target: float = 0.0, x0=None, n_grid: int = 18, n_search: int = 4000, rng=None
                 ) -> tuple[float, float, float]:
    """``(a, b, log_rmse)`` for one channel by robust least squares in log space.

    With ``e_row (G,)`` (the mean column sum as a linear map of R_d on the grid) and ``e_target``
    (the measured mean column sum), the albedo is tied to the diffusion length so that the energy
    matches exactly (:func:`_albedo_for_energy`) and only ``b`` is fitted; else ``(a, b)`` are both
    free. Starts: ``x0``, or the three best points of a grid (``n_grid`` values of b, times
    ``n_grid`` of a when free) scored on ``n_search`` random entries."""
    lo, hi = _bounds()
    lm = np.log(meas)
    tied = e_row is not None

    def ab(p):
        return (_albedo_for_energy(e_row, e_target, p[0], grid, eta), p[0]) if tied else (p[0], p[1])

    if x0 is None:
        sub = np.arange(len(lm)) if len(lm) <= n_search else np.sort(
            (rng or np.random.default_rng(0)).choice(len(lm), n_search, replace=False))
        bs = np.linspace(lo[1], hi[1], n_grid)
        if tied:
            P = np.array([[_albedo_for_energy(e_row, e_target, b, grid, eta), b] for b in bs])  # n_grid root solves
        else:
            A, B = np.meshgrid(np.linspace(lo[0], hi[0], n_grid), bs, indexing="ij")
            P = np.column_stack([A.ravel(), B.ravel()])
        ss, sa = coefficients(P[:, 0], P[:, 1])
        R = dipole_rd(grid[:, None], ss[None, :], sa[None, :], eta)  # (G, candidates)
        cost = _robust_cost(np.log(np.maximum(W[sub] @ R, EPS_DIV)) - lm[sub, None])
        starts = [P[i, 1:] if tied else P[i] for i in np.argsort(cost)[:3]]
    else:
        starts = [np.asarray(x0, float)[1:] if tied else np.asarray(x0, float)]

    def resid(p):
        return np.log(np.maximum(W @ dipole_rd(grid, *coefficients(*ab(p)), eta), EPS_DIV)) - lm

    blo, bhi = (lo[1:], hi[1:]) if tied else (lo, hi)
    best = None
    for x in starts:
        sol = least_squares(resid, np.clip(x, blo + 1e-9, bhi - 1e-9), bounds=(blo, bhi), loss="soft_l1",
                            f_scale=LOSS_SCALE_LOG)
        if best is None or sol.cost < best.cost:
            best = sol
    a, b = ab(best.x)
    return float(a), float(b), float(np.sqrt(np.mean(best.fun ** 2)))


def fit_dipole(model: Model, n_per_bin: int = 1500, n_bins: int = 16, n_check_columns: int = 48,
               match_energy: bool = True, seed: int = 0, min_rel: float = DIPOLE_FIT_MIN_REL) -> DipoleFit:
    """Fit a homogeneous dipole material to ``model``'s observed F entries (see the module docstring).

    ``n_per_bin`` x ``n_bins``: the stratified subset (at most ~24k entries by default);
    ``min_rel``: entries below this times the median observed diagonal (per channel) are left out;
    ``n_check_columns``: lit columns whose total reflectance ``sum_r A_r F[r, k]`` is checked and, with
    ``match_energy``, matched exactly (their mean fixes the albedo for each diffusion length; without,
    albedo and diffusion length both come from the log entries). Raises ``ProcessingError`` when a channel has
    fewer than 10 usable entries (nothing observed above the noise).
    """
    t0 = time.perf_counter()
    mesh = model.mesh
    N = mesh.n_vertices
    if np.shape(model.F) != (N, N, 3) or np.shape(model.observed) != (N, N):
        raise InputError(f"F {np.shape(model.F)} / observed {np.shape(model.observed)} do not match {N} vertices")
    rng = np.random.default_rng(seed)
    obs = np.asarray(model.observed, bool)
    r, k, _ = _stratified_entries(mesh, obs, n_per_bin, n_bins, rng)
    order = np.lexsort((k, r))  # sorted gathers read the memory map in order
    r, k = r[order], k[order]
    meas = np.asarray(model.F[r, k], np.float64) * float(model.F_scale)  # (n, 3)
    meas = np.where(np.isfinite(meas), meas, 0.0)
    dg = np.arange(N)[obs[np.arange(N), np.arange(N)]]
    diag = np.asarray(model.F[dg, dg], np.float64) * float(model.F_scale) if len(dg) else np.zeros((0, 3))
    peak = np.median(diag, axis=0) if len(dg) else np.percentile(meas, 99.9, axis=0)
    thr = np.maximum(min_rel * peak, EPS_DIV)
    grid = default_grid(mesh)
    W, _ = radial_weights(mesh, r, k, grid)
    # the energy rows: total reflectance of a few lit columns, measured and as a linear map of R_d
    # (on the observed rows only: like with like, whatever hole filling put into the others)
    pool = np.flatnonzero(np.asarray(model.lit, bool) & obs[np.arange(N), np.arange(N)])
    pool = pool if len(pool) else np.arange(N)
    cc = np.sort(rng.choice(pool, size=min(n_check_columns, len(pool)), replace=False))
    e_meas = column_sums(model, cc, observed_only=True)  # (m, 3), observed rows
    e_all = column_sums(model, cc)
    E_all, E, _ = column_sum_weights(mesh, cc, grid, row_mask=obs[:, cc].T)  # (m, G) each
    eta = float(model.eta)
    ss, sa, rmse, n_used = np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3, np.int64)
    for c in range(3):  # channels are independent
        use = meas[:, c] > thr[c]
        if use.sum() < 10:
            raise ProcessingError(f"channel {'rgb'[c]}: only {int(use.sum())} observed F entries above "
                                  f"{thr[c]:.3g} mm^-2", "fit_dipole", "check the model: F looks empty")
        args = (eta, E.mean(axis=0), float(e_meas[:, c].mean())) if match_energy else (eta,)
        a, b, _ = _fit_channel(W[use], grid, meas[use, c], *args, rng=rng)
        pred = W @ dipole_rd(grid, *coefficients(a, b), eta)
        use2 = (pred > thr[c]) & (meas[:, c] > 0)  # second pass: select on the prediction
        if use2.sum() >= 10:
            use = use2
        a, b, rm = _fit_channel(W[use], grid, meas[use, c], *args, x0=(a, b))
        s1, s2 = coefficients(a, b)
        ss[c], sa[c], rmse[c], n_used[c] = float(s1), float(s2), rm, int(use.sum())
    rd = dipole_rd(grid[:, None], ss[None, :], sa[None, :], eta)
    mat = Material(ss, sa, eta, "dipole_fit")
    return DipoleFit(sa, ss, eta, rmse, n_used, np.mean(e_meas, axis=0), np.mean(E @ rd, axis=0),
                     np.mean(e_all, axis=0), np.mean(E_all @ rd, axis=0),
                     np.asarray(dipole_total_reflectance(ss, sa, eta)), len(cc), time.perf_counter() - t0,
                     MaterialField(base=mat, eta=eta))


def relight_dipole(fit: DipoleFit, mesh: Mesh, lights, camera, fresnel: bool = True, **kwargs):
    """Images of the fitted homogeneous material: ``(images (n_lights, H, W, 3) float32, mask (H, W))``.

    The *exact* rendering (:func:`~disco_core.simulate.truth_render.truth_image`, the renderer of the
    ground truth, with ``kwargs`` such as ``n_samples``) of the homogeneous material on the model's
    mesh — the best a homogeneous material can do, free of the model's own discretisation.
    """
    from ..simulate.truth_render import truth_image

    return truth_image(mesh, fit.material_field, lights, camera, eta=fit.eta, fresnel=fresnel, **kwargs)


__all__ = ["DipoleFit", "fit_dipole", "relight_dipole", "radial_weights", "coefficients", "parameters",
           "column_sum_weights", "default_grid", "polar_rule", "DIPOLE_FIT_MIN_REL"]
