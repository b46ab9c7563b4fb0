"""Meshes and attributes in and out of Blender in bulk (``foreach_get`` / ``foreach_set`` on contiguous
typed arrays, as glTF-Blender-IO does; no per-vertex Python loop).

- :func:`read_triangles` — an object's vertices (local coordinates) and its loop triangles;
- :func:`target_mesh_mm` — a scan target as a validated :class:`disco_core.geometry.mesh.Mesh` in
  turntable millimetres (through :meth:`TurntableFrame.mesh_to_mm`, the one conversion);
- :func:`scene_occluders` — the other mesh objects a render sees, as occluders in the model's millimetres
  (their evaluated geometry, modifiers included: what casts the shadows in Cycles);
- :func:`new_mesh` — a triangle mesh from arrays, with per-corner UVs;
- :func:`set_point_attribute`, :func:`set_color_attribute` — per-vertex data.

The vertex order of a Blender mesh is kept as is: per-vertex results from ``disco_core`` map onto it
one to one.
"""
import bpy
import numpy as np

from ..disco_core.geometry.mesh import make_mesh
from ..disco_core.fsutil import crc32
from ..disco_core.geometry.occluders import occluder_mesh

_KIND = {"FLOAT": ("value", np.float32), "INT": ("value", np.int32), "BOOLEAN": ("value", bool),
         "FLOAT_COLOR": ("color", np.float32)}


def read_triangles(obj) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices (n, 3) float64 local, triangles (m, 3) int64)`` of a mesh object's own data (not the
    modifier result: per-vertex results must map onto the data the user edits)."""
    me = obj.data
    me.calc_loop_triangles()
    v = np.empty(len(me.vertices) * 3, np.float32)
    me.vertices.foreach_get("co", v)
    t = np.empty(len(me.loop_triangles) * 3, np.int32)
    me.loop_triangles.foreach_get("vertices", t)
    return v.reshape(-1, 3).astype(np.float64), t.reshape(-1, 3).astype(np.int64)


def target_mesh_mm(obj, frame):
    """The object as a :class:`Mesh` in the turntable frame (mm); raises ``MeshError`` for a mesh that
    processing could not use (loose vertices, non-manifold edges, degenerate faces...)."""
    v, t = read_triangles(obj)
    return make_mesh(frame.mesh_to_mm(v, np.array(obj.matrix_world, dtype=np.float64)), t, name=obj.name)


def scene_occluders(context, model_obj, frame, skip=()) -> list:
    """``[Mesh]``: every mesh object of the view layer that renders (not hidden from renders), other than
    the model itself, its Cycles twin, rig objects (those with a DISCO role) and the objects named in
    ``skip``, as an occluder (:func:`disco_core.geometry.occluders.occluder_mesh`) in ``frame``'s mm."""
    deps = context.evaluated_depsgraph_get()
    out = []
    for o in sorted(context.view_layer.objects, key=lambda o: o.name):
        if o.type != "MESH" or o.hide_render or o == model_obj or o.name in skip or o.get("disco_twin_of") \
                or getattr(getattr(o, "disco", None), "role", "NONE") != "NONE":
            continue
        ev = o.evaluated_get(deps)
        me = ev.to_mesh()
        try:
            me.calc_loop_triangles()
            v = np.empty(len(me.vertices) * 3, np.float32)
            me.vertices.foreach_get("co", v)
            t = np.empty(len(me.loop_triangles) * 3, np.int32)
            me.loop_triangles.foreach_get("vertices", t)
        finally:
            ev.to_mesh_clear()
        if len(t) == 0:
            continue
        v_mm = frame.mesh_to_mm(v.reshape(-1, 3).astype(np.float64), np.array(o.matrix_world, np.float64))
        key = (crc32(np.ascontiguousarray(v_mm).data), crc32(np.ascontiguousarray(t).data), len(t))
        hit = _OCCLUDERS.get(o.name)
        if hit is None or hit[0] != key:  # an unchanged occluder stays the same Mesh: the environment
            hit = (key, occluder_mesh(v_mm, t.reshape(-1, 3), o.name))  # transfer built with it stays valid
            _OCCLUDERS[o.name] = hit
        out.append(hit[1])
    return out


#: occluder meshes by object name, with the checksums of what they were made from
_OCCLUDERS: dict = {}


def new_mesh(name: str, vertices, faces, corner_uv=None, uv_name: str = "atlas"):
    """A Blender mesh of triangles ``faces (m, 3)`` over ``vertices (n, 3)``; ``corner_uv (3m, 2)``: the
    uv of each face corner in face order (becomes the active UV map ``uv_name``)."""
    v = np.ascontiguousarray(vertices, np.float32).reshape(-1, 3)
    f = np.ascontiguousarray(faces, np.int32).reshape(-1, 3)
    me = bpy.data.meshes.new(name)
    me.vertices.add(len(v))
    me.vertices.foreach_set("co", v.ravel())
    me.loops.add(3 * len(f))
    me.loops.foreach_set("vertex_index", f.ravel())
    me.polygons.add(len(f))
    me.polygons.foreach_set("loop_start", np.arange(0, 3 * len(f), 3, dtype=np.int32))
    me.update(calc_edges=True)
    if corner_uv is not None:
        uv = np.ascontiguousarray(corner_uv, np.float32).reshape(-1, 2)
        layer = me.uv_layers.new(name=uv_name)
        layer.uv.foreach_set("vector", uv.ravel())
        me.uv_layers.active = layer
    return me


def _attribute(me, name: str, kind: str, domain: str = "POINT"):
    old = me.attributes.get(name)
    if old is not None and (old.data_type != kind or old.domain != domain):
        me.attributes.remove(old)
        old = None
    return old if old is not None else me.attributes.new(name, kind, domain)


def set_point_attribute(me, name: str, values, kind: str = "FLOAT"):
    """Write ``values (n,)`` as a per-vertex attribute (``FLOAT``, ``INT`` or ``BOOLEAN``), replacing an
    older one of that name."""
    key, dtype = _KIND[kind]
    a = np.ascontiguousarray(values, dtype).ravel()
    if len(a) != len(me.vertices):
        raise ValueError(f"{len(a)} values for {len(me.vertices)} vertices")
    attr = _attribute(me, name, kind)
    attr.data.foreach_set(key, a)
    return attr


def set_color_attribute(me, name: str, rgba):
    """Write ``rgba (n, 4)`` linear colours as a per-vertex colour attribute and make it the active and
    rendered colour (what the viewport's Attribute colour shading shows)."""
    a = np.ascontiguousarray(rgba, np.float32).reshape(-1, 4)
    if len(a) != len(me.vertices):
        raise ValueError(f"{len(a)} colours for {len(me.vertices)} vertices")
    attr = me.color_attributes.get(name)
    if attr is not None and (attr.data_type != "FLOAT_COLOR" or attr.domain != "POINT"):
        me.color_attributes.remove(attr)
        attr = None
    if attr is None:
        attr = me.color_attributes.new(name, "FLOAT_COLOR", "POINT")
    attr.data.foreach_set("color", a.ravel())
    me.color_attributes.active_color = attr
    me.color_attributes.render_color_index = me.color_attributes.active_color_index
    return attr


def get_attribute(me, name: str) -> np.ndarray:
    """An attribute's values as an array (``(n,)``, or ``(n, 4)`` for colours)."""
    attr = me.attributes[name]
    key, dtype = _KIND[attr.data_type]
    width = 4 if key == "color" else 1
    out = np.empty(len(attr.data) * width, dtype)
    attr.data.foreach_get(key, out)
    return out.reshape(-1, 4) if width == 4 else out
