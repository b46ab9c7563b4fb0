"""Laser frames, lit images and evaluation truth images of a capture from the Monte Carlo truth
(paper §3.2, §4, Figure 3: for each view, for each colour, for each laser spot one frame).

:class:`MonteCarloCapture` is what :func:`disco_core.simulate.rig.simulate_capture` asks for when a
scene says ``truth = "montecarlo"``:

- :meth:`MonteCarloCapture.response`: per view the radiance per mW of laser power of every captured
  laser frame, ``(k, 3, H*W) float32`` (mW mm^-2 sr^-1 / mW), in the frame convention of the rig
  (``value = value_per_radiance * L * P_c(t)``; glints, drift, noise and quantisation are added by the
  rig's effect code afterwards). One light-tracing walk per turntable angle and colour serves all cameras
  of that angle: photons of a spot start on the projector ray of the same laser grid and hits as
  ``rig._laser_hits``; with ``beam_footprint`` their directions are spread so that they cross the plane
  normal to the beam at the central hit with a 2D Gaussian of the scene's 1/e^2 radius (sigma = radius / 2),
  each entering with Fresnel at the real surface point and facet normal it hits (a ray that misses
  carries no power); without it all photons follow the central ray. Each spot's photons are split into
  two independent halves, so every frame has a noise estimate (``|a - b| / 2`` per pixel).
- :meth:`MonteCarloCapture.lit_image`: the fully lit image (paper §4: two spotlights beside the camera),
  rendered by light tracing from the two point lights of ``lit_image.render_lit``, exposed like it, with
  its fill-light floor on every object pixel (the silhouette registration needs every object pixel).
- :func:`render_eval_truth`: the truth images of ``[[evaluate.lights]]`` from their cameras, by path
  tracing from the camera (:mod:`.backward`), with a standard-error image from independent batches and
  the pixels' coverage.

Effects: ``fresnel`` unlisted makes the boundary index-matched (eta = 1: no Fresnel, refraction or
total internal reflection; the Fresnel code is never entered); ``interreflection`` listed makes light
that leaves the object (and the laser's reflected part) enter again where it hits it (all bounces);
``beam_footprint`` as above. The camera effects and ``specular`` (the glint, a surface reflection: not
part of the subsurface truth) stay the rig's.
"""
from __future__ import annotations

import time

import numpy as np

from ...constants import CHANNELS
from ...geometry.frames import Camera
from .boundary import MeshBoundary
from .camera import CameraHooks, coverage
from .checkpoint import PartStore
from .medium import Medium
from .settings import MonteCarloSettings
from .sources import RaySource
from .walk import walk

#: one walk serves as many spots as fit this many accumulated image values (float64): the photons of all
#: its spots stream through one batch, so numpy works on full arrays until the walk's very end
_WALK_IMAGE_VALUES = 24_000_000


def beam_offsets(dirs: np.ndarray, dist: np.ndarray, u: np.ndarray, v: np.ndarray, radius_mm: float,
                 rng) -> np.ndarray:
    """``beam_footprint``: unit directions ``(n, 3)`` spread about the central rays ``dirs (n, 3)`` so that
    they cross the plane normal to the beam at distance ``dist (n,)`` with a 2D Gaussian of 1/e^2 radius
    ``radius_mm`` (sigma = radius / 2 per axis); ``u, v (n, 3)`` span that plane."""
    off = rng.normal(0.0, 0.5 * radius_mm, (len(dirs), 2)) / dist[:, None]
    d = dirs + off[:, :1] * u + off[:, 1:] * v
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def beam_sampler(origin: np.ndarray, dirs: np.ndarray, dist: np.ndarray, radius_mm: float, n_per: int,
                 footprint: bool):
    """A sampler over ``k`` laser spots, ``n_per`` photons each (spot-major), of ``1 / n_per`` mW each:
    ``src = 2 spot + half``. ``dirs (k, 3)`` central rays from ``origin``, ``dist (k,)`` to their hits."""
    from .optics import onb

    k = len(dirs)
    u, v = onb(dirs)
    state = {"i": 0}
    total = k * n_per

    def sample(n, rng):
        i0 = state["i"]
        i = np.arange(i0, min(i0 + n, total))
        state["i"] = i0 + len(i)
        spot = i // n_per
        d = dirs[spot].copy()
        if footprint and radius_mm > 0:
            d = beam_offsets(d, dist[spot], u[spot], v[spot], radius_mm, rng)
        half = (i % n_per) % 2
        return np.broadcast_to(origin, (len(i), 3)).copy(), d, np.full(len(i), 1.0 / n_per), 2 * spot + half

    return sample


def _merge(part: dict, st) -> None:
    """A walk's counters, kernel and fallback into a part's statistics."""
    for key, v in st.to_dict().items():
        part["walk"][key] = part["walk"].get(key, 0) + v
    part["kernels"][st.kernel] = part["kernels"].get(st.kernel, 0) + 1
    if st.fallback and st.fallback not in part["fallbacks"]:
        part["fallbacks"].append(st.fallback)


def _noise(part: dict, vi: int, c: int, both: np.ndarray) -> None:
    """Per view and colour: RMS over the frames' pixels above 1e-3 of each frame's peak of the standard
    error (``|a - b| / 2``) relative to the value, and the same for the frame sums."""
    tot = both.sum(axis=1)
    se = 0.5 * np.abs(both[:, 0] - both[:, 1])
    peak = tot.max(axis=1, keepdims=True)
    sel = tot > 1e-3 * np.maximum(peak, 1e-300)
    if not sel.any():
        return
    rel = np.sqrt(np.mean((se[sel] / tot[sel]) ** 2))
    s_sum = 0.5 * np.abs(both[:, 0].sum(1) - both[:, 1].sum(1))
    rel_sum = float(np.sqrt(np.mean((s_sum / np.maximum(tot.sum(1), 1e-300)) ** 2)))
    part["noise"].append({"view": int(vi), "channel": CHANNELS[c], "pixel_rel_se_rms": float(rel),
                          "frame_sum_rel_se_rms": rel_sum, "pixels": int(sel.sum())})


class MonteCarloCapture:
    """The Monte Carlo laser responses and lit images of one scene (see the module docstring)."""

    def __init__(self, scene, poses, hits, settings: MonteCarloSettings | None = None, parts=None):
        self.scene = scene
        self.parts = parts if parts is not None else PartStore(None)
        self.s = settings if settings is not None else scene.montecarlo
        self.boundary = MeshBoundary(scene.mesh)
        eta = scene.material.eta if scene.has("fresnel") else 1.0
        self.media = [Medium.from_field(scene.material, c, self.s.g, eta) for c in range(3)]
        self.poses, self.hits = poses, hits
        self.seed = int(scene.seed if self.s.seed is None else self.s.seed)
        self._cache: dict = {}
        self.stats: dict = {"seconds_frames": 0.0, "seconds_lit": 0.0, "photons": 0, "walk": {}, "noise": []}

    def _part(self, name: str, compute) -> dict:
        """``compute(stats) -> {name: array}`` for one part of the capture, or its kept result
        (:mod:`.checkpoint`); the part's statistics are added to the capture's either way."""
        got = self.parts.load(name)
        if got is None:
            part = {"seconds_frames": 0.0, "seconds_lit": 0.0, "photons": 0, "walk": {}, "noise": [],
                    "kernels": {}, "fallbacks": []}
            arrays = compute(part)
            self.parts.save(name, arrays, part)
        else:
            arrays, part = got
        for key in ("seconds_frames", "seconds_lit", "photons"):
            self.stats[key] += part[key]
        for key in ("walk", "kernels"):
            acc = self.stats.setdefault(key, {})
            for k, v in part[key].items():
                acc[k] = acc.get(k, 0) + v
        self.stats["noise"].extend(part["noise"])
        if part["fallbacks"]:
            self.stats.setdefault("fallbacks", set()).update(part["fallbacks"])
        return arrays

    def _rng(self, *key) -> np.random.Generator:
        return np.random.default_rng([self.seed & 0xFFFFFFFF, 0x3C4F, *[int(k) for k in key]])

    def _angle(self, ai: int) -> dict:
        """Responses of every camera of turntable angle ``ai``: ``{view index: (k, 3, H*W) float32}``, computed
        once by one walk per colour for all cameras of the angle and held until each view is served."""
        if ai in self._cache:
            return self._cache[ai]
        views = [vi for vi, p in enumerate(self.poses) if p[1] == ai]
        got = self._part(f"frames_a{ai:03d}", lambda part: self._walk_angle(ai, views, part))
        out = {vi: got[f"v{vi:03d}"] for vi in views}
        self._cache[ai] = out  # kept until each of its views has been served (the views come camera by camera)
        return out

    def _walk_angle(self, ai: int, views: list[int], part: dict) -> dict:
        """:meth:`_angle`'s walks: ``{"vNNN": (k, 3, H*W) float32}``; statistics into ``part``."""
        t0 = time.perf_counter()
        h = self.hits[ai]
        cams: list[Camera] = [self.poses[vi][3] for vi in views]
        proj = self.poses[views[0]][4]
        k = len(h.lasers)
        n_per = int(self.s.photons_per_spot)
        out = {vi: np.zeros((k, 3, cams[0].height * cams[0].width), np.float32) for vi in views}
        if k:
            d_c = h.points - proj.position
            dist = np.linalg.norm(d_c, axis=1)
            d_c /= dist[:, None]
            per_walk = max(1, _WALK_IMAGE_VALUES // (2 * len(cams) * cams[0].height * cams[0].width))
            for c in range(3):
                med = self.media[c]
                for s0 in range(0, k, per_walk):
                    s1 = min(k, s0 + per_walk)
                    hooks = CameraHooks(self.boundary, med, cams, 2 * (s1 - s0), self.s.connect_depth_mfp,
                                        self.s.connect_probability)
                    smp = beam_sampler(proj.position, d_c[s0:s1], dist[s0:s1], self.scene.beam_radius_mm, n_per,
                                       self.scene.has("beam_footprint"))
                    ir = self.scene.has("interreflection")
                    st = walk(RaySource(smp, (s1 - s0) * n_per, self.boundary, med, stochastic=ir), med,
                              self.boundary, self._rng(ai, c, s0), hooks, 2 * (s1 - s0), interreflection=ir,
                              kernel=self.s.kernel)
                    _merge(part, st)
                    img = hooks.images.reshape(s1 - s0, 2, len(cams), -1)
                    for j, vi in enumerate(views):
                        both = img[:, :, j]
                        out[vi][s0:s1, c] = both.sum(axis=1)
                        _noise(part, vi, c, both)
            part["photons"] += 3 * k * n_per
        part["seconds_frames"] += time.perf_counter() - t0
        return {f"v{vi:03d}": a for vi, a in out.items()}

    def response(self, vi: int) -> np.ndarray:
        """``(k, 3, H*W) float32`` radiance per mW of laser power of view ``vi``'s frames."""
        ai = self.poses[vi][1]
        views = self._angle(ai)
        resp = views.pop(vi)
        if not views:
            del self._cache[ai]
        return resp

    def lit_image(self, vi: int, cam: Camera, hit: np.ndarray, value_at_full_scale: float) -> np.ndarray:
        """The fully lit image ``(H, W, 3) float32`` (frame values) of view ``vi``; see the module docstring."""
        from ..lit_image import LIT_AMBIENT, LIT_EXPOSURE

        img = self._part(f"lit_v{vi:03d}", lambda part: {"img": self._light_lit(vi, cam, part)})["img"]
        H, W = cam.height, cam.width
        peak = float(img.max()) if img.size else 0.0
        val = img * (LIT_EXPOSURE * value_at_full_scale / peak) if peak > 0 else img
        floor = 2.0 * LIT_AMBIENT * LIT_EXPOSURE * value_at_full_scale * 0.5
        val[hit] = np.maximum(val[hit], floor)
        val[~hit] = 0.0
        return val.reshape(H, W, 3).astype(np.float32)

    def _light_lit(self, vi: int, cam: Camera, part: dict) -> np.ndarray:
        """:meth:`lit_image`'s light tracing: ``(H*W, 3) float64`` radiance; statistics into ``part``."""
        from ...specs import LightSpec
        from ..lit_image import LIT_LIGHT_OFFSET
        from .images import render_forward

        t0 = time.perf_counter()
        c = cam.center
        dist = float(np.linalg.norm(c - self.scene.mesh.vertices.mean(0)))
        side = cam.R[0] * LIT_LIGHT_OFFSET * dist
        up = -cam.R[1] * 0.1 * dist
        img = np.zeros((cam.height * cam.width, 3))
        n = max(1, int(self.s.lit_photons) // 2)
        for li, p in enumerate((c + side + up, c - side + up)):
            light = LightSpec(f"lit{li}", "point", np.full(3, dist * dist), position=p)
            for ch in range(3):
                m, _, st = render_forward(self.boundary, self.media[ch], cam, light, n, self._rng(vi, 100 + li, ch),
                                          n_batches=2, depth_mfp=self.s.connect_depth_mfp, kernel=self.s.kernel,
                                          connect_probability=self.s.connect_probability)
                _merge(part, st)
                img[:, ch] += m
        part["seconds_lit"] += time.perf_counter() - t0
        return img

    def info(self) -> dict:
        """The engine, its settings and noise estimates (for the truth folder's ``montecarlo.json``)."""
        noise = self.stats["noise"]
        return {"engine": "disco_core.simulate.montecarlo", "method": "light tracing with camera connections "
                "through the refractive boundary (laser frames, lit images)",
                "settings": self.s.to_dict(), "seed": self.seed, "eta": float(self.media[0].eta),
                "media": [{"channel": CHANNELS[m.channel], "sigma_s": m.sigma_s, "sigma_a": m.sigma_a, "g": m.g,
                           "majorant": m.majorant, "veins": len(m.veins)} for m in self.media],
                "photons": int(self.stats["photons"]), "walk": self.stats["walk"],
                "kernel": {"asked": self.s.kernel, "ran": dict(self.stats.get("kernels", {})),
                           "fallbacks": sorted(self.stats.get("fallbacks", ()))},
                "seconds_frames": round(self.stats["seconds_frames"], 3),
                "seconds_lit": round(self.stats["seconds_lit"], 3),
                "frame_noise": {"pixel_rel_se_rms_median": float(np.median([x["pixel_rel_se_rms"] for x in noise]))
                                if noise else None, "per_view_channel": noise}}


def render_eval_truth(scene, camera: Camera, lights, settings: MonteCarloSettings, seed: int,
                      boundary: MeshBoundary | None = None, parts: PartStore | None = None, key: str = "") -> dict:
    """Truth images of ``lights`` from ``camera``: ``{"images": (n_lights, H, W, 3) float32, "se": same,
    "coverage": (H, W), "seconds": float, "stats": dict}`` by camera-side path tracing (``image_spp``
    samples per pixel, ``batches`` batches). ``parts``: each colour is kept there as part ``KEY_cC``
    (:mod:`.checkpoint`); ``seconds`` counts the kept colours' own."""
    from .backward import render_backward

    b = boundary if boundary is not None else MeshBoundary(scene.mesh)
    parts = parts if parts is not None else PartStore(None)
    eta = scene.material.eta if scene.has("fresnel") else 1.0
    H, W = camera.height, camera.width
    imgs = np.zeros((len(lights), H * W, 3))
    ses = np.zeros((len(lights), H * W, 3))
    walk_stats: dict = {}
    seconds = 0.0
    for c in range(3):
        name = f"{key}_c{c}"
        got = parts.load(name)
        if got is None:
            t0 = time.perf_counter()
            med = Medium.from_field(scene.material, c, settings.g, eta)
            rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0xE7A1, c])
            m, s, st = render_backward(b, med, camera, lights, settings.image_spp, rng, n_batches=settings.batches,
                                       interreflection=scene.has("interreflection"),
                                       depth_mfp=settings.connect_depth_mfp, kernel=settings.kernel,
                                       connect_probability=settings.connect_probability)
            got = {"mean": m, "se": s}, {"walk": st.to_dict(), "seconds": time.perf_counter() - t0}
            parts.save(name, *got)
        arrays, part = got
        imgs[:, :, c], ses[:, :, c] = arrays["mean"], arrays["se"]
        seconds += part["seconds"]
        for k, v in part["walk"].items():
            walk_stats[k] = walk_stats.get(k, 0) + v
    return {"images": imgs.reshape(len(lights), H, W, 3).astype(np.float32),
            "se": ses.reshape(len(lights), H, W, 3).astype(np.float32), "coverage": coverage(b, camera),
            "seconds": seconds, "stats": walk_stats}


__all__ = ["MonteCarloCapture", "beam_sampler", "beam_offsets", "render_eval_truth"]
