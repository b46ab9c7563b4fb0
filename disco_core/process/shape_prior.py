"""The prior in the object's own shape: a diffusion solve in the scanned volume (paper §6.2, beyond it).

The dipole prior (:mod:`.prior`) is the solution of the diffusion equation in a *half-space*: light that
diffuses away from the surface goes on into an infinite medium and is absorbed there. In a part of the
object that is thin against the diffusion length — a leg, an ear, a tail — it cannot: the far surface
turns it back or lets it out, so more of it leaves, on both sides. Measured on an independent Monte Carlo
scan of a thin-limbed skin figure (legs ~5 mm, red diffusion length 3.7 mm), a model built on the
half-space prior was 25 % too dark in red under uniform light and 55-65 % too dark under a back light,
and so was the fitted dipole; laser spots lit from the cameras' side never measure the light that goes
through a limb, so the residual cannot repair what the prior leaves out there.

This module solves the *same* diffusion equation — ``-div(D grad phi) + sigma_a phi = s``,
``D = 1 / (3 sigma_t')``, with the dipole's extrapolated boundary ``phi = 0`` at ``z_b = 2 A D`` outside
the surface (Jensen et al. 2001) — in the scan's own volume, on a voxel grid, once per colour, and
returns the **shape factor**

    kappa[r, k] = G_shape(r, k) / G_flat(|x_r - x_k|)

between the transport mesh's vertices: light put in at vertex k (at the dipole's source depth
``z_r = 1 / sigma_t'`` below it) and read out at vertex r, over what the same discretisation gives in a
flat half-space at the same distance. On a flat, thick region kappa is 1; the discretisation's own
error (the source's voxel, the boundary's steps) largely cancels in the ratio. The global term's prior
becomes ``dipole x kappa`` (:mod:`.residual`): the measured residual is taken against it and the hole
filling degrades to it.

Finite volumes: interior voxel faces conduct ``D h``; a face towards the outside leaks
``D h^2 |n_a| / (t_n + z_b)`` (``t_n`` the normal distance from the voxel centre to the surface, ``n_a`` the
surface normal's component along the face — a tilted surface's steps then leak as the surface does);
absorption ``sigma_a h^3``. One grid for every colour, its spacing from the volume alone (about
``MAX_VOXELS`` interior voxels), so that two scans of one mesh share it: what the grid must resolve is the
shape, not the diffusion length. Measured on the tests' pebble (radius ~12 mm, diffusion lengths 2.5-6.9
mm), the median far-light gain of the red colour was 1.154 / 1.158 / 1.178 / 1.184 / 1.245 at 57k / 33k /
20k / 12k / 7k voxels, the same in every colour: the boundary's steps, not the diffusion length, set the
error. A colour whose diffusion length is under one spacing keeps the dipole (factor 1), and so do
vertices in parts under two voxels thick. The cost: one sparse LU per colour (a symmetric minimum-degree
ordering) and one solve per transport vertex; about 20 s for the pebble's 642 vertices on 20k voxels.
Sources and read-outs are trilinear over the interior voxels at depth
``z_r`` (clamped to half the local thickness). Near the diagonal (within ``KAPPA_NEAR_H`` voxels) the
factor is blended to 1, where the solve resolves nothing the dipole does not.

How much of a finite body's light the factor carries, against the Monte Carlo truth (pencil beams at 40
vertices of the tuning figure, its skin alone, η 1.35; a column's total diffuse reflectance): the body
returns 1.32 / 1.33 / 1.25 times the half-space's (R/G/B; its legs and neck let out what a half-space
absorbs). The prior with the factor blended to 1 within two spacings and no factor for a colour under two
spacings of diffusion length carried 1.15 / 1.11 / 1.00 of it (0.86 / 0.84 / 0.80 of the truth's totals);
within one spacing, down to one spacing of diffusion length, 1.20 / 1.16 / 1.13 (0.90 / 0.89 / 0.91) — the
defaults; no blend at all on 40,000 voxels, 0.92 / 0.91 / 0.91. The rest is the diffusion approximation's
own (2-4 transport mean free paths across a leg).
"""
from __future__ import annotations

import hashlib
import time
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..geometry.mesh import Mesh
from ..geometry.raycast import first_hits
from ..optics.dipole import boundary_a, dipole_rd

#: about this many interior voxels: the grid spacing is (volume / MAX_VOXELS)^(1/3) ...
MAX_VOXELS = 20_000
#: ... and fewer on a large transport mesh: voxels x vertices (the solve's right-hand sides) at most this,
#: so that the cost stays that of a 1300-vertex transport mesh on 40,000 voxels (a dense scan's 2930
#: vertices get ~17,700 voxels, under 2600 vertices get MAX_VOXELS)
VOXEL_SOURCE_BUDGET = 5.2e7
MIN_VOXELS = 5_000
#: a colour whose diffusion length is under this many grid spacings keeps the half-space dipole (factor 1;
#: 2 lost a quarter of a body's light in blue on the tuning figure, the module docstring)
MIN_VOXELS_PER_DIFFUSION_LENGTH = 1.0
#: the shape factor is 1 within this many grid spacings of the diagonal, fully the solve's beyond twice that
#: (2 lost 5 % of a body's light in red on the tuning figure)
KAPPA_NEAR_H = 1.0
#: ... except where the solve finds the pair unconnected (a factor under this: across a gap of air)
KAPPA_DISCONNECTED = 0.05
#: the flat reference reaches this many diffusion lengths (plus the near zone); beyond, kappa is held
FLAT_REACH_LENGTHS = 8.0
#: the shape factor is clipped to [KAPPA_MIN, KAPPA_MAX] (below: pairs the volume hardly connects, across
#: a gap between two legs that the half-space dipole bridges in a straight line)
KAPPA_MIN, KAPPA_MAX = 1e-3, 10.0
#: lateral sub-voxel offsets of the flat reference's source, averaged (in grid spacings)
_FLAT_OFFSETS = ((0.0, 0.0, 0.25), (0.5, 0.25, 0.5), (0.25, 0.5, 0.75))
_DIRS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], np.int64)


@dataclass(frozen=True, eq=False)
class VoxelVolume:
    """Interior voxels of a closed surface: ``index (nx, ny, nz) int64`` (-1 outside), ``origin (3,)`` the
    centre of voxel (0, 0, 0), spacing ``h`` (mm); the walls: ``wall_voxel (m,)``, ``wall_cos (m,)``
    (|n_a|) and ``wall_dist (m,)`` (t_n, mm), one per voxel face towards the outside."""

    index: np.ndarray
    origin: np.ndarray
    h: float
    wall_voxel: np.ndarray
    wall_cos: np.ndarray
    wall_dist: np.ndarray

    @property
    def n(self) -> int:
        return int(self.index.max()) + 1


def _walls(index: np.ndarray, ijk: np.ndarray, centres: np.ndarray, h: float, mesh: Mesh | None,
           plane: tuple[float, float] | None = None):
    """The voxel faces towards the outside, with the surface's normal distance and cosine (module docstring).
    ``mesh``: cast each face's ray at it; ``plane = (z0, 1)``: a flat top surface at height z0 (reference)."""
    shape = np.array(index.shape)
    wv, wc, wd = [], [], []
    for d in _DIRS:
        nb = ijk + d
        inside = np.all((nb >= 0) & (nb < shape), axis=1)
        out = np.ones(len(ijk), bool)
        out[inside] = index[tuple(nb[inside].T)] < 0
        if not out.any():
            continue
        v = np.nonzero(out)[0]
        if mesh is not None:
            hit, face, point, _ = first_hits(mesh, centres[v], np.broadcast_to(d.astype(float), (len(v), 3)))
            t = np.where(hit, np.linalg.norm(point - centres[v], axis=1), 0.5 * h)
            n = mesh.face_normals[np.maximum(face, 0)]
            c = np.where(hit, np.abs(n @ d.astype(float)), 1.0)
            bad = ~hit | (t > 1.5 * h) | (c < 1e-3)  # the inside test and the ray disagree: a half voxel
            t = np.where(bad, 0.5 * h, t)
            c = np.where(bad, 1.0, c)
        else:
            z0 = plane[0]
            top = d[2] == 1
            t = np.where(top, z0 - centres[v, 2], 0.5 * h) if top else np.full(len(v), 0.5 * h)
            c = np.ones(len(v))
        wv.append(v)
        wc.append(c)
        wd.append(np.clip(t * c, 0.0, 1.5 * h))
    cat = (lambda a, dt: np.concatenate(a).astype(dt) if a else np.zeros(0, dt))
    return cat(wv, np.int64), cat(wc, np.float64), cat(wd, np.float64)


def voxelize(mesh: Mesh, h: float) -> VoxelVolume:
    """The interior voxels of ``mesh`` at spacing ``h`` (ray-parity inside test with Embree)."""
    lo = mesh.vertices.min(axis=0) - 1.5 * h
    hi = mesh.vertices.max(axis=0) + 1.5 * h
    shape = np.maximum(np.ceil((hi - lo) / h).astype(int), 1)
    g = np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), axis=-1).reshape(-1, 3)
    centres = lo + g * h
    inside = np.asarray(mesh.trimesh.contains(centres), bool)
    index = np.full(tuple(shape), -1, np.int64)
    ijk = g[inside]
    index[tuple(ijk.T)] = np.arange(len(ijk))
    wv, wc, wd = _walls(index, ijk, centres[inside], h, mesh)
    return VoxelVolume(index, lo, float(h), wv, wc, wd)


def operator(vol: VoxelVolume, D: float, sigma_a: float, z_b: float) -> sp.csc_matrix:
    """The finite-volume diffusion matrix ``(n, n)`` (symmetric positive definite; module docstring)."""
    n = vol.n
    ijk = np.argwhere(vol.index >= 0)
    ids = vol.index[tuple(ijk.T)]
    rows, cols = [], []
    shape = np.array(vol.index.shape)
    for d in _DIRS[::2]:  # +x, +y, +z: each interior face once
        nb = ijk + d
        ok = np.all(nb < shape, axis=1)
        j = np.full(len(ijk), -1, np.int64)
        j[ok] = vol.index[tuple(nb[ok].T)]
        m = j >= 0
        rows.append(ids[m])
        cols.append(j[m])
    r = np.concatenate(rows)
    c = np.concatenate(cols)
    g = D * vol.h
    diag = np.zeros(n)
    np.add.at(diag, r, g)
    np.add.at(diag, c, g)
    np.add.at(diag, vol.wall_voxel, D * vol.h ** 2 * vol.wall_cos / (vol.wall_dist + z_b))
    diag += sigma_a * vol.h ** 3
    off = np.full(len(r), -g)
    A = sp.coo_matrix((np.concatenate([off, off, diag]), (np.concatenate([r, c, np.arange(n)]),
                                                         np.concatenate([c, r, np.arange(n)]))), shape=(n, n))
    return A.tocsc()


def stencil(vol: VoxelVolume, points: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
    """``(S (n_voxels, m), inside (m,))``: trilinear weights of ``points (m, 3)`` over the interior voxels,
    each column renormalised to 1 over the interior ones (the nearest interior voxel when none is), and
    the weight that fell on interior voxels before that."""
    p = (np.asarray(points, float) - vol.origin) / vol.h
    base = np.floor(p).astype(np.int64)
    f = p - base
    shape = np.array(vol.index.shape)
    rows, cols, vals = [], [], []
    m = len(p)
    for corner in np.ndindex(2, 2, 2):
        o = np.array(corner)
        q = base + o
        w = np.prod(np.where(o == 1, f, 1.0 - f), axis=1)
        ok = np.all((q >= 0) & (q < shape), axis=1)
        idx = np.full(m, -1, np.int64)
        idx[ok] = vol.index[tuple(q[ok].T)]
        good = (idx >= 0) & (w > 0)
        rows.append(idx[good])
        cols.append(np.nonzero(good)[0])
        vals.append(w[good])
    r, c, v = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
    tot = np.bincount(c, v, minlength=m)
    inside = tot.copy()
    lost = np.nonzero(tot <= 1e-9)[0]
    if lost.size:  # no interior corner: the nearest interior voxel
        ijk = np.argwhere(vol.index >= 0)
        from scipy.spatial import cKDTree

        _, nn = cKDTree(ijk.astype(float)).query(p[lost])
        r = np.concatenate([r, vol.index[tuple(ijk[nn].T)]])
        c = np.concatenate([c, lost])
        v = np.concatenate([v, np.ones(lost.size)])
        tot = np.bincount(c, v, minlength=m)
    return sp.csr_matrix((v / tot[c], (r, c)), shape=(vol.n, m)), inside


def _depth_points(mesh: Mesh, depth: float) -> tuple[np.ndarray, np.ndarray]:
    """``(points (K, 3), thickness (K,))``: the vertices moved ``depth`` along their inward normals, at most
    half the way to the far surface, and the distance to that surface (inf when the ray leaves nothing)."""
    nrm = mesh.vertex_normals
    o = mesh.vertices - 1e-3 * nrm
    hit, _, point, _ = first_hits(mesh, o, -nrm)
    t = np.where(hit, np.linalg.norm(point - o, axis=1), np.inf)
    return mesh.vertices - np.minimum(depth, 0.5 * t)[:, None] * nrm, t


def pcg(A: sp.spmatrix, b: np.ndarray, rtol: float = 1e-7, max_iter: int = 5000) -> np.ndarray:
    """Jacobi-preconditioned conjugate gradients for the SPD ``A``: ``x`` with ``|A x - b| <= rtol |b|``
    (our own: scipy's keyword for the tolerance changed between the versions we support)."""
    A = A.tocsr()
    dinv = 1.0 / A.diagonal()
    x = np.zeros_like(b)
    r = b.copy()
    z = dinv * r
    p = z.copy()
    rz = float(r @ z)
    nb = float(np.linalg.norm(b)) or 1.0
    for _ in range(max_iter):
        Ap = A @ p
        alpha = rz / float(p @ Ap)
        x += alpha * p
        r -= alpha * Ap
        if np.linalg.norm(r) <= rtol * nb:
            break
        z = dinv * r
        rz_new = float(r @ z)
        p = z + (rz_new / rz) * p
        rz = rz_new
    return x


def green(A: sp.csc_matrix, S: sp.csr_matrix, block: int = 32) -> np.ndarray:
    """``S^T A^-1 S (m, m)``: the solve between every pair of the stencils ``S (n, m)`` (one sparse LU, then
    ``block`` right-hand sides at a time: ``n x block`` values held, never ``n x m``). In single precision:
    measured 1.6x faster than double on 20,000 voxels, and within 5e-5 of it (the factor's tolerances are
    percent)."""
    # A is symmetric positive definite: a symmetric ordering and no pivoting (half the fill of COLAMD's)
    lu = spla.splu(A.astype(np.float32), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                   options={"SymmetricMode": True})
    m = S.shape[1]
    St = S.T.tocsr()
    Sc = S.tocsc()
    out = np.empty((m, m))
    for c0 in range(0, m, block):
        c1 = min(m, c0 + block)
        out[:, c0:c1] = St @ lu.solve(np.asfortranarray(Sc[:, c0:c1].toarray(), np.float32)).astype(np.float64)
    return out


def flat_reference(h: float, D: float, sigma_a: float, z_b: float, z_r: float, reach: float) -> tuple[np.ndarray, np.ndarray]:
    """``(d (m,), G (m,))``: the same discretisation's read-out against distance in a flat half-space
    (a box ``reach`` wide and deep below a plane), averaged over sub-voxel source offsets."""
    n_lat = int(np.ceil((reach + 3 * h) / h))
    n_dep = int(np.ceil((min(reach, 60.0 * max(z_r, 1e-3)) + z_r + 3 * h) / h)) + 1
    dists = np.linspace(0.0, reach, 128)
    acc = np.zeros_like(dists)
    for ox, oy, oz in _FLAT_OFFSETS:
        shape = (2 * n_lat + 1, 2 * n_lat + 1, n_dep)
        ijk = np.argwhere(np.ones(shape, bool))
        index = np.arange(len(ijk)).reshape(shape)
        origin = np.array([-n_lat * h, -n_lat * h, -(n_dep - 1) * h])
        centres = origin + ijk * h
        z0 = oz * h  # the surface plane, above the top layer's centres (at z = 0)
        wv, wc, wd = _walls(index, ijk, centres, h, None, plane=(z0, 1.0))
        vol = VoxelVolume(index, origin, h, wv, wc, wd)
        A = operator(vol, D, sigma_a, z_b)
        src = np.array([[ox * h, oy * h, z0 - z_r]])
        S, _ = stencil(vol, src)
        x = pcg(A, np.asarray(S.todense()).ravel())
        ang = np.array([0.0, np.pi / 5, np.pi / 3, 0.7 * np.pi])
        pts = np.stack([(ox * h + np.outer(dists, np.cos(ang))).ravel(), (oy * h + np.outer(dists, np.sin(ang))).ravel(),
                        np.full(dists.size * ang.size, z0 - z_r)], axis=1)
        E, _ = stencil(vol, pts)
        acc += (E.T @ x).reshape(dists.size, ang.size).mean(axis=1)
    return dists, acc / len(_FLAT_OFFSETS) * D / (z_r + z_b)


def at_spots(kappa: np.ndarray | None, faces: np.ndarray, spot_face: np.ndarray, spot_bary: np.ndarray) -> np.ndarray | float:
    """``(m, K, 3) float32``: the shape factor from each of ``m`` spots (entry face and barycentrics on the
    mesh of ``kappa (K, K, 3)``) to every vertex — the barycentric mix of its face's columns; 1.0 when
    ``kappa`` is None (no shape factor)."""
    if kappa is None:
        return 1.0
    cols = faces[np.asarray(spot_face)]  # (m, 3)
    b = np.asarray(spot_bary, np.float32)
    return np.einsum("mj,rmjc->mrc", b, kappa[:, cols, :]).astype(np.float32)


@dataclass(frozen=True)
class ShapeFactor:
    """``kappa (K, K, 3) float32`` on the transport mesh's vertices (symmetric) and what was done."""

    kappa: np.ndarray
    stats: dict


#: the last shape factors computed in this process, kept while their kappa totals at most this many bytes
CACHE_BYTES = 256 * 2**20
_CACHE: OrderedDict[str, ShapeFactor] = OrderedDict()


def _cache_key(mesh: Mesh, ss: np.ndarray, sa: np.ndarray, eta: float, max_voxels: int) -> str:
    h = hashlib.sha1()
    for a in (mesh.vertices, mesh.faces, ss, sa, np.array([eta, max_voxels], float)):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def shape_factor(mesh: Mesh, sigma_s_prime, sigma_a, eta: float, max_voxels: int = MAX_VOXELS) -> ShapeFactor:
    """The shape factor (module docstring) of ``mesh`` (the transport mesh) for a homogeneous material
    ``sigma_s_prime, sigma_a (3,)`` mm^-1 of relative index ``eta``. A pure function of its inputs: the
    last results (up to :data:`CACHE_BYTES`) are kept, so that processing one scan again with other
    options (a sweep, an ablation, a resumed bundle) solves once; their ``kappa`` is read-only and their
    ``stats["cached"]`` is True."""
    ss, sa = np.asarray(sigma_s_prime, float), np.asarray(sigma_a, float)
    key = _cache_key(mesh, ss, sa, float(eta), int(max_voxels))
    if key in _CACHE:
        _CACHE.move_to_end(key)
        hit = _CACHE[key]
        return ShapeFactor(hit.kappa, {**hit.stats, "cached": True})
    sf = _shape_factor(mesh, ss, sa, float(eta), int(max_voxels))
    sf.kappa.flags.writeable = False
    if sf.kappa.nbytes <= CACHE_BYTES:
        _CACHE[key] = sf
        while sum(v.kappa.nbytes for v in _CACHE.values()) > CACHE_BYTES:
            _CACHE.popitem(last=False)
    return sf


def _shape_factor(mesh: Mesh, ss: np.ndarray, sa: np.ndarray, eta: float, max_voxels: int) -> ShapeFactor:
    """:func:`shape_factor` without the cache."""
    t0 = time.perf_counter()
    K = mesh.n_vertices
    st = ss + sa
    D = 1.0 / (3.0 * st)
    s_tr = np.sqrt(3.0 * sa * st)
    z_b = 2.0 * boundary_a(eta) * D
    z_r = 1.0 / st
    volume = float(abs(mesh.trimesh.volume))
    n_vox = max(MIN_VOXELS, min(int(max_voxels), int(VOXEL_SOURCE_BUDGET / max(K, 1))))
    h_grid = float(np.round((max(volume, 1e-9) / n_vox) ** (1.0 / 3.0), 4))
    diff = mesh.vertices[:, None, :] - mesh.vertices[None, :, :]
    dist = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
    del diff
    kappa = np.ones((K, K, 3), np.float32)
    stats = {"voxels": [], "h_mm": [], "far_light_gain_median": [], "far_light_gain_p05_p95": [], "clipped_fraction": [],
             "unresolved_fraction": [], "skipped": [], "seconds": 0.0, "cached": False}
    vol = None
    for c in range(3):
        L = 1.0 / max(s_tr[c], 1e-9)
        h = h_grid
        stats["h_mm"].append(h)
        if h > L / MIN_VOXELS_PER_DIFFUSION_LENGTH:  # the grid cannot resolve this colour's diffusion: 1
            for key in ("voxels", "far_light_gain_median", "far_light_gain_p05_p95", "clipped_fraction",
                        "unresolved_fraction"):
                stats[key].append(None)
            stats["skipped"].append(f"diffusion length {L:.2f} mm under {MIN_VOXELS_PER_DIFFUSION_LENGTH:g} "
                                    f"voxels of {h:.2f} mm")
            continue
        stats["skipped"].append(None)
        vol = vol if vol is not None else voxelize(mesh, h)
        A = operator(vol, D[c], sa[c], z_b[c])
        pts, thick = _depth_points(mesh, z_r[c])
        S, inside = stencil(vol, pts)
        # parts thinner than the grid resolves (an ear under two voxels thick): no shape factor there
        unresolved = (inside < 0.5) | (thick < 2.0 * h)
        G = green(A, S) * (D[c] / (z_r[c] + z_b[c]))
        G = 0.5 * (G + G.T)
        near = KAPPA_NEAR_H * h
        reach = min(FLAT_REACH_LENGTHS * L + 2.0 * near, float(dist.max()))
        fd, fg = flat_reference(h, D[c], sa[c], z_b[c], z_r[c], max(reach, 2.0 * near + h))
        ref = np.interp(np.minimum(dist, fd[-1]), fd, fg)
        beyond = dist > fd[-1]  # beyond the reference's reach: the decay of the half-space, e^(-s_tr d) / d^2
        ref[beyond] *= np.exp(-s_tr[c] * (dist[beyond] - fd[-1])) * (fd[-1] / dist[beyond]) ** 2
        k = G / np.maximum(ref, 1e-300)
        clip = (k > KAPPA_MAX) | (k < KAPPA_MIN)
        k = np.clip(k, KAPPA_MIN, KAPPA_MAX)
        k[unresolved, :] = 1.0
        k[:, unresolved] = 1.0
        w = np.clip((dist - near) / near, 0.0, 1.0)
        w = w * w * (3.0 - 2.0 * w)
        # pairs the volume does not connect (across an air gap narrower than the near zone) keep their factor
        w[k < KAPPA_DISCONNECTED] = 1.0
        kappa[:, :, c] = np.exp(w * np.log(k))
        far = dist > 2.0 * near
        # what it does to the light: each column's transport beyond the near zone, dipole-weighted
        P = dipole_rd(np.maximum(dist, near), ss[c], sa[c], eta) * far * mesh.vertex_areas[:, None]
        gain = (P * kappa[:, :, c]).sum(axis=0) / np.maximum(P.sum(axis=0), 1e-300)
        stats["voxels"].append(vol.n)
        stats["unresolved_fraction"].append(float(unresolved.mean()))
        stats["far_light_gain_median"].append(float(np.median(gain)))
        stats["far_light_gain_p05_p95"].append([float(x) for x in np.percentile(gain, [5, 95])])
        stats["clipped_fraction"].append(float(clip[far].mean()) if far.any() else 0.0)
    stats["seconds"] = time.perf_counter() - t0
    return ShapeFactor(kappa, stats)


__all__ = ["ShapeFactor", "shape_factor", "at_spots", "green", "pcg", "voxelize", "operator", "stencil", "flat_reference", "VoxelVolume"]
