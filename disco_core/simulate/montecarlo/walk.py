"""The volumetric random walk (paper §3 Eq. 1: the transport that the BSSRDF S stands for, simulated
instead of approximated; no diffusion anywhere).

Photons are walked as a structure of arrays, many at once, vectorised over photons:

- **free paths** by delta (Woodcock) tracking with the channel's majorant ``sigma_bar``: tentative
  collisions at rate ``sigma_bar``, real with probability ``sigma_t(x) / sigma_bar`` (Woodcock et al.
  1965; Novák et al. 2018, "Monte Carlo methods for volumetric light transport simulation", §5.2);
  a homogeneous medium has only real collisions;
- **collisions**: the weight is multiplied by the single-scattering albedo ``sigma_s / sigma_t``
  (survival biasing; the absorbed part ``w (1 - albedo)`` is tallied) and the direction is drawn from
  Henyey-Greenstein; the :class:`Hooks` see every real collision *before* the new direction
  (next-event connections to cameras or lights);
- **boundary**: a flight is checked against the boundary by a ray cast limited to its length (skipped
  when the flight is shorter than the safe distance); at a hit the smooth dielectric interface reflects
  with the exact Fresnel probability (total internal reflection included) or transmits: the photon
  leaves (Snell direction, the coating's ``tau``), the hooks' ``escape`` sees it, and with
  ``interreflection`` it is traced outside until it enters the object again or leaves the scene;
- **Russian roulette** on the weight (below ``RR_WEIGHT_MIN`` of its start, survival
  ``w / RR_WEIGHT_SURVIVE``, unbiased);
- **cracks** crossed by a flight segment multiply the weight by their transmission (absorbing disks).

A photon crossing the boundary from outside while counted inside (Embree is not watertight on every
edge) is a *leak*: it is killed and counted (``WalkStats.leaked``), never hidden; tests require 0 on
closed meshes. The source tops the batch up whenever it drains, so numpy works on large arrays until
the very end.

Estimator: the collision estimator with survival biasing; every quantity tallied is an unbiased
estimate (of radiance in the hooks, of escaping/absorbed power per source in :class:`WalkStats`).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .boundary import Hits
from .constants import (BATCH_PHOTONS, KERNEL_DEFAULT, KERNELS, MAX_STEPS, REFILL_FRACTION, RR_WEIGHT_MIN,
                        RR_WEIGHT_SURVIVE, SURFACE_EPS_MM)
from .medium import Medium
from .optics import fresnel_dielectric, hg_sample, reflect, refract

#: times an escaping photon is followed outside (interreflection) before it counts as gone
_MAX_OUTSIDE_BOUNCES = 8


@dataclass
class Photons:
    """A batch of photons inside the medium: ``pos, dir (n, 3)``, weight ``w (n,)`` (mW), its start
    weight ``w0 (n,)`` (roulette reference) and ``src (n,) int64`` (which source or image it serves)."""

    pos: np.ndarray
    dir: np.ndarray
    w: np.ndarray
    w0: np.ndarray
    src: np.ndarray

    def __len__(self) -> int:
        return len(self.w)

    def take(self, i) -> "Photons":
        return Photons(self.pos[i], self.dir[i], self.w[i], self.w0[i], self.src[i])

    @staticmethod
    def cat(parts: list["Photons"]) -> "Photons":
        parts = [p for p in parts if p is not None and len(p)]
        if not parts:
            return Photons.empty()
        return Photons(*(np.concatenate([getattr(p, k) for p in parts]) for k in ("pos", "dir", "w", "w0", "src")))

    @staticmethod
    def empty() -> "Photons":
        return Photons(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros(0, np.int64))


class Hooks:
    """What a walk tallies. Subclasses override what they need; every method gets global arrays."""

    def scatter(self, src, x, d_in, w, g, rng) -> None:
        """A real collision at ``x (n, 3)``: the photons travelled along ``d_in`` and carry ``w`` (mW,
        albedo applied) into a HG(``g``) lobe about ``d_in``."""

    def escape(self, src, y, d_out, w, face, rng) -> None:
        """Photons leave the object at ``y`` along ``d_out`` (outside), carrying ``w`` (mW)."""


@dataclass
class WalkStats:
    """Counters of one walk; ``escaped``/``absorbed`` are per source (mW)."""

    n_src: int
    escaped: np.ndarray = None
    absorbed: np.ndarray = None
    launched: int = 0
    steps: int = 0
    collisions: int = 0
    real_collisions: int = 0
    boundary_hits: int = 0
    ray_casts: int = 0
    leaked: int = 0
    truncated: int = 0
    roulette_killed: int = 0
    reentered: int = 0
    kernel: str = "numpy"  # which implementation walked ("numba": kernel.py)
    fallback: str | None = None  # why "numba" was asked for and numpy ran

    def __post_init__(self):
        self.escaped = np.zeros(self.n_src) if self.escaped is None else self.escaped
        self.absorbed = np.zeros(self.n_src) if self.absorbed is None else self.absorbed

    def merge(self, o: "WalkStats") -> "WalkStats":
        out = WalkStats(self.n_src, self.escaped + o.escaped, self.absorbed + o.absorbed)
        for k in ("launched", "steps", "collisions", "real_collisions", "boundary_hits", "ray_casts", "leaked",
                  "truncated", "roulette_killed", "reentered"):
            setattr(out, k, getattr(self, k) + getattr(o, k))
        out.kernel = self.kernel if self.kernel == o.kernel else "mixed"
        out.fallback = self.fallback or o.fallback
        return out

    def to_dict(self) -> dict:
        return {k: int(getattr(self, k)) for k in ("launched", "steps", "collisions", "real_collisions",
                                                    "boundary_hits", "ray_casts", "leaked", "truncated",
                                                    "roulette_killed", "reentered")}


def _tally(acc: np.ndarray, src: np.ndarray, w: np.ndarray) -> None:
    """``acc[src] += w`` (repeated indices add up); O(len(src)), not O(len(acc))."""
    if len(src):
        np.add.at(acc, src, w)


def enter(boundary, medium: Medium, o, d, w, src, rng, stochastic: bool = False,
          stats: WalkStats | None = None) -> Photons:
    """Light arriving from outside along rays ``o + t d`` (``w`` mW each, ``src`` its source) enters the
    object where the rays first hit it: the Fresnel-transmitted part (the weight times ``1 - R``, or,
    with ``stochastic``, all of it with probability ``1 - R`` and the reflected rest traced on outside:
    interreflection) refracts in, times the coating's ``tau``. Rays that miss carry nothing."""
    parts = []
    o, d, w, src = (np.asarray(a) for a in (o, d, w, src))
    for _ in range(_MAX_OUTSIDE_BOUNCES if stochastic else 1):
        if len(o) == 0:
            break
        h = boundary.intersect(o, d)
        if stats is not None:
            stats.ray_casts += len(o)
        i = np.flatnonzero(h.hit & (np.einsum("ij,ij->i", d, h.normal) < 0))
        if len(i) == 0:
            break
        y = o[i] + h.t[i, None] * d[i]
        n = h.normal[i]
        di, wi, si = d[i], w[i], src[i]
        if medium.eta != 1.0:
            R = fresnel_dielectric(np.einsum("ij,ij->i", di, n), medium.eta)
            if stochastic:
                refl = fresnel_choice(R, rng)
            else:
                wi = wi * (1.0 - R)
                refl = np.zeros(len(i), bool)
            t, _ = refract(di, n, medium.eta)
        else:
            refl = np.zeros(len(i), bool)
            t = di
        tau = medium.boundary_tau(y)
        wt = wi if tau is None else wi * tau  # the transmitted part crosses the coating
        go = ~refl & (wt > 0)
        parts.append(Photons(y[go] - n[go] * SURFACE_EPS_MM, t[go], wt[go], wt[go], si[go]))
        # reflected light goes on outside (stochastic only)
        r = np.flatnonzero(refl)
        o, d, w, src = y[r] + n[r] * SURFACE_EPS_MM, reflect(di[r], n[r]), wi[r], si[r]
    return Photons.cat(parts)


def fresnel_choice(R: np.ndarray, rng) -> np.ndarray:
    """Interreflection's entry: reflect (True) with probability ``R``, the reflected light traced on."""
    return rng.random(len(R)) < R


def reenter(boundary, medium: Medium, y, n, d_out, w, src, rng, stats: WalkStats) -> Photons:
    """Interreflection: light that left the object at ``y`` (facet normals ``n``) along ``d_out`` is traced
    outside and enters the object again where it hits it (Fresnel by choice, all bounces)."""
    return enter(boundary, medium, y + n * SURFACE_EPS_MM, d_out, w, src, rng, stochastic=True, stats=stats)


def walk(source, medium: Medium, boundary, rng: np.random.Generator, hooks: Hooks, n_src: int,
         interreflection: bool = False, batch: int = BATCH_PHOTONS, use_safe_distance: bool = True,
         progress: Callable[[int], None] | None = None, kernel: str | None = None) -> WalkStats:
    """Walk every photon that ``source`` emits until it is absorbed (roulette) or leaves the object.

    ``source.emit(n, rng) -> Photons`` gives up to ``n`` photons already inside (None or empty when it
    is exhausted). ``n_src``: number of source indices (per-source tallies). ``interreflection``: a
    photon that leaves is traced outside and enters again where it hits the object. ``kernel``: "numba"
    (default ``KERNEL_DEFAULT``; :mod:`.fast`, where it supports the boundary and hooks, else this numpy
    code, the reference, with ``WalkStats.fallback`` saying why) or "numpy". Returns the :class:`WalkStats`.
    """
    kernel = KERNEL_DEFAULT if kernel is None else kernel
    if kernel not in KERNELS:
        raise ValueError(f"kernel {kernel!r}: use one of {list(KERNELS)}")
    fallback = None
    if kernel == "numba":
        from .fast import fast_walk, unsupported

        fallback = unsupported(hooks, boundary, medium)
        if fallback is None:
            return fast_walk(source, medium, boundary, rng, hooks, n_src, interreflection, use_safe_distance, progress)
    stats = WalkStats(int(n_src))
    stats.fallback = fallback
    mu = medium.majorant
    eta = medium.eta
    g = medium.g
    act = Photons.empty()
    steps = np.zeros(0, np.int64)
    exhausted = False
    while True:
        if not exhausted and len(act) < REFILL_FRACTION * batch:
            new = source.emit(batch - len(act), rng)
            if new is None or len(new) == 0:
                exhausted = True
            else:
                stats.launched += len(new)
                act = Photons.cat([act, new])
                steps = np.concatenate([steps, np.zeros(len(new), np.int64)])
                if progress is not None:
                    progress(len(new))
        n = len(act)
        if n == 0:
            if exhausted:
                break
            continue
        stats.steps += 1
        stats.collisions += n
        pos, d, w = act.pos, act.dir, act.w
        s = rng.exponential(1.0 / mu, n)
        need = np.ones(n, bool) if not use_safe_distance else s >= boundary.safe_distance(pos)
        t_b = np.full(n, np.inf)
        face = np.full(n, -1, np.int64)
        normal = np.zeros((n, 3))
        ni = np.flatnonzero(need)
        if len(ni):
            h: Hits = boundary.intersect(pos[ni], d[ni], s[ni])
            stats.ray_casts += len(ni)
            t_b[ni], face[ni], normal[ni] = h.t, h.face, h.normal
        hb = face >= 0
        step_len = np.where(hb, t_b, s)
        new_pos = pos + step_len[:, None] * d
        cf = medium.crack_factor(pos, new_pos)
        if cf is not None:
            w = w * cf
        alive = w > 0
        # ---------------------------------------------------------------- collisions in the medium
        ci = np.flatnonzero(~hb & alive)
        if len(ci):
            x = new_pos[ci]
            if medium.homogeneous:
                real = ci
                alb = np.full(len(ci), medium.sigma_s / (medium.sigma_s + medium.sigma_a))
            else:
                ss, sa = medium.coefficients(x)
                st = ss + sa
                keep = rng.random(len(ci)) * mu < st
                real = ci[keep]
                alb = ss[keep] / st[keep]
            stats.real_collisions += len(real)
            if len(real):
                wr = w[real]
                _tally(stats.absorbed, act.src[real], wr * (1.0 - alb))
                wr = wr * alb
                w[real] = wr
                hooks.scatter(act.src[real], new_pos[real], d[real], wr, g, rng)
                d = d.copy()
                d[real] = hg_sample(d[real], g, rng)
        # ---------------------------------------------------------------- boundary
        bi = np.flatnonzero(hb & alive)
        if len(bi):
            stats.boundary_hits += len(bi)
            nb = normal[bi]
            cos = np.einsum("ij,ij->i", d[bi], nb)
            leak = cos <= 0.0
            if leak.any():
                stats.leaked += int(leak.sum())
                w[bi[leak]] = 0.0
                bi, nb, cos = bi[~leak], nb[~leak], cos[~leak]
            y = new_pos[bi]
            if eta != 1.0:
                R = fresnel_dielectric(cos, 1.0 / eta)
                refl = rng.random(len(bi)) < R
            else:
                refl = np.zeros(len(bi), bool)
            ri = bi[refl]
            d = d.copy()
            if len(ri):
                d[ri] = reflect(d[ri], nb[refl])
                new_pos[ri] = y[refl] - nb[refl] * SURFACE_EPS_MM
            ti = bi[~refl]
            if len(ti):
                yt, nt = y[~refl], nb[~refl]
                dt = refract(d[ti], nt, 1.0 / eta)[0] if eta != 1.0 else d[ti]
                wt = w[ti]
                tau = medium.boundary_tau(yt)
                if tau is not None:
                    wt = wt * tau
                _tally(stats.escaped, act.src[ti], wt)
                hooks.escape(act.src[ti], yt, dt, wt, face[ti], rng)
                w[ti] = 0.0
                if interreflection:
                    back = reenter(boundary, medium, yt, nt, dt, wt, act.src[ti], rng, stats)
                    if len(back):
                        stats.reentered += len(back)
                        _tally(stats.escaped, back.src, -back.w)  # it did not leave after all
                        act = Photons.cat([Photons(new_pos, d, w, act.w0, act.src), back])
                        steps = np.concatenate([steps, np.zeros(len(back), np.int64)])
                        new_pos, d, w = act.pos, act.dir, act.w
                        n = len(act)
        # ---------------------------------------------------------------- roulette, compaction
        low = (w > 0) & (w < RR_WEIGHT_MIN * act.w0)
        li = np.flatnonzero(low)
        if len(li):
            ws = RR_WEIGHT_SURVIVE * act.w0[li]
            surv = rng.random(len(li)) * ws < w[li]
            stats.roulette_killed += int((~surv).sum())
            w[li] = np.where(surv, ws, 0.0)
        steps = steps + 1
        over = steps >= MAX_STEPS
        if over.any():
            stats.truncated += int((over & (w > 0)).sum())
            w = np.where(over, 0.0, w)
        keep = w > 0
        act = Photons(new_pos[keep], d[keep], w[keep], act.w0[keep], act.src[keep])
        steps = steps[keep]
    return stats


__all__ = ["Photons", "Hooks", "WalkStats", "enter", "walk", "reenter", "fresnel_choice"]
