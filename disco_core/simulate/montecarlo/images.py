"""Truth images under lights (paper §8): light tracing from the light with camera connections
(:func:`render_forward`) or path tracing from the camera (:func:`~.backward.render_backward`), per
channel, with standard errors from independent batches.

Which estimator, per light (measured in docs/montecarlo.md): the camera-side one spends its samples on
the pixels that are scored, so it is the default for every light type; light tracing is the
independent cross-check (and the only one for laser frames, where the source is a beam).
"""
from __future__ import annotations

import numpy as np

from ...geometry.frames import Camera
from .camera import CameraHooks
from .constants import CONNECT_DEPTH_MFP, N_BATCHES
from .lights import light_sampler
from .sources import RaySource
from .walk import WalkStats, walk


def render_forward(boundary, medium, camera: Camera, light, n_photons: int, rng: np.random.Generator,
                   occluders=(), n_batches: int = N_BATCHES, interreflection: bool = False,
                   depth_mfp: float = CONNECT_DEPTH_MFP, kernel: str | None = None,
                   connect_probability: float = 1.0, neighbours: int = 2) -> tuple[np.ndarray, np.ndarray, WalkStats]:
    """``(mean (H*W,), standard error (H*W,), stats)`` of one channel (``medium.channel``) under
    ``light`` by light tracing with ``n_photons`` photons in ``n_batches`` independent batches
    (``kernel``: :func:`~.walk.walk`'s)."""
    nb = max(1, int(n_batches))
    per = [n_photons // nb + (1 if b < n_photons % nb else 0) for b in range(nb)]
    samplers = [light_sampler(light, medium.channel, boundary, per[b] * nb, occluders, src=b) for b in range(nb)]
    state = {"b": 0, "left": list(per)}

    def sample(n, rng_):
        outs = []
        need = n
        while need > 0 and state["b"] < nb:
            b = state["b"]
            k = min(need, state["left"][b])
            outs.append(samplers[b](k, rng_))
            state["left"][b] -= k
            need -= k
            if state["left"][b] == 0:
                state["b"] += 1
        return tuple(np.concatenate([o[i] for o in outs]) for i in range(4))

    hooks = CameraHooks(boundary, medium, [camera], nb, depth_mfp, connect_probability, neighbours)
    stats = walk(RaySource(sample, int(n_photons), boundary, medium, stochastic=interreflection), medium, boundary,
                 rng, hooks, nb, interreflection=interreflection, kernel=kernel)
    imgs = hooks.images[:, 0, :]  # (nb, npix): each batch's photons carry weight / (per_b * nb)
    mean = imgs.sum(axis=0)
    est = imgs * nb * (np.asarray(per, float).sum() / nb) / np.asarray(per, float)[:, None]
    se = est.std(axis=0, ddof=1) / np.sqrt(nb) if nb > 1 else np.zeros_like(mean)
    return mean, se, stats


__all__ = ["render_forward"]
