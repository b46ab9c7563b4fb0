"""Relighting (paper §3 Eq. 1, §8): lights and irradiance, model relighting with F, images, evaluation.

- :mod:`.lights` — the model's light integration: irradiance with shadows and the light entering the
  surface for every light type of :mod:`disco_core.specs` (which defines the lights and reads light files);
- :mod:`.relight` — per-vertex radiosity ``B = F Phi`` and radiance towards a viewer; the full model
  (:func:`relight_full`: light map, local kernels, global term; §3.1, §8);
- :mod:`.lightmap` — irradiance on the atlas and its hat projection; :mod:`.local` — the kernels as
  sparse operators with the energy split against F;
- :mod:`.image` — Gouraud-shaded images of a relit model, EXR/PNG output, camera files;
- :mod:`.evaluate` — scores against the ground truth (imported on demand: it pulls in the
  simulator's truth renderer).
"""
from .image import camera_from_spec, load_camera, render_model_image, write_exr_image, write_preview
from ..specs.lights import load_lights
from .lights import irradiance
from .relight import Relit, radiance_towards, relight_full, relight_vertices

__all__ = ["load_lights", "irradiance", "relight_vertices", "relight_full", "Relit", "radiance_towards",
           "render_model_image", "camera_from_spec", "load_camera", "write_exr_image", "write_preview"]
