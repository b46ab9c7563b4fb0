"""``disco bench environment``: what environment light and live relighting cost, and what the fast path's
speed costs in accuracy (paper §8 relights under lamps; environments are a departure).

On the demo cow (the synthetic-F model of :func:`~.relight_bench.bench_full_relight`, 256^2 atlas, 7x7
kernels; the time of each step does not depend on F's values):

- the update rate of a live relight (:mod:`disco_addon.live`'s work, without Blender's write-back): a moved
  lamp (light map with shadows, local term, ``F Phi``) and a rotated HDRI through the precomputed
  spherical-harmonic transfer (:mod:`.env_transfer`), coarse (global term) and refined (full model);
- the one-off transfer build and its size;
- the accuracy: the light entering the chart texels through the transfer against the exact per-cell
  integration (:mod:`.lights`), for a smooth lobe sky and an HDRI with a small sun, and the exact
  integration at the vertices against every pixel of the image as its own shadowed directional light
  (the brute-force sum).
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

TITLE = "Environment light and live relighting (demo cow, synthetic F, 256x256 atlas)"


def sky_image(H: int = 128, W: int = 256, sun=(0.5, -0.3, 0.6), sun_deg: float = 2.5, sun_value: float = 100.0):
    """An HDRI (top row first): a bluish sky brighter towards the zenith, a dark ground, a small bright sun."""
    from ..specs.environment_map import pixel_directions

    w, _ = pixel_directions(H, W)
    sky = np.where(w[:, 2] > 0, 0.2 + 0.3 * w[:, 2], 0.05)[:, None] * np.array([0.6, 0.8, 1.0])
    s = np.asarray(sun, float) / np.linalg.norm(sun)
    sky = sky + (w @ s > np.cos(np.radians(sun_deg)))[:, None] * sun_value
    return sky.reshape(H, W, 3).astype(np.float32)


def _rate(fn, reps: int) -> float:
    best = np.inf
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def _rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.sqrt(np.mean((a - b) ** 2)) / max(np.sqrt(np.mean(b ** 2)), 1e-300))


def bench_environment(reps: int = 5, order: int | None = None) -> list[dict]:
    """Rows ``{"what", "value", "unit"}`` (module docstring)."""
    from ..capture.exr import write_rgb
    from ..constants import ENV_SH_ORDER, RAY_OFFSET_MM
    from ..geometry.atlas import build_atlas
    from ..geometry.raycast import any_hit
    from ..model.bundle import Model
    from ..simulate.scene import default_scene_path, load_scene
    from ..specs.environment_map import pixel_directions, rotation_z
    from ..specs.lights import parse_light_table
    from .env_transfer import EnvironmentTransfer
    from .lightmap import light_map
    from .lights import entering_light
    from .relight import apply_F_fast, relight_full
    from .relight_bench import synthetic_F, synthetic_kernels

    order = ENV_SH_ORDER if order is None else int(order)
    scene = load_scene(default_scene_path())
    mesh, N, S = scene.mesh, scene.mesh.n_vertices, 256
    model = Model(mesh, synthetic_F(mesh), np.ones((N, N), bool), np.ones(N, bool), np.ones(N, np.float32),
                  scene.material.eta, atlas=build_atlas(mesh, S), kernel_params=synthetic_kernels(S),
                  correction=np.ones((S, S, 3), np.float32), T_rho=np.ones((S, S, 3), np.float32), kernel_size=7)
    apply_F_fast(model, np.zeros((1, N, 3)))  # the channel-major copy of F, once per model
    rows = []

    def put(what, value, unit):
        rows.append({"what": what, "value": float(value), "unit": unit})

    lamp = parse_light_table({"name": "key", "type": "point", "position": [-110.0, -90.0, 110.0],
                              "intensity": [4000.0, 4000.0, 4000.0]}, "bench")
    lobe = parse_light_table({"name": "lobe", "type": "environment", "radiance": [0.6, 0.6, 0.6],
                              "lobe_direction": [-0.3, -0.5, 0.81], "lobe_sharpness": 3.0}, "bench")
    with tempfile.TemporaryDirectory() as tmp:
        img = sky_image()
        write_rgb(Path(tmp) / "sky.exr", img, storage="float")
        skies = [parse_light_table({"name": f"hdri{a}", "type": "environment", "image": str(Path(tmp) / "sky.exr"),
                                    "rotation_deg": float(a)}, "bench") for a in range(0, 360, 30)]
        for l in skies:  # images read once, as a live session has them
            from ..specs.emission import environment_image

            environment_image(l)
        t = time.perf_counter()
        T = EnvironmentTransfer.build(model, order=order)
        put(f"transfer build (order {order}, {T.n_dirs} directions; once per model)", time.perf_counter() - t, "s")
        put("transfer size", T.nbytes / 1e6, "MB")
        sec = _rate(lambda: relight_full(model, [lamp]), reps)
        put("moved lamp: refined relight (light map, local, F Phi)", 1.0 / sec, "updates/s")
        sec = _rate(lambda: relight_full(model, [lamp], ("global",)), reps)
        put("moved lamp: coarse relight (global term)", 1.0 / sec, "updates/s")
        k = iter(range(10 ** 9))
        sec = _rate(lambda: relight_full(model, [skies[next(k) % len(skies)]], env_transfer=T), reps)
        put("rotated HDRI, transfer: full model", 1.0 / sec, "updates/s")
        sec = _rate(lambda: relight_full(model, [skies[next(k) % len(skies)]], ("global",), env_transfer=T), reps)
        put("rotated HDRI, transfer: coarse (global term)", 1.0 / sec, "updates/s")
        t = time.perf_counter()
        exact = light_map(model, [skies[1]])
        put("rotated HDRI, exact (2048 cells, shadow rays per texel)", 1.0 / (time.perf_counter() - t), "updates/s")
        fast = light_map(model, [skies[1]], env_transfer=T)
        put("HDRI with a 2.5-deg sun: transfer vs exact, texel flux", _rel(fast.flux, exact.flux), "rel. RMSE")
        el, fl = light_map(model, [lobe]), light_map(model, [lobe], env_transfer=T)
        put("smooth lobe sky (kappa 3): transfer vs exact, texel flux", _rel(fl.flux, el.flux), "rel. RMSE")
        # exact integration against every pixel as its own directional light, at the vertices
        got = entering_light(mesh, mesh.vertices, mesh.vertex_normals, [skies[1]], 1.0, fresnel=False)[0]
        w, om = pixel_directions(*img.shape[:2])
        wd = w @ rotation_z(skies[1].rotation_deg)
        p, n = mesh.vertices, mesh.vertex_normals
        c = np.clip(n @ wd.T, 0.0, None)
        i, j = np.nonzero(c > 0)
        blocked = any_hit(mesh, p[i] + n[i] * RAY_OFFSET_MM * 10 + wd[j] * RAY_OFFSET_MM, wd[j])
        c[i[blocked], j[blocked]] = 0.0
        want = c @ (np.asarray(img, np.float64).reshape(-1, 3) * om[:, None])
        put(f"exact (2048 cells) vs every pixel a directional light ({img.shape[1]}x{img.shape[0]}), vertices",
            _rel(got, want), "rel. RMSE")
    return rows


__all__ = ["bench_environment", "sky_image", "TITLE"]
