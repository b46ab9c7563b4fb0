"""``disco bench montecarlo``: the Monte Carlo truth's speed on a validation-sized object, both kernels in one
table (docs/montecarlo.md, "Speed").

A 70 mm marble-like sphere (Jensen's marble, eta 1.3, g = 0) as a closed mesh of ``faces`` triangles;
per row: the kernel, what was run, photons (or camera samples), seconds, rates, noise, and a projection:
the capture row extrapolates one measured spot batch to a validation capture (``CAPTURE_SPOTS`` spots x 3
colours x 4 cameras of 128^2, ``CAPTURE_PHOTONS`` photons per spot; the noise scales as 1/sqrt(photons));
the truth-image rows extrapolate a measured run at ``spp`` samples per pixel to 3 % relative per-pixel noise
(RMS over the object's pixels) for all three colours. The numpy rows use the numpy path's old default
(every collision connects, ``connect_probability = 1``), the numba rows both that and the new default.
"""
from __future__ import annotations

import time

import numpy as np

from ...geometry.frames import Camera, intrinsics, look_at
from ...geometry.mesh import make_mesh
from .boundary import MeshBoundary
from .camera import CameraHooks
from .capture import beam_sampler
from .medium import Medium
from .sources import RaySource
from .walk import Hooks, walk

#: Jensen et al. 2001's marble, red channel: sigma_s' and sigma_a in mm^-1 (the numbers of optics/dipole.py)
MARBLE_RED = (2.19, 0.0021)
TITLE = "Monte Carlo truth: speed on a 70 mm marble sphere, numpy and numba kernels (this machine, 2 shared cores)"


def _sphere(faces: int):
    import trimesh

    sub = int(np.clip(np.round(np.log(faces / 20.0) / np.log(4.0)), 1, 7))
    s = trimesh.creation.icosphere(subdivisions=sub, radius=35.0)
    return make_mesh(np.asarray(s.vertices), np.asarray(s.faces), "sphere70")


def _cams(n: int, size: int):
    out = []
    for k in range(n):
        a = 2 * np.pi * k / max(n, 1) * 0.25 - 0.4
        pos = np.array([250.0 * np.cos(a), 250.0 * np.sin(a), 60.0])
        R, t = look_at(pos, [0.0, 0.0, 0.0])
        out.append(Camera(intrinsics(size, size, 20.0), R, t, size, size))
    return out


#: the validation capture the capture row projects to
CAPTURE_SPOTS, CAPTURE_PHOTONS = 500, 4000


def _spots(b, proj, n_spots):
    ang = np.linspace(0.0, 2 * np.pi, n_spots, endpoint=False)
    aims = np.array([20.0, 5.0, 25.0]) + 6.0 * np.column_stack([np.cos(ang), np.sin(ang), np.zeros(n_spots)])
    dd = (aims - proj) / np.linalg.norm(aims - proj, axis=1, keepdims=True)
    return dd, b.intersect(np.broadcast_to(proj, dd.shape), dd).t


def _row(kernel, run, photons, seconds, rate, conn, noise, projection) -> dict:
    return {"kernel": kernel, "run": run, "photons": photons, "seconds": round(seconds, 2),
            "photons/s": round(rate), "connections/s": conn, "noise": noise, "projection": projection}


def bench_montecarlo(quick: bool = False, faces: int = 20480, kernels=("numpy", "numba")) -> list[dict]:
    from ...specs import LightSpec
    from .backward import render_backward
    from .constants import CONNECT_PROBABILITY

    mesh = _sphere(faces)
    b = MeshBoundary(mesh)
    b.safe_distance(np.zeros((1, 3)))
    med = Medium(MARBLE_RED[0], MARBLE_RED[1], 0.0, 1.3)
    rows = []
    proj = np.array([200.0, 50.0, 150.0])
    d1, t1 = _spots(b, proj, 1)
    cams = _cams(4, 128)
    cam = _cams(1, 128)[0]
    lights = {"environment lobe": LightSpec("sky", "environment", np.full(3, 1.0),
                                            lobe_direction=np.array([0.0, 0.3, 1.0]) / np.hypot(0.3, 1.0),
                                            lobe_sharpness=3.0),
              "point": LightSpec("key", "point", np.full(3, 5e4), position=np.array([150.0, -150.0, 120.0]))}
    if "numba" in kernels:  # compile (or load the cached machine code) outside the timings
        from .fast import kgeom

        kgeom(b)
        walk(RaySource(beam_sampler(proj, d1, t1, 1.0, 50, True), 50, b, med), med, b, np.random.default_rng(0),
             CameraHooks(b, med, cams[:1], 2), 2, kernel="numba")
        render_backward(b, med, _cams(1, 8)[0], list(lights.values()), 1, np.random.default_rng(0), n_batches=2,
                        kernel="numba")
    for kern in kernels:
        fast = kern == "numba"
        rng = np.random.default_rng(0)
        # 1. the walk alone (red, the longest walks)
        n = (2000 if quick else 8000) * (10 if fast else 1)
        t0 = time.perf_counter()
        st = walk(RaySource(beam_sampler(proj, d1, t1, 1.0, n, True), n, b, med), med, b, rng, Hooks(), 2,
                  kernel=kern)
        s = time.perf_counter() - t0
        rows.append(_row(kern, "walk only, red, one spot", n, s, n / s, "-",
                         f"{st.collisions / n:.0f} collisions/photon, {st.collisions / s:.3g} collisions/s", "-"))
        # 2. spots streamed through one walk (as a capture does) with connections to 4 cameras of 128^2
        for q in ((1.0, CONNECT_PROBABILITY) if fast else (1.0,)):
            n_spots, per = ((4, 250) if quick else (8, 500)) if not fast else ((8, 500) if quick else (16, 2000))
            dd, tt = _spots(b, proj, n_spots)
            hooks = CameraHooks(b, med, cams, 2 * n_spots, connect_probability=q)
            t0 = time.perf_counter()
            walk(RaySource(beam_sampler(proj, dd, tt, 1.0, per, True), n_spots * per, b, med), med, b, rng, hooks,
                 2 * n_spots, kernel=kern)
            s = time.perf_counter() - t0
            img = hooks.images.reshape(n_spots, 2, -1)
            tot = img.sum(axis=1)
            se = 0.5 * np.abs(img[:, 0] - img[:, 1])
            sel = tot > 1e-3 * tot.max(axis=1, keepdims=True)
            core = tot > 0.1 * tot.max(axis=1, keepdims=True)
            rel = float(np.sqrt(np.mean((se[sel] / tot[sel]) ** 2)))
            rel_core = float(np.sqrt(np.mean((se[core] / tot[core]) ** 2)))
            k = n_spots * per
            f = np.sqrt(per / CAPTURE_PHOTONS)
            total = CAPTURE_SPOTS * 3 * CAPTURE_PHOTONS
            rows.append(_row(kern, f"{n_spots} spots x {per} photons, red, 4 cameras 128^2, connect_probability {q:g}",
                             k, s, k / s, f"{hooks.n_connections / s:.3g}",
                             f"rel. SE per lit pixel (RMS, > 1e-3 peak) {rel:.3f}, bright core (> 0.1 peak) {rel_core:.3f}",
                             f"capture {CAPTURE_SPOTS} spots x 3 colours x {CAPTURE_PHOTONS} photons: "
                             f"{total / (k / s) / 60:.0f} min, noise {rel * f:.3f} (core {rel_core * f:.3f})"))
        # 3. truth images, camera-side path tracing, 128^2
        for name, light in lights.items():
            spp = (4 if quick else 16) * (4 if fast else 1) // (2 if name == "point" else 1)
            if name == "point" and not fast:
                continue  # numpy: minutes for a point light's connections at every collision
            t0 = time.perf_counter()
            q = CONNECT_PROBABILITY if fast else 1.0
            m, se, _ = render_backward(b, med, cam, [light], max(spp, 1), rng, n_batches=4, kernel=kern,
                                       connect_probability=q)
            s = time.perf_counter() - t0
            obj = m[0] > 0
            rel = float(np.sqrt(np.mean((se[0][obj] / m[0][obj]) ** 2)))
            need = max(spp, 1) * (rel / 0.03) ** 2
            rows.append(_row(kern, f"truth image 128^2, {name}, red, {max(spp, 1)} spp"
                             + (f", connect_probability {q:g}" if name == "point" else ""), int(obj.sum() * max(spp, 1)),
                             s, obj.sum() * max(spp, 1) / s, "-", f"rel. SE per pixel (RMS over the object) {rel:.3f}",
                             f"3 % needs {need:.0f} spp: {s * need / max(spp, 1) / 60:.1f} min per colour, "
                             f"{3 * s * need / max(spp, 1) / 60:.1f} min for RGB"))
    if "numba" in kernels:
        rows += bench_connection_search(quick)
    return rows


def interior_points(b: MeshBoundary, n: int, rng) -> np.ndarray:
    """``(<= n, 3)`` points 0.05-2.4 mm under random facets that lie inside (odd crossings along a ray)."""
    f = rng.integers(0, b.n_faces, n)
    p = np.einsum("ij,ijk->ik", rng.dirichlet([1, 1, 1], n), b.vertices[b.faces[f]])
    x = p - b.normals[f] * rng.uniform(0.05, 2.4, n)[:, None]
    d = np.tile(np.array([0.31, 0.52, 0.80]) / np.linalg.norm([0.31, 0.52, 0.80]), (n, 1))
    count = np.zeros(n, int)
    o, alive = x.copy(), np.ones(n, bool)
    for _ in range(16):
        idx = np.flatnonzero(alive)
        h = b.intersect(o[idx], d[idx])
        count[idx[h.hit]] += 1
        o[idx[h.hit]] += d[idx[h.hit]] * (h.t[h.hit][:, None] + 1e-4)
        alive[idx[~h.hit]] = False
        if not alive.any():
            break
    return x[count % 2 == 1]


def bench_connection_search(quick: bool = False) -> list[dict]:
    """The compiled camera connection's refraction-path search on the thin-limbed validation figure
    (0.9 mm facets, eta 1.4) at each search level: the fixed point alone, with its one-ring, and the complete
    search (also every facet near the straight exit, culled before solving: the default; docs/montecarlo.md
    "Method"). Microseconds per connection and refraction points found per connection, at points
    0.05-2.4 mm inside."""
    from importlib.resources import files

    from ...geometry.mesh import load_mesh
    from ...numba_support import njit
    from .fast import kgeom
    from .kernel import BALL_FACETS, MAXSOL, STACK, find_exits

    @njit
    def search(x, gp, nodes, info, tris, prim, fac, nbp, nbi, cam, level):
        """``find_exits`` at every point of ``x (n, 3)`` towards ``cam``: the solutions found."""
        stk = np.empty(2 * STACK + BALL_FACETS, np.int64)
        sol_f, sol_y = np.empty(MAXSOL, np.int64), np.empty((MAXSOL, 3))
        tot = 0
        for i in range(x.shape[0]):
            tot += find_exits(gp, nodes, info, tris, prim, stk, fac, nbp, nbi, 1.4, x[i, 0], x[i, 1], x[i, 2],
                              cam[0], cam[1], cam[2], level, sol_f, sol_y)
        return tot

    b = MeshBoundary(load_mesh(files("disco_core.data") / "figure.ply", unit="mm"))
    x = interior_points(b, 1000 if quick else 6000, np.random.default_rng(0))
    g = kgeom(b)
    arrays = (g.gp, g.nodes, g.info, g.tris, g.prim, g.fac, g.nbp, g.nbi, np.array([70.0, -175.0, 75.0]))
    rows = []
    for level, what in ((0, "fixed point only"), (1, "fixed point + one-ring"),
                        (2, "+ facets near the straight exit, culled (the default)")):
        search(x[:4], *arrays, level)  # compile outside the timing
        t0 = time.perf_counter()
        found = search(x, *arrays, level)
        s = time.perf_counter() - t0
        rows.append(_row("numba", f"camera connection, {what}, figure, eta 1.4",
                         len(x), s, len(x) / s, f"{len(x) / s:.3g}", f"{found / len(x):.3f} refraction points "
                         f"per connection", f"{s / len(x) * 1e6:.1f} us per connection"))
    return rows


__all__ = ["bench_montecarlo", "bench_connection_search", "interior_points", "TITLE"]
