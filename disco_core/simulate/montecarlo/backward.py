"""Image formation from the camera (backward path tracing; paper §8: the truth images a relit model
is scored against).

Per pixel, ``spp`` rays jittered uniformly over the pixel's footprint (the same box filter as the
light-tracing images of :mod:`.camera`) hit the object, refract in with the Fresnel transmittance and
the coating (:func:`~.walk.enter`), and walk the medium with the same walk code as photons (importance
instead of power: the medium is reciprocal). The light is gathered

- from **positioned lights** (point, spot, projector) by a next-event connection at every real collision
  through the refractive boundary (:func:`~.connect.connect`, the generalised geometry term serves both
  directions), times the light's intensity towards the exit point;
- from **directional lights** by the refracted-beam connection (:func:`~.connect.connect_directional`);
- from **environment lights** where the path leaves the object: the exit direction's radiance when
  nothing (the object, an occluder) blocks it.

The radiance factors ``1/eta^2`` on the camera side and ``eta^2`` on the light side cancel, so the
path's weight starts at ``F_t tau`` and ends at the light's value. Standard errors come from
``n_batches`` independent batches (sample ``k`` of a pixel belongs to batch ``k mod n_batches``).
"""
from __future__ import annotations

import numpy as np

from ...geometry.frames import Camera
from .connect import connect, connect_directional, roulette
from .constants import CONNECT_DEPTH_MFP, N_BATCHES, SURFACE_EPS_MM
from .emission import POSITIONED, color, environment_radiance, intensity
from .walk import Hooks, WalkStats, enter, walk


class _Gather(Hooks):
    def __init__(self, boundary, medium, lights, channel, n_src, occluders, depth_mfp, connect_probability=1.0,
                 neighbours: int = 2):
        self.neighbours = int(neighbours)
        self.b, self.m, self.lights, self.c = boundary, medium, list(lights), int(channel)
        self.occ = [tuple(occluders.get(l.name, ())) if isinstance(occluders, dict) else tuple(occluders)
                    for l in self.lights]
        self.img = np.zeros((len(self.lights), n_src))
        self.depth = depth_mfp
        self.q0 = float(connect_probability)
        self.nee = [i for i, l in enumerate(self.lights) if l.type in POSITIONED or l.type == "directional"]
        self.env = [i for i, l in enumerate(self.lights) if l.type == "environment"]

    def scatter(self, src, x, d_in, w, g, rng):
        if not self.nee:
            return
        keep, q = roulette(self.b, self.m, x, rng, self.depth, self.q0)
        if not keep.size:
            return
        x, d_in, w, src = x[keep], d_in[keep], w[keep] / q, src[keep]
        for i in self.nee:
            l = self.lights[i]
            if l.type == "directional":
                con = connect_directional(self.b, self.m, x, d_in, g, np.asarray(l.direction, float), rng,
                                          self.occ[i], self.neighbours)
                le = np.full(len(con.row), color(l, self.c))
            else:
                con = connect(self.b, self.m, x, d_in, g, np.asarray(l.position, float), rng, self.occ[i],
                              self.neighbours)
                le = intensity(l, -con.out, self.c)
            if con.row.size:
                np.add.at(self.img[i], src[con.row], w[con.row] * con.value * le)

    def escape(self, src, y, d_out, w, face, rng):
        if not self.env:
            return
        _, nf = self.b.facet_planes(face)
        o = y + nf * SURFACE_EPS_MM
        free = ~self.b.intersect(o, d_out).hit
        for i in self.env:
            ok = free.copy()
            for occ in self.occ[i]:
                ok &= ~occ.intersect(o, d_out).hit
            val = np.where(ok, w * environment_radiance(self.lights[i], d_out, self.c), 0.0)
            np.add.at(self.img[i], src, val)


def render_backward(boundary, medium, camera: Camera, lights, spp: int, rng: np.random.Generator,
                    occluders=(), n_batches: int = N_BATCHES, interreflection: bool = False,
                    depth_mfp: float = CONNECT_DEPTH_MFP, kernel: str | None = None,
                    connect_probability: float = 1.0, neighbours: int = 2) -> tuple[np.ndarray, np.ndarray, WalkStats]:
    """Radiance images of one channel (``medium``) under ``lights`` from ``camera``: ``(mean (n_lights,
    H*W), standard error (n_lights, H*W), stats)`` in mW mm^-2 sr^-1. ``occluders``: a list for all
    lights or a dict light name -> list. ``kernel``: :func:`~.walk.walk`'s. ``connect_probability``: every
    real collision connects to the positioned and directional lights with this probability (weight 1/q).
    ``neighbours``: the refraction-path search (:func:`~.connect.connect`'s)."""
    H, W = camera.height, camera.width
    npix = H * W
    spp = int(spp)
    nb = max(1, min(int(n_batches), spp))
    # the pixels that see the object at all (any footprint sample would hit): test the pixel corners too
    o, d = camera.all_pixel_rays()
    state = {"k": 0}
    total = npix * spp

    def sample(n, rng_):
        k0 = state["k"]
        k = np.arange(k0, min(k0 + n, total))
        state["k"] = k0 + len(k)
        pix = k % npix
        s = k // npix
        u = (pix % W) + rng_.random(len(k)) - 0.5
        v = (pix // W) + rng_.random(len(k)) - 0.5
        oo, dd = camera.pixel_rays(np.column_stack([u, v]))
        return oo, dd, np.full(len(k), 1.0 / spp), (pix + npix * (s % nb)).astype(np.int64)

    class _Src:
        left = total

        def emit(self, n, rng_):
            out = []
            while state["k"] < total and sum(len(p) for p in out) < max(1, n // 2):
                oo, dd, ww, ss = sample(n, rng_)
                out.append(enter(boundary, medium, oo, dd, ww, ss, rng_))
            from .walk import Photons

            return Photons.cat(out) if out else None

    hooks = _Gather(boundary, medium, lights, getattr(medium, "channel", 0), npix * nb, occluders, depth_mfp,
                    connect_probability, neighbours)
    stats = walk(_Src(), medium, boundary, rng, hooks, npix * nb, interreflection=interreflection, kernel=kernel)
    per_batch = hooks.img.reshape(len(hooks.lights), nb, npix)
    counts = np.array([np.sum((np.arange(spp) % nb) == b) for b in range(nb)], float)  # samples per pixel and batch
    means_b = per_batch * (spp / counts)[None, :, None]  # each batch's own estimate of the pixel value
    mean = per_batch.sum(axis=1)
    se = means_b.std(axis=1, ddof=1) / np.sqrt(nb) if nb > 1 else np.zeros_like(mean)
    return mean, se, stats


__all__ = ["render_backward"]
