"""The Monte Carlo truth's scene keys (docs/scene.md, docs/montecarlo.md).

Top level ``truth = "montecarlo"`` (default ``"diffusion"``) selects this engine for ``disco simulate``;
``[material]`` gains ``g`` (Henyey-Greenstein anisotropy, ``sigma_s = sigma_s' / (1 - g)``, default
``G_DEFAULT`` = 0) and ``roughness`` (boundary roughness; only 0, the smooth dielectric, is implemented:
anything else is refused rather than silently ignored). ``[montecarlo]`` holds the engine's knobs,
each with a documented default (:data:`DEFAULTS`).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

from ...errors import SchemaError
from .constants import CONNECT_DEPTH_MFP, CONNECT_PROBABILITY, G_DEFAULT, G_MAX, KERNEL_DEFAULT, KERNELS, N_BATCHES

TRUTHS = ("diffusion", "montecarlo")


@dataclass(frozen=True)
class MonteCarloSettings:
    """``[montecarlo]``: photons per laser spot and colour, photons per lit image and colour, camera
    samples per pixel of an evaluation truth image, the connection roulette, batches, seed."""

    photons_per_spot: int = 4000
    lit_photons: int = 60000
    image_spp: int = 64
    connect_depth_mfp: float = CONNECT_DEPTH_MFP
    connect_probability: float = CONNECT_PROBABILITY
    batches: int = N_BATCHES
    seed: int | None = None  # None: the scene's seed
    eval_images: bool = True
    kernel: str = KERNEL_DEFAULT  # "numba" (compiled, kernel.py) or "numpy" (the reference); same estimators
    g: float = G_DEFAULT
    roughness: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)


DEFAULTS = MonteCarloSettings()


def _num(d: dict, key: str, default, where: str, lo=None, hi=None, integer=False):
    v = d.get(key, default)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise SchemaError(f"{key} must be a number, got {v!r}", where)
    if integer and float(v) != int(v):
        raise SchemaError(f"{key} must be a whole number, got {v!r}", where)
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise SchemaError(f"{key} = {v} outside [{lo}, {hi}]", where)
    return int(v) if integer else float(v)


def parse_truth(raw: dict, where: str) -> str:
    t = raw.get("truth", "diffusion")
    if t not in TRUTHS:
        raise SchemaError(f"truth = {t!r}", where, f"use one of {list(TRUTHS)} (a top-level key, before any table)")
    return str(t)


def parse_settings(raw: dict, where: str) -> MonteCarloSettings:
    """The ``[montecarlo]`` table and the MC keys of ``[material]`` of a parsed scene TOML."""
    mc = raw.get("montecarlo", {})
    mat = raw.get("material", {})
    if not isinstance(mc, dict):
        raise SchemaError("montecarlo must be a table", where)
    known = set(DEFAULTS.to_dict()) - {"g", "roughness"}
    unknown = sorted(set(mc) - known)
    if unknown:
        raise SchemaError(f"montecarlo: unknown keys {unknown}", where, f"known keys: {sorted(known)}")
    g = _num(mat, "g", G_DEFAULT, where + " [material]", lo=-G_MAX, hi=G_MAX)
    rough = _num(mat, "roughness", 0.0, where + " [material]", lo=0.0, hi=1.0)
    if rough != 0.0:
        raise SchemaError(f"material.roughness = {rough}: a rough (microfacet) boundary is not implemented in the "
                          "Monte Carlo truth", where, "use roughness = 0 (a smooth dielectric boundary)")
    d = DEFAULTS
    eval_images = mc.get("eval_images", d.eval_images)
    if not isinstance(eval_images, bool):
        raise SchemaError(f"montecarlo.eval_images must be true or false, got {eval_images!r}", where)
    kernel = mc.get("kernel", d.kernel)
    if kernel not in KERNELS:
        raise SchemaError(f"montecarlo.kernel = {kernel!r}", where, f"use one of {list(KERNELS)}")
    return MonteCarloSettings(
        photons_per_spot=_num(mc, "photons_per_spot", d.photons_per_spot, where, 1, 1e9, True),
        lit_photons=_num(mc, "lit_photons", d.lit_photons, where, 0, 1e10, True),
        image_spp=_num(mc, "image_spp", d.image_spp, where, 1, 1e6, True),
        connect_depth_mfp=_num(mc, "connect_depth_mfp", d.connect_depth_mfp, where, 0.0, 100.0),
        connect_probability=_num(mc, "connect_probability", d.connect_probability, where, 1e-6, 1.0),
        batches=_num(mc, "batches", d.batches, where, 2, 1000, True),
        seed=_num(mc, "seed", None, where, 0, 2**63 - 1, True), eval_images=eval_images, kernel=str(kernel), g=g,
        roughness=rough)


__all__ = ["TRUTHS", "MonteCarloSettings", "DEFAULTS", "parse_truth", "parse_settings"]
