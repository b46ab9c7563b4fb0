"""A physical prior for the global term: the homogeneous dipole, hat-averaged on the mesh (paper §6.2).

The paper fills F by filtering ``ln F`` on the mesh and calls function fitting inappropriate for
heterogeneous objects (§6.2). On a sparse scan that filter has too little to work with: a column whose
vertex the laser never reached is interpolated from neighbours whose responses peak somewhere else,
and it comes out dark (on a cow with 2.9 mm spots and 2k vertices its energy was half the truth's).
Here a smooth physical model carries what the data cannot — where light enters, the shape of the
near field, the energy — and the measurement carries what the model cannot: F = prior x residual,
and only the residual is filtered (:mod:`.residual`). Where no data is near, F degrades to the fitted
material, not to darkness.

The prior is the dipole of Jensen et al. 2001 with one ``(sigma_s', sigma_a)`` per channel, fitted to
the scan (:mod:`.prior_fit`). This module evaluates it in the two representations the global term
needs, both with the hat averaging of §6 (:mod:`disco_core.geometry.fan_quadrature`):

- :func:`vertex_prior` — the model's entries ``P[r, k] = avg_k R(|y - x_r|)``: light entering through
  vertex k's hat, leaving at vertex r (the convention of the true F, row values nodal);
- :func:`spot_prior` — what a laser spot's frame measures: light entering at the spot's beam
  (a Gaussian of the capture's ``beam_radius_mm``, seven sub-rays of the degree-5 rule cast onto the
  mesh), leaving through row r's hat (resampling's hat projection of the pixels, §6.1).

The ratio ``measured / spot_prior`` is the spot's residual; transferred to nearby vertices and
multiplied by ``vertex_prior`` it is a column of F centred on the vertex, without the beam's blur and
without the offset between spot and vertex that biases a sparse scan (:mod:`.residual`).

Far pairs (the point beyond ``FAR_FAN_RADII`` fan radii of the vertex) use the second-moment
expansion of the hat average, ``f(r) + (f''(r) n^T C n + f'(r)/r (tr C - n^T C n)) / 2`` with ``C``
the fan's hat-weighted covariance (plus the beam's), which is within 0.1 % of the quadrature there and
costs three kernel evaluations instead of a fan's worth.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..errors import InputError
from ..geometry.fan_quadrature import DUNAVANT7, face_quadrature, hat_average, vertex_fans
from ..geometry.mesh import Mesh
from ..geometry.raycast import first_hits
from ..optics.dipole import dipole_rd

#: a pair is "far" when the point is beyond this many fan radii of the vertex (moment expansion)
FAR_FAN_RADII = 4.0
#: ... and only where the fan is small against the decay: sigma_tr x fan radius below this (the expansion's
#: relative error grows like (sigma_tr rho)^4 / 24; quadrature with Dunavant's rule otherwise)
FAR_MAX_DECAY = 0.6
#: finite-difference step (mm) of the far expansion's radial derivatives
_FD_STEP_MM = 0.02
#: the degree-5 rule of a circular Gaussian beam: the centre with weight 1/2, six points on the 1/e^2
#: radius (= 2 sigma) with 1/12 each (moments up to the fourth match the Gaussian's)
BEAM_RULE = ((0.0, 0.0, 0.5),) + tuple((1.0, j * np.pi / 3.0, 1.0 / 12.0) for j in range(6))
#: pairs per block of the far expansion
_PAIR_BLOCK = 1 << 20


#: a radial profile's correction is held within this factor either way (:class:`RadialProfile`)
PROFILE_MAX_FACTOR = 2.0


@dataclass(frozen=True)
class RadialProfile:
    """A correction of the dipole by a factor of the distance alone, per colour (:mod:`.radial_profile`):
    nodes ``distance_mm`` and their ``factor`` (an empty colour: 1). Between nodes ``ln c`` is linear in
    ``ln d`` or, ``smooth``, a monotone cubic (PCHIP) of it — what a factor inside the kernel needs, so that
    the far expansion's derivatives of ``R c`` stay finite; held constant beyond the first and last node,
    and clipped to ``[1 / PROFILE_MAX_FACTOR, PROFILE_MAX_FACTOR]``."""

    distance_mm: tuple
    factor: tuple
    smooth: bool = False

    def __call__(self, d: np.ndarray, c: int) -> np.ndarray:
        """``c(d)`` for distances ``d`` (mm) in colour ``c``."""
        x, f = np.asarray(self.distance_mm[c], float), np.asarray(self.factor[c], float)
        d = np.asarray(d, float)
        if x.size == 0:
            return np.ones(d.shape)
        lf = np.log(np.clip(f, 1.0 / PROFILE_MAX_FACTOR, PROFILE_MAX_FACTOR))
        if x.size == 1:
            return np.full(d.shape, float(np.exp(lf[0])))
        lx = np.log(x)
        t = np.log(np.maximum(d, 1e-6))
        if not self.smooth:
            return np.exp(np.interp(t, lx, lf))
        from scipy.interpolate import PchipInterpolator

        return np.exp(PchipInterpolator(lx, lf)(np.clip(t, lx[0], lx[-1])))

    def key(self) -> tuple:
        return (self.smooth,) + tuple(tuple(np.round(np.asarray(a, float), 9)) for a in (*self.distance_mm, *self.factor))

    def stats(self) -> dict:
        return {"distance_mm": [np.round(x, 3).tolist() for x in map(np.asarray, self.distance_mm)],
                "factor": [np.round(f, 6).tolist() for f in map(np.asarray, self.factor)],
                "max_factor": PROFILE_MAX_FACTOR, "smooth": self.smooth}

    @staticmethod
    def from_stats(st: dict) -> "RadialProfile":
        return RadialProfile(tuple(tuple(x) for x in st["distance_mm"]), tuple(tuple(f) for f in st["factor"]),
                             bool(st.get("smooth", False)))


@dataclass(frozen=True)
class Prior:
    """A homogeneous dipole material, per channel R, G, B (mm^-1), and the relative index ``eta``;
    ``profile``: the scan's radial profile over the dipole, multiplied into the kernel itself (so every hat
    average of :func:`vertex_prior` and :func:`spot_prior` sees it point by point; None: the dipole)."""

    sigma_s_prime: np.ndarray
    sigma_a: np.ndarray
    eta: float
    profile: RadialProfile | None = None

    def radial(self, d) -> np.ndarray:
        """``R_d(d) c(d) (len(d), 3)`` mm^-2 for distances ``d (q,)`` mm (the dipole's closed form, times the
        profile when there is one)."""
        d = np.asarray(d, np.float64).reshape(-1, 1)
        out = dipole_rd(d, self.sigma_s_prime[None, :], self.sigma_a[None, :], self.eta)
        if self.profile is not None:
            out = out * np.stack([self.profile(d[:, 0], c) for c in range(3)], axis=1)
        return out

    def table(self) -> "RadialTable":
        """The kernel and its 2D Laplacian tabulated for fast look-ups (built once per prior)."""
        key = (tuple(np.round(self.sigma_s_prime, 12)), tuple(np.round(self.sigma_a, 12)), float(self.eta),
               None if self.profile is None else self.profile.key())
        t = _TABLES.get(key)
        if t is None:
            t = _TABLES[key] = RadialTable.build(self)
            while len(_TABLES) > 16:
                _TABLES.pop(next(iter(_TABLES)))
        return t

    @property
    def diffusion_length_mm(self) -> np.ndarray:
        s = self.sigma_a * (self.sigma_a + self.sigma_s_prime)
        return 1.0 / np.sqrt(3.0 * s)


_TABLES: dict = {}
#: radial table: nodes from 0 with spacing TABLE_H0 + TABLE_GROWTH * d, up to TABLE_MAX_MM (beyond: 0)
TABLE_H0, TABLE_GROWTH, TABLE_MAX_MM = 1e-3, 2e-3, 400.0


@dataclass(frozen=True, eq=False)
class RadialTable:
    """``ln R`` and ``L = R'' + R'/d`` (the radial kernel's 2D Laplacian) on a graded grid of distances
    (spacing ``TABLE_H0 + TABLE_GROWTH d``), interpolated linearly in the grid's own coordinate
    ``x = ln(1 + q d / h0) / ln(1 + q)`` (O(1) look-up, no search): relative error ~1e-6 for the dipole.
    ``__call__(d) -> (q, 3) float32``."""

    grid: np.ndarray
    log_r: np.ndarray  # (G, 3) float32
    lap: np.ndarray  # (G, 3) float32
    d1: np.ndarray  # (G, 3) float32 R'
    d2: np.ndarray  # (G, 3) float32 R''


    @staticmethod
    def build(prior: "Prior") -> "RadialTable":
        q = TABLE_GROWTH
        n = int(np.ceil(np.log1p(q * TABLE_MAX_MM / TABLE_H0) / np.log1p(q))) + 2
        g = TABLE_H0 * np.expm1(np.arange(n) * np.log1p(q)) / q
        h = 1e-4
        f0 = prior.radial(g)
        fp, fm = prior.radial(g + h), prior.radial(np.abs(g - h))
        d1, d2 = (fp - fm) / (2 * h), (fp - 2 * f0 + fm) / (h * h)
        lap = d2 + d1 / np.maximum(g, h)[:, None]
        f32 = lambda x: x.astype(np.float32)
        return RadialTable(g, f32(np.log(np.maximum(f0, 1e-300))), f32(lap), f32(d1), f32(d2))

    def _locate(self, d):
        """Node index and fraction of distances ``d`` (the grid is geometric: O(1), no search)."""
        d = np.asarray(d, np.float32).reshape(-1)
        x = np.log1p(d * np.float32(TABLE_GROWTH / TABLE_H0)) * np.float32(1.0 / np.log1p(TABLE_GROWTH))
        np.minimum(x, np.float32(len(self.grid) - 2), out=x)
        i = x.astype(np.int32)
        return i, (x - i)[:, None]

    def __call__(self, d) -> np.ndarray:
        i, t = self._locate(d)
        lo = np.take(self.log_r, i, axis=0)
        return np.exp(lo + t * (np.take(self.log_r, i + 1, axis=0) - lo))

    def derivatives(self, d) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(R, R', R'')`` each ``(q, 3) float32``."""
        i, t = self._locate(d)
        lerp = lambda a: np.take(a, i, axis=0) + t * (np.take(a, i + 1, axis=0) - np.take(a, i, axis=0))
        return np.exp(lerp(self.log_r)), lerp(self.d1), lerp(self.d2)

    def laplacian(self, d) -> np.ndarray:
        i, t = self._locate(d)
        lo = np.take(self.lap, i, axis=0)
        return lo + t * (np.take(self.lap, i + 1, axis=0) - lo)


@dataclass(frozen=True, eq=False)
class FanMoments:
    """Per vertex: the hat-weighted mean offset ``mu (N, 3)`` of its fan from ``x_k``, the covariance
    about that mean ``cov (N, 3, 3)`` (mm^2) and the fan radius ``radius (N,)`` (farthest fan corner)."""

    mu: np.ndarray
    cov: np.ndarray
    radius: np.ndarray


def fan_moments(mesh: Mesh) -> FanMoments:
    """The hat-function moments of every vertex fan (Dunavant's rule is exact for them), cached per mesh."""
    return _fan_moments_cached(mesh)


@lru_cache(maxsize=8)
def _fan_moments_cached(mesh: Mesh) -> FanMoments:
    X = mesh.vertices
    indptr, fan_face, fan_corner = vertex_fans(mesh)
    k = np.repeat(np.arange(mesh.n_vertices), np.diff(indptr))
    tri = X[mesh.faces[fan_face]]  # (m, 3, 3)
    b, w = DUNAVANT7
    pts = np.einsum("qj,mjk->mqk", b, tri) - X[k][:, None, :]  # offsets from x_k
    hat = (w[None, :] * b[:, fan_corner].T) * mesh.face_areas[fan_face][:, None]  # (m, q)
    A = mesh.vertex_areas
    mu = np.zeros((mesh.n_vertices, 3))
    M2 = np.zeros((mesh.n_vertices, 3, 3))
    np.add.at(mu, k, np.einsum("mq,mqd->md", hat, pts))
    np.add.at(M2, k, np.einsum("mq,mqd,mqe->mde", hat, pts, pts))
    mu /= A[:, None]
    cov = M2 / A[:, None, None] - mu[:, :, None] * mu[:, None, :]
    radius = np.zeros(mesh.n_vertices)
    np.maximum.at(radius, k, np.linalg.norm(tri - X[k][:, None, :], axis=2).max(axis=1))
    return FanMoments(mu, cov, radius)


def _far_average(prior: Prior, d_vec: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """The second-moment hat average for offsets ``d_vec (n, 3)`` = fan mean - point, ``cov (n, 3, 3)``."""
    r = np.maximum(np.linalg.norm(d_vec, axis=1), 1e-9)
    n = d_vec / r[:, None]
    h = _FD_STEP_MM
    f0, fp, fm = prior.radial(r), prior.radial(r + h), prior.radial(np.maximum(r - h, 0.0))
    d1 = (fp - fm) / (2 * h)
    d2 = (fp - 2 * f0 + fm) / (h * h)
    nCn = np.einsum("ni,nij,nj->n", n, cov, n)
    tr = np.trace(cov, axis1=1, axis2=2)
    return f0 + 0.5 * (d2 * nCn[:, None] + (d1 / r[:, None]) * (tr - nCn)[:, None])


def hat_prior(prior: Prior, mesh: Mesh, points, vertices, point_faces=None, point_bary=None,
              extra_cov=None) -> np.ndarray:
    """``(n, 3)`` the prior's hat average ``avg_k R(|y - p|)`` for pairs ``(points[e], vertices[e])``:
    quadrature (:func:`~disco_core.geometry.fan_quadrature.hat_average`) for near pairs, the moment
    expansion for far ones. ``extra_cov (n, 3, 3)``: a spread of the point itself (a beam) added to the
    fan's covariance in the far expansion (near pairs must pass their spread as sub-points)."""
    P = np.asarray(points, np.float64).reshape(-1, 3)
    K = np.asarray(vertices, np.int64).reshape(-1)
    fm = fan_moments(mesh)
    d_vec = mesh.vertices[K] + fm.mu[K] - P
    s_tr = float(np.max(1.0 / prior.diffusion_length_mm))
    far = (np.linalg.norm(d_vec, axis=1) > FAR_FAN_RADII * fm.radius[K]) & (s_tr * fm.radius[K] < FAR_MAX_DECAY)
    out = np.zeros((len(K), 3))
    fi = np.flatnonzero(far)
    for p0 in range(0, len(fi), _PAIR_BLOCK):
        ii = fi[p0:p0 + _PAIR_BLOCK]
        cov = fm.cov[K[ii]] if extra_cov is None else fm.cov[K[ii]] + np.asarray(extra_cov)[ii]
        out[ii] = _far_average(prior, d_vec[ii], cov)
    ni = np.flatnonzero(~far)
    if ni.size:
        pf = None if point_faces is None else np.asarray(point_faces, np.int64).reshape(-1)[ni]
        pb = None if point_bary is None else np.asarray(point_bary, np.float64).reshape(-1, 3)[ni]
        out[ni] = hat_average(mesh, prior.radial, P[ni], K[ni], pf, pb, channels=3,
                              far_factor=np.inf if s_tr * float(fm.radius[K].max()) >= FAR_MAX_DECAY else 5.0)
    return out


@dataclass(frozen=True, eq=False)
class FaceRule:
    """Dunavant's rule on every face: ``points (F, 7, 3)`` and the hat-moment weights ``hat (F, 7, 3)``
    (``area_f w_q b_j(q)``: the moment of corner j is ``sum_q hat[f, q, j] g(|y_q - p|)``)."""

    points: np.ndarray
    hat: np.ndarray
    centroid: np.ndarray
    longest: np.ndarray
    flat: np.ndarray  # (7F, 3) the points, flattened
    sq: np.ndarray  # (7F,) their squared norms


@lru_cache(maxsize=8)
def face_rule(mesh: Mesh) -> FaceRule:
    b, w = DUNAVANT7
    tri = mesh.vertices[mesh.faces]
    pts = np.einsum("qj,fjk->fqk", b, tri)
    hat = mesh.face_areas[:, None, None] * (w[:, None] * b)[None]
    longest = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(axis=1)
    flat = pts.reshape(-1, 3)
    return FaceRule(pts, hat, tri.mean(axis=1), longest, flat, np.sum(flat * flat, axis=1))


def _blurred(prior: Prior, d: np.ndarray, sigma2: np.ndarray | None) -> np.ndarray:
    """``R(d) + sigma^2 / 2 (R'' + R'/d)`` (a radial kernel blurred by a 2D Gaussian of variance ``sigma2``
    per direction on the surface, to second order) for ``d (..., q)``; ``(..., q, 3)``."""
    shape = d.shape
    flat = d.reshape(-1)
    f0 = prior.radial(flat)
    if sigma2 is None or not np.any(sigma2 > 0):
        return f0.reshape(shape + (3,))
    h = _FD_STEP_MM
    fp, fm = prior.radial(flat + h), prior.radial(np.maximum(flat - h, 0.0))
    lap = (fp - 2 * f0 + fm) / (h * h) + (fp - fm) / (2 * h) / np.maximum(flat, h)[:, None]
    s2 = np.broadcast_to(np.asarray(sigma2, float).reshape(-1, *([1] * (len(shape) - 1))), shape).reshape(-1)
    return (f0 + 0.5 * s2[:, None] * lap).reshape(shape + (3,))


def rows_from_points(prior: Prior, mesh: Mesh, sub_points, sub_weights, sub_faces=None, sub_bary=None,
                     sigma2=None, near_mm=None, rows=None, chunk: int = 16) -> np.ndarray:
    """``(S, N, 3)`` the prior's hat averages over every vertex fan of light entering at a spread point:
    ``P[s, r] = sum_b w_sb avg_r R(|y - p_sb|)`` for sub-points ``sub_points (S, B, 3)`` with weights
    ``sub_weights (S, B)`` (their faces and barycentrics ``sub_faces``/``sub_bary (S, B[, 3])``, -1 for
    a vertex point or none). Faces whose centroid lies within ``near_mm`` (default: two of their longest
    edges plus three spreads) of the first sub-point get exact rules per sub-point
    (:func:`~disco_core.geometry.fan_quadrature.face_quadrature`); the others Dunavant's rule at the first
    sub-point with the spread as a second-order blur of variance ``sigma2 (S,)`` (mm^2 per direction).
    ``rows``: only these vertices (``(S, len(rows), 3)``; only the faces of their fans are integrated)."""
    sp_ = np.asarray(sub_points, np.float64)
    S, B = sp_.shape[:2]
    w = np.asarray(sub_weights, np.float64).reshape(S, B)
    sf = np.full((S, B), -1, np.int64) if sub_faces is None else np.asarray(sub_faces, np.int64).reshape(S, B)
    sb = np.zeros((S, B, 3)) if sub_bary is None else np.asarray(sub_bary, np.float64).reshape(S, B, 3)
    s2 = np.zeros(S) if sigma2 is None else np.asarray(sigma2, np.float64).reshape(S)
    fr = face_rule(mesh)
    A = mesh.vertex_areas
    if rows is None:
        fsel, gather, N, A_out = None, _corner_matrix(mesh), mesh.n_vertices, A
    else:
        rows = np.asarray(rows, np.int64).reshape(-1)
        indptr, fan_face, _ = vertex_fans(mesh)
        mark = np.zeros(mesh.n_faces, bool)
        mark[fan_face[np.concatenate([np.arange(indptr[r], indptr[r + 1]) for r in rows]) if rows.size else []]] = True
        fsel = np.flatnonzero(mark)
        full = _corner_matrix(mesh)[rows]  # (len(rows), 3F)
        cols = (3 * fsel[:, None] + np.arange(3)[None]).ravel()
        gather, N, A_out = full[:, cols].tocsr(), rows.size, A[rows]
        fr = FaceRule(fr.points[fsel], fr.hat[fsel], fr.centroid[fsel], fr.longest[fsel],
                      fr.points[fsel].reshape(-1, 3), fr.sq.reshape(-1, 7)[fsel].ravel())
    F = len(fr.points)
    face_area = mesh.face_areas if fsel is None else mesh.face_areas[fsel]
    face_id = np.arange(mesh.n_faces) if fsel is None else fsel
    tab = prior.table()
    b7, w7 = DUNAVANT7
    wb = w7[:, None] * b7  # (7, 3): the hat moment weights of a unit-area face
    out = np.zeros((S, N, 3))
    for s0 in range(0, S, chunk):  # chunks of points, vectorised over faces and rule points
        s1 = min(S, s0 + chunk)
        n = s1 - s0
        p = sp_[s0:s1, 0]
        d2 = (fr.sq[None, :] - 2.0 * (p @ fr.flat.T)) + np.sum(p * p, axis=1)[:, None]  # (n, F 7) BLAS
        d = np.sqrt(np.maximum(d2, 0.0)).reshape(-1)
        g = tab(d)
        if np.any(s2[s0:s1] > 0):
            g += (0.5 * np.repeat(s2[s0:s1], F * 7)[:, None] * tab.laplacian(d)).astype(np.float32)
        mom = np.einsum("sfqc,qj->sfjc", g.reshape(n, F, 7, 3), wb, optimize=True)
        mom *= face_area[None, :, None, None]
        reach = (2.0 * fr.longest[None, :] + 3.0 * np.sqrt(2.0 * s2[s0:s1])[:, None]) if near_mm is None \
            else np.full((n, F), float(near_mm))
        ss, ff = np.nonzero(np.linalg.norm(fr.centroid[None] - p[:, None, :], axis=2) < reach)
        if ss.size:  # exact near moments, per sub-point
            mom[ss, ff] = 0.0
            for b in range(B):
                wgt = w[s0 + ss, b]
                keep = wgt > 0
                if not keep.any():
                    continue
                si, fi = ss[keep], ff[keep]
                acc = np.zeros((si.size, 3, 3))
                for e, dist, cw in face_quadrature(mesh, sp_[s0 + si, b], face_id[fi], sf[s0 + si, b], sb[s0 + si, b]):
                    val = tab(dist)  # (q, 3)
                    for j in range(3):
                        for c in range(3):
                            acc[:, j, c] += np.bincount(e, cw[:, j] * val[:, c], si.size)
                mom[si, fi] += wgt[keep, None, None] * acc
        # corner moments -> vertices: one sparse product for the chunk, all channels
        res = gather @ mom.reshape(n, 3 * F, 3).transpose(1, 0, 2).reshape(3 * F, n * 3)
        out[s0:s1] = res.reshape(N, n, 3).transpose(1, 0, 2)
    return out / A_out[None, :, None]


@lru_cache(maxsize=8)
def _corner_matrix(mesh: Mesh):
    """``(N, 3F)`` CSR: row k sums the moments of the face corners that are vertex k."""
    import scipy.sparse as sps

    F = mesh.n_faces
    return sps.csr_matrix((np.ones(3 * F), (mesh.faces.ravel(), np.arange(3 * F))), shape=(mesh.n_vertices, 3 * F))


#: the second-moment expansion is used for a fan (or, for larger fans, each of its faces) when sigma_tr times
#: its radius is below this: the expansion's relative error, ~(sigma_tr rho)^4 / 24, stays under ~0.5 %
EXPANSION_MAX_DECAY = 0.6
#: ... for pairs beyond this many fan radii (nearer ones: quadrature)
VERTEX_FAR_FAN_RADII = 2.5


@dataclass(frozen=True, eq=False)
class CornerMoments:
    """Per (face, corner) slot: ``vertex (3F,)``, weight ``w (3F,)`` = ``∫_f b_j dA / A_j``, the hat-weighted
    mean point ``mean (3F, 3)`` and covariance ``cov (3F, 3, 3)`` — the pieces of a fan for the
    expansion when the whole fan is too large for it."""

    vertex: np.ndarray
    w: np.ndarray
    mean: np.ndarray
    cov: np.ndarray
    radius: np.ndarray


@lru_cache(maxsize=8)
def corner_moments(mesh: Mesh) -> CornerMoments:
    b, wq = DUNAVANT7
    tri = mesh.vertices[mesh.faces]  # (F, 3, 3)
    pts = np.einsum("qj,fjk->fqk", b, tri)  # (F, q, 3)
    hw = (wq[:, None] * b)[None] * mesh.face_areas[:, None, None]  # (F, q, 3 corners)
    W = hw.sum(axis=1)  # (F, 3)
    mean = np.einsum("fqj,fqk->fjk", hw, pts) / W[..., None]
    rel = pts[:, None, :, :] - mean[:, :, None, :]  # (F, 3, q, 3)
    cov = np.einsum("fqj,fjqk,fjql->fjkl", hw, rel, rel) / W[..., None, None]
    radius = np.linalg.norm(tri[:, None, :, :] - mean[:, :, None, :], axis=3).max(axis=2)  # (F, 3)
    v = mesh.faces.ravel()
    return CornerMoments(v, (W / mesh.vertex_areas[mesh.faces]).ravel(), mean.reshape(-1, 3), cov.reshape(-1, 3, 3),
                         radius.ravel())


def _expansion(tab: "RadialTable", centre: np.ndarray, cov: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``(b, n, 3)`` the second-moment expansion of ``avg R(|y - p|)`` for points ``(b, 3)`` against
    spreads with means ``centre (n, 3)`` and covariances ``cov (n, 3, 3)`` (float32)."""
    d = centre[None] - points[:, None, :].astype(np.float32)
    r = np.maximum(np.linalg.norm(d, axis=2), np.float32(1e-6))
    n = d / r[..., None]
    nCn = np.einsum("bni,nij,bnj->bn", n, cov, n, optimize=True)
    tr = np.trace(cov, axis1=1, axis2=2)
    f0, f1, f2 = tab.derivatives(r.ravel())
    shp = r.shape + (3,)
    return f0.reshape(shp) + 0.5 * (f2.reshape(shp) * nCn[..., None]
                                    + (f1.reshape(shp) / r[..., None]) * (tr[None] - nCn)[..., None])


def vertex_prior(prior: Prior, mesh: Mesh, rows) -> np.ndarray:
    """``(len(rows), N, 3)`` the model-side prior ``P[r, k] = avg_k R(|y - x_r|)`` for vertex ``rows``
    against every column k (the prior is radial, so this is also the hat average over r's fan seen
    from x_k: the matrix is symmetric up to the quadrature). Far pairs take the second-moment expansion
    of the fan, or of each of its faces where the fan is large against the diffusion length; near pairs
    (within ``VERTEX_FAR_FAN_RADII`` fan radii) are integrated (:func:`hat_average`). A mesh whose faces
    are themselves too large for the expansion gets Dunavant's rule on every face (:func:`rows_from_points`)."""
    rows = np.asarray(rows, np.int64).reshape(-1)
    fm = fan_moments(mesh)
    cm = corner_moments(mesh)
    s_tr = float(np.max(1.0 / prior.diffusion_length_mm))
    if s_tr * float(np.median(cm.radius)) >= EXPANSION_MAX_DECAY:
        return rows_from_points(prior, mesh, mesh.vertices[rows][:, None, :], np.ones((rows.size, 1)))
    X = mesh.vertices
    N = mesh.n_vertices
    big = s_tr * fm.radius >= EXPANSION_MAX_DECAY  # these fans are expanded face by face
    small = np.flatnonzero(~big)
    slots = np.flatnonzero(big[cm.vertex])
    sv = cm.vertex[slots]
    gather = None
    if slots.size:
        import scipy.sparse as sps

        gather = sps.csr_matrix((cm.w[slots], (sv, np.arange(slots.size))), shape=(N, slots.size)).astype(np.float32)
    c_small, v_small = (X[small] + fm.mu[small]).astype(np.float32), fm.cov[small].astype(np.float32)
    c_slot, v_slot = cm.mean[slots].astype(np.float32), cm.cov[slots].astype(np.float32)
    tab = prior.table()
    out = np.empty((rows.size, N, 3), np.float32)
    for b0 in range(0, rows.size, 32):  # blocks of rows x all columns
        rb = rows[b0:b0 + 32]
        val = np.empty((rb.size, N, 3), np.float32)
        val[:, small] = _expansion(tab, c_small, v_small, X[rb])
        if slots.size:
            e = _expansion(tab, c_slot, v_slot, X[rb])  # (b, slots, 3)
            big_vals = gather @ e.transpose(1, 0, 2).reshape(slots.size, -1)  # (N, b*3)
            bigc = np.flatnonzero(big)
            val[:, bigc] = big_vals.reshape(N, rb.size, 3)[bigc].transpose(1, 0, 2)
        dist = np.linalg.norm(X[None] + fm.mu[None] - X[rb][:, None, :], axis=2)
        bi, ki = np.nonzero(dist <= VERTEX_FAR_FAN_RADII * fm.radius[None])
        if bi.size:
            val[bi, ki] = hat_average(mesh, tab, X[rb[bi]], ki, channels=3, far_factor=np.inf)
        out[b0:b0 + rb.size] = val
    return out


@dataclass(frozen=True)
class BeamHits:
    """The sub-rays of laser spots on the mesh: ``points (S, B, 3)``, ``faces (S, B)`` (-1: the sub-ray
    missed or landed on another part of the surface), ``bary (S, B, 3)``, ``weights (S, B)`` (the beam
    rule's, renormalised over the sub-rays that land), ``cov (S, 3, 3)`` the beam's spread on the surface
    (for the far expansion)."""

    points: np.ndarray
    faces: np.ndarray
    bary: np.ndarray
    weights: np.ndarray
    cov: np.ndarray


def beam_hits(mesh: Mesh, points, faces, bary, origins, radius_mm: float) -> BeamHits:
    """Cast each spot's beam sub-rays (:data:`BEAM_RULE` on the 1/e^2 ``radius_mm``, parallel to the
    central ray from ``origins (S, 3)`` — the projector — to ``points (S, 3)``) onto the mesh. A
    sub-ray is kept when it lands within three beam radii of the spot (else it met another part of
    the surface: resampling rejects such split beams anyway)."""
    P = np.asarray(points, np.float64).reshape(-1, 3)
    S = len(P)
    d = P - np.asarray(origins, np.float64).reshape(-1, 3)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    a = np.cross(d, np.array([0.0, 0.0, 1.0]))
    bad = np.linalg.norm(a, axis=1) < 1e-6
    a[bad] = np.cross(d[bad], np.array([1.0, 0.0, 0.0]))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = np.cross(d, a)
    rule = np.asarray(BEAM_RULE)
    R = float(radius_mm)
    off = R * rule[:, 0][None, :, None] * (np.cos(rule[:, 1])[None, :, None] * a[:, None, :]
                                           + np.sin(rule[:, 1])[None, :, None] * b[:, None, :])  # (S, B, 3)
    B = len(rule)
    pts = np.broadcast_to(P[:, None, :], (S, B, 3)).copy()
    fcs = np.broadcast_to(np.asarray(faces, np.int64).reshape(-1, 1), (S, B)).copy()
    bry = np.broadcast_to(np.asarray(bary, np.float64).reshape(-1, 1, 3), (S, B, 3)).copy()
    ok = np.ones((S, B), bool)
    if R > 0:
        ring = np.flatnonzero(rule[:, 0] > 0)
        back = 4.0 * R + 1.0  # start the sub-rays a little in front of the surface
        o = (P[:, None, :] + off[:, ring] - back * d[:, None, :]).reshape(-1, 3)
        hit, f, p, bb = first_hits(mesh, o, np.repeat(d, len(ring), axis=0))
        p = p.reshape(S, len(ring), 3)
        good = hit.reshape(S, len(ring)) & (np.linalg.norm(p - P[:, None, :], axis=2) < 3.0 * R)
        pts[:, ring] = np.where(good[..., None], p, P[:, None, :])
        fcs[:, ring] = np.where(good, f.reshape(S, len(ring)), -1)
        bry[:, ring] = np.where(good[..., None], bb.reshape(S, len(ring), 3), 0.0)
        ok[:, ring] = good
    w = np.where(ok, rule[None, :, 2], 0.0)
    w /= w.sum(axis=1, keepdims=True)
    rel = pts - P[:, None, :]
    cov = np.einsum("sb,sbi,sbj->sij", w, rel, rel)
    return BeamHits(pts, np.where(ok, fcs, -1), bry, w, cov)


def spot_prior(prior: Prior, mesh: Mesh, beams: BeamHits, spots, rows=None) -> np.ndarray:
    """``(len(spots), len(rows) or N, 3)`` what the prior says spot ``s`` measures in row r's hat: the hat
    average over r's fan of R from the beam's sub-ray hits (exact on the faces near the spot; a
    second-order blur by the beam's spread elsewhere). ``spots``: indices into ``beams``; ``rows``:
    vertex indices (default all)."""
    spots = np.asarray(spots, np.int64).reshape(-1)
    sigma2 = 0.5 * np.trace(beams.cov[spots], axis1=1, axis2=2)  # variance per direction on the surface
    return rows_from_points(prior, mesh, beams.points[spots], beams.weights[spots], beams.faces[spots],
                            beams.bary[spots], sigma2, rows=rows)


def check_prior(prior: Prior, where: str = "prior") -> Prior:
    """Raise ``InputError`` unless the coefficients are positive and finite (3,) arrays."""
    for name in ("sigma_s_prime", "sigma_a"):
        v = np.asarray(getattr(prior, name), float)
        if v.shape != (3,) or not np.all(np.isfinite(v)) or np.any(v <= 0):
            raise InputError(f"{where}: {name} = {v.tolist()}", fix="positive coefficients (mm^-1) per channel")
    return prior


__all__ = ["Prior", "RadialProfile", "PROFILE_MAX_FACTOR", "FanMoments", "fan_moments", "hat_prior", "vertex_prior", "rows_from_points", "face_rule", "BeamHits", "beam_hits",
           "spot_prior", "check_prior", "BEAM_RULE", "FAR_FAN_RADII"]
