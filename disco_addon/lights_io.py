"""Blender light objects <-> :class:`disco_core.render.blender_lights.BlenderLight` (bpy adapter; every
axis, unit and slide convention is in :mod:`disco_core.render.blender_lights`, nothing is converted here).

- :func:`read_light` — a light object as plain data (colour x power x 2^exposure, the temperature
  colour when it is used, a textured spot's slide read with ``pixels.foreach_get`` and linearised);
- :func:`scene_lights` — the lights a render sees (in the view layer, not hidden from renders,
  with power): what relighting and the Cycles comparison both use;
- :func:`add_light` — a light object from a :class:`BlenderLight`; a textured spot (the projector)
  gets the node tree below;
- :func:`read_world` — the scene's world as a :class:`BlenderWorld`: a Background node's colour and
  strength, or an Environment Texture (equirectangular) into it, optionally through a Mapping node that
  turns it about Z. Anything else in the world's tree (a Sky Texture, other nodes, links into the
  strength) is reported as an :class:`InputError` rather than relit as something it is not.

**A textured spot** (Blender has no projector light): a spot whose light shader reads its image
through the light-local direction. Cycles gives a light shader's Texture Coordinate > Normal as the
unit direction from the light to the shaded point in the light's own axes (checked by the
extension's tests), so the tree is ``Normal -> Separate XYZ -> s = kx * x / -z + 1/2,
t = ky * y / -z + 1/2 -> Image Texture (Linear, Clip) -> Emission colour``. The two Math nodes
:data:`MAP_S` and :data:`MAP_T` hold ``kx`` and ``ky`` (their second input): reading them back gives
the field of view, so what Cycles renders and what disco relights come from the same numbers.
"""
import bpy
import numpy as np
from mathutils import Matrix

from ..disco_core.errors import InputError
from ..disco_core.render.blender_lights import BlenderLight, BlenderWorld
from . import compat, images

#: node names of a projector light's tree
SLIDE_NODE = "DISCO slide"
MAP_S, MAP_T = "DISCO slide s", "DISCO slide t"
#: colour spaces whose pixels are linear as stored
LINEAR_SPACES = ("Non-Color", "Linear Rec.709", "Linear", "Linear CIE-XYZ E", "Linear CIE-XYZ D65")


def _srgb_decode(x: np.ndarray) -> np.ndarray:
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def slide_pixels(img, light_name: str) -> np.ndarray:
    """``(H, W, 3) float64`` linear RGB of a slide image, Blender's row order (row 0 = bottom)."""
    w, h = img.size
    if w < 1 or h < 1:
        raise InputError(f"the slide image {img.name!r} of light {light_name!r} is empty or missing", "Relight",
                         "load the image again")
    a = images.image_array(img).astype(np.float64)
    rgb = a[..., :3] if a.shape[2] >= 3 else np.repeat(a[..., :1], 3, axis=2)
    space = img.colorspace_settings.name
    if img.colorspace_settings.is_data or space in LINEAR_SPACES or (img.is_float and space.startswith("Linear")):
        return rgb
    if space == "sRGB":
        return rgb if img.is_float else _srgb_decode(np.clip(rgb, 0.0, 1.0))
    raise InputError(f"the slide image {img.name!r} is in colour space {space!r}", "Relight",
                     "set its colour space to sRGB, Linear Rec.709 or Non-Color")


def _slide(data):
    """``(slide, mapping)`` of a spot light's node tree, or ``(None, None)`` for a plain spot."""
    nt = compat.node_tree(data)
    if nt is None:
        return None, None
    node = nt.nodes.get(SLIDE_NODE)
    if node is None:
        if any(n.type == "TEX_IMAGE" for n in nt.nodes):
            raise InputError(f"spot light {data.name!r} has an image in its node tree that disco cannot read",
                             "Relight", "make projectors with DISCO > Relight > Add projector")
        return None, None
    if node.image is None:
        raise InputError(f"projector light {data.name!r} has no slide image", "Relight", "pick an image in its "
                         f"'{SLIDE_NODE}' node")
    s, t = nt.nodes.get(MAP_S), nt.nodes.get(MAP_T)
    if s is None or t is None:
        raise InputError(f"projector light {data.name!r} lost its slide mapping nodes", "Relight",
                         "make it again with DISCO > Relight > Add projector")
    return slide_pixels(node.image, data.name), (float(s.inputs[1].default_value), float(t.inputs[1].default_value))


def read_light(obj) -> BlenderLight:
    """A light object as a :class:`BlenderLight` (``energy`` includes ``2^exposure``; ``color`` the
    temperature colour when the light uses one)."""
    d = obj.data
    color = np.array(d.color, np.float64)
    if getattr(d, "use_temperature", False):
        color = color * np.array(d.temperature_color, np.float64)
    energy = float(d.energy) * 2.0 ** float(getattr(d, "exposure", 0.0))
    slide, mapping = _slide(d) if d.type == "SPOT" else (None, None)
    return BlenderLight(obj.name, d.type, np.array(obj.matrix_world, np.float64), color, energy,
                        float(getattr(d, "spot_size", 0.0)), float(getattr(d, "spot_blend", 0.0)), slide, mapping,
                        radius=float(getattr(d, "shadow_soft_size", 0.0)) if d.type in ("POINT", "SPOT") else 0.0,
                        angle=float(getattr(d, "angle", 0.0)) if d.type == "SUN" else 0.0,
                        shape=str(getattr(d, "shape", "SQUARE")), size=float(getattr(d, "size", 0.0)),
                        size_y=float(getattr(d, "size_y", 0.0)), spread=float(getattr(d, "spread", np.pi)))


def scene_lights(context) -> list:
    """``[(object, BlenderLight)]`` of the lights a render of the view layer sees, sorted by name."""
    context.view_layer.update()
    objs = sorted((o for o in context.view_layer.objects if o.type == "LIGHT" and not o.hide_render
                   and float(o.data.energy) > 0.0), key=lambda o: o.name)
    return [(o, read_light(o)) for o in objs]


def _world_error(world, what: str, fix: str) -> InputError:
    return InputError(f"world {world.name!r}: {what}", "Relight", fix)


def _linked_from(socket):
    return socket.links[0].from_node if socket.is_linked and socket.links else None


def _world_rotation(world, tex) -> float:
    """The Z rotation (degrees) of a Mapping node before an Environment Texture, 0 without one."""
    node = _linked_from(tex.inputs["Vector"])
    if node is None:
        return 0.0
    fix = "feed the Environment Texture from Texture Coordinate > Generated, through a Mapping node (Point) at most"
    if node.type != "MAPPING" or node.vector_type != "POINT":
        raise _world_error(world, f"its Environment Texture's vector comes from a {node.bl_label} node", fix)
    src = _linked_from(node.inputs["Vector"])
    out = node.inputs["Vector"].links[0].from_socket.name if src is not None else None
    if src is None or src.type != "TEX_COORD" or out != "Generated":
        raise _world_error(world, "its Mapping node is not fed by Texture Coordinate > Generated", fix)
    loc = [float(x) for x in node.inputs["Location"].default_value]
    rot = [float(x) for x in node.inputs["Rotation"].default_value]
    scale = [float(x) for x in node.inputs["Scale"].default_value]
    if any(n.is_linked for n in node.inputs[1:]) or abs(rot[0]) > 1e-9 or abs(rot[1]) > 1e-9 or \
            any(abs(x) > 1e-9 for x in loc) or any(abs(x - 1.0) > 1e-9 for x in scale):
        raise _world_error(world, "its Mapping node does more than turn the sky about Z", "keep location 0, scale 1 "
                           "and X, Y rotation 0 (disco's environment turns about +Z only)")
    return float(np.degrees(rot[2]))


def read_world(scene) -> BlenderWorld | None:
    """The world of ``scene`` as a :class:`BlenderWorld` (module docstring), or None without a world.
    Raises :class:`InputError` naming the node disco cannot read."""
    world = scene.world
    if world is None:
        return None
    nt = compat.node_tree(world)
    if nt is None:
        return BlenderWorld(world.name, np.array(world.color, np.float64), 1.0)
    outs = [n for n in nt.nodes if n.type == "OUTPUT_WORLD" and n.is_active_output] or \
        [n for n in nt.nodes if n.type == "OUTPUT_WORLD"]
    if not outs:
        return None
    bg = _linked_from(outs[0].inputs["Surface"])
    if bg is None:
        return None
    if bg.type != "BACKGROUND":
        raise _world_error(world, f"its surface is a {bg.bl_label} node", "connect a Background node to the World "
                           "Output (disco reads its colour or Environment Texture and its strength)")
    if bg.inputs["Strength"].is_linked:
        raise _world_error(world, "its Background strength is driven by nodes", "give the Strength a plain value")
    strength = float(bg.inputs["Strength"].default_value)
    col = bg.inputs["Color"]
    src = _linked_from(col)
    if src is None:
        return BlenderWorld(world.name, np.array(col.default_value[:3], np.float64), strength)
    if src.type == "TEX_SKY":
        raise _world_error(world, "its colour is a Sky Texture, which disco cannot read", "bake the sky to an "
                           "equirectangular image and use it in an Environment Texture")
    if src.type != "TEX_ENVIRONMENT":
        raise _world_error(world, f"its colour comes from a {src.bl_label} node", "use a plain colour or an "
                           "Environment Texture (equirectangular)")
    if src.image is None:
        raise _world_error(world, "its Environment Texture has no image", "open an HDRI in it")
    if src.projection != "EQUIRECTANGULAR":
        raise _world_error(world, f"its Environment Texture uses the {src.projection.lower()} projection",
                           "use an equirectangular image")
    return BlenderWorld(world.name, np.ones(3), strength, slide_pixels(src.image, world.name),
                        _world_rotation(world, src))


def _projector_tree(data, img, mapping) -> None:
    nt = compat.node_tree(data, create=True)
    for n in [n for n in nt.nodes if n.type not in ("EMISSION", "OUTPUT_LIGHT")]:
        nt.nodes.remove(n)
    emission = next(n for n in nt.nodes if n.type == "EMISSION")
    coord = nt.nodes.new("ShaderNodeTexCoord")
    sep = nt.nodes.new("ShaderNodeSeparateXYZ")
    neg = nt.nodes.new("ShaderNodeMath")
    neg.operation, neg.inputs[1].default_value = "MULTIPLY", -1.0
    comb = nt.nodes.new("ShaderNodeCombineXYZ")
    tex = nt.nodes.new("ShaderNodeTexImage")
    tex.name = tex.label = SLIDE_NODE
    tex.image, tex.interpolation, tex.extension = img, "Linear", "CLIP"
    nt.links.new(coord.outputs["Normal"], sep.inputs[0])
    nt.links.new(sep.outputs["Z"], neg.inputs[0])
    for axis, name, k, out in (("X", MAP_S, mapping[0], 0), ("Y", MAP_T, mapping[1], 1)):
        div = nt.nodes.new("ShaderNodeMath")
        div.operation = "DIVIDE"
        nt.links.new(sep.outputs[axis], div.inputs[0])
        nt.links.new(neg.outputs[0], div.inputs[1])
        mad = nt.nodes.new("ShaderNodeMath")
        mad.name = mad.label = name
        mad.operation = "MULTIPLY_ADD"
        mad.inputs[1].default_value, mad.inputs[2].default_value = float(k), 0.5
        nt.links.new(div.outputs[0], mad.inputs[0])
        nt.links.new(mad.outputs[0], comb.inputs[out])
    nt.links.new(comb.outputs[0], tex.inputs["Vector"])
    nt.links.new(tex.outputs["Color"], emission.inputs["Color"])
    emission.inputs["Strength"].default_value = 1.0
    for i, n in enumerate((coord, sep, neg, comb, tex)):
        n.location = (-900 + 180 * i, 300)


def add_light(context, bl: BlenderLight, collection=None):
    """A light object showing ``bl`` (its radius, sun angle or area shape as given), linked to ``collection`` (default
    the scene's); a textured spot gets its slide as a packed float image and the node tree of the
    module docstring."""
    if bl.kind not in ("POINT", "SPOT", "SUN", "AREA"):
        raise InputError(f"light {bl.name!r}: kind {bl.kind!r}", "Relight", "use POINT, SPOT, SUN or AREA")
    data = bpy.data.lights.new(bl.name, bl.kind)
    data.color = [float(c) for c in bl.color]
    data.energy = float(bl.energy)
    if bl.kind == "SUN":
        data.angle = float(bl.angle)
    elif bl.kind == "AREA":
        data.shape, data.size, data.size_y, data.spread = str(bl.shape), float(bl.size), float(bl.size_y), \
            float(bl.spread)
    else:
        data.shadow_soft_size = float(bl.radius)
    if bl.kind == "SPOT":
        data.spot_size, data.spot_blend = float(bl.spot_size), float(bl.spot_blend)
        data.show_cone = bl.slide is not None
    obj = bpy.data.objects.new(bl.name, data)
    (collection or context.scene.collection).objects.link(obj)
    obj.matrix_world = Matrix(np.asarray(bl.matrix_world, np.float64).tolist())
    if bl.slide is not None:
        s = np.asarray(bl.slide, np.float32)
        rgba = np.concatenate([s, np.ones(s.shape[:2] + (1,), np.float32)], axis=2)
        img = images.float_image(f"{obj.name} slide", rgba)
        _projector_tree(data, img, bl.slide_mapping)
    return obj


def set_slide(obj, img, mapping) -> None:
    """Give a spot light object the slide ``img`` with slide mapping ``(kx, ky)`` (rebuilds its tree)."""
    if obj.type != "LIGHT" or obj.data.type != "SPOT":
        raise InputError(f"{obj.name!r} is not a spot light", "Relight", "select a spot light")
    _projector_tree(obj.data, img, mapping)
