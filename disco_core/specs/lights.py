"""Light specifications: the light types, their keys and units, light tables and light files (paper §3
Eq. 1, §8: relighting under new illumination).

A light is defined by what it emits; how a renderer integrates that over a surface is the renderer's
business (the model's :mod:`disco_core.render.lights`, the ground truth's
:mod:`disco_core.simulate.truth_lights`). Types (``docs/scene.md`` documents every key):

- **point** (``position`` mm, ``intensity`` I mW/sr per channel): an isotropic point source;
- **spot**: a point light (``position``, ``intensity``) aimed at ``target`` with a cone of half angle
  ``cone_deg`` whose outer ``blend`` fraction (in cosine) is soft, :func:`~.emission.spot_falloff`
  (Blender/Cycles' falloff: ``spot_size = 2 cone_deg``, ``spot_blend = blend``);
- **directional** (``direction`` unit, the way the light *travels*; ``irradiance`` mW/mm^2 per
  channel on a surface facing it): a distant sun;
- **projector** (a slide projector, the paper's Figure 10): a point light (``position``,
  ``intensity`` at slide value 1) seen through a slide, aimed at ``target`` with ``up`` and the full
  horizontal field of view ``fov_deg``; the slide is a ``texture`` (PNG or EXR) or a ``pattern``
  (:data:`SLIDE_PATTERNS`); :mod:`.projector` defines the slide's coordinates and orientation;
- **environment** (a distant environment, Blender's world): radiance arriving from every direction
  ``w`` (unit, from the surface *towards* the sky),
  ``L(w) = radiance * exp(lobe_sharpness * (w . lobe_direction - 1))`` in mW mm^-2 sr^-1 per channel
  (:func:`~.emission.environment_radiance`). ``lobe_sharpness`` kappa >= 0 (default 0: a uniform sky,
  the "furnace" light; then a convex object's irradiance is ``pi * radiance`` everywhere);
  ``lobe_direction`` (unit, towards the bright part of the sky) is required when kappa > 0. The
  object shadows itself (a direction blocked by the object brings no light); nothing else occludes.
  With an ``image`` (an equirectangular EXR or HDR file, relative to the file that names it) the sky is
  that image instead: ``L(w) = strength * radiance * img(Rz(rotation_deg) w)``, ``radiance`` a tint
  (default white), ``strength`` >= 0 (default 1) and ``rotation_deg`` Blender's Mapping-node rotation
  about +Z (:mod:`.environment_map` defines the mapping; the lobe keys are refused with an image).
- **area** (Blender's area light): a flat Lambertian emitter centred at ``position`` (mm), shining along
  ``direction`` (unit, the way the light travels; or towards ``target``), ``shape`` ``"rectangle"``
  (``size_mm`` x ``size_y_mm`` along right x up, ``up`` default +Z, or +Y for a light shining straight up
  or down) or ``"disk"`` (diameters ``size_mm``,
  ``size_y_mm``: an ellipse), ``intensity`` I mW/sr per channel along its normal (``I cos`` at an angle;
  the light emits ``pi I`` in all). It casts soft shadows.
- **soft point, spot and sun lights**: ``radius_mm`` > 0 makes a point or spot light a sphere of that
  radius (Blender's *Radius*); ``angle_deg`` > 0 gives a directional light that angular diameter
  (Blender's sun *Angle*). Their irradiance is the ideal light's; their shadows are soft
  (:mod:`disco_core.render.lights` samples the light). The ground truth of a simulated scene knows
  ideal lights only: a scene that names an area light or a soft light is refused.
- **beam** (a laser pointer, the rig's own light, paper §3.2 and §4.1): a collimated Gaussian beam
  from ``position`` (mm) along ``direction`` (unit) or towards ``target``, of 1/e^2 radius
  ``radius_mm`` (>= 0; 0 is an infinitely thin ray) and ``power`` mW per channel. Its irradiance on a
  surface is the cross-section profile times the incidence cosine, ``E = P G(r) cos(theta)`` with
  ``G`` the normalised Gaussian of the distance ``r`` to the axis (:func:`~.emission.beam_profile`),
  and only the first surface the beam meets is lit. Collimated: the footprint does not grow with the
  distance, and the power entering the surface is ``P Ft_i`` wherever it lands.

Light files (TOML, for ``disco render``): ``[[lights]]`` tables, or a single light's keys at top
level, with the keys of a scene's ``[[evaluate.lights]]`` (:func:`parse_light_table`); a
projector's ``texture`` path is relative to the file that names it.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError, SchemaError
from ..tomlio import read_toml
from .reader import TableReader, unit_vector

#: light types; ``projector`` is a slide projector (a spot light with a texture, paper Figure 10),
#: ``environment`` a distant sky, ``beam`` a collimated laser beam (the rig's light)
LIGHT_TYPES = ("point", "spot", "directional", "projector", "environment", "beam", "area")
#: light types with a position (rejected inside a closed object)
POSITIONED_TYPES = ("point", "spot", "projector", "beam", "area")
#: shapes of an area light
AREA_SHAPES = ("rectangle", "disk")
#: light types at infinity: a direction the object does not block brings their light
DISTANT_TYPES = ("directional", "environment")
#: procedural slides of a projector and their parameters (defaults)
SLIDE_PATTERNS = {"edge": {"angle_deg": 0.0, "offset": 0.0}, "checker": {"cells": 8}}
#: largest lobe sharpness kappa an environment may have (a lobe about 1/sqrt(kappa) rad wide)
MAX_LOBE_SHARPNESS = 1.0e4


@dataclass(frozen=True)
class LightSpec:
    """A light for relighting. ``type`` is one of :data:`LIGHT_TYPES` (module docstring for the keys).

    point/spot/projector: ``position`` (mm), ``intensity`` in ``color`` (mW/sr per channel; for a
    projector at slide value 1); spot adds ``target``, ``cone_deg`` (half angle) and ``blend``
    (fraction of the cone that is soft). directional: ``direction`` (unit, pointing *from* the
    light), ``irradiance`` in ``color`` (mW/mm^2 per channel). environment: ``radiance`` in ``color``
    (mW mm^-2 sr^-1 per channel), ``lobe_direction`` (unit, towards the bright sky, or None) and
    ``lobe_sharpness`` (kappa >= 0; 0 is a uniform sky), or an ``image`` (absolute path of an
    equirectangular EXR/HDR) with ``strength`` and ``rotation_deg`` (about +Z). beam: ``position`` (the
    beam's origin, mm),
    ``direction`` (unit, the way the light travels; ``target`` too when the file gave one),
    ``radius_mm`` (1/e^2 radius), ``power`` in ``color`` (mW per channel). area: ``position``,
    ``direction`` (its normal, the way the light travels), ``up``, ``shape``, ``size_mm``, ``size_y_mm``,
    ``intensity`` in ``color`` (mW/sr along the normal). A point or spot light's ``radius_mm`` > 0 is a
    sphere light; a directional light's ``angle_deg`` > 0 its angular diameter (soft shadows).

    projector (a slide projector, :mod:`disco_core.specs.projector` documents the slide's
    orientation): ``target`` (a point on the axis), ``up`` (world direction that is up on the slide,
    default +Z; not parallel to the axis), ``fov_deg`` (full *horizontal* field of view; the
    vertical one follows from the slide's aspect ratio), and one slide: ``texture`` (absolute path
    of a PNG (sRGB) or EXR (linear) image; loaded once, then cached in ``_cache``) or ``pattern``
    (a key of :data:`SLIDE_PATTERNS`) with ``pattern_params`` (``edge``: ``angle_deg``, ``offset``;
    ``checker``: ``cells``; both: ``aspect`` = width / height, default 1).
    """

    name: str
    type: str
    color: np.ndarray  # (3,) intensity, irradiance or radiance per channel
    position: np.ndarray | None = None
    target: np.ndarray | None = None
    direction: np.ndarray | None = None
    cone_deg: float = 30.0
    blend: float = 0.1
    up: np.ndarray | None = None
    fov_deg: float = 30.0
    texture: str | None = None
    pattern: str | None = None
    pattern_params: dict = field(default_factory=dict)
    lobe_direction: np.ndarray | None = None
    lobe_sharpness: float = 0.0
    radius_mm: float = 0.0
    image: str | None = None
    strength: float = 1.0
    rotation_deg: float = 0.0
    angle_deg: float = 0.0
    shape: str = "rectangle"
    size_mm: float = 0.0
    size_y_mm: float = 0.0
    #: slide images loaded from ``texture`` (filled by :mod:`disco_core.specs.projector`, not compared)
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)


#: the largest intensity a light may have (mW/sr; beyond, relit radiances leave float32's range)
MAX_INTENSITY = 1e12


def _light(r: TableReader, base_dir: Path | None = None) -> LightSpec:
    name = str(r.get("name"))
    typ = str(r.get("type"))
    if typ not in LIGHT_TYPES:
        raise SchemaError(f"{r.prefix}type {typ!r} unknown", r.where, f"use one of {', '.join(LIGHT_TYPES)}")
    if typ == "directional":
        return LightSpec(name, typ, r.vec("irradiance", default=[1.0, 1.0, 1.0]),
                         direction=unit_vector(r.vec("direction"), r.where, r.prefix + "direction"),
                         angle_deg=r.num("angle_deg", 0.0, lo=0.0, hi=90.0))
    if typ == "environment":
        return _environment(r, name, base_dir)
    if typ == "beam":
        return _beam(r, name)
    pos = r.vec("position")
    color = r.vec("intensity", default=[1.0, 1.0, 1.0])
    if np.any(color < 0) or np.any(color > MAX_INTENSITY):
        raise SchemaError(f"{r.prefix}intensity {color.tolist()} outside [0, {MAX_INTENSITY:g}]", r.where,
                          "use intensities >= 0 (mW/sr) of a real lamp")
    if typ == "projector":
        return _projector(r, name, pos, color, base_dir)
    if typ == "area":
        return _area(r, name, pos, color)
    tgt = r.vec("target") if typ == "spot" else None
    if tgt is not None and np.linalg.norm(tgt - pos) < 1e-9:
        raise SchemaError(f"{r.prefix}target equals position", r.where, "aim the spot at a point away from it")
    radius = r.num("radius_mm", 0.0, lo=0.0, hi=1.0e4)
    if typ != "spot":
        return LightSpec(name, typ, color, position=pos, radius_mm=radius)
    return LightSpec(name, typ, color, position=pos, target=tgt, radius_mm=radius,
                     cone_deg=r.num("cone_deg", 30.0, lo=0.1, hi=89.9), blend=r.num("blend", 0.1, lo=0, hi=1))


def _area(r: TableReader, name: str, pos: np.ndarray, color: np.ndarray) -> LightSpec:
    """A ``type = "area"`` table (module docstring)."""
    if ("direction" in r.d) == ("target" in r.d):
        raise SchemaError(f"area light {name!r} needs exactly one of 'direction' and 'target'", r.where,
                          "give direction = [x, y, z] (the way the light shines) or target = [x, y, z]")
    if "target" in r.d:
        tgt = r.vec("target")
        if np.linalg.norm(tgt - pos) < 1e-9:
            raise SchemaError(f"{r.prefix}target equals position", r.where,
                              "aim the area light at a point away from it")
        d = (tgt - pos) / np.linalg.norm(tgt - pos)
    else:
        d = unit_vector(r.vec("direction"), r.where, r.prefix + "direction")
    given = "up" in r.d
    up = unit_vector(r.vec("up", default=[0.0, 0.0, 1.0]), r.where, r.prefix + "up")
    if not given and np.linalg.norm(np.cross(d, up)) < 1e-6:
        up = np.array([0.0, 1.0, 0.0])  # shining straight up or down: +Y is up on the light
    if np.linalg.norm(np.cross(d, up)) < 1e-6:
        raise SchemaError(f"{r.prefix}up {up.tolist()} is parallel to the area light's direction", r.where,
                          "give an 'up' across it, e.g. [0, 1, 0] for a light shining straight down")
    shape = str(r.get("shape", "rectangle"))
    if shape not in AREA_SHAPES:
        raise SchemaError(f"{r.prefix}shape {shape!r} unknown", r.where, f"use one of {', '.join(AREA_SHAPES)}")
    size = r.num("size_mm", lo=1e-3, hi=1e5)
    size_y = r.num("size_y_mm", size, lo=1e-3, hi=1e5)
    return LightSpec(name, "area", color, position=pos, direction=d, up=up, shape=shape, size_mm=size,
                     size_y_mm=size_y)


def _beam(r: TableReader, name: str) -> LightSpec:
    """A ``type = "beam"`` table: ``position``, one of ``direction`` / ``target``, ``radius_mm`` (default
    1 mm, the paper's ~2 mm beam), ``power`` (mW per channel, default 1)."""
    pos = r.vec("position")
    if ("direction" in r.d) == ("target" in r.d):
        raise SchemaError(f"beam light {name!r} needs exactly one of 'direction' and 'target'", r.where,
                          "give direction = [x, y, z] (the way the light travels) or target = [x, y, z]")
    tgt = None
    if "target" in r.d:
        tgt = r.vec("target")
        if np.linalg.norm(tgt - pos) < 1e-9:
            raise SchemaError(f"{r.prefix}target equals position", r.where, "aim the beam at a point away from it")
        d = (tgt - pos) / np.linalg.norm(tgt - pos)
    else:
        d = unit_vector(r.vec("direction"), r.where, r.prefix + "direction")
    power = r.vec("power", default=[1.0, 1.0, 1.0])
    if np.any(power < 0):
        raise SchemaError(f"{r.prefix}power {power.tolist()} is negative", r.where, "use powers >= 0 (mW)")
    return LightSpec(name, "beam", power, position=pos, target=tgt, direction=d,
                     radius_mm=r.num("radius_mm", 1.0, lo=0.0, hi=1.0e3))


def _environment(r: TableReader, name: str, base_dir: Path | None = None) -> LightSpec:
    """A ``type = "environment"`` table (module docstring): a lobe sky, or an image sky."""
    radiance = r.vec("radiance", default=[1.0, 1.0, 1.0])
    if np.any(radiance < 0):
        raise SchemaError(f"{r.prefix}radiance {radiance.tolist()} is negative", r.where,
                          "use radiances >= 0 (mW mm^-2 sr^-1)")
    if "image" in r.d:
        for k in ("lobe_sharpness", "lobe_direction"):
            if k in r.d:
                raise SchemaError(f"{r.prefix}{k}: an image environment has no lobe (light {name!r})", r.where,
                                  "give either image (with strength, rotation_deg) or the lobe keys")
        from .environment_map import ENV_IMAGE_SUFFIXES

        img = Path(str(r.get("image")))
        if img.suffix.lower() not in ENV_IMAGE_SUFFIXES:
            raise SchemaError(f"{r.prefix}image {str(img)!r} of light {name!r} is neither .exr nor .hdr", r.where,
                              "use an equirectangular OpenEXR or Radiance HDR file")
        if not img.is_absolute():
            img = (base_dir if base_dir is not None else Path.cwd()) / img
        if not img.is_file():
            raise SchemaError(f"environment image {str(img)!r} of light {name!r} not found", r.where,
                              "image paths are relative to the file that names them")
        return LightSpec(name, "environment", radiance, image=str(img),
                         strength=r.num("strength", 1.0, lo=0.0, hi=MAX_INTENSITY),
                         rotation_deg=r.num("rotation_deg", 0.0, lo=-3600.0, hi=3600.0))
    kappa = r.num("lobe_sharpness", 0.0, lo=0.0, hi=MAX_LOBE_SHARPNESS)
    lobe = None
    if "lobe_direction" in r.d:
        lobe = unit_vector(r.vec("lobe_direction"), r.where, r.prefix + "lobe_direction")
    elif kappa > 0:
        raise SchemaError(f"environment light {name!r} has lobe_sharpness = {kappa:g} but no lobe_direction",
                          r.where, "give lobe_direction = [x, y, z] (towards the bright sky), or lobe_sharpness = 0")
    return LightSpec(name, "environment", radiance, lobe_direction=lobe, lobe_sharpness=kappa)


def _projector(r: TableReader, name: str, pos: np.ndarray, color: np.ndarray, base_dir: Path | None) -> LightSpec:
    """A ``type = "projector"`` table (see :class:`LightSpec`); ``texture`` is resolved against ``base_dir``."""
    tgt = r.vec("target")
    axis = tgt - pos
    if np.linalg.norm(axis) < 1e-9:
        raise SchemaError(f"{r.prefix}target equals position", r.where, "aim the projector at a point away from it")
    up = unit_vector(r.vec("up", default=[0.0, 0.0, 1.0]), r.where, r.prefix + "up")
    if np.linalg.norm(np.cross(axis / np.linalg.norm(axis), up)) < 1e-6:
        raise SchemaError(f"{r.prefix}up {up.tolist()} is parallel to the projector's axis (target - position)",
                          r.where, "give an 'up' direction across the axis, e.g. [0, 1, 0] for a projector "
                          "looking straight down")
    fov = r.num("fov_deg", 30.0, lo=0.1, hi=170.0)
    has_tex, has_pat = "texture" in r.d, "pattern" in r.d
    if has_tex == has_pat:
        raise SchemaError(f"projector light {name!r} needs exactly one slide: 'texture' or 'pattern'", r.where,
                          f"texture = \"slide.png\" (PNG or EXR), or pattern = one of {sorted(SLIDE_PATTERNS)}")
    texture, pattern, params = None, None, {}
    if has_tex:
        tex = Path(str(r.get("texture")))
        if tex.suffix.lower() not in (".png", ".exr"):
            raise SchemaError(f"{r.prefix}texture {str(tex)!r} of light {name!r} is neither .png nor .exr", r.where)
        if not tex.is_absolute():
            tex = (base_dir if base_dir is not None else Path.cwd()) / tex
        if not tex.is_file():
            raise SchemaError(f"slide texture {str(tex)!r} of projector light {name!r} not found", r.where,
                              "texture paths are relative to the file that names them")
        texture = str(tex)
        if "aspect" in r.d:
            raise SchemaError(f"{r.prefix}aspect: a texture slide takes its aspect from the image", r.where)
    else:
        pattern = str(r.get("pattern"))
        if pattern not in SLIDE_PATTERNS:
            raise SchemaError(f"{r.prefix}pattern {pattern!r} unknown", r.where, f"use one of {sorted(SLIDE_PATTERNS)}")
        dflt = SLIDE_PATTERNS[pattern]
        if pattern == "edge":
            params = {"angle_deg": r.num("angle_deg", dflt["angle_deg"], lo=-360.0, hi=360.0),
                      "offset": r.num("offset", dflt["offset"], lo=-1.0, hi=1.0)}
        else:
            params = {"cells": int(r.num("cells", dflt["cells"], lo=1, hi=4096))}
        params["aspect"] = r.num("aspect", 1.0, lo=0.01, hi=100.0)
    return LightSpec(name, "projector", color, position=pos, target=tgt, up=up, fov_deg=fov, texture=texture,
                     pattern=pattern, pattern_params=params)


def parse_light_table(d: dict, where: str, base_dir: str | Path | None = None, prefix: str = "",
                      other_keys: tuple = ()) -> LightSpec:
    """One light from a TOML table (a scene's ``[[evaluate.lights]]``, a light file's ``[[lights]]``).
    ``base_dir``: the folder a projector's relative ``texture`` path is resolved against (the TOML
    file's folder; default: the working directory). Raises ``SchemaError`` naming ``where`` and the key
    (``prefix`` + key, e.g. ``evaluate.lights[0].``), also for a key this light type does not read
    (``other_keys``: keys the caller reads itself, e.g. a scene light's ``camera``)."""
    if not isinstance(d, dict):
        raise SchemaError("a light must be a table", where)
    r = TableReader(d, where, prefix)
    light = _light(r, None if base_dir is None else Path(base_dir))
    c = np.asarray(light.color, np.float64)
    if c.shape != (3,) or np.any(c < 0) or np.any(c > MAX_INTENSITY):
        raise SchemaError(f"{prefix}{light.name!r}'s {light.type} light colour {c.tolist()} outside "
                          f"[0, {MAX_INTENSITY:g}]", where, "give three values >= 0 per channel")
    r.used.update(other_keys)
    r.refuse_unread(f"a {light.type} light")
    return light


def load_lights(path: str | Path) -> list[LightSpec]:
    """Read a light TOML file: ``[[lights]]`` tables or one light at top level -> ``list[LightSpec]``.

    Raises ``SchemaError``/``InputError`` naming the file on a missing file, bad TOML, unknown
    light type, missing keys or repeated names.
    """
    path = Path(path)
    where = str(path)
    raw = read_toml(path, "light file", "check the path given to --lights")
    if "lights" in raw:
        tables = raw["lights"]
        if not isinstance(tables, list) or not tables or not all(isinstance(t, dict) for t in tables):
            raise SchemaError("'lights' must be a non-empty array of tables ([[lights]])", where)
        lights = [parse_light_table(t, f"{where} [[lights]][{i}]", path.parent) for i, t in enumerate(tables)]
    elif "type" in raw:
        lights = [parse_light_table(raw, where, path.parent)]
    else:
        raise SchemaError("no lights found", where, "add [[lights]] tables with name, type, ...")
    names = [l.name for l in lights]
    if len(set(names)) != len(names):
        raise SchemaError(f"light names repeat: {names}", where, "give every light its own name")
    return lights


def is_soft(l: LightSpec) -> bool:
    """Does ``l`` cast soft shadows (an area light, a point or spot light with a radius, a sun with an angle)?"""
    return l.type == "area" or (l.type in ("point", "spot") and float(l.radius_mm) > 0) or \
        (l.type == "directional" and float(l.angle_deg) > 0)


def as_light_list(lights) -> list[LightSpec]:
    """``lights`` (one LightSpec or an iterable of them) as a list; ``InputError`` for anything else."""
    if isinstance(lights, LightSpec):
        return [lights]
    lights = list(lights)
    if not all(isinstance(l, LightSpec) for l in lights):
        raise InputError("lights must be LightSpec objects", fix="load them with load_lights() or load_scene()")
    return lights


def light_names(lights) -> list[str]:
    """Names of ``lights`` (a LightSpec or a list) in order."""
    return [l.name for l in as_light_list(lights)]


__all__ = ["LightSpec", "LIGHT_TYPES", "POSITIONED_TYPES", "DISTANT_TYPES", "SLIDE_PATTERNS", "MAX_LOBE_SHARPNESS",
           "AREA_SHAPES", "is_soft",
           "parse_light_table", "load_lights", "as_light_list", "light_names"]
