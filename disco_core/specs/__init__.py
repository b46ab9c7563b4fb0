"""Light and camera specifications (paper §3 Eq. 1, §8): what a light emits, where a camera looks.

Neutral ground between the model's renderer (:mod:`disco_core.render`) and the ground truth
(:mod:`disco_core.simulate`): both read the same lights and cameras from the same files, but each
integrates the light with its own code, so a bug in one cannot cancel in the comparison
(DESIGN.md "Ground truth and honesty"). This package imports neither of them.

- :mod:`.lights` — :class:`LightSpec`, the light types, light tables and light files;
- :mod:`.emission` — what a light emits: a spot's cone, an environment's radiance per direction, a beam's
  cross-section;
- :mod:`.environment_map` — equirectangular sky images (Blender's world mapping);
- :mod:`.projector` — a slide projector's frame, slide coordinates and slide values;
- :mod:`.check` — validation of lights against a mesh (a light inside a closed object is refused);
- :mod:`.cameras` — :class:`CameraSpec` and camera tables;
- :mod:`.reader` — typed access to TOML tables with errors naming the file and the key.
"""
from .cameras import CameraSpec, parse_camera_table
from .check import check_lights, inside_mesh
from .emission import (beam_axis, beam_profile, environment_cells, environment_image, environment_radiance, smoothstep,
                       spot_falloff)
from .lights import (DISTANT_TYPES, LIGHT_TYPES, POSITIONED_TYPES, SLIDE_PATTERNS, LightSpec, as_light_list,
                     light_names, load_lights, parse_light_table)
from .projector import load_slide, projector_frame, projector_transmission, slide_aspect, slide_uv, slide_value

__all__ = ["CameraSpec", "parse_camera_table", "LightSpec", "LIGHT_TYPES", "POSITIONED_TYPES", "DISTANT_TYPES",
           "SLIDE_PATTERNS", "parse_light_table", "load_lights", "light_names", "as_light_list", "check_lights",
           "inside_mesh", "environment_radiance", "environment_cells", "environment_image", "beam_axis", "beam_profile",
           "smoothstep", "spot_falloff", "projector_frame", "load_slide",
           "slide_aspect", "slide_uv", "slide_value", "projector_transmission"]
