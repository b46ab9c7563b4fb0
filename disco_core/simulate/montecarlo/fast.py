"""Driving the compiled walk (:mod:`.kernel`) from :func:`~.walk.walk` (``kernel = "numba"``).

:func:`unsupported` says whether a walk can run compiled: the boundary (:class:`~.boundary.MeshBoundary`,
:class:`~.boundary.SlabBoundary`), the medium (veins, patches, cracks: all compiled) and the hooks
(:class:`~.walk.Hooks` itself, :class:`~.camera.CameraHooks`, the backward gather of point, spot,
projector (an ``edge`` slide), directional and environment lights without occluders, the slab tally of
:mod:`.validate`). Anything else — a hook class of a test or a caller, a projector with a texture or a
checker slide (read by :mod:`disco_core.specs`), occluders — runs on the numpy path, which is the
reference, and the walk's statistics say why (``WalkStats.kernel``, ``WalkStats.fallback``).

:func:`fast_walk` emits photons from the source in rounds (``FAST_ROUND_PHOTONS``), as the numpy walk does
(the entry, Fresnel and the coating stay :func:`~.walk.enter`'s), sorts each round by source, cuts it into
``FAST_CHUNKS`` chunks that own whole sources, and walks the chunks in parallel on a pool of threads (the
compiled chunk releases the GIL). With interreflection
the photons that left are re-entered by :func:`~.walk.reenter` between rounds and walked in the next one.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import numpy as np

from . import walk as _walk
from .boundary import MeshBoundary, SlabBoundary
from .bvh import BVH, build_bvh
from .constants import CONNECT_BALL_FACTOR, CONNECT_BALL_MAX_MM, CONNECT_BALL_MIN_MM, FAST_CHUNKS, FAST_ROUND_PHOTONS
from ...numba_support import available, threads


class KGeom(NamedTuple):
    """The boundary for the kernel, packed (the layouts are :mod:`.kernel`'s docstring's)."""

    gp: np.ndarray
    sdf: np.ndarray
    nodes: np.ndarray
    info: np.ndarray
    tris: np.ndarray
    prim: np.ndarray
    fac: np.ndarray
    nbp: np.ndarray
    nbi: np.ndarray
    normals: np.ndarray


class KMed(NamedTuple):
    """One channel's medium: ``mp`` (sigma_s, sigma_a, g, eta, majorant, sigma_t,min, homogeneous),
    ``veins (n, 13)`` (direction, period, width, warp, warp direction, warp period, strength, sigma_s,
    sigma_a), ``patches (n, 6)`` (centre, radius, edge, tau of the channel), ``cracks (n, 8)`` (point,
    normal, radius, transmission)."""

    mp: np.ndarray
    veins: np.ndarray
    patches: np.ndarray
    cracks: np.ndarray


class KHooks(NamedTuple):
    """What the kernel tallies: ``hp`` (mode kernel.MODE_*, connection probability, depth in mfp, neighbours,
    pixels per image); ``cams (n, 26)`` (K, R, t row-major, centre, width, height) and ``images`` (flat
    ``[src, cam, pixel]``); ``lights (n, 25)`` (kind, position, spot or projector axis, cos of the cone, blend
    width, direction, colour, row of ``light_img``; a projector's right and slide-up, tan(fov/2), 1/aspect, its
    edge's cos, sin and offset), ``envs (n, 6)`` (radiance, sharpness, lobe direction, row) and
    ``light_img (rows, n_src)``; ``face_tally (faces, n_src)`` (or empty)."""

    hp: np.ndarray
    cams: np.ndarray
    images: np.ndarray
    lights: np.ndarray
    envs: np.ndarray
    light_img: np.ndarray
    face_tally: np.ndarray


def _f2(n, m):
    return np.zeros((n, m))


def kgeom(boundary) -> KGeom:
    """The kernel's view of ``boundary`` (built once and kept on it)."""
    g = getattr(boundary, "_kgeom", None)
    if g is not None:
        return g
    gp = np.zeros(16)
    gp[13:16] = CONNECT_BALL_FACTOR, CONNECT_BALL_MIN_MM, CONNECT_BALL_MAX_MM
    if isinstance(boundary, MeshBoundary):
        b = boundary
        b.safe_distance(b.vertices[:1])  # builds the grid
        b.neighbours(np.zeros(1, np.int64))  # builds the one-rings
        b.near_edge(np.zeros(1, np.int64), b.vertices[:1], np.ones(1), np.ones(1))  # the dihedral bound
        sdf = b._sdf
        d00, d01, d11 = b._d
        gp[0], gp[1], gp[2:5], gp[5] = 0.0, -np.inf, b.center, b.scale_mm
        gp[6:9], gp[9], gp[10:13] = sdf.lo, sdf.cell, sdf.shape
        tri = b.vertices[b.faces]
        cen = tri.mean(axis=1)
        rad = np.linalg.norm(tri - cen[:, None], axis=2).max(axis=1)
        off = np.einsum("ij,ij->i", b.normals, b._a)
        fac = np.column_stack([b._a, b.normals, b._e1, b._e2, d00, d01, d11, b._inv_den, b._heights, b._dihedral,
                               np.zeros((len(off), 4)), b.normals, off, cen, rad])
        bvh = build_bvh(b.vertices, b.faces, b.center)
        g = KGeom(gp, np.ascontiguousarray(sdf.values, np.float32).ravel(), bvh.nodes, bvh.info, bvh.tris, bvh.prim,
                  np.ascontiguousarray(fac, np.float64), np.asarray(b._nbr.indptr, np.int64),
                  np.asarray(b._nbr.indices, np.int64), np.ascontiguousarray(b.normals, np.float64))
    elif isinstance(boundary, SlabBoundary):
        b = boundary
        gp[0], gp[1], gp[5], gp[9], gp[10:13] = 1.0, b.z_bottom, 1.0, 1.0, 1.0
        tri = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
        bvh = build_bvh(tri, np.array([[0, 1, 2]]), np.zeros(3))  # never cast (the slab is analytic)
        fac = np.zeros((2, 32))
        fac[:, 0:3], fac[:, 3:6] = b._p, b._n
        g = KGeom(gp, np.zeros(1, np.float32), bvh.nodes, bvh.info, bvh.tris, bvh.prim, fac, np.zeros(3, np.int64),
                  np.zeros(0, np.int64), np.ascontiguousarray(b._n, np.float64))
    else:
        raise TypeError(f"no compiled boundary for {type(boundary).__name__}")
    boundary._kgeom = g
    return g


def kmed(medium) -> KMed:
    c = int(medium.channel)
    mp = np.array([medium.sigma_s, medium.sigma_a, medium.g, medium.eta, medium.majorant, medium.sigma_t_min,
                   1.0 if medium.homogeneous else 0.0], float)
    veins = np.array([[*v.direction, v.period_mm, v.width_mm, v.warp_mm, *v.warp_direction, v.warp_period_mm,
                       v.strength, vs, va] for v, vs, va in medium.veins], float).reshape(-1, 13)
    patches = np.array([[*p.center, p.radius_mm, p.edge_mm, float(np.asarray(p.transmission).reshape(-1)[c])]
                        for p in medium.patches], float).reshape(-1, 6)
    cracks = np.array([[*k.point, *k.normal, k.radius_mm, k.transmission] for k in medium.cracks],
                      float).reshape(-1, 8)
    return KMed(mp, veins, patches, cracks)


def _cam_row(cam) -> np.ndarray:
    return np.concatenate([np.asarray(cam.K, float).ravel(), np.asarray(cam.R, float).ravel(),
                           np.asarray(cam.t, float).ravel(), np.asarray(cam.center, float).ravel(),
                           [float(cam.width), float(cam.height)]])


def _empty_hooks(mode=0, q0=1.0, depth_mfp=0.0, neighbours=2, npix=0, **kw) -> dict:
    d = dict(hp=np.array([mode, q0, depth_mfp, float(int(neighbours)), npix], float), cams=_f2(0, 26),
             images=np.zeros(0), lights=_f2(0, 25), envs=_f2(0, 6), light_img=_f2(0, 0), face_tally=_f2(0, 0))
    d.update(kw)
    return d


def hooks_spec(hooks, boundary) -> tuple[dict | None, str | None]:
    """``(KHooks fields, None)`` for hooks the kernel implements, else ``(None, why not)``."""
    from .backward import _Gather
    from .camera import CameraHooks
    from .kernel import L_DIRECTIONAL, L_POINT, L_PROJECTOR, L_SPOT, MODE_CAMERAS, MODE_LIGHTS
    from .validate import _FaceTally
    from .walk import Hooks

    cls = type(hooks)
    sc, es = cls.scatter, cls.escape
    if sc is Hooks.scatter and es is Hooks.escape:
        return _empty_hooks(), None
    if sc is CameraHooks.scatter and es is Hooks.escape:
        h = hooks
        return _empty_hooks(MODE_CAMERAS, q0=h.q0, depth_mfp=h.depth_mfp, neighbours=h.neighbours,
                            cams=np.ascontiguousarray([_cam_row(c) for c in h.cameras]), npix=h.H * h.W,
                            images=h.images.reshape(-1)), None
    if sc is Hooks.scatter and es is _FaceTally.escape:
        if hooks.acc.shape[0] != getattr(boundary, "n_faces", -1):
            return None, "face tally of another boundary"
        return _empty_hooks(face_tally=hooks.acc), None
    if sc is _Gather.scatter and es is _Gather.escape:
        h = hooks
        if any(len(o) for o in h.occ):
            return None, "occluders"
        lights, envs = [], []
        for i, l in enumerate(h.lights):
            col = float(np.asarray(l.color, float).reshape(-1)[h.c])
            row = np.zeros(25)
            row[12], row[13] = col, i
            if l.type == "point":
                row[0] = L_POINT
                row[1:4] = l.position
            elif l.type == "spot":
                row[0] = L_SPOT
                row[1:4] = l.position
                axis = np.asarray(l.target, float) - np.asarray(l.position, float)
                row[4:7] = axis / np.linalg.norm(axis)
                row[7] = np.cos(np.radians(l.cone_deg))
                row[8] = (1.0 - row[7]) * float(l.blend)
            elif l.type == "projector" and l.texture is None and l.pattern == "edge":
                from ...specs import projector_frame, slide_aspect
                from ...specs.lights import SLIDE_PATTERNS

                row[0] = L_PROJECTOR
                row[1:4] = l.position
                frame = projector_frame(l)  # right, slide-up, axis
                row[14:17], row[17:20], row[4:7] = frame
                row[20] = np.tan(np.radians(0.5 * float(l.fov_deg)))
                row[21] = 1.0 / slide_aspect(l)
                pp = {**SLIDE_PATTERNS["edge"], **l.pattern_params}
                a = np.radians(float(pp["angle_deg"]))
                row[22:25] = np.cos(a), np.sin(a), float(pp["offset"])
            elif l.type == "directional":
                row[0] = L_DIRECTIONAL
                ell = np.asarray(l.direction, float)
                row[9:12] = ell / np.linalg.norm(ell)
            elif l.type == "environment":
                kappa = float(getattr(l, "lobe_sharpness", 0.0) or 0.0)
                lobe = getattr(l, "lobe_direction", None)
                e = np.zeros(6)
                e[0], e[5] = col, i
                if kappa > 0.0 and lobe is not None:
                    e[1] = kappa
                    e[2:5] = np.asarray(lobe, float) / np.linalg.norm(lobe)
                envs.append(e)
                continue
            else:
                return None, f"{l.type} light"
            lights.append(row)
        return _empty_hooks(MODE_LIGHTS if lights else 0, q0=h.q0, depth_mfp=float(h.depth), neighbours=h.neighbours,
                            lights=np.array(lights, float).reshape(-1, 25), envs=np.array(envs, float).reshape(-1, 6),
                            light_img=h.img), None
    return None, f"hooks {cls.__name__}"


def unsupported(hooks, boundary, medium) -> str | None:
    """None when this walk can run compiled, else why not."""
    why = available()
    if why:
        return why
    if not isinstance(boundary, (MeshBoundary, SlabBoundary)):
        return f"boundary {type(boundary).__name__}"
    return hooks_spec(hooks, boundary)[1]


def _chunks(src: np.ndarray, n_chunks: int) -> tuple[np.ndarray, np.ndarray]:
    """``(order, chunk_ptr)``: photons sorted by source, cut into about ``n_chunks`` runs of whole sources."""
    order = np.argsort(src, kind="stable")
    s = src[order]
    starts = np.flatnonzero(np.diff(s)) + 1  # where a new source begins
    target = max(1, -(-len(s) // n_chunks))
    j = np.unique(np.searchsorted(starts, np.arange(1, n_chunks) * target))
    cuts = starts[j[j < len(starts)]]
    return order.astype(np.int64), np.unique(np.concatenate([[0], cuts, [len(s)]])).astype(np.int64)


_POOL: ThreadPoolExecutor | None = None


def _run_chunks(fn, args, tail, n_chunks: int) -> None:
    """``fn(*args, c, *tail)`` for every chunk ``c``, on ``threads()`` threads (the compiled chunk releases
    the GIL); the first chunk runs here, first, so that a cold process compiles once, not per thread."""
    global _POOL
    if n_chunks <= 0:
        return
    fn(*args, 0, *tail)
    nt = threads()
    if nt <= 1 or n_chunks == 1:
        for c in range(1, n_chunks):
            fn(*args, c, *tail)
        return
    if _POOL is None:
        _POOL = ThreadPoolExecutor(max_workers=nt, thread_name_prefix="disco-mc")
    for f in [_POOL.submit(fn, *args, c, *tail) for c in range(1, n_chunks)]:
        f.result()


def fast_walk(source, medium, boundary, rng: np.random.Generator, hooks, n_src: int, interreflection: bool = False,
              use_safe_distance: bool = True, progress=None, round_photons: int = FAST_ROUND_PHOTONS):
    """:func:`~.walk.walk` on the compiled kernel (same arguments, same :class:`~.walk.WalkStats`)."""
    from . import kernel as K

    stats = _walk.WalkStats(int(n_src))
    stats.kernel = "numba"
    geo, med = kgeom(boundary), kmed(medium)
    spec, why = hooks_spec(hooks, boundary)
    if spec is None:  # pragma: no cover - unsupported() is asked first
        raise ValueError(why)
    hk = KHooks(**spec)
    normals = geo.normals
    pending = None
    exhausted = False
    while True:
        parts = [pending] if pending is not None and len(pending) else []
        pending = None
        if not exhausted:
            new = source.emit(round_photons, rng)
            if new is None or len(new) == 0:
                exhausted = True
            else:
                stats.launched += len(new)
                parts.append(new)
                if progress is not None:
                    progress(len(new))
        if not parts:
            if exhausted:
                break
            continue
        act = _walk.Photons.cat(parts)
        n = len(act)
        order, ptr = _chunks(act.src, FAST_CHUNKS)
        counters = np.zeros((len(ptr) - 1, K.N_COUNTERS), np.int64)
        rec = np.zeros((n if interreflection else 0, 8))
        seed = np.uint64(rng.integers(0, 2 ** 63, dtype=np.int64))
        args = (*geo[:-1], *med, *hk, np.ascontiguousarray(act.pos, np.float64), np.ascontiguousarray(act.dir, np.float64),
                np.ascontiguousarray(act.w, np.float64), np.ascontiguousarray(act.w0, np.float64),
                np.ascontiguousarray(act.src, np.int64), order, ptr)
        tail = (seed, bool(use_safe_distance), stats.escaped, stats.absorbed, counters, rec)
        _run_chunks(K.walk_chunk, args, tail, len(ptr) - 1)
        c = counters.sum(axis=0)
        stats.steps = max(stats.steps, int(counters[:, K.C_STEPS].max(initial=0)))
        stats.collisions += int(c[K.C_COLL])
        stats.real_collisions += int(c[K.C_REAL])
        stats.boundary_hits += int(c[K.C_BHIT])
        stats.ray_casts += int(c[K.C_CASTS])
        stats.leaked += int(c[K.C_LEAK])
        stats.truncated += int(c[K.C_TRUNC])
        stats.roulette_killed += int(c[K.C_RR])
        if hasattr(hooks, "n_connections"):
            hooks.n_connections += int(c[K.C_CONN])
            hooks.n_solutions += int(c[K.C_SOL])
        if interreflection:
            i = np.flatnonzero(rec[:, 6] > 0)
            if i.size:
                face = rec[i, 7].astype(np.int64)
                back = _walk.reenter(boundary, medium, rec[i, 0:3], normals[face], rec[i, 3:6], rec[i, 6], act.src[i],
                                     rng, stats)
                if len(back):
                    stats.reentered += len(back)
                    _walk._tally(stats.escaped, back.src, -back.w)
                    pending = back
    return stats


__all__ = ["fast_walk", "unsupported", "hooks_spec", "kgeom", "kmed", "KGeom", "KMed", "KHooks"]
