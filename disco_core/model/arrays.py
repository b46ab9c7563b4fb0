"""A model bundle as the flat arrays a 3D application imports (paper §3.1: the hierarchical model's
mesh, atlas and textures; DESIGN.md: the Blender extension's Model panel).

:func:`load_model_arrays` opens a bundle (``F`` memory-mapped and never copied: it stays in the bundle,
referenced by path) and returns a :class:`ModelArrays`:

- the mesh: ``vertices (n, 3) float32`` mm in the turntable frame, ``faces (m, 3) int32``;
- ``corner_uv (3m, 2) float32``: the atlas uv of every face corner in face order (``uv[uv_faces]``),
  ``None`` for a schema-1 bundle without an atlas;
- ``point_attributes``, name -> ``(n,) float32`` per vertex: ``observed`` (fraction of the vertex's
  row of F that was measured, light leaving it), ``observed_in`` (fraction of its column, light
  entering it), ``lit`` (1 where the column had laser light), ``confidence`` (summed confidence of
  the measurements of its row);
- ``images``, name -> ``(S, S, 4) float32`` RGBA, row 0 = atlas row 0 (texel ``(i, j)`` at uv
  ``((j + 0.5) / S, (i + 0.5) / S)``: Blender's image rows also start at v = 0, so no flip), alpha 1:
  ``T_rho`` (RGB), ``correction`` (RGB), ``kernel_params_a`` = ``[alpha1, alpha2, c1_R, c1_G]`` and
  ``kernel_params_b`` = ``[c1_B, c2_R, c2_G, c2_B]`` (the layout of :mod:`.kernels` split in two),
  ``kernel_flags`` (the bit mask as a float in R, G = B = 0);
- ``info``: eta, F's shape/dtype/scale, atlas size, kernel size, schema version.

No value is changed: the arrays are the bundle's, only re-laid out (the extension's tests compare a
Blender import with :func:`disco_core.model.bundle.load_bundle` itself).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import SchemaError
from .bundle import Model, load_bundle

#: names of the per-vertex attributes, in the order a UI lists them
POINT_ATTRIBUTES = ("observed", "observed_in", "lit", "confidence")
#: image name -> (bundle texture, channels taken from it)
IMAGE_LAYOUT = {"T_rho": ("T_rho", (0, 1, 2)), "correction": ("correction", (0, 1, 2)),
                "kernel_params_a": ("kernel_params", (0, 1, 2, 3)), "kernel_params_b": ("kernel_params", (4, 5, 6, 7)),
                "kernel_flags": ("kernel_flags", (0,))}


@dataclass
class ModelArrays:
    """See the module docstring."""

    name: str
    path: Path
    vertices: np.ndarray
    faces: np.ndarray
    corner_uv: np.ndarray | None
    point_attributes: dict
    images: dict
    info: dict = field(default_factory=dict)


def _rgba(tex: np.ndarray, channels: tuple) -> np.ndarray:
    t = np.asarray(tex)
    t = t[..., None] if t.ndim == 2 else t
    S = t.shape[0]
    out = np.zeros((S, S, 4), np.float32)
    out[..., 3] = 1.0
    out[..., :len(channels)] = t[..., list(channels)].astype(np.float32)
    return out


def model_arrays(model: Model, name: str = "model", path: str | Path = "") -> ModelArrays:
    """The arrays of an in-memory :class:`~.bundle.Model` (``F`` is not read)."""
    mesh = model.mesh
    n = mesh.n_vertices
    obs = np.asarray(model.observed, bool)
    if obs.shape != (n, n):
        raise SchemaError(f"observed has shape {obs.shape}, expected ({n}, {n})", str(path))
    attrs = {"observed": obs.mean(1, dtype=np.float64).astype(np.float32),
             "observed_in": obs.mean(0, dtype=np.float64).astype(np.float32),
             "lit": np.asarray(model.lit, bool).astype(np.float32),
             "confidence": np.nan_to_num(np.asarray(model.confidence, np.float32), nan=0.0, posinf=0.0, neginf=0.0)}
    uv = None
    images = {}
    if model.atlas is not None:
        at = model.atlas
        if at.uv_faces.shape != (mesh.n_faces, 3):
            raise SchemaError(f"atlas uv_faces {at.uv_faces.shape} do not match the mesh's {mesh.n_faces} faces",
                              str(path), "re-run `disco process`")
        uv = np.ascontiguousarray(at.uv[at.uv_faces.reshape(-1)], np.float32)
        for key, (src, ch) in IMAGE_LAYOUT.items():
            tex = getattr(model, src)
            if tex is not None:
                images[key] = _rgba(tex, ch)
    F = model.F
    info = {"eta": float(model.eta), "F_shape": list(np.shape(F)), "F_dtype": str(np.asarray(F[:0, :0]).dtype),
            "F_scale": float(model.F_scale), "atlas_size": int(model.atlas.size) if model.atlas is not None else 0,
            "kernel_size": int(model.kernel_size), "schema_version": int(model.meta.get("schema_version", 1)),
            "has_local": bool(model.has_local)}
    return ModelArrays(str(name), Path(path), np.asarray(mesh.vertices, np.float32),
                       np.asarray(mesh.faces, np.int32), uv, attrs, images, info)


def load_model_arrays(path: str | Path) -> ModelArrays:
    """Open the bundle at ``path`` (``F`` memory-mapped, not copied) and return its arrays; the name is
    the folder's stem (``cow.disco`` -> ``cow``)."""
    p = Path(path)
    model = load_bundle(p, mmap=True)
    return model_arrays(model, p.stem if p.suffix == ".disco" else p.name, p.resolve())
