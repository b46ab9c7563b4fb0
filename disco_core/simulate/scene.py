"""The scene file (TOML) of the virtual rig: mesh, material field, rig, effects, evaluation set.

Schema (``docs/scene.md`` documents every key; :func:`load_scene` validates and raises
``SchemaError`` naming the file and the key)::

    schema_version = 1
    name = "cow"
    notes = "..."                       # e.g. why the demo grid is coarser than a real rig's

    [mesh]       path (relative to the scene file, or "package:spot.ply"), unit, up, target_size_mm, center
    [material]   base = "marble" | {sigma_s_prime=[..], sigma_a=[..]}, eta
    [[material.veins]]   material, direction, period_mm, width_mm, warp_mm, warp_direction, warp_period_mm
    [[material.patches]] center, radius_mm, transmission=[r,g,b], edge_mm
    [[material.cracks]]  point, normal, radius_mm, transmission
    [rig]        turntable_deg = [...], frame_storage = "half", frame_compression = "rle"
    [rig.camera] width, height, fov_x_deg
    [[rig.cameras]]  position (lab frame, mm), target
    [rig.projector]  position, target, grid_step_mm (spot spacing on the object), beam_radius_mm
    [rig.lasers]     power_mw = [10, 10, 10], wavelength_nm = [635, 532, 476]
    [rig.camera_model] full_scale (radiance at clipping), dynamic_range_db = 120, read_noise (fraction of
                       the 120 dB floor), photons_at_full_scale
    [rig.drift]      amplitude (relative), period_s
    effects = ["fresnel", "beam_footprint", ...]   # only these are simulated
    [[evaluate.lights]]  name, type = point|spot|directional|projector|environment, position/direction,
                         target, intensity/irradiance, cone_deg, blend; projector: up, fov_deg, texture or
                         pattern = "edge" (angle_deg, offset) | "checker" (cells), aspect; environment:
                         radiance, lobe_direction, lobe_sharpness (parsed by disco_core.specs.lights)
    [evaluate.lights.camera]  optional per-light camera (keys of [evaluate.camera]): the light is
                         scored from it instead of [evaluate.camera]
    [evaluate.camera]    position, target, width, height, fov_x_deg

All positions are millimetres. The lab frame coincides with the world (turntable) frame at
turntable angle 0. Lights and cameras are :mod:`disco_core.specs` (shared with the model's renderer);
this module reads the rest.
"""
from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from ..constants import ETA_DEFAULT, LASER_WAVELENGTHS_NM
from ..errors import SchemaError
from ..geometry.mesh import Mesh, load_mesh
from ..optics.dipole import JENSEN_2001, Material
from ..specs.cameras import CameraSpec, camera_spec
from ..specs.lights import LightSpec, is_soft, parse_light_table
from ..specs.reader import TableReader, unit_vector
from .material_field import Crack, MaterialField, Patch, Veins
from .montecarlo.settings import parse_settings, parse_truth

#: the shipped data package, named relative to this one (inside the Blender extension the top package is
#: ``bl_ext.<repository>.disco.disco_core``, not ``disco_core``)
_DATA_PACKAGE = __package__.rsplit(".", 1)[0] + ".data"

SCHEMA_VERSION = 1
#: every effect the virtual rig knows; a scene lists the ones to simulate
KNOWN_EFFECTS = ("fresnel", "beam_footprint", "specular", "shot_noise", "read_noise", "dynamic_range",
                 "laser_drift", "interreflection")


@dataclass(frozen=True)
class CameraModel:
    """The HDR camera: radiance ``full_scale`` clips; ``dynamic_range_db`` below it is the floor."""

    full_scale: float = 20.0
    dynamic_range_db: float = 120.0
    read_noise: float = 1.0  # standard deviation in units of the floor
    photons_at_full_scale: float = 1e7
    value_at_full_scale: float = 1000.0  # stored frame value of a clipped pixel

    @property
    def floor(self) -> float:
        """Radiance of the smallest resolved step."""
        return self.full_scale * 10.0 ** (-self.dynamic_range_db / 20.0)

    @property
    def value_per_radiance(self) -> float:
        return self.value_at_full_scale / self.full_scale


@dataclass
class Scene:
    path: Path
    name: str
    notes: str
    mesh: Mesh
    material: MaterialField
    turntable_deg: list[float]
    camera: CameraSpec  # intrinsics template (width, height, fov) — positions are in `cameras`
    cameras: list[CameraSpec]
    projector_position: np.ndarray
    projector_target: np.ndarray
    grid_step_mm: float
    beam_radius_mm: float
    laser_power_mw: np.ndarray  # (3,)
    laser_wavelength_nm: np.ndarray  # (3,)
    camera_model: CameraModel
    drift_amplitude: float
    drift_period_s: float
    effects: tuple[str, ...]
    eval_lights: list[LightSpec]
    eval_camera: CameraSpec | None
    frame_storage: str = "half"
    frame_compression: str = "rle"
    seed: int = 0
    raw: dict = field(default_factory=dict)
    #: per-light cameras (``[evaluate.lights.camera]``) by light name; other lights use ``eval_camera``
    eval_light_cameras: dict = field(default_factory=dict)
    #: the ground truth ``disco simulate`` renders from: "diffusion" (the material field's R_d) or
    #: "montecarlo" (volumetric Monte Carlo, :mod:`disco_core.simulate.montecarlo`)
    truth: str = "diffusion"
    #: the Monte Carlo engine's settings (``[montecarlo]``, ``[material] g``), always parsed and validated
    montecarlo: object = None

    def has(self, effect: str) -> bool:
        return effect in self.effects

    def camera_for(self, light_name: str) -> CameraSpec | None:
        """The camera a held-out light is scored from: its own ``[evaluate.lights.camera]`` if it has
        one, else ``[evaluate.camera]`` (None if neither)."""
        return self.eval_light_cameras.get(light_name, self.eval_camera)


# ---------------------------------------------------------------------------------------------- parsing

def _material(spec, where: str, key: str, eta: float) -> Material:
    if isinstance(spec, str):
        if spec.lower() not in JENSEN_2001:
            raise SchemaError(f"{key}: unknown material {spec!r}", where, f"use one of {sorted(JENSEN_2001)}")
        return Material.named(spec, eta)
    if isinstance(spec, dict):
        r = TableReader(spec, where, f"{key}.")
        ss, sa = r.vec("sigma_s_prime"), r.vec("sigma_a")
        if np.any(ss <= 0) or np.any(sa <= 0):
            raise SchemaError(f"{key}: coefficients must be positive (mm^-1)", where)
        return Material(ss, sa, eta, str(spec.get("name", "custom")))
    raise SchemaError(f"{key} must be a material name or a table of coefficients", where)


def _resolve_mesh_path(p: str, scene_dir: Path, where: str) -> Path:
    if p.startswith("package:"):
        return Path(str(resources.files(_DATA_PACKAGE).joinpath(p.split(":", 1)[1])))
    q = Path(p)
    return q if q.is_absolute() else (scene_dir / q)


#: the keys of every table of a scene file (the realism and Monte Carlo tables check their own; the
#: evaluation lights are checked by their parser; [rig.reference] by the drift reference tile): an unknown
#: key is refused with the nearest known one, so a typo like ``fov_x_dg`` never goes unnoticed
SCENE_KEYS = {
    "": {"schema_version", "name", "notes", "seed", "truth", "effects", "mesh", "material", "rig", "evaluate",
         "montecarlo", "realism"},
    "mesh": {"path", "unit", "scale", "up", "center", "target_size_mm", "subdivide"},
    "material": {"base", "eta", "veins", "patches", "cracks", "g", "roughness"},
    "material.veins": {"material", "direction", "period_mm", "width_mm", "warp_mm", "warp_direction",
                       "warp_period_mm", "strength"},
    "material.patches": {"center", "radius_mm", "transmission", "edge_mm"},
    "material.cracks": {"point", "normal", "radius_mm", "transmission"},
    "rig": {"camera", "cameras", "turntable_deg", "projector", "lasers", "camera_model", "drift", "frame_storage",
            "frame_compression", "reference"},
    "rig.camera": {"width", "height", "fov_x_deg", "target"},
    "rig.cameras": {"position", "target", "width", "height", "fov_x_deg"},
    "rig.projector": {"position", "target", "grid_step_mm", "beam_radius_mm"},
    "rig.lasers": {"power_mw", "wavelength_nm"},
    "rig.camera_model": {"full_scale", "dynamic_range_db", "read_noise", "photons_at_full_scale"},
    "rig.drift": {"amplitude", "period_s", "reference_every"},
    "evaluate": {"camera", "lights"},
    "evaluate.camera": {"position", "target", "width", "height", "fov_x_deg"},
}


def check_scene_keys(raw: dict, where: str) -> None:
    """Refuse a key no part of the scene reads (:data:`SCENE_KEYS`), naming it with a "did you mean"."""
    from .. import schema

    for path, known in SCENE_KEYS.items():
        node = [raw]
        for part in path.split(".") if path else ():
            node = [t for n in node if isinstance(n, dict) for t in
                    (n.get(part) if isinstance(n.get(part), list) else [n.get(part)]) if isinstance(t, dict)]
        for t in node:
            try:
                schema.known_keys(t, known, where)
            except SchemaError as exc:
                raise SchemaError(f"[{path or 'top level'}]: {exc.what}", where, exc.fix) from None


def load_scene(path: str | Path) -> Scene:
    """Parse and validate a scene TOML file."""
    path = Path(path)
    where = str(path)
    if not path.is_file():
        raise SchemaError("scene file not found", where)
    try:
        raw = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise SchemaError(f"not valid TOML: {exc}", where) from exc
    top = TableReader(raw, where)
    if top.get("schema_version") != SCHEMA_VERSION:
        raise SchemaError(f"unknown schema_version {raw.get('schema_version')!r} (this disco reads "
                          f"{SCHEMA_VERSION})", where)
    check_scene_keys(raw, where)
    m = top.table("mesh")
    mesh = load_mesh(_resolve_mesh_path(str(m.get("path")), path.parent, where), unit=str(m.get("unit", "mm")),
                     scale=m.num("scale", 1.0, lo=1e-9), up=str(m.get("up", "z")),
                     center=bool(m.get("center", False)),
                     target_size_mm=m.num("target_size_mm") if "target_size_mm" in m.d else None)
    subdivide = int(m.num("subdivide", 0, lo=0, hi=3))
    if m.d.get("subdivide", 0) != subdivide:
        raise SchemaError(f"mesh.subdivide = {m.d.get('subdivide')!r}", where, "give a whole number 0..3")
    if subdivide:
        mesh = subdivide_smooth(mesh, subdivide)
    mat = top.table("material")
    eta = mat.num("eta", ETA_DEFAULT, lo=1.0, hi=3.0)
    base = _material(mat.get("base"), where, "material.base", eta)
    veins = tuple(Veins(_material(v.get("material"), where, v.prefix + "material", eta),
                        unit_vector(v.vec("direction"), where, v.prefix + "direction"),
                        v.num("period_mm", 18.0, lo=0.1), v.num("width_mm", 2.5, lo=0.01),
                        v.num("warp_mm", 0.0, lo=0),
                        unit_vector(v.vec("warp_direction", default=[0, 0, 1.0]), where, "warp"),
                        v.num("warp_period_mm", 25.0, lo=0.1), v.num("strength", 1.0, lo=0, hi=1))
                  for v in mat.tables("veins"))
    patches = tuple(Patch(p.vec("center"), p.num("radius_mm", lo=0), np.clip(p.vec("transmission"), 1e-4, 1.0),
                          p.num("edge_mm", 1.0, lo=0)) for p in mat.tables("patches"))
    cracks = tuple(Crack(c.vec("point"), unit_vector(c.vec("normal"), where, c.prefix + "normal"),
                         c.num("radius_mm", lo=0), c.num("transmission", 0.03, lo=0, hi=1))
                   for c in mat.tables("cracks"))
    field_ = MaterialField(base, veins, patches, cracks, eta)

    rig = top.table("rig")
    cam_t = camera_spec(rig.table("camera"), posed=False)
    cams = [camera_spec(c, cam_t) for c in rig.tables("cameras")]
    if not cams:
        raise SchemaError("rig.cameras is empty", where, "add at least one [[rig.cameras]] with position and target")
    tt = rig.get("turntable_deg", [0.0])
    if (not isinstance(tt, list) or not tt
            or not all(isinstance(a, (int, float)) and not isinstance(a, bool) and -3600.0 <= a <= 3600.0 for a in tt)):
        raise SchemaError("rig.turntable_deg must be a non-empty list of angles", where,
                          "give angles in degrees within +-3600 (NaN, Inf and booleans are refused)")
    pr = rig.table("projector")
    if np.linalg.norm(pr.vec("position") - pr.vec("target", default=[0, 0, 0.0])) < 1e-9:
        raise SchemaError("rig.projector position and target coincide", where, "aim the projector at the object")
    lz = rig.table("lasers")
    cm = rig.table("camera_model")
    camera_model = CameraModel(cm.num("full_scale", 20.0, lo=1e-12), cm.num("dynamic_range_db", 120.0, lo=20, hi=200),
                               cm.num("read_noise", 1.0, lo=0), cm.num("photons_at_full_scale", 1e7, lo=1))
    dr = rig.table("drift")
    effects = top.get("effects", [])
    if not isinstance(effects, list):
        raise SchemaError("effects must be a list of names", where)
    unknown = [e for e in effects if not isinstance(e, str) or e not in KNOWN_EFFECTS]
    if unknown:
        raise SchemaError(f"unknown effects {unknown}", where, f"known effects: {list(KNOWN_EFFECTS)}")
    storage = str(rig.get("frame_storage", "half"))
    comp = str(rig.get("frame_compression", "rle"))
    if storage not in ("half", "float"):
        raise SchemaError(f"rig.frame_storage {storage!r}", where, "use 'half' or 'float'")
    if comp not in ("none", "rle", "zips", "zip", "piz"):
        raise SchemaError(f"rig.frame_compression {comp!r}", where, "use none, rle, zips, zip or piz")
    ev = top.table("evaluate")
    light_tables = ev.tables("lights")
    lights = [parse_light_table(l.d, where, path.parent, prefix=l.prefix, other_keys=("camera",))
              for l in light_tables]
    names = [l.name for l in lights]
    if len(set(names)) != len(names):
        raise SchemaError(f"evaluate.lights names repeat: {names}", where)
    for l, t in zip(lights, light_tables):
        if is_soft(l):  # the truths (diffusion and Monte Carlo) integrate ideal lights only
            raise SchemaError(f"{t.prefix.rstrip('.')}: {l.name!r} is an area light or has a radius or angle; the "
                              "simulated truth knows ideal lights only", where,
                              "use point, spot, directional, projector or environment lights without radius_mm / "
                              "angle_deg (disco render and Blender take soft lights)")
    eval_cam = camera_spec(ev.table("camera")) if "camera" in ev.d else None
    light_cams = {l.name: camera_spec(t.table("camera")) for l, t in zip(lights, light_tables) if "camera" in t.d}
    return Scene(
        path=path, name=str(top.get("name", path.stem)), notes=str(top.get("notes", "")), mesh=mesh,
        material=field_, turntable_deg=[float(a) for a in tt], camera=cam_t, cameras=cams,
        projector_position=pr.vec("position"), projector_target=pr.vec("target", default=[0, 0, 0.0]),
        grid_step_mm=pr.num("grid_step_mm", 1.0, lo=0.05), beam_radius_mm=pr.num("beam_radius_mm", 1.0, lo=0),
        laser_power_mw=lz.vec("power_mw", default=[10.0, 10.0, 10.0]),
        laser_wavelength_nm=lz.vec("wavelength_nm", default=list(LASER_WAVELENGTHS_NM)),
        camera_model=camera_model, drift_amplitude=dr.num("amplitude", 0.0, lo=0, hi=0.9),
        drift_period_s=dr.num("period_s", 600.0, lo=1e-3), effects=tuple(effects), eval_lights=lights,
        eval_camera=eval_cam, frame_storage=storage, frame_compression=comp,
        seed=int(top.num("seed", 0, lo=0, hi=2**63 - 1)), raw=raw, eval_light_cameras=light_cams,
        truth=parse_truth(raw, where), montecarlo=parse_settings(raw, where))


def subdivide_smooth(mesh: Mesh, levels: int) -> Mesh:
    """Loop subdivision (``levels`` times): a smoother truth object than its control mesh (the Monte Carlo
    truth refracts at the facets, so a truth mesh should be fine)."""
    import trimesh

    from ..geometry.mesh import make_mesh

    v, f = mesh.vertices, mesh.faces
    v, f = trimesh.remesh.subdivide_loop(v, f, iterations=int(levels))
    return make_mesh(np.asarray(v), np.asarray(f), name=f"{mesh.name} (subdivided {levels}x)")


def default_scene_path() -> Path:
    """The demo scene shipped in the package (the "spot" cow)."""
    return Path(str(resources.files(_DATA_PACKAGE).joinpath("demo_scene.toml")))
