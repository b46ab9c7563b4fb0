"""The compiled walk: the same transport as :mod:`.walk` and :mod:`.connect`, one photon at a time in numba
(``[montecarlo] kernel = "numba"``, the default; the numpy path stays the reference, ``kernel = "numpy"``).

Why: the numpy walk spends its time on per-batch overhead of ever smaller arrays (a connection is a dozen
numpy calls on a few hundred rows, ~30 µs each). Here a photon's whole life — delta tracking, the
boundary (:mod:`.bvh` ray casts, Fresnel, Snell), survival biasing, roulette, and at every real collision
the camera or light connections through the refractive boundary (the fixed-point facet search and the
one-ring test of :func:`~.connect.find_exits`, the planar refraction solve, the generalised geometry term,
visibility) — runs in compiled code, photons in parallel over the cores (chunks of photons on threads, each call
releasing the GIL; numba's ``prange`` cannot pass the named tuples of arrays into a parallel loop body).

The walk and its hooks are here; the boundary and medium primitives (casts, facets, transmittance) are
:mod:`.kernel_boundary`, the connections through the boundary :mod:`.kernel_connect`.

The estimators are the numpy path's, term for term (docs/montecarlo.md, "Method"); only the random
numbers differ. Per-photon random streams (:mod:`.kernel_scalar`, with the scalar optics; SplitMix64, Steele, Lea, Flood 2014, seeded by a hash of the
walk's seed and the photon's index) make a run independent of the thread count and deterministic per
seed; photons are grouped into chunks that own whole sources (``src``), so every tally a chunk writes
(``images[src]``, ``escaped[src]``, ...) is its own: no races, no atomics, a fixed summation order.

Geometry, medium and tallies arrive as a few packed arrays built by :mod:`.fast` (the only caller): numba
passes a named tuple of ~30 arrays to a non-inlined function at ~250 ns a call (reference counts of every
member), a plain array at ~1 ns, so the hot functions take only the arrays they read:

- ``gp`` (float64): boundary type (0 mesh, 1 slab), slab bottom, mesh centre (3), scale, safe-grid origin
  (3), cell, shape (3), the ball search's radius: factor, least and most (constants ``CONNECT_BALL_*``);
  ``sdf`` the grid's lower bounds (float32, C order);
- ``fac (nf, 32)``: facet point a (3), normal (3), edges e1, e2 (6), d00, d01, d11, 1/den (barycentrics),
  heights over the three edges (3), largest normal angle to the one-ring, unused (4), then one 64-byte
  line for the search's cull: normal (3), its offset n.a, centroid (3), bounding radius about it;
  ``nbp, nbi`` the one-rings (CSR);
- the BVH ``nodes, info, tris, prim`` (:mod:`.bvh`) and ``stk``, its traversal stack;
- ``mp`` (float64): sigma_s, sigma_a, g, eta, majorant, sigma_t,min, homogeneous; ``veins, patches, cracks``;
- ``hp`` (float64): scatter mode, connection probability, depth (mfp), neighbours, pixels per image; the
  cameras, lights and their tallies (:class:`~.fast.KHooks`).
"""
from __future__ import annotations

import math

import numpy as np

from .bvh import STACK
from .constants import MAX_STEPS, RR_WEIGHT_MIN, RR_WEIGHT_SURVIVE, SURFACE_EPS_MM
from .kernel_boundary import boundary_tau, cast, coefficients, crack_factor, safe_distance
from .kernel_connect import BALL_FACETS, MAXSOL, connect_directional, connect_point, find_exits, plane_refraction
from .kernel_scalar import fresnel, hg_phase, hg_sample, rand, rand_exp, refract, seed_stream
from ...constants import EPS_LENGTH_MM
from ...numba_support import njit


# counters of a chunk (kernel -> WalkStats / hooks)
C_STEPS, C_COLL, C_REAL, C_BHIT, C_CASTS, C_LEAK, C_TRUNC, C_RR, C_CONN, C_SOL = range(10)
N_COUNTERS = 10

# scatter modes
MODE_NONE, MODE_CAMERAS, MODE_LIGHTS = 0, 1, 2
# light kinds of MODE_LIGHTS
L_POINT, L_SPOT, L_DIRECTIONAL, L_PROJECTOR = 0, 1, 2, 3


# ---------------------------------------------------------------------------------------------- hooks
@njit(cache=True)
def _spot_falloff(L, dx, dy, dz):
    c = dx * L[4] + dy * L[5] + dz * L[6]
    c0, width = L[7], L[8]
    if width <= 0.0:
        return 1.0 if c >= c0 else 0.0
    t = min(max((c - c0) / width, 0.0), 1.0)
    return t * t * (3.0 - 2.0 * t)


@njit(cache=True)
def _slide_edge(L, dx, dy, dz):
    """A projector's ``edge`` slide (disco_core.specs.projector) along unit ``d`` from it: 1 on the lit side of
    the edge inside the frustum, else 0."""
    z = dx * L[4] + dy * L[5] + dz * L[6]
    if not z > EPS_LENGTH_MM:
        return 0.0
    s = 1.0 / (z * L[20])
    u = (dx * L[14] + dy * L[15] + dz * L[16]) * s
    v = (dx * L[17] + dy * L[18] + dz * L[19]) * s
    if abs(u) > 1.0 or abs(v) > L[21]:
        return 0.0
    return 1.0 if u * L[22] + v * L[23] > L[24] else 0.0


@njit(cache=True)
def scatter(gp, nodes, info, tris, prim, stk, fac, nbp, nbi, mp, veins, patches, cracks, hp, cams, images, lights,
            light_img, src, xx, xy, xz, ix, iy, iz, ww, st, sol_f, sol_y, sol_v, cnt):
    """The hooks at a real collision kept by the connection roulette (``ww``: the weight after the albedo,
    over the roulette's probability): connections to the cameras (``MODE_CAMERAS``,
    :class:`~.camera.CameraHooks`) or the lights (``MODE_LIGHTS``, the backward gather)."""
    nb = int(hp[3])  # the search level (connect.connect's neighbours)
    if hp[0] == MODE_CAMERAS:
        ncam = cams.shape[0]
        npix = int(hp[4])
        for ci in range(ncam):
            C = cams[ci]
            cnt[C_CONN] += 1
            nv = connect_point(gp, nodes, info, tris, prim, stk, fac, nbp, nbi, mp, veins, patches, cracks, xx, xy, xz,
                               ix, iy, iz, C[21], C[22], C[23], nb, st, sol_f, sol_y, sol_v)
            cnt[C_SOL] += nv
            for s in range(nv):
                yx, yy, yz = sol_y[s, 0], sol_y[s, 1], sol_y[s, 2]
                px = C[9] * yx + C[10] * yy + C[11] * yz + C[18]
                py = C[12] * yx + C[13] * yy + C[14] * yz + C[19]
                pz = C[15] * yx + C[16] * yy + C[17] * yz + C[20]
                zz = pz if abs(pz) >= 1e-12 else 1e-12
                u = np.rint((C[0] * px + C[1] * py + C[2] * pz) / zz)
                v = np.rint((C[3] * px + C[4] * py + C[5] * pz) / zz)
                if not (pz > 0.0 and u >= 0.0 and u < C[24] and v >= 0.0 and v < C[25]):
                    continue
                ddx, ddy, ddz = yx - C[21], yy - C[22], yz - C[23]
                cos = min(max(pz / max(math.sqrt(ddx * ddx + ddy * ddy + ddz * ddz), 1e-300), 1e-6), 1.0)
                omega = cos * cos * cos / (C[0] * C[4])
                pix = int(v) * int(C[24]) + int(u)
                images[(src * ncam + ci) * npix + pix] += ww * sol_v[s] / omega
    elif hp[0] == MODE_LIGHTS:
        for li in range(lights.shape[0]):
            L = lights[li]
            kind = int(L[0])
            if kind == L_DIRECTIONAL:
                nv = connect_directional(gp, nodes, info, tris, prim, stk, fac, nbp, nbi, mp, veins, patches, cracks,
                                         xx, xy, xz, ix, iy, iz, L[9], L[10], L[11], nb, st, sol_f, sol_y, sol_v)
            else:
                nv = connect_point(gp, nodes, info, tris, prim, stk, fac, nbp, nbi, mp, veins, patches, cracks, xx, xy,
                                   xz, ix, iy, iz, L[1], L[2], L[3], nb, st, sol_f, sol_y, sol_v)
            cnt[C_CONN] += 1
            cnt[C_SOL] += nv
            acc = 0.0
            for s in range(nv):
                le = L[12]
                if kind == L_SPOT or kind == L_PROJECTOR:
                    dx, dy, dz = sol_y[s, 0] - L[1], sol_y[s, 1] - L[2], sol_y[s, 2] - L[3]
                    dn = math.sqrt(dx * dx + dy * dy + dz * dz)
                    if kind == L_SPOT:
                        le *= _spot_falloff(L, dx / dn, dy / dn, dz / dn)
                    else:
                        le *= _slide_edge(L, dx / dn, dy / dn, dz / dn)
                acc += sol_v[s] * le
            light_img[int(L[13]), src] += ww * acc


@njit(cache=True)
def escape(gp, nodes, info, tris, prim, stk, envs, light_img, face_tally, src, yx, yy, yz, nx, ny, nz, dx, dy, dz, w,
           face):
    """The hooks where a photon leaves: the per-face tally (slab validation) and environment lights."""
    if face_tally.shape[0]:
        face_tally[face, src] += w
    E = envs
    if E.shape[0]:
        e = SURFACE_EPS_MM
        tv, _ = cast(gp, nodes, info, tris, prim, stk, yx + nx * e, yy + ny * e, yz + nz * e, dx, dy, dz, np.inf, True)
        if tv < np.inf:
            return
        for i in range(E.shape[0]):
            rad = E[i, 0]
            if E[i, 1] > 0.0:
                c = min(max(dx * E[i, 2] + dy * E[i, 3] + dz * E[i, 4], -1.0), 1.0)
                rad *= math.exp(E[i, 1] * (c - 1.0))
            light_img[int(E[i, 5]), src] += w * rad


# ---------------------------------------------------------------------------------------------- the walk
@njit(cache=True)
def walk_photon(gp, sdf, nodes, info, tris, prim, stk, fac, nbp, nbi, mp, veins, patches, cracks, hp, cams, images,
                lights, envs, light_img, face_tally, k, pos, dirs, wts, w0s, src, use_safe, st, sol_f, sol_y, sol_v,
                cnt, escaped, absorbed, rec):
    """Walk photon ``k`` of the batch until it is absorbed (roulette) or leaves (:func:`~.walk.walk`)."""
    px, py, pz = pos[k, 0], pos[k, 1], pos[k, 2]
    dx, dy, dz = dirs[k, 0], dirs[k, 1], dirs[k, 2]
    w, w0, s_ = wts[k], w0s[k], src[k]
    sigma_s, sigma_a, g, eta, mu, st_min = mp[0], mp[1], mp[2], mp[3], mp[4], mp[5]
    homogeneous = mp[6] != 0.0
    mode = hp[0]
    q0, depth_mfp = hp[1], hp[2]
    mean = 1.0 / mu
    has_cracks = cracks.shape[0] > 0
    has_patches = patches.shape[0] > 0
    rec_on = rec.shape[0] > 0
    e = SURFACE_EPS_MM
    steps = 0
    n_coll = n_real = n_bhit = n_cast = 0
    while w > 0.0:
        steps += 1
        n_coll += 1
        s = rand_exp(st, mean)
        tb, face = np.inf, -1
        if (not use_safe) or s >= safe_distance(gp, sdf, px, py, pz):
            n_cast += 1
            tb, face = cast(gp, nodes, info, tris, prim, stk, px, py, pz, dx, dy, dz, s, False)
        hit = face >= 0
        step = tb if hit else s
        nx_, ny_, nz_ = px + step * dx, py + step * dy, pz + step * dz
        if has_cracks:
            w *= crack_factor(cracks, px, py, pz, nx_, ny_, nz_)
        px, py, pz = nx_, ny_, nz_
        if w > 0.0 and not hit:
            real = True
            if homogeneous:
                alb = sigma_s / (sigma_s + sigma_a)
            else:
                ss, sa = coefficients(mp, veins, px, py, pz)
                stt = ss + sa
                real = rand(st) * mu < stt
                alb = ss / stt
            if real:
                n_real += 1
                absorbed[s_] += w * (1.0 - alb)
                w *= alb
                if mode != MODE_NONE:
                    # connection roulette by depth (connect.roulette): the safe distance of the new vertex
                    zc = safe_distance(gp, sdf, px, py, pz)
                    q = q0 * min(1.0, math.exp(-(st_min * zc - depth_mfp)))
                    if rand(st) < q:
                        scatter(gp, nodes, info, tris, prim, stk, fac, nbp, nbi, mp, veins, patches, cracks, hp, cams,
                                images, lights, light_img, s_, px, py, pz, dx, dy, dz, w / q, st, sol_f, sol_y, sol_v,
                                cnt)
                dx, dy, dz = hg_sample(dx, dy, dz, g, st)
        elif w > 0.0:
            n_bhit += 1
            nx, ny, nz = fac[face, 3], fac[face, 4], fac[face, 5]
            cos = dx * nx + dy * ny + dz * nz
            if cos <= 0.0:
                cnt[C_LEAK] += 1
                w = 0.0
            else:
                refl = False
                if eta != 1.0:
                    refl = rand(st) < fresnel(cos, 1.0 / eta)
                if refl:
                    dx, dy, dz = dx - 2.0 * cos * nx, dy - 2.0 * cos * ny, dz - 2.0 * cos * nz
                    px, py, pz = px - nx * e, py - ny * e, pz - nz * e
                else:
                    if eta != 1.0:
                        tx, ty, tz, _ = refract(dx, dy, dz, nx, ny, nz, 1.0 / eta)
                    else:
                        tx, ty, tz = dx, dy, dz
                    wt = w
                    if has_patches:
                        wt *= boundary_tau(patches, px, py, pz)
                    escaped[s_] += wt
                    if face_tally.shape[0] or envs.shape[0]:
                        escape(gp, nodes, info, tris, prim, stk, envs, light_img, face_tally, s_, px, py, pz, nx, ny,
                               nz, tx, ty, tz, wt, face)
                    if rec_on:
                        rec[k, 0], rec[k, 1], rec[k, 2] = px, py, pz
                        rec[k, 3], rec[k, 4], rec[k, 5] = tx, ty, tz
                        rec[k, 6], rec[k, 7] = wt, face
                    w = 0.0
        if w > 0.0 and w < RR_WEIGHT_MIN * w0:
            ws = RR_WEIGHT_SURVIVE * w0
            if rand(st) * ws < w:
                w = ws
            else:
                cnt[C_RR] += 1
                w = 0.0
        if steps >= MAX_STEPS and w > 0.0:
            cnt[C_TRUNC] += 1
            w = 0.0
    cnt[C_COLL] += n_coll
    cnt[C_REAL] += n_real
    cnt[C_BHIT] += n_bhit
    cnt[C_CASTS] += n_cast
    if steps > cnt[C_STEPS]:
        cnt[C_STEPS] = steps


@njit(cache=True, nogil=True)
def walk_chunk(gp, sdf, nodes, info, tris, prim, fac, nbp, nbi, mp, veins, patches, cracks, hp, cams, images, lights,
               envs, light_img, face_tally, pos, dirs, wts, w0s, src, order, chunk_ptr, c, seed, use_safe, escaped,
               absorbed, counters, rec):  # pragma: no cover - compiled
    """Walk the photons ``order[chunk_ptr[c]:chunk_ptr[c + 1]]`` of chunk ``c`` (a chunk owns its photons'
    sources; chunks run on threads in parallel, the GIL released). ``seed`` (uint64) and the photon's
    batch index seed its stream. ``counters (n_chunks, N_COUNTERS)``; ``rec (n, 8)`` (or ``(0, 8)``):
    escape records ``(y, d_out, w, face)`` for interreflection (``w = 0``: none)."""
    st = np.empty(1, np.uint64)
    stk = np.empty(2 * STACK + BALL_FACETS, np.int64)  # cast stack, ball stack, ball candidates
    sol_f = np.empty(MAXSOL, np.int64)
    sol_y = np.empty((MAXSOL, 3))
    sol_v = np.empty(MAXSOL)
    cnt = np.zeros(N_COUNTERS, np.int64)
    for j in range(chunk_ptr[c], chunk_ptr[c + 1]):
        k = order[j]
        st[0] = seed_stream(seed, np.uint64(k))
        walk_photon(gp, sdf, nodes, info, tris, prim, stk, fac, nbp, nbi, mp, veins, patches, cracks, hp, cams, images,
                    lights, envs, light_img, face_tally, k, pos, dirs, wts, w0s, src, use_safe, st, sol_f, sol_y, sol_v,
                    cnt, escaped, absorbed, rec)
    for i in range(N_COUNTERS):
        counters[c, i] = cnt[i]


__all__ = ["walk_chunk", "connect_point", "connect_directional", "find_exits", "plane_refraction", "fresnel",
           "refract", "hg_sample", "hg_phase", "seed_stream", "rand", "cast", "safe_distance", "MAXSOL", "N_COUNTERS"]
