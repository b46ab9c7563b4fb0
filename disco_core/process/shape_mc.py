"""The prior in the object's own shape by photon transport instead of diffusion (paper §6.2, beyond it).

:mod:`.shape_prior` solves the diffusion equation in the scanned volume; its shape factor carries what a
body's thin parts do to the light — up to the diffusion approximation's own error, which is largest
where a limb is a few transport mean free paths across. Against pencil beams of the Monte Carlo truth on
the tuning figure (its skin alone), the diffusion factor carried 0.90–0.92 of the column totals the
truth has, and a model built on it was 13–17 % too dark under uniform light and 30–40 % under a back
light, all the light lost in the entries no camera measured (through a leg, round a flank).

This module computes the same factor by tracing photons through the transport mesh's volume filled with
the fitted homogeneous material — no diffusion anywhere:

- a pencil beam enters at each transport vertex along its inward normal (after the boundary: weight 1);
- free paths are exponential in ``sigma_t' = sigma_s' + sigma_a``, scattering is isotropic (the
  similarity relation: the fitted ``sigma_s'`` is already reduced), each event keeps ``sigma_s' / sigma_t'``
  of the weight, Russian roulette below :data:`ROULETTE_WEIGHT`;
- at the boundary (one ray cast per step against the mesh, Embree) the smooth dielectric of relative
  index ``eta`` reflects the photon specularly with its unpolarised Fresnel reflectance from inside
  (:func:`disco_core.optics.fresnel.fresnel_reflectance` at ``1 / eta``: total internal reflection beyond
  the critical angle), otherwise it leaves, and its weight is scored to the hit face's three vertices by
  the barycentric weights — light out through each vertex's hat;
- ``G[r, k]`` = light out through hat r per photon entering at k, per mm² (the mean of ``G`` and ``G^T``:
  light transport is reciprocal, and the two are independent estimates).

The same walker in a flat half-space (one source, :data:`FLAT_PHOTONS` photons, exits in annuli) gives the
flat profile ``g(d)``; averaged over vertex r's hat from a point at vertex k (:func:`flat_in_hats`, the
walk's own geometry) it is ``G_flat[r, k]``, and the factor is the walk in the shape over the walk in a
half-space, in the same hats:

    kappa = S G S^T / S G_flat S^T        (S: the one-ring mean, :func:`one_ring_mean`)

— so the walker's own departure from the dipole in a flat half-space (the near field, single scattering)
cancels and kappa is the shape's effect alone, like the diffusion solve's, with no blend near the diagonal
(the two walks meet the same hats there). Summing both sides over the one-rings of both ends before the
ratio is taken is the noise's remedy: a pair's estimate rests on the photons of about seven columns into
seven hats, and one no photon reached takes its neighbours'. Far pairs (beyond :data:`NEAR_EDGES` median
edges) whose whole neighbourhood no photon connected keep :data:`~.shape_prior.KAPPA_MIN`; the factor is
clipped to ``[KAPPA_MIN, KAPPA_MAX]`` like the solve's. The statistics report the far light's gain per
column (median, 5th and 95th percentiles), the unconnected pairs, the weight lost through holes of the mesh
(0 on a closed scan), the photons and the time.

The walker shares no code with the truth engine of :mod:`disco_core.simulate` (its own loop, the model's
Fresnel and ray casting), so validating against that engine stays a test of the method, not of shared
code. Cost: about ``photons x steps`` ray casts per colour. On the Monte Carlo tuning figure it was not
better relit than the diffusion solve (docs/tuning.md), so it is an option (``--shape-prior montecarlo``).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..geometry.mesh import Mesh
from ..geometry.raycast import first_hits
from ..optics.dipole import dipole_rd
from ..optics.fresnel import fresnel_reflectance
from .prior import Prior
from .shape_prior import KAPPA_MAX, KAPPA_MIN, ShapeFactor

#: photons per transport vertex and colour (default)
PHOTONS_PER_VERTEX = 1000
#: photons of the flat half-space's profile, per colour
FLAT_PHOTONS = 200_000
#: Russian roulette below this weight (survivors x 1 / ROULETTE_SURVIVAL)
ROULETTE_WEIGHT, ROULETTE_SURVIVAL = 0.05, 0.5
#: a photon is dropped after this many steps (its weight is ~0 by then)
MAX_STEPS = 5000
#: pairs beyond this many median edges are "far": the statistics' far light, and the pairs that count as
#: unconnected when no photon reached their neighbourhood
NEAR_EDGES = 1.0
#: photons traced at once (memory: ~200 bytes each)
BATCH = 400_000
#: a ray starts this far (mm) off the surface it left
_EPS = 1e-4


@dataclass
class _Photons:
    pos: np.ndarray
    dir: np.ndarray
    w: np.ndarray
    src: np.ndarray


def _isotropic(n: int, rng) -> np.ndarray:
    z = rng.uniform(-1.0, 1.0, n)
    phi = rng.uniform(0.0, 2.0 * np.pi, n)
    s = np.sqrt(np.maximum(1.0 - z * z, 0.0))
    return np.stack([s * np.cos(phi), s * np.sin(phi), z], axis=1)


def _step(p: _Photons, t_hit: np.ndarray, normal: np.ndarray, sigma_t: float, albedo: float, eta: float, rng):
    """One event for every photon: ``(leaves (n,) bool, lost weight)``, ``p`` updated in place (a leaving
    photon stands at its exit point). ``t_hit`` the distance to the boundary along ``p.dir`` (inf: none),
    ``normal`` the outward normal there."""
    n = len(p.w)
    s = rng.exponential(1.0 / sigma_t, n)
    scatter = s < t_hit
    i = np.flatnonzero(scatter)
    p.pos[i] += s[i, None] * p.dir[i]
    p.dir[i] = _isotropic(i.size, rng)
    p.w[i] *= albedo
    j = np.flatnonzero(~scatter & np.isfinite(t_hit))
    hit = p.pos[j] + t_hit[j, None] * p.dir[j]
    nj = normal[j]
    cos = np.abs(np.einsum("ij,ij->i", p.dir[j], nj))
    reflect = rng.random(j.size) < fresnel_reflectance(cos, 1.0 / eta)
    leaves = np.zeros(n, bool)
    leaves[j[~reflect]] = True
    r = j[reflect]
    d = p.dir[r] - 2.0 * np.einsum("ij,ij->i", p.dir[r], nj[reflect])[:, None] * nj[reflect]
    p.dir[r] = d
    p.pos[r] = hit[reflect] - _EPS * nj[reflect]
    p.pos[j[~reflect]] = hit[~reflect]
    lost = ~scatter & ~np.isfinite(t_hit)  # no boundary ahead: outside the volume (a leak of the mesh)
    lost_weight = float(p.w[lost].sum())
    p.w[lost] = 0.0
    small = p.w < ROULETTE_WEIGHT
    survive = rng.random(n) < ROULETTE_SURVIVAL
    p.w[small & ~survive & ~leaves] = 0.0
    p.w[small & survive & ~leaves] /= ROULETTE_SURVIVAL
    return leaves, lost_weight


def flat_profile(sigma_s_prime: float, sigma_a: float, eta: float, photons: int = FLAT_PHOTONS, seed: int = 0,
                 edges: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """``(d (b,), g (b,), total)``: the walker's light out per photon and mm² in annuli around a pencil beam
    entering a flat half-space along its normal (annulus centres ``d`` mm, log-spaced), and the total diffuse
    reflectance (the fraction of the weight that leaves)."""
    rng = np.random.default_rng(seed)
    st = sigma_s_prime + sigma_a
    if edges is None:
        edges = np.r_[0.0, np.geomspace(0.02 / st, 60.0 / np.sqrt(3.0 * sigma_a * st), 120)]
    acc = np.zeros(len(edges) - 1)
    total = 0.0
    up = np.array([0.0, 0.0, 1.0])
    p = _Photons(np.zeros((photons, 3)), np.tile(-up, (photons, 1)), np.ones(photons), np.zeros(photons, np.int64))
    p.pos[:, 2] = -_EPS
    for _ in range(MAX_STEPS):
        if not len(p.w):
            break
        dz = p.dir[:, 2]
        t = np.where(dz > 0, -p.pos[:, 2] / np.maximum(dz, 1e-300), np.inf)
        leaves, _ = _step(p, t, np.broadcast_to(up, p.pos.shape), st, sigma_s_prime / st, eta, rng)
        rho = np.hypot(p.pos[leaves, 0], p.pos[leaves, 1])
        b = np.searchsorted(edges, rho, side="right") - 1
        ok = (b >= 0) & (b < len(acc))
        acc += np.bincount(b[ok], p.w[leaves][ok], minlength=len(acc))
        total += float(p.w[leaves].sum())
        keep = ~leaves & (p.w > 0)
        p = _Photons(p.pos[keep], p.dir[keep], p.w[keep], p.src[keep])
    area = np.pi * (edges[1:] ** 2 - edges[:-1] ** 2)
    return 0.5 * (edges[1:] + edges[:-1]), acc / (area * photons), total / photons


def walk_mesh(mesh: Mesh, sigma_s_prime: float, sigma_a: float, eta: float, photons_per_vertex: int,
              seed: int = 0) -> tuple[np.ndarray, float]:
    """``(G (K, K) float64, leaked)``: light out through each vertex's hat (rows) per photon entering along
    the inward normal at each vertex (columns), per mm² of the hat (module docstring), before symmetrising;
    and the fraction of the photons' weight lost through holes of the mesh (a ray that met no boundary)."""
    K = mesh.n_vertices
    rng = np.random.default_rng(seed)
    st = sigma_s_prime + sigma_a
    albedo = sigma_s_prime / st
    nrm = mesh.vertex_normals
    G = np.zeros(K * K)
    leaked = 0.0
    src_all = np.repeat(np.arange(K), photons_per_vertex)
    fn = mesh.face_normals
    for b0 in range(0, len(src_all), BATCH):
        src = src_all[b0:b0 + BATCH]
        p = _Photons(mesh.vertices[src] - _EPS * nrm[src], -nrm[src].copy(), np.ones(len(src)), src)
        for _ in range(MAX_STEPS):
            if not len(p.w):
                break
            hit, face, point, bary = first_hits(mesh, p.pos, p.dir)
            t = np.where(hit, np.linalg.norm(point - p.pos, axis=1), np.inf)
            normal = fn[np.maximum(face, 0)]
            leaves, lost = _step(p, t, normal, st, albedo, eta, rng)
            leaked += lost
            if leaves.any():
                f = mesh.faces[face[leaves]]
                wv = bary[leaves] * p.w[leaves, None]
                np.add.at(G, (f * K + p.src[leaves, None]).ravel(), wv.ravel())
            keep = ~leaves & (p.w > 0)
            p = _Photons(p.pos[keep], p.dir[keep], p.w[keep], p.src[keep])
    areas = np.maximum(mesh.vertex_areas, 1e-12)  # (a vertex of no area receives nothing: 0, not inf)
    return G.reshape(K, K) / (areas[:, None] * photons_per_vertex), leaked / max(len(src_all), 1)


def _point_pairs(mesh: Mesh):
    """Every pair (point at vertex k, hat of vertex r), ``[r, k]`` row-major: ``(points, rows, faces, bary)``
    for :func:`~disco_core.geometry.fan_quadrature.hat_average`."""
    K = mesh.n_vertices
    f = mesh.faces
    face_of = np.zeros(K, np.int64)
    face_of[f.ravel()] = np.repeat(np.arange(len(f)), 3)  # one face of each vertex ...
    bary = (f[face_of] == np.arange(K)[:, None]).astype(np.float64)  # ... and the vertex's corner of it
    k = np.tile(np.arange(K), K)
    r = np.repeat(np.arange(K), K)
    return mesh.vertices[k], r, face_of[k], bary[k]


def flat_in_hats(mesh: Mesh, profiles: list) -> np.ndarray:
    """``(K, K, 3)``: the flat half-space's walk (``profiles``: ``(d, g)`` per colour from :func:`flat_profile`)
    from a point at vertex k, averaged over vertex r's hat — the geometry of the walk in the shape. Beyond
    the last annulus with light ``g`` follows the dipole's decay."""
    from ..geometry.fan_quadrature import hat_average

    tabs = []
    for d, g, (ss, sa, eta) in profiles:
        good = g > 0
        lg = np.convolve(np.pad(np.log(g[good]), 2, mode="edge"), np.full(5, 0.2), mode="valid")  # annuli's noise
        tabs.append((d[good], lg, ss, sa, eta))

    def f(x):
        out = np.empty((len(x), 3))
        for c, (d, lg, ss, sa, eta) in enumerate(tabs):
            v = np.exp(np.interp(x, d, lg))
            beyond = x > d[-1]
            if beyond.any():
                v[beyond] *= dipole_rd(x[beyond], ss, sa, eta) / dipole_rd(d[-1], ss, sa, eta)
            out[:, c] = v
        return out

    K = mesh.n_vertices
    pts, rows, faces, bary = _point_pairs(mesh)
    return hat_average(mesh, f, pts, rows, faces, bary, channels=3, far_factor=np.inf).reshape(K, K, 3)


def one_ring_mean(mesh: Mesh):
    """``(K, K)`` sparse: each vertex's mean over itself and its one-ring."""
    import scipy.sparse as sp

    K = mesh.n_vertices
    f = mesh.faces
    i = np.concatenate([f[:, 0], f[:, 1], f[:, 2], np.arange(K)])
    j = np.concatenate([f[:, 1], f[:, 2], f[:, 0], np.arange(K)])
    A = sp.coo_matrix((np.ones(len(i)), (i, j)), shape=(K, K)).tocsr()
    A = ((A + A.T) > 0).astype(np.float64)
    return sp.diags(1.0 / np.asarray(A.sum(axis=1)).ravel()) @ A


def mc_shape_factor(mesh: Mesh, prior: Prior, photons_per_vertex: int = PHOTONS_PER_VERTEX,
                    seed: int = 0) -> ShapeFactor:
    """The shape factor of ``mesh`` (the transport mesh) for the homogeneous ``prior`` by photon transport
    (module docstring): ``kappa (K, K, 3) float32``, symmetric, and statistics."""
    t0 = time.perf_counter()
    K = mesh.n_vertices
    X = mesh.vertices
    dist = np.linalg.norm(X[:, None, :] - X[None, :, :], axis=2)
    stats = {"method": "montecarlo", "photons_per_vertex": int(photons_per_vertex), "flat_photons": FLAT_PHOTONS,
             "flat_total_reflectance": [], "far_light_gain_median": [], "far_light_gain_p05_p95": [],
             "unconnected_fraction": [], "leaked_fraction": [], "seconds_flat": 0.0, "seconds_colour": []}
    profiles = []
    for c in range(3):
        ss, sa = float(prior.sigma_s_prime[c]), float(prior.sigma_a[c])
        fd, fg, tot = flat_profile(ss, sa, prior.eta, seed=seed + 17 * c)
        profiles.append((fd, fg, (ss, sa, prior.eta)))
        stats["flat_total_reflectance"].append(tot)
    flat = flat_in_hats(mesh, profiles)
    stats["seconds_flat"] = time.perf_counter() - t0
    S = one_ring_mean(mesh)
    near = NEAR_EDGES * float(np.median(mesh.edge_lengths))
    far = dist > near
    kappa = np.ones((K, K, 3), np.float32)
    for c in range(3):
        t1 = time.perf_counter()
        ss, sa = profiles[c][2][:2]
        G, leaked = walk_mesh(mesh, ss, sa, prior.eta, photons_per_vertex, seed=seed + 31 * c + 1)
        stats["leaked_fraction"].append(leaked)
        # a ratio of sums over both ends' one-rings, so that a pair no photon reached takes its neighbours'
        # (the factor varies over a limb's width, not from vertex to vertex)
        num = S @ (S @ (0.5 * (G + G.T))).T
        den = S @ (S @ flat[:, :, c]).T
        unconnected = (num <= 0) & far
        k = np.clip(num / np.maximum(den, 1e-300), KAPPA_MIN, KAPPA_MAX)
        k[unconnected] = KAPPA_MIN
        kappa[:, :, c] = 0.5 * (k + k.T)
        P = dipole_rd(np.maximum(dist, near), ss, sa, prior.eta) * far * mesh.vertex_areas[:, None]
        gain = (P * kappa[:, :, c]).sum(axis=0) / np.maximum(P.sum(axis=0), 1e-300)
        stats["far_light_gain_median"].append(float(np.median(gain)))
        stats["far_light_gain_p05_p95"].append([float(x) for x in np.percentile(gain, [5, 95])])
        stats["unconnected_fraction"].append(float(unconnected[far].mean()) if far.any() else 0.0)
        stats["seconds_colour"].append(time.perf_counter() - t1)
    stats["seconds"] = time.perf_counter() - t0
    return ShapeFactor(kappa, stats)


__all__ = ["mc_shape_factor", "walk_mesh", "flat_profile", "flat_in_hats", "one_ring_mean", "PHOTONS_PER_VERTEX", "FLAT_PHOTONS"]
