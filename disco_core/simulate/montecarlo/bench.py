"""``disco bench montecarlo``: the Monte Carlo truth's speed on a validation-sized object (docs/montecarlo.md).

A 70 mm marble-like sphere (Jensen's marble, eta 1.3, g = 0) as a closed mesh of ``faces`` triangles;
per row: what was run, photons (or camera samples), seconds, rates, and the resulting noise. The capture
row is extrapolated from one measured spot batch to the issue's validation capture (406 spots x 3
colours x 4 cameras of 128^2); the truth-image row from a measured run at ``spp`` samples per pixel to
3 % relative per-pixel noise (noise falls as 1/sqrt(samples)).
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
TITLE = "Monte Carlo truth: speed on a 70 mm marble sphere (this machine, 2 shared cores)"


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


def bench_montecarlo(quick: bool = False, faces: int = 20480) -> list[dict]:
    mesh = _sphere(faces)
    b = MeshBoundary(mesh)
    b.safe_distance(np.zeros((1, 3)))
    med = Medium(MARBLE_RED[0], MARBLE_RED[1], 0.0, 1.3)
    rows = []
    rng = np.random.default_rng(0)
    proj = np.array([200.0, 50.0, 150.0])
    aim = np.array([[20.0, 5.0, 25.0]])
    hit = b.intersect(proj[None], (aim - proj) / np.linalg.norm(aim - proj))
    y = proj + hit.t[:, None] * (aim - proj) / np.linalg.norm(aim - proj)
    d = (y - proj) / np.linalg.norm(y - proj)
    dist = np.linalg.norm(y - proj, axis=1)
    n = 2000 if quick else 8000
    # 1. the walk alone (red, the longest walks)
    t0 = time.perf_counter()
    st = walk(RaySource(beam_sampler(proj, d, dist, 1.0, n, True), n, b, med), med, b, rng, Hooks(), 2)
    s = time.perf_counter() - t0
    rows.append({"run": "walk only, red, one spot", "photons": n, "seconds": round(s, 2),
                 "photons/s": round(n / s), "collisions/photon": round(st.collisions / n, 1),
                 "collisions/s": f"{st.collisions / s:.3g}", "noise": "-"})
    # 2. spots streamed through one walk (as a capture does) with connections to 4 cameras of 128^2
    cams = _cams(4, 128)
    n_spots, per = (4, 250) if quick else (16, 1500)
    ang = np.linspace(0.0, 2 * np.pi, n_spots, endpoint=False)
    aims = np.array([20.0, 5.0, 25.0]) + 6.0 * np.column_stack([np.cos(ang), np.sin(ang), np.zeros(n_spots)])
    dd = (aims - proj) / np.linalg.norm(aims - proj, axis=1, keepdims=True)
    hh = b.intersect(np.broadcast_to(proj, dd.shape), dd)
    hooks = CameraHooks(b, med, cams, 2 * n_spots)
    t0 = time.perf_counter()
    walk(RaySource(beam_sampler(proj, dd, hh.t, 1.0, per, True), n_spots * per, b, med), med, b, rng, hooks,
         2 * n_spots)
    s = time.perf_counter() - t0
    img = hooks.images.reshape(n_spots, 2, -1)
    tot = img.sum(axis=1)
    se = 0.5 * np.abs(img[:, 0] - img[:, 1])
    sel = tot > 1e-3 * tot.max(axis=1, keepdims=True)
    rel = float(np.sqrt(np.mean((se[sel] / tot[sel]) ** 2))) if sel.any() else float("nan")
    k = n_spots * per
    rows.append({"run": f"{n_spots} spots x {per} photons in one walk, red, 4 cameras 128^2", "photons": k,
                 "seconds": round(s, 2), "photons/s": round(k / s), "collisions/photon": "-",
                 "collisions/s": f"{hooks.n_connections / s:.3g} connections/s",
                 "noise": f"{rel:.2f} rel. SE per lit pixel (RMS, > 1e-3 peak)"})
    per_spot = s / k * 4000
    rows.append({"run": "validation capture, extrapolated: 406 spots x 3 colours, 4000 photons/spot",
                 "photons": 406 * 3 * 4000, "seconds": round(406 * 3 * per_spot), "photons/s": round(k / s),
                 "collisions/photon": "-", "collisions/s": "-",
                 "noise": f"{rel * np.sqrt(per / 4000):.2f} rel. SE per lit pixel"})
    # 3. a truth image: environment lobe, camera-side path tracing, 128^2
    from ...specs import LightSpec
    from .backward import render_backward

    cam = _cams(1, 128)[0]
    light = LightSpec("sky", "environment", np.full(3, 1.0), lobe_direction=np.array([0.0, 0.3, 1.0]) / np.hypot(0.3, 1.0),
                      lobe_sharpness=3.0)
    spp = 4 if quick else 16
    t0 = time.perf_counter()
    m, se, _ = render_backward(b, med, cam, [light], spp, rng, n_batches=4)
    s = time.perf_counter() - t0
    obj = m[0] > 0
    rel = float(np.sqrt(np.mean((se[0][obj] / m[0][obj]) ** 2)))
    need = spp * (rel / 0.03) ** 2
    rows.append({"run": f"truth image 128^2, environment lobe, red, {spp} spp", "photons": int(obj.sum() * spp),
                 "seconds": round(s, 1), "photons/s": round(obj.sum() * spp / s), "collisions/photon": "-",
                 "collisions/s": "-", "noise": f"{rel:.3f} rel. SE per pixel (RMS); 3 % needs {need:.0f} spp "
                 f"= {s * need / spp:.0f} s per channel"})
    return rows


__all__ = ["bench_montecarlo", "TITLE"]
