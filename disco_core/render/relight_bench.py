"""``disco bench relight``: what relighting costs per frame (paper §8: rendering with the global term).

One frame = one light: irradiance with self-shadows at the vertices and the incident flux
(:func:`~disco_core.render.relight.incident_flux`), radiosity ``B = F Phi``
(:func:`~disco_core.render.relight.apply_F`, F read from the memory-mapped bundle in row blocks) and the
image (one Embree ray per pixel + Gouraud, :func:`~disco_core.render.image.render_model_image`) from the
scene's held-out camera at its own size and at twice its size. Measured for F stored as float32 and
float16 (bundles written with :func:`~disco_core.model.bundle.write_bundle`), with the bundle size on disk
and the float16 price in accuracy (its B and image against the float32 ones).

:func:`bench_full_relight` times the hierarchical model of §3.1/§8 per frame (one light): the light
map with shadows on the atlas (:func:`~disco_core.render.lightmap.light_map`), the local term (sparse
kernels, :meth:`~disco_core.render.local.LocalOperator.apply`), the global term ``(F - dF) Phi``
(:func:`~disco_core.render.relight.apply_F_fast`) and the image (ray cast, Gouraud x T_rho + local,
bilinear atlas look-ups), for the cow with a 256^2 and a 512^2 atlas and 7x7 kernels, plus the
one-off costs (atlas, operator build). Kernels are synthetic too (the far part of the synthetic F:
``m(d) = w_c exp(-d / 5 mm) / (2 pi 25 mm^2)``) unless a measured model is given.

Departure: F is SYNTHETIC — ``F[r, k, c] = w_c exp(-|x_r - x_k| / 5 mm) / (2 pi 25 mm^2)`` over all
vertex pairs, a dense matrix of the size and value range of a measured one. The true hat-averaged F
(:func:`~disco_core.simulate.truth_throughput.truth_F`) takes far too long to build for all columns
of the cow; the time of each step does not depend on the values, only the float16 accuracy rows do.
Times are warm (page cache, Embree BVH built; the BVH build is its own row), best of ``reps``.
"""
from __future__ import annotations

import dataclasses
import os
import tempfile
import time
from pathlib import Path

import numpy as np

#: length (mm) and channel weights of the synthetic F
SYNTH_LENGTH_MM = 5.0
SYNTH_WEIGHTS = (1.0, 0.8, 0.6)


def synthetic_F(mesh, length_mm: float = SYNTH_LENGTH_MM, weights=SYNTH_WEIGHTS) -> np.ndarray:
    """``(N, N, 3) float32`` dense ``w_c exp(-d / length) / (2 pi length^2)`` (mm^-2), d vertex distances (mm)."""
    from scipy.spatial.distance import cdist

    v = np.asarray(mesh.vertices, np.float64)
    base = np.exp(-cdist(v, v) / length_mm).astype(np.float32)
    base *= np.float32(1.0 / (2.0 * np.pi * length_mm**2))
    F = np.empty(base.shape + (3,), np.float32)
    for c, w in enumerate(weights):  # three channels
        np.multiply(base, np.float32(w), out=F[:, :, c])
    return F


def _best(fn, reps: int):
    """``(best seconds, last result)`` of ``reps`` calls of ``fn()``."""
    best, out = float("inf"), None
    for _ in range(max(1, reps)):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def _best_from_memory(fn, reps: int, scratch: np.ndarray):
    """``(best seconds, last result)`` of ``reps`` calls of ``fn()``, each after reading ``scratch`` (a
    buffer larger than the last-level cache), so what ``fn`` reads comes from memory, not from cache."""
    best, out = float("inf"), None
    for _ in range(max(1, reps)):
        float(scratch.sum())
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def _dir_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file())


def bench_relight(scene=None, reps: int = 9, scales=(1, 2)) -> list[dict]:
    """Per-frame relighting times (ms) for F stored as float32 and float16, bundle sizes (MB) and the
    float16 accuracy (relative to float32), on ``scene`` (default: the demo scene, 2930-vertex cow)
    with its ``[[evaluate.lights]]`` (one per type) and ``[evaluate.camera]`` scaled by ``scales``.

    Returns rows ``{"step", "unit", "float32", "float16"}``. ~5-15 s on the demo cow (2 busy cores).
    """
    from ..model.bundle import Model, load_bundle, write_bundle
    from ..simulate.scene import default_scene_path, load_scene
    from .image import camera_from_spec, render_model_image
    from .relight import apply_F, incident_flux

    scene = load_scene(default_scene_path()) if scene is None else scene
    mesh = scene.mesh
    N = mesh.n_vertices
    fresnel = scene.has("fresnel")
    lights = {}
    for l in scene.eval_lights:  # the first light of each type
        lights.setdefault(l.type, l)
    specs = []
    if scene.eval_camera is not None:
        specs = [dataclasses.replace(scene.eval_camera, width=scene.eval_camera.width * s,
                                     height=scene.eval_camera.height * s) for s in scales]
    dtypes = ("float32", "float16")
    res = {d: {} for d in dtypes}
    order: list[tuple[str, str]] = []

    def put(d, step, unit, value):
        if (step, unit) not in order:
            order.append((step, unit))
        res[d][(step, unit)] = float(value)

    B_ref = img_ref = None
    with tempfile.TemporaryDirectory() as tmp:
        F = synthetic_F(mesh)
        model = Model(mesh, F, np.ones((N, N), bool), np.ones(N, bool), np.ones(N, np.float32), scene.material.eta)
        for d in dtypes:
            t = time.perf_counter()
            path = write_bundle(Path(tmp) / f"bench_{d}.disco", model, d)
            put(d, "write bundle", "s", time.perf_counter() - t)
        del F, model
        for d in dtypes:
            path = Path(tmp) / f"bench_{d}.disco"
            put(d, "bundle on disk", "MB", _dir_bytes(path) / 1e6)
            put(d, "F.npy on disk", "MB", os.path.getsize(path / "F.npy") / 1e6)
            t = time.perf_counter()
            m = load_bundle(path, mmap=True)
            put(d, "load bundle (mmap)", "ms", 1e3 * (time.perf_counter() - t))
            cams = [camera_from_spec(s) for s in specs]
            if d == dtypes[0] and cams:  # first ray cast on a fresh mesh builds the BVH
                t = time.perf_counter()
                render_model_image(m, np.zeros((N, 3)), cams[0], fresnel)
                put(d, "Embree BVH build + first cast", "ms", 1e3 * (time.perf_counter() - t))
            irr_ms = []
            phi = None
            for typ, l in lights.items():
                s, p = _best(lambda l=l: incident_flux(m, [l], fresnel), reps)
                put(d, f"irradiance + shadows ({typ})", "ms", 1e3 * s)
                irr_ms.append(1e3 * s)
                phi = p if phi is None else phi
            if phi is None:
                continue
            s, B = _best(lambda: apply_F(m.F, phi, m.F_scale), reps)
            put(d, "B = F Phi (1 light)", "ms", 1e3 * s)
            f_ms = 1e3 * s
            if len(lights) > 1:
                phis = np.concatenate([incident_flux(m, [l], fresnel) for l in lights.values()])
                s, _ = _best(lambda: apply_F(m.F, phis, m.F_scale), reps)
                put(d, f"B = F Phi ({len(lights)} lights in one pass)", "ms", 1e3 * s)
            for spec, cam in zip(specs, cams):
                s, (img, _) = _best(lambda cam=cam: render_model_image(m, B[0], cam, fresnel), reps)
                put(d, f"image {spec.width}x{spec.height}", "ms", 1e3 * s)
                put(d, f"total per frame {spec.width}x{spec.height}", "ms", float(np.mean(irr_ms)) + f_ms + 1e3 * s)
                if spec is specs[0]:
                    if d == dtypes[0]:
                        B_ref, img_ref = B, img
                    else:
                        ref = np.abs(B_ref).max()
                        put(d, "B max abs diff / max B, vs float32", "1", np.abs(B - B_ref).max() / max(ref, 1e-300))
                        den = np.sqrt(np.mean(img_ref.astype(np.float64) ** 2))
                        put(d, "image RMS diff / RMS, vs float32", "1",
                            np.sqrt(np.mean((img.astype(np.float64) - img_ref) ** 2)) / max(den, 1e-300))
            del m
    return [{"step": step, "unit": unit, **{dt: res[dt].get((step, unit), "-") for dt in dtypes}}
            for step, unit in order]


def bench_fphi(scene=None, light_counts=(1, 2, 4), reps: int = 15, bandwidth_bytes: int = 1 << 29) -> dict:
    """``B = F Phi`` against the memory limit (:mod:`~disco_core.render.fphi`), on the demo cow's synthetic F
    stored as float32 and float16: for each dtype and number of lights the best of ``reps`` times (ms), the
    limit ``F bytes / read bandwidth`` and their ratio, and the reference path (blocks + BLAS).

    The read bandwidth is measured in the same run (:func:`~disco_core.render.fphi.read_bandwidth`, a 512 MiB
    buffer, ``bandwidth_bytes``) before and after the timings, and the higher of the two is used (the stricter limit). Before each
    timed call a 128 MiB scratch buffer is read, so F comes from memory, not from the last-level cache (the
    demo's float16 F, 52 MB, would otherwise sit partly in a 32 MB L3 and beat the limit). Returns
    ``{"rows", "lines", "bandwidth_GBps", "how"}``; ``lines`` are ``"float32 F·Phi: 3.2 ms, bandwidth limit
    3.1 ms: 1.03x"``, one per dtype (one light). ~10 s on the demo cow."""
    from ..simulate.scene import default_scene_path, load_scene
    from .fphi import fphi, fphi_blocks, kernel_reads, read_bandwidth

    scene = load_scene(default_scene_path()) if scene is None else scene
    N = scene.mesh.n_vertices
    bw0, how = read_bandwidth(bandwidth_bytes)
    rng = np.random.default_rng(0)
    F32 = synthetic_F(scene.mesh)
    scratch = np.ones(1 << 25, np.float32)  # 128 MiB
    timings = {}
    for dt in ("float32", "float16"):
        F = F32 if dt == "float32" else F32.astype(np.float16)
        for L in light_counts:
            phi = rng.random((L, N, 3))
            fphi(F, phi)  # compile (first call per process), warm the caches
            timings[(dt, L)] = (_best_from_memory(lambda: fphi(F, phi), reps, scratch)[0],
                                _best_from_memory(lambda: fphi_blocks(F, phi), 3, scratch)[0],
                                kernel_reads(F, L), F.nbytes)
        del F
    bw1, _ = read_bandwidth(bandwidth_bytes)
    bw = max(bw0, bw1)
    rows, lines = [], []
    for (dt, L), (t, t_ref, compiled, nbytes) in timings.items():
        limit = nbytes / bw
        rows.append({"F dtype": dt, "lights": L, "F MB": nbytes / 1e6, "F Phi ms": 1e3 * t,
                     "limit ms": 1e3 * limit, "ratio": t / limit, "path": "compiled" if compiled else "BLAS blocks",
                     "BLAS blocks ms": 1e3 * t_ref})
        if L == light_counts[0]:
            lines.append(f"{dt} F·Phi: {1e3 * t:.1f} ms, bandwidth limit {1e3 * limit:.1f} ms: {t / limit:.2f}x")
    return {"rows": rows, "lines": lines, "bandwidth_GBps": bw / 1e9, "how": how}


#: the table title for :func:`bench_fphi` rows
FPHI_TITLE = ("B = F Phi against the memory limit (demo cow, 2930 vertices, SYNTHETIC dense F; limit = F bytes / "
              "read bandwidth measured in the same run; F read from memory, not cache; best of 15)")


#: an edge projector on the cow's flank (the issue's ``shadow_edge`` light) when the scene has no projector
BENCH_PROJECTOR = dict(name="edge", type="projector", position=[-90.0, -40.0, 70.0], target=[-10.0, -5.0, 25.0],
                       up=[0.0, 0.0, 1.0], fov_deg=30.0, intensity=[3000.0, 3000.0, 3000.0], pattern="edge",
                       pattern_params={"angle_deg": 0.0, "offset": 0.0})


def synthetic_kernels(S: int, length_mm: float = SYNTH_LENGTH_MM, weights=SYNTH_WEIGHTS) -> np.ndarray:
    """``(S, S, 8) float32`` kernel parameters of the synthetic F's own fall-off (one exponential)."""
    p = np.zeros(8, np.float32)
    p[0] = p[1] = -1.0 / length_mm
    p[2:5] = np.asarray(weights, np.float32) / np.float32(2.0 * np.pi * length_mm**2)
    return np.broadcast_to(p, (S, S, 8)).copy()


def bench_full_relight(scene=None, sizes=(256, 512), kernel_size: int = 7, reps: int = 9, model=None,
                       figures: Path | None = None) -> list[dict]:
    """Full relighting per frame (ms) for each atlas size in ``sizes``: rows ``{"step", "unit",
    "<S>x<S>", ...}``. ``model``: a measured model (its own atlas, kernels, F; ``sizes`` ignored).
    Each light type of the scene's ``[[evaluate.lights]]`` (and an edge projector) gets a light-map row;
    the per-frame rows use the projector. ``figures``: write ``lightmap_<S>.png`` (the projector's light
    map) there. ~30 s on the demo cow (2 busy cores, both sizes)."""
    from ..geometry.atlas import build_atlas
    from ..model.bundle import Model
    from ..simulate.scene import default_scene_path, load_scene
    from ..specs.lights import parse_light_table
    from .image import camera_from_spec, render_model_image
    from .lightmap import fill_index, light_map, light_map_figure
    from .local import LocalOperator
    from .relight import Relit, apply_F_fast

    scene = load_scene(default_scene_path()) if scene is None else scene
    mesh = scene.mesh
    N = mesh.n_vertices
    fresnel = scene.has("fresnel")
    lights = {}
    for l in scene.eval_lights:
        lights.setdefault(l.type, l)
    if "projector" not in lights:
        lights["projector"] = parse_light_table(dict(BENCH_PROJECTOR), "bench projector")
    cam = camera_from_spec(scene.eval_camera) if scene.eval_camera is not None else None
    models = {}
    if model is not None:
        models[f"{model.atlas.size}x{model.atlas.size} (measured)"] = (model, float("nan"))
    else:
        F = synthetic_F(mesh)
        for S in sizes:
            t = time.perf_counter()
            atlas = build_atlas(mesh, int(S))
            t_atlas = time.perf_counter() - t
            models[f"{S}x{S}"] = (Model(mesh, F, np.ones((N, N), bool), np.ones(N, bool), np.ones(N, np.float32),
                                        scene.material.eta, atlas=atlas, kernel_params=synthetic_kernels(int(S)),
                                        correction=np.ones((S, S, 3), np.float32),
                                        T_rho=np.ones((S, S, 3), np.float32), kernel_size=kernel_size), t_atlas)
    res: dict = {k: {} for k in models}
    order: list[tuple[str, str]] = []

    def put(col, step, unit, value):
        if (step, unit) not in order:
            order.append((step, unit))
        res[col][(step, unit)] = value if isinstance(value, (int, np.integer)) else float(value)

    for col, (m, t_atlas) in models.items():
        S = int(m.atlas.size)
        if np.isfinite(t_atlas):
            put(col, "atlas (xatlas + texel maps, once)", "s", t_atlas)
        put(col, "chart texels", "count", int(np.count_nonzero(m.atlas.chart_texel)))
        t = time.perf_counter()
        op = LocalOperator.build(m, kernel_size=kernel_size if model is None else None)
        put(col, f"local operator build ({op.size}x{op.size} kernels, once)", "s", time.perf_counter() - t)
        put(col, "local operator non-zeros per channel", "count", op.stats["nnz"])
        apply_F_fast(m, np.zeros((1, N, 3)))  # the channel-major copy of F (once per model)
        lm_ms = {}
        for typ, l in lights.items():
            sec, lm = _best(lambda l=l: light_map(m, [l], fresnel), reps)
            put(col, f"light map + shadows ({typ})", "ms", 1e3 * sec)
            lm_ms[typ] = 1e3 * sec
        lm = light_map(m, [lights["projector"]], fresnel)
        if figures is not None:
            Path(figures).mkdir(parents=True, exist_ok=True)
            light_map_figure(Path(figures) / f"lightmap_{S}.png", lm, m.atlas,
                             title=f"light map of the {scene.name} under an edge projector ({S}x{S} atlas)")
        src, dst = fill_index(m.atlas)

        def local_step():
            loc = op.apply(lm.flux)
            tex = np.zeros((1, S * S, 3), np.float32)
            tex[:, dst] = loc[:, src]
            return tex.reshape(1, S, S, 3)

        s_loc, tex = _best(local_step, reps)
        put(col, "local term (kernels x light map, 3 sparse products)", "ms", 1e3 * s_loc)

        def global_step():
            phi = op.far_flux(lm.vertex_flux)
            return apply_F_fast(m, phi) - op.near_apply(phi)

        s_glob, B = _best(global_step, reps)
        put(col, "global term (F - dF) Phi", "ms", 1e3 * s_glob)
        put(col, "local + global terms", "ms", 1e3 * (s_loc + s_glob))
        total = lm_ms["projector"] + 1e3 * (s_loc + s_glob)
        if cam is not None:
            relit = Relit(B.astype(np.float32), tex, m.T_rho, ("local", "global"), m.atlas)
            render_model_image(m, relit, cam, fresnel)  # BVH and nearest-chart map, once
            s_img, _ = _best(lambda: render_model_image(m, relit, cam, fresnel), reps)
            put(col, f"image {cam.width}x{cam.height} (Gouraud x T_rho + local)", "ms", 1e3 * s_img)
            total += 1e3 * s_img
        put(col, "total per frame (projector light)", "ms", total)
    cols = list(models)
    return [{"step": step, "unit": unit, **{c: res[c].get((step, unit), "-") for c in cols}} for step, unit in order]


#: the table title for :func:`bench_full_relight` rows
FULL_TITLE = ("Full relighting per frame (§8: light map, local kernels, global term, image; demo cow, 2930 vertices; "
              "SYNTHETIC F and kernels, for timing; warm, best of 9)")

#: the table title for :func:`bench_relight` rows (``disco bench relight``)
TITLE = ("Relighting time per frame (demo cow, 2930 vertices; SYNTHETIC dense F = exp(-d/5 mm), for timing "
         "only; F memory-mapped; warm, best of 9)")

__all__ = ["bench_relight", "bench_full_relight", "bench_fphi", "FPHI_TITLE", "synthetic_F", "synthetic_kernels", "TITLE", "FULL_TITLE",
           "SYNTH_LENGTH_MM", "SYNTH_WEIGHTS", "BENCH_PROJECTOR"]
