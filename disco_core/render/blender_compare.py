"""Comparing renders of a relit model with a Cycles twin and the ground truth (paper §8: relit
images against reality; DESIGN.md "Ground truth and honesty"). No ``bpy`` here: the Blender extension
renders and hands the images over as arrays.

- :func:`read_layers`: a Cycles multilayer EXR -> pass name -> ``(H, W, C) float32`` (row 0 = top);
  :func:`subsurface_part`: the twin's light that went through the surface, ``(Diffuse Direct +
  Diffuse Indirect) x Diffuse Color`` (Cycles 4+ books subsurface scattering as diffuse; the
  specular reflection of the twin's surface, which a DISCO model does not carry, is left out);
- :func:`write_comparison`: float RGB EXRs of every render, PNG previews at one exposure, a
  side-by-side image and ``compare.json`` with relative RMSE, PSNR and mean ratio of each pair
  (:func:`disco_core.render.evaluate.image_metrics`) over the pixels every render covers;
- :func:`truth_scene_path`: the scene file of the model's capture truth (``CAPTURE.truth/`` beside
  the capture the bundle's provenance names), if it exists.

The side-by-side image: top row the renders (DISCO relit | Cycles twin | truth, when there is one),
bottom row each render's relative error ``|a - ref| / ref`` against the reference (the truth, or else
the twin), black 0 to white 50 %. PNGs are tone-mapped with :func:`disco_core.render.image.tonemap`
and written by :func:`write_png` (zlib, no imaging library: Blender's Python has none).
"""
from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path

import numpy as np

from ..constants import COMPARE_MIN_ALPHA, EPS_DIV
from ..errors import FrameError, InputError
from ..fsutil import atomic_write_bytes, atomic_write_json
from .evaluate import image_metrics
from .image import exposure_for, tonemap, write_exr_image

#: display order of the renders a comparison knows (others follow in the order given)
ORDER = ("relit", "twin", "truth", "disco", "dipole", "twin_combined")
#: the relative error shown as white in the error maps
ERROR_WHITE = 0.5


#: Blender 4.2 writes the passes of a multilayer EXR under short names; later versions under these
_SHORT_PASS_NAMES = {"DiffDir": "Diffuse Direct", "DiffInd": "Diffuse Indirect", "DiffCol": "Diffuse Color",
                     "GlossDir": "Glossy Direct", "GlossInd": "Glossy Indirect", "GlossCol": "Glossy Color"}


def read_layers(path: str | Path) -> dict[str, np.ndarray]:
    """The passes of a Cycles multilayer EXR: ``{"Combined": (H, W, 4), "Diffuse Direct": (H, W, 3),
    ...}`` float32, row 0 the top of the image (view layer prefix removed; Blender 4.2's short pass names,
    ``DiffDir`` etc., read as the long ones). Raises ``FrameError``."""
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise FrameError("render not found", str(path), "render again")
    out: dict[str, np.ndarray] = {}
    try:
        with OpenEXR.File(str(path), separate_channels=False) as f:
            for part in f.parts:
                for name, ch in part.channels.items():
                    a = np.asarray(ch.pixels, np.float32)
                    key = name.split(".", 1)[-1]
                    out[_SHORT_PASS_NAMES.get(key, key)] = a if a.ndim == 3 else a[..., None]
    except (OSError, RuntimeError, ValueError) as exc:
        raise FrameError(f"unreadable EXR: {exc}", str(path)) from exc
    if not out:
        raise FrameError("the EXR holds no channels", str(path))
    return {k: np.where(np.isfinite(v), v, 0.0).astype(np.float32) for k, v in out.items()}


def subsurface_part(layers: dict) -> np.ndarray:
    """``(H, W, 3)``: ``(Diffuse Direct + Diffuse Indirect) x Diffuse Color`` of :func:`read_layers`'
    passes (missing Indirect counts as 0). Raises ``InputError`` when Direct or Color is missing."""
    for k in ("Diffuse Direct", "Diffuse Color"):
        if k not in layers:
            raise InputError(f"the render has no '{k}' pass", "compare", "enable the diffuse passes")
    d = layers["Diffuse Direct"][..., :3].astype(np.float64)
    if "Diffuse Indirect" in layers:
        d = d + layers["Diffuse Indirect"][..., :3]
    return (d * layers["Diffuse Color"][..., :3]).astype(np.float32)


def write_png(path: str | Path, rgb8) -> Path:
    """Write ``(H, W, 3) uint8`` as an 8-bit RGB PNG (zlib), atomically."""
    a = np.ascontiguousarray(rgb8, np.uint8)
    if a.ndim != 3 or a.shape[2] != 3:
        raise InputError(f"image has shape {a.shape}, expected (H, W, 3) uint8", str(path))
    h, w = a.shape[:2]
    raw = np.concatenate([np.zeros((h, 1), np.uint8), a.reshape(h, w * 3)], axis=1).tobytes()  # filter 0 per row

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)) + \
        chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b"")
    atomic_write_bytes(path, png)
    return Path(path)


def error_image(image, reference, mask) -> np.ndarray:
    """``(H, W, 3) uint8`` grey map of ``|image - reference| / reference`` (channel mean, relative to
    the reference's mean brightness where that is dark), black = 0, white = :data:`ERROR_WHITE`."""
    a = np.asarray(image, np.float64).mean(-1)
    r = np.asarray(reference, np.float64).mean(-1)
    m = np.asarray(mask, bool)
    floor = 0.05 * (float(r[m].mean()) if m.any() else 0.0) + EPS_DIV
    e = np.where(m, np.abs(a - r) / np.maximum(r, floor), 0.0)
    g = np.round(np.clip(e / ERROR_WHITE, 0.0, 1.0) * 255.0).astype(np.uint8)
    return np.repeat(g[..., None], 3, axis=2)


def side_by_side(rows: list[list[np.ndarray]], gap: int = 2) -> np.ndarray:
    """Tile ``(H, W, 3) uint8`` images (all one size) in rows, ``gap`` pixels of dark grey between."""
    tiles = [t for r in rows for t in r]
    if not tiles:
        raise InputError("nothing to tile", "compare")
    h, w = tiles[0].shape[:2]
    ncol = max(len(r) for r in rows)
    out = np.full((len(rows) * (h + gap) - gap, ncol * (w + gap) - gap, 3), 40, np.uint8)
    for i, r in enumerate(rows):
        for j, t in enumerate(r):
            if t.shape[:2] != (h, w):
                raise InputError(f"tile {i},{j} is {t.shape[:2]}, expected {(h, w)}", "compare")
            out[i * (h + gap):i * (h + gap) + h, j * (w + gap):j * (w + gap) + w] = t
    return out


def coverage_mask(masks) -> np.ndarray:
    """Pixels every render covers: the AND of boolean masks or alpha images (alpha >=
    :data:`~disco_core.constants.COMPARE_MIN_ALPHA`)."""
    out = None
    for m in masks:
        m = np.asarray(m)
        b = m >= COMPARE_MIN_ALPHA if m.dtype.kind == "f" else m.astype(bool)
        out = b if out is None else (out & b)
    if out is None:
        raise InputError("no masks", "compare")
    return out


def write_comparison(out_dir: str | Path, renders: dict, mask, units: str = "", info: dict | None = None) -> dict:
    """Write a comparison of ``renders`` (name -> ``(H, W, 3)`` radiance, one unit; names as in
    :data:`ORDER`) over ``mask (H, W) bool`` into ``out_dir``: ``<name>.exr``, ``<name>.png``,
    ``side_by_side.png`` and ``compare.json`` (returned as a dict: ``metrics`` per pair
    ``"<image>_vs_<reference>"``, ``files``, ``reference``, ``exposure``, ``units``, ``n_pixels`` and
    ``info``). Pairs: relit vs twin, relit vs disco (the node against disco_core's own image), and,
    with a truth, every render vs the truth and the twin vs the dipole (the exact rendering of the
    fitted material: what the twin should reproduce)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    mask = np.asarray(mask, bool)
    names = [n for n in ORDER if n in renders] + [n for n in renders if n not in ORDER]
    imgs = {}
    for n in names:
        a = np.asarray(renders[n], np.float32)
        if a.shape != mask.shape + (3,):
            raise InputError(f"render {n!r} has shape {a.shape}, expected {mask.shape + (3,)}", "compare")
        imgs[n] = np.where(np.isfinite(a), a, 0.0).astype(np.float32)
    ref = "truth" if "truth" in imgs else ("twin" if "twin" in imgs else names[0])
    pairs = [("relit", "twin"), ("relit", "disco"), ("twin_combined", "twin")]
    if "truth" in imgs:
        pairs += [(n, "truth") for n in names if n != "truth"] + [("twin", "dipole")]
    metrics = {f"{a}_vs_{b}": image_metrics(imgs[a], imgs[b], mask) for a, b in pairs if a in imgs and b in imgs}
    ex = exposure_for(imgs[ref], mask)
    files = {}
    for n, a in imgs.items():
        write_exr_image(out / f"{n}.exr", a)
        write_png(out / f"{n}.png", tonemap(a, None, ex)[0])
        files[n] = [f"{n}.exr", f"{n}.png"]
    top = [n for n in ("relit", "twin", "truth") if n in imgs]
    row1 = [tonemap(imgs[n], None, ex)[0] for n in top]
    row2 = [error_image(imgs[n], imgs[ref], mask) for n in top if n != ref]
    write_png(out / "side_by_side.png", side_by_side([row1, row2] if row2 else [row1]))
    files["side_by_side"] = ["side_by_side.png"]
    report = {"metrics": metrics, "reference": ref, "exposure": float(ex), "units": units,
              "n_pixels": int(mask.sum()), "side_by_side": {"top": top, "bottom": [f"|{n} - {ref}| / {ref}"
                                                                                  for n in top if n != ref],
                                                            "error_white": ERROR_WHITE},
              "files": files, "info": info or {}}
    atomic_write_json(out / "compare.json", json.loads(json.dumps(report, default=_plain)))
    return report


def _plain(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON: {type(x).__name__}")


def truth_scene_path(bundle_path: str | Path, meta: dict) -> Path | None:
    """The ground-truth scene file of a bundle made from a simulated capture: ``provenance.capture`` +
    ``.truth/`` + the ``scene_file`` its ``truth.json`` names; None when any part is missing."""
    cap = (meta.get("provenance") or {}).get("capture")
    if not cap:
        return None
    cap = Path(cap)
    if not cap.is_absolute():
        cap = Path(bundle_path).parent / cap
    tj = Path(str(cap) + ".truth") / "truth.json"
    try:
        name = json.loads(tj.read_text()).get("scene_file")
    except (OSError, ValueError):
        return None
    p = tj.parent / str(name) if name else None
    return p if p is not None and p.is_file() else None


__all__ = ["read_layers", "subsurface_part", "write_png", "error_image", "side_by_side", "coverage_mask",
           "write_comparison", "truth_scene_path", "ORDER", "ERROR_WHITE"]
