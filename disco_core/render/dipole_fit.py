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
``sigma_a = (1 - alpha') sigma_t``), within the bounds ``ONE_MINUS_ALBEDO_RANGE`` and
``DIFFUSION_LENGTH_RANGE_MM`` (1e-6-0.99 and 0.05-100 mm: Jensen et al. 2001's measured materials lie
within 3e-5-0.98 and 0.4-18 mm).
Two measurements fix them:

- the *shape*: ``ln F_dipole - ln F`` on a random subset of observed entries stratified by distance
  (equal numbers per distance bin: the near peak and the far tail both count), under a robust
  ``soft_l1`` loss of scale 0.2; the far-field amplitude ~ alpha' (z_r + z_v) ∝ 1/sigma_t and the
  decay sigma_tr fix both parameters even where the mesh cannot resolve z_r, F being absolutely
  calibrated;
- the *energy*: the mean over a few lit columns of ``sum_r A_r F[r, k]`` over each column's observed
  rows above the entry threshold, against the dipole's sums over the same rows (like with like:
  what hole filling put into the other rows, and a floor or censored noise under the threshold, do
  not enter).

``mode`` says how they combine. ``"joint"`` (the default, :data:`~disco_core.constants.DIPOLE_FIT_MODE`)
minimises the mean robust cost of the entries plus ``DIPOLE_FIT_ENERGY_WEIGHT`` (1: the energy
counts as much as all entries together) times a robust (soft_l1, scale ``DIPOLE_FIT_ENERGY_SCALE``
= 0.05) cost of the log energy residual, over both parameters: an energy the shape agrees with is
matched to about a percent, an energy the shape does not share (single scattering, a biased or
blurred F, a heterogeneous object) pulls with a bounded force and cannot drag the parameters to a
bound. ``"shape"`` uses the entries alone. ``"match_energy"`` ties the albedo to the diffusion
length so that the energy is returned exactly and fits only b to the shape — when energy and shape
disagree this tie drives the albedo to its bound (``1 - alpha' = 1e-6``) and the diffusion length
to 100 mm, which :attr:`DipoleFit.warnings` then says. Why energy at all: a relit image under broad
light is, by reciprocity, the rows' energy, so a fit that misses it by 10 % renders 10 % dark; why
not only energy: a homogeneous material with a diffusion length of 100 mm is not a baseline for
marble. Measured on synthetic scans and the demo cow: ``docs/baselines.md``.

Starts: the three best of an 18 x 18 grid over the bounds (18 values of b when tied), refined by
``least_squares`` (the robust costs written as squared residuals). Two passes: entries are first
selected on their *measured* value, then on the first fit's *predicted* value (a selection
independent of the noise, so the tail near the threshold is not biased upwards) and refitted. The
threshold is the larger of ``DIPOLE_FIT_MIN_REL`` x the median observed diagonal and
``DIPOLE_FIT_FLOOR_FACTOR`` (3) x the measured floor — the 1 % quantile of the positive entries of
the subset: a floored F piles its far entries up at the floor, a censored one just above it, and a
clean F's smallest entries lie far below the other bound, so the floor changes nothing there.

**Report.** :class:`DipoleFit` reports the shape residual (``log_rmse``: RMS of the log residuals of
the fitted entries), the energy residual (``energy_residual``, fit / measured - 1, with both
energies), the total diffuse reflectance over all rows of the model's F and of the fit on the same
mesh (``total_reflectance_F``, ``total_reflectance_mesh``: these agree when hole filling is
consistent with the observed rows), the half-space ``dipole_total_reflectance`` (a closed, curved
object returns a little more: light leaving far away is counted on the mesh, not lost in a plane),
the threshold, floor and reach of the fitted entries, and ``warnings`` — plain strings, one per
condition naming the channels, never Python warnings: a parameter within ``DIPOLE_FIT_BOUND_TOL_LOG``
(5 %) of its bound (a degenerate fit), a diffusion length over ``DIPOLE_FIT_WARN_LENGTH_REACH`` (1.5)
x the largest distance among the fitted entries (unresolved), an energy residual over
``DIPOLE_FIT_WARN_ENERGY`` (10 %), a shape residual over ``DIPOLE_FIT_WARN_LOG_RESIDUAL`` (0.5: far
from homogeneous — the demo cow's 0.7-1.3 says so).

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

from ..constants import (CHANNELS, DIPOLE_FIT_BOUND_TOL_LOG, DIPOLE_FIT_ENERGY_SCALE, DIPOLE_FIT_ENERGY_WEIGHT,
                         DIPOLE_FIT_FLOOR_FACTOR, DIPOLE_FIT_FLOOR_QUANTILE,
                         DIPOLE_FIT_MIN_REL, DIPOLE_FIT_MODE, DIPOLE_FIT_WARN_ENERGY, DIPOLE_FIT_WARN_LENGTH_REACH,
                         DIPOLE_FIT_WARN_LOG_RESIDUAL, EPS_DIV)
from ..errors import InputError, ProcessingError
from ..geometry.mesh import Mesh
from ..model.bundle import Model
from ..optics.dipole import Material, dipole_rd, dipole_total_reflectance
from ..simulate.material_field import MaterialField
from ..simulate.truth_render import subdivision_bary
from ..simulate.truth_throughput import triangle_rule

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
#: bounds of the fit parameters: 1 - alpha' and the diffusion length 1/sigma_tr (mm); Jensen et al. 2001's
#: materials span 3e-5 (cream, R) to 0.98 (ketchup, B) and 0.39 mm (ketchup, B) to 18 mm (skim milk, R)
ONE_MINUS_ALBEDO_RANGE = (1e-6, 0.99)
DIFFUSION_LENGTH_RANGE_MM = (0.05, 100.0)
#: the fit's modes (module docstring, "The fit"): entries and energy / entries alone / energy tied
MODES = ("joint", "shape", "match_energy")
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
    the mask marks only (one pass for both); with ``row_mask (len(cols), N, C)``, ``E_masked`` is
    ``(len(cols), C, G)``, one mask per channel."""
    cols = np.asarray(cols, np.int64).ravel()
    N = mesh.n_vertices
    rows, cc = _check_entries(mesh, np.tile(np.arange(N), len(cols)), np.repeat(cols, N))
    grid = default_grid(mesh) if grid is None else np.asarray(grid, np.float64)
    G, m = len(grid), len(cols)
    A = np.broadcast_to(mesh.vertex_areas, (m, N)).ravel()
    Am = None
    if row_mask is not None:
        mask = np.asarray(row_mask, bool)
        if mask.shape[:2] != (m, N) or mask.ndim not in (2, 3):
            raise InputError(f"row_mask has shape {mask.shape}; expected ({m}, {N}) or ({m}, {N}, C)")
        Am = A[:, None] * mask.reshape(m * N, -1)  # (m N, C)
    E = np.zeros(m * G)
    Em = None if Am is None else np.zeros((Am.shape[1], m * G))
    for e, g, w in _radial_blocks(mesh, rows, cc, grid):  # accumulate without building W
        idx = (e // N) * G + g
        E += np.bincount(idx, weights=w * A[e], minlength=len(E))
        for c in range(0 if Am is None else Am.shape[1]):
            Em[c] += np.bincount(idx, weights=w * Am[e, c], minlength=len(E))
    E = E.reshape(m, G)
    if Am is None:
        return E, grid
    Em = Em.reshape(-1, m, G).transpose(1, 0, 2)  # (m, C, G)
    return E, (Em[:, 0] if mask.ndim == 2 else Em), grid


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

    ``log_rmse``: the shape residual, RMS of the natural-log residuals ``ln F_fit - ln F`` over the
    ``n_entries`` entries of the final fit;
    ``energy_observed_F`` / ``energy_observed_fit``: mean over ``n_check_columns`` lit columns of
    ``sum_r A_r F[r, k]`` over the column's observed rows above ``threshold``, for the measured F / for
    the fitted dipole on the same mesh; ``energy_residual``: their ratio minus 1 (0 when the fit
    matched the energy);
    ``total_reflectance_F`` / ``total_reflectance_mesh``: the same over all rows (the model's F with
    its hole-filled entries / the fitted dipole);
    ``total_reflectance_halfspace``: the fit's ``dipole_total_reflectance`` (a flat half-space);
    ``threshold``: the entry threshold (mm^-2), the larger of ``min_rel`` x the median diagonal and
    ``DIPOLE_FIT_FLOOR_FACTOR`` x ``noise_floor`` (the measured floor, mm^-2); ``reach_mm``: the largest
    distance between row and column vertex among the fitted entries;
    ``mode``: the fit's mode (:data:`MODES`); ``warnings``: one line per suspicious result (a
    parameter at/near its bound, a diffusion length beyond the reach, a large energy or shape
    residual; module docstring, "Report"), empty for a sound fit — data, never Python warnings.
    ``material_field``: the homogeneous field to relight with (:func:`relight_dipole`)."""

    sigma_a: np.ndarray
    sigma_s_prime: np.ndarray
    eta: float
    log_rmse: np.ndarray
    n_entries: np.ndarray
    energy_observed_F: np.ndarray
    energy_observed_fit: np.ndarray
    energy_residual: np.ndarray
    total_reflectance_F: np.ndarray
    total_reflectance_mesh: np.ndarray
    total_reflectance_halfspace: np.ndarray
    n_check_columns: int
    threshold: np.ndarray
    noise_floor: np.ndarray
    reach_mm: np.ndarray
    mode: str
    warnings: list[str]
    seconds: float
    material_field: MaterialField = field(repr=False)

    @property
    def material(self) -> Material:
        return self.material_field.base

    @property
    def diffusion_length_mm(self) -> np.ndarray:
        """``1 / sigma_tr`` (mm) per channel."""
        return 1.0 / np.sqrt(3.0 * self.sigma_a * (self.sigma_a + self.sigma_s_prime))

    @property
    def one_minus_albedo(self) -> np.ndarray:
        """``1 - alpha' = sigma_a / (sigma_a + sigma_s')`` per channel."""
        return self.sigma_a / (self.sigma_a + self.sigma_s_prime)

    def metrics(self, prefix: str = "dipole") -> dict:
        """Flat dotted keys for ``metrics.json``: plain floats/ints per channel (``dipole.sigma_a.r``,
        ...), ``dipole.mode`` (str), ``dipole.n_warnings`` (int) and ``dipole.warnings`` (str: the
        warnings joined by ``" | "``, empty for a sound fit)."""
        out: dict = {f"{prefix}.eta": float(self.eta), f"{prefix}.seconds_fit": float(self.seconds),
                     f"{prefix}.n_check_columns": int(self.n_check_columns), f"{prefix}.mode": str(self.mode),
                     f"{prefix}.n_warnings": len(self.warnings), f"{prefix}.warnings": " | ".join(self.warnings)}
        for name in ("sigma_a", "sigma_s_prime", "log_rmse", "n_entries", "energy_observed_F",
                     "energy_observed_fit", "energy_residual", "total_reflectance_F", "total_reflectance_mesh",
                     "total_reflectance_halfspace", "diffusion_length_mm", "one_minus_albedo", "threshold",
                     "noise_floor", "reach_mm"):
            v = np.asarray(getattr(self, name))
            for c, ch in enumerate(CHANNELS):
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


def _rho(res: np.ndarray, scale: float) -> np.ndarray:
    """The soft_l1 cost of each residual, ``2 s^2 (sqrt(1 + (res / s)^2) - 1)`` (``res^2`` for small ones,
    ``2 s |res|`` for large ones); ``scale = inf``: plain ``res^2``."""
    if not np.isfinite(scale):
        return np.square(res)
    return 2.0 * scale * scale * (np.sqrt(1.0 + np.square(res / scale)) - 1.0)


def _root(res: np.ndarray, scale: float) -> np.ndarray:
    """Residuals whose squares are the costs :func:`_rho` (signed, smooth through 0): linear least
    squares on these minimises the robust cost."""
    return np.sign(res) * np.sqrt(_rho(res, scale))


def _cost(res: np.ndarray, res_energy, energy_weight: float, energy_scale: float) -> np.ndarray:
    """The joint fit's objective per candidate: the mean robust cost of the entries' log residuals
    ``res (n, ...)`` plus ``energy_weight`` times the robust cost of the log energy residual ``(...)``."""
    out = _rho(res, LOSS_SCALE_LOG).mean(axis=0)
    return out + energy_weight * _rho(np.asarray(res_energy), energy_scale) if energy_weight > 0 else out


def _fit_channel(W: sp.csr_matrix, grid: np.ndarray, meas: np.ndarray, eta: float, e_row: np.ndarray,
                 e_target: float, mode: str, energy_weight: float, energy_scale: float, x0=None,
                 n_grid: int = 18, n_search: int = 4000, rng=None) -> tuple[float, float, float]:
    """``(a, b, log_rmse)`` for one channel (module docstring, "The fit").

    ``e_row (G,)``: the mean column sum of the lit check columns as a linear map of R_d on the grid;
    ``e_target``: the measured mean column sum. ``mode``: ``"joint"`` minimises the mean robust cost
    of the log residuals of the entries plus ``energy_weight`` times the robust cost (scale
    ``energy_scale``) of the log energy residual ``ln(e_row @ R_d / e_target)``, over (a, b);
    ``"shape"``: the entries alone; ``"match_energy"``: the albedo tied to the diffusion length so that
    the energy matches exactly (:func:`_albedo_for_energy`), only ``b`` fitted to the entries. Starts:
    ``x0``, or the three best points of a grid (``n_grid`` values of b, times ``n_grid`` of a unless
    tied) scored on ``n_search`` random entries."""
    lo, hi = _bounds()
    lm = np.log(meas)
    tied = mode == "match_energy"
    w_e = energy_weight if mode == "joint" else 0.0
    le = np.log(max(e_target, EPS_DIV))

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
        lp = np.log(np.maximum(W[sub] @ R, EPS_DIV))
        cost = _cost(lp - lm[sub, None], np.log(np.maximum(e_row @ R, EPS_DIV)) - le, w_e, energy_scale)
        starts = [P[i, 1:] if tied else P[i] for i in np.argsort(cost)[:3]]
    else:
        starts = [np.asarray(x0, float)[1:] if tied else np.asarray(x0, float)]

    def log_pred(p):
        rd = dipole_rd(grid, *coefficients(*ab(p)), eta)
        return np.log(np.maximum(W @ rd, EPS_DIV)), float(np.log(max(float(e_row @ rd), EPS_DIV)))

    if tied:
        def resid(p):
            return log_pred(p)[0] - lm
        kw = {"loss": "soft_l1", "f_scale": LOSS_SCALE_LOG}
    else:
        inv_n = 1.0 / np.sqrt(len(lm))

        def resid(p):
            lp, lE = log_pred(p)
            r = _root(lp - lm, LOSS_SCALE_LOG) * inv_n
            return np.r_[r, np.sqrt(w_e) * _root(np.atleast_1d(lE - le), energy_scale)] if w_e > 0 else r
        kw = {"loss": "linear"}

    blo, bhi = (lo[1:], hi[1:]) if tied else (lo, hi)
    best = None
    for x in starts:
        sol = least_squares(resid, np.clip(x, blo + 1e-9, bhi - 1e-9), bounds=(blo, bhi), **kw)
        if best is None or sol.cost < best.cost:
            best = sol
    a, b = ab(best.x)
    return float(a), float(b), float(np.sqrt(np.mean((log_pred(best.x)[0] - lm) ** 2)))


def _noise_floor(meas: np.ndarray) -> np.ndarray:
    """``(3,)`` the measured floor per channel: the ``DIPOLE_FIT_FLOOR_QUANTILE`` quantile of the positive
    entries of the stratified subset ``meas (n, 3)`` (0 without any). A floored or censored F piles
    its far entries up at (censored: just above) the floor, so the quantile finds it; a clean F's
    smallest entries are far below any threshold, so it changes nothing there."""
    out = np.zeros(meas.shape[1])
    for c in range(meas.shape[1]):
        pos = meas[meas[:, c] > 0, c]
        out[c] = float(np.quantile(pos, DIPOLE_FIT_FLOOR_QUANTILE)) if len(pos) else 0.0
    return out


def _check_warnings(a: np.ndarray, b: np.ndarray, log_rmse: np.ndarray, energy_residual: np.ndarray,
                    reach_mm: np.ndarray) -> list[str]:
    """The fit's warnings (module docstring, "Report"): one line per condition, naming the channels."""
    lo, hi = _bounds()
    oma, ell = np.exp(a), np.exp(b)
    tol = DIPOLE_FIT_BOUND_TOL_LOG
    g = lambda v: ", ".join(f"{x:.3g}" for x in v)
    checks = []  # (per-channel flag, text before the channels, text after them given the flagged channels)
    for name, p, v, i, unit in (("albedo", a, oma, 0, ""), ("diffusion length", b, ell, 1, " mm")):
        sym = "1 - alpha'" if i == 0 else "1 / sigma_tr"
        for side, edge in (("lower", lo[i]), ("upper", hi[i])):
            checks.append((np.abs(p - edge) <= tol, f"{name} at its {side} bound",
                           lambda m, v=v, sym=sym, edge=edge, unit=unit:
                           f"{sym} = {g(v[m])}{unit} (bound {np.exp(edge):.3g}{unit}): the data ask for a material "
                           f"outside the physical range, the fit is degenerate"))
    checks.append((ell > DIPOLE_FIT_WARN_LENGTH_REACH * reach_mm, "diffusion length beyond the fitted entries' reach",
                   lambda m: f"{g(ell[m])} mm against {g(reach_mm[m])} mm: the fall-off is not resolved"))
    checks.append((np.abs(energy_residual) > DIPOLE_FIT_WARN_ENERGY,
                   f"energy residual over {100 * DIPOLE_FIT_WARN_ENERGY:g} %",
                   lambda m: f"{', '.join(f'{100 * x:+.0f}' for x in energy_residual[m])} % (fit / measured - 1 on "
                             f"the measured rows of the check columns)"))
    checks.append((log_rmse > DIPOLE_FIT_WARN_LOG_RESIDUAL, f"shape residual over {DIPOLE_FIT_WARN_LOG_RESIDUAL:g}",
                   lambda m: f"{', '.join(f'{x:.2f}' for x in log_rmse[m])} (RMS, natural log): the object is far "
                             f"from homogeneous, or F far from a diffusion profile"))
    out = []
    for flag, head, tail in checks:
        m = np.asarray(flag, bool)
        if m.any():
            chans = ", ".join(ch for ch, f in zip(CHANNELS, m) if f)
            out.append(f"{head} in channel{'s' if m.sum() > 1 else ''} {chans}: {tail(m)}")
    return out


def fit_dipole(model: Model, n_per_bin: int = 1500, n_bins: int = 16, n_check_columns: int = 48,
               mode: str = DIPOLE_FIT_MODE, energy_weight: float = DIPOLE_FIT_ENERGY_WEIGHT,
               energy_scale: float = DIPOLE_FIT_ENERGY_SCALE, seed: int = 0,
               min_rel: float = DIPOLE_FIT_MIN_REL) -> DipoleFit:
    """Fit a homogeneous dipole material to ``model``'s observed F entries (see the module docstring).

    ``n_per_bin`` x ``n_bins``: the stratified subset (at most ~24k entries by default);
    ``min_rel``: entries below this times the median observed diagonal (per channel) are left out;
    ``n_check_columns``: lit columns whose total reflectance ``sum_r A_r F[r, k]`` over the observed
    rows is the energy (their mean: checked in every mode, fitted in ``"joint"``, matched exactly in
    ``"match_energy"``). ``mode``: one of :data:`MODES` (``"joint"``: entries and energy, both
    parameters free; ``"shape"``: the entries alone; ``"match_energy"``: the albedo tied to the
    diffusion length so that the energy is matched exactly); ``energy_weight``, ``energy_scale``: the
    joint fit's weight of the energy term against the mean entry and its robust loss's scale (natural
    log). Raises ``InputError`` for an unknown mode, ``ProcessingError`` when a channel has fewer than
    10 usable entries (nothing observed above the noise).
    """
    t0 = time.perf_counter()
    mesh = model.mesh
    N = mesh.n_vertices
    if mode not in MODES:
        raise InputError(f"unknown dipole fit mode {mode!r}", "fit_dipole", f"use one of {MODES}")
    if not (np.isfinite(energy_weight) and energy_weight >= 0 and energy_scale > 0):
        raise InputError(f"energy_weight {energy_weight!r} / energy_scale {energy_scale!r}", "fit_dipole",
                         "give a finite weight >= 0 and a scale > 0 (inf: a plain square)")
    if np.shape(model.F) != (N, N, 3) or np.shape(model.observed) != (N, N):
        raise InputError(f"F {np.shape(model.F)} / observed {np.shape(model.observed)} do not match {N} vertices")
    rng = np.random.default_rng(seed)
    obs = np.asarray(model.observed, bool)
    r, k, dist = _stratified_entries(mesh, obs, n_per_bin, n_bins, rng)
    order = np.lexsort((k, r))  # sorted gathers read the memory map in order
    r, k, dist = r[order], k[order], dist[order]
    meas = np.asarray(model.F[r, k], np.float64) * float(model.F_scale)  # (n, 3)
    meas = np.where(np.isfinite(meas), meas, 0.0)
    dg = np.arange(N)[obs[np.arange(N), np.arange(N)]]
    diag = np.asarray(model.F[dg, dg], np.float64) * float(model.F_scale) if len(dg) else np.zeros((0, 3))
    peak = np.median(diag, axis=0) if len(dg) else np.percentile(meas, 99.9, axis=0)
    floor = _noise_floor(meas)
    thr = np.maximum(np.maximum(min_rel * peak, DIPOLE_FIT_FLOOR_FACTOR * floor), EPS_DIV)
    grid = default_grid(mesh)
    W, _ = radial_weights(mesh, r, k, grid)
    # the energy: total reflectance of a few lit columns over their observed rows above the threshold
    # (the measurable light, like with like: what hole filling put into the other rows, and a floor
    # or censored noise under the threshold, do not enter), measured and as a linear map of R_d
    pool = np.flatnonzero(np.asarray(model.lit, bool) & obs[np.arange(N), np.arange(N)])
    pool = pool if len(pool) else np.arange(N)
    cc = np.sort(rng.choice(pool, size=min(n_check_columns, len(pool)), replace=False))
    # one gather of the check columns for both sums (relight.column_sums has no per-entry mask)
    Fc = np.asarray(model.F[:, cc, :], np.float64) * float(model.F_scale)  # (N, m, 3)
    Fc = np.where(np.isfinite(Fc), Fc, 0.0)
    counted = obs[:, cc, None] & (Fc > thr)  # (N, m, 3)
    A = mesh.vertex_areas
    e_all = np.einsum("r,rkc->kc", A, Fc)  # (m, 3), all rows (the hole-filled ones too)
    e_meas = np.einsum("r,rkc->kc", A, Fc * counted)
    E_all, E, _ = column_sum_weights(mesh, cc, grid, row_mask=counted.transpose(1, 0, 2))  # (m, G), (m, 3, G)
    e_row = E.mean(axis=0)  # (3, G)
    eta = float(model.eta)
    a_c, b_c, rmse, reach, n_used = np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3, np.int64)
    for c in range(3):  # channels are independent
        use = meas[:, c] > thr[c]
        if use.sum() < 10:
            raise ProcessingError(f"channel {CHANNELS[c]}: only {int(use.sum())} observed F entries above "
                                  f"{thr[c]:.3g} mm^-2", "fit_dipole", "check the model: F looks empty")
        args = (eta, e_row[c], float(e_meas[:, c].mean()), mode, float(energy_weight), float(energy_scale))
        a, b, _ = _fit_channel(W[use], grid, meas[use, c], *args, rng=rng)
        pred = W @ dipole_rd(grid, *coefficients(a, b), eta)
        use2 = (pred > thr[c]) & (meas[:, c] > 0)  # second pass: select on the prediction
        if use2.sum() >= 10:
            use = use2
        a_c[c], b_c[c], rmse[c] = _fit_channel(W[use], grid, meas[use, c], *args, x0=(a, b))
        n_used[c], reach[c] = int(use.sum()), float(dist[use].max())
    ss, sa = coefficients(a_c, b_c)
    rd = dipole_rd(grid[:, None], ss[None, :], sa[None, :], eta)
    e_obs_F, e_obs_fit = np.mean(e_meas, axis=0), np.einsum("cg,gc->c", e_row, rd)
    e_res = e_obs_fit / np.maximum(e_obs_F, EPS_DIV) - 1.0
    mat = Material(ss, sa, eta, "dipole_fit")
    return DipoleFit(sigma_a=sa, sigma_s_prime=ss, eta=eta, log_rmse=rmse, n_entries=n_used,
                     energy_observed_F=e_obs_F, energy_observed_fit=e_obs_fit, energy_residual=e_res,
                     total_reflectance_F=np.mean(e_all, axis=0), total_reflectance_mesh=np.mean(E_all @ rd, axis=0),
                     total_reflectance_halfspace=np.asarray(dipole_total_reflectance(ss, sa, eta)),
                     n_check_columns=len(cc), threshold=thr, noise_floor=floor, reach_mm=reach, mode=mode,
                     warnings=_check_warnings(a_c, b_c, rmse, e_res, reach),
                     seconds=time.perf_counter() - t0, material_field=MaterialField(base=mat, eta=eta))


def relight_dipole(fit: DipoleFit, mesh: Mesh, lights, camera, fresnel: bool = True, **kwargs):
    """Images of the fitted homogeneous material: ``(images (n_lights, H, W, 3) float32, mask (H, W))``.

    The *exact* rendering (:func:`~disco_core.simulate.truth_render.truth_image`, the renderer of the
    ground truth, with ``kwargs`` such as ``n_samples``) of the homogeneous material on the model's
    mesh — the best a homogeneous material can do, free of the model's own discretisation.
    """
    from ..simulate.truth_render import truth_image

    return truth_image(mesh, fit.material_field, lights, camera, eta=fit.eta, fresnel=fresnel, **kwargs)


__all__ = ["DipoleFit", "fit_dipole", "relight_dipole", "radial_weights", "coefficients", "parameters",
           "column_sum_weights", "default_grid", "polar_rule", "MODES", "DIPOLE_FIT_MIN_REL"]
