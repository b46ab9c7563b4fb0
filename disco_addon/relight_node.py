"""The "DISCO Translucency" shader node (a ``ShaderNodeCustomGroup``) and the material that shows a relit
model (paper §3.1 and §8: the relit hierarchical model rendered per pixel).

The node renders what :func:`disco_core.render.image.render_model_image` computes for a relit model,
in the shader instead of by ray casting::

    Radiance = Strength * Ft_o(IOR) / pi * (global(x) * T_rho(uv) + local(uv))

- ``global``: the per-vertex radiosity of the global term, a point-domain colour attribute
  (:data:`GLOBAL_ATTRIBUTE`), Gouraud-interpolated across faces as disco does;
- ``T_rho`` and ``local``: float images on the atlas, read through the atlas UV map with linear
  interpolation (texel centres at ``(j + 0.5) / S``, disco's convention; no flip, rows start at v = 0);
- ``Ft_o = 1 - Fresnel(IOR)``: Blender's Fresnel node is the exact unpolarised dielectric
  reflectance of the shading normal and the view ray, as :func:`disco_core.optics.fresnel.fresnel_transmittance`;
- ``Strength``: :func:`disco_core.render.blender_lights.radiance_scale` (disco's mW mm^-2 sr^-1 ->
  Blender radiance), so a Cycles render of the object and of its Cycles twin are in the same numbers.

Outputs: ``Emission`` (a shader: the relit surface emits its radiance and reflects nothing) and
``Radiance`` (the colour, to mix into other shaders). A node without a T_rho image leaves T_rho out
(1), one without a local image leaves the local term out. Each node owns its inner node tree (made in
``init``, copied with the node, removed with it). The node is in the shader editor's Add > Shader menu.
"""
import math

import bpy

from . import compat

#: the colour attribute the relight operator writes (global-term radiosity per vertex, mW/mm^2)
GLOBAL_ATTRIBUTE = "disco_global"
#: the model's atlas UV map (operators.model / mesh_io.new_mesh)
ATLAS_UV = "atlas"
NODE_IDNAME = "DISCO_ShaderNodeTranslucency"
_INPUTS = (("Strength", 1.0), ("IOR", 1.3))


def _update(self, context):
    self.rebuild()


def _new_tree(name: str):
    ng = bpy.data.node_groups.new(name, "ShaderNodeTree")
    for n, v in _INPUTS:
        s = ng.interface.new_socket(n, in_out="INPUT", socket_type="NodeSocketFloat")
        s.default_value = v
        s.min_value = 0.0 if n == "Strength" else 1.0
    ng.interface.new_socket("Emission", in_out="OUTPUT", socket_type="NodeSocketShader")
    ng.interface.new_socket("Radiance", in_out="OUTPUT", socket_type="NodeSocketColor")
    nodes, links = ng.nodes, ng.links
    gin, gout = nodes.new("NodeGroupInput"), nodes.new("NodeGroupOutput")
    gin.location, gout.location = (-900, 0), (700, 0)
    attr = nodes.new("ShaderNodeAttribute")
    attr.name, attr.attribute_type = "global", "GEOMETRY"
    uv = nodes.new("ShaderNodeUVMap")
    uv.name = "uv"
    for name, y in (("detail", 200), ("local", -150)):
        t = nodes.new("ShaderNodeTexImage")
        t.name, t.label, t.interpolation, t.extension = name, name, "Linear", "EXTEND"
        t.location = (-500, y)
        links.new(uv.outputs["UV"], t.inputs["Vector"])
    mul = nodes.new("ShaderNodeVectorMath")
    mul.name, mul.operation = "global_x_detail", "MULTIPLY"
    add = nodes.new("ShaderNodeVectorMath")
    add.name, add.operation = "plus_local", "ADD"
    fres = nodes.new("ShaderNodeFresnel")
    fres.name = "fresnel"
    links.new(gin.outputs["IOR"], fres.inputs["IOR"])
    ft = nodes.new("ShaderNodeMath")
    ft.name, ft.operation = "ft_o", "SUBTRACT"
    ft.inputs[0].default_value = 1.0
    links.new(fres.outputs[0], ft.inputs[1])
    k = nodes.new("ShaderNodeMath")
    k.name, k.operation = "strength_over_pi", "MULTIPLY"
    k.inputs[1].default_value = 1.0 / math.pi
    links.new(gin.outputs["Strength"], k.inputs[0])
    k2 = nodes.new("ShaderNodeMath")
    k2.name, k2.operation = "factor", "MULTIPLY"
    links.new(ft.outputs[0], k2.inputs[0])
    links.new(k.outputs[0], k2.inputs[1])
    scale = nodes.new("ShaderNodeVectorMath")
    scale.name, scale.operation = "radiance", "SCALE"
    links.new(k2.outputs[0], scale.inputs["Scale"])
    emit = nodes.new("ShaderNodeEmission")
    emit.name = "emission"
    emit.inputs["Strength"].default_value = 1.0
    links.new(scale.outputs["Vector"], emit.inputs["Color"])
    links.new(emit.outputs[0], gout.inputs["Emission"])
    links.new(scale.outputs["Vector"], gout.inputs["Radiance"])
    for i, n in enumerate((attr, uv, mul, add, fres, ft, k, k2, scale, emit)):
        n.location = (-700 + 130 * i, -350 if n in (fres, ft, k, k2) else 0)
    return ng


class DISCO_ShaderNodeTranslucency(bpy.types.ShaderNodeCustomGroup):
    """Relit DISCO model: (global radiosity x T_rho + local) x Fresnel transmittance / pi, as emission"""

    bl_idname = NODE_IDNAME
    bl_label = "DISCO Translucency"
    bl_width_default = 220

    global_attribute: bpy.props.StringProperty(
        name="Global", default=GLOBAL_ATTRIBUTE, update=_update,
        description="Colour attribute with the global term's radiosity per vertex (mW/mm^2)")
    uv_map: bpy.props.StringProperty(name="UV map", default=ATLAS_UV, update=_update,
                                     description="The model's atlas UV map")
    detail_image: bpy.props.PointerProperty(name="T_rho", type=bpy.types.Image, update=_update,
                                            description="Detail texture T_rho on the atlas (none: 1)")
    local_image: bpy.props.PointerProperty(name="Local", type=bpy.types.Image, update=_update,
                                           description="Local-term radiosity on the atlas (mW/mm^2; none: 0)")

    @classmethod
    def poll(cls, ntree):
        return ntree.bl_idname == "ShaderNodeTree"

    def init(self, context):
        self.node_tree = _new_tree(".DISCO Translucency")
        self.rebuild()

    def copy(self, node):
        self.node_tree = node.node_tree.copy()

    def free(self):
        ng = self.node_tree
        if ng is not None and ng.users <= 1:
            bpy.data.node_groups.remove(ng)

    def rebuild(self) -> None:
        """Point the inner nodes at the attribute, UV map and images, linking around missing images."""
        ng = self.node_tree
        if ng is None:
            return
        nodes, links = ng.nodes, ng.links
        nodes["global"].attribute_name = self.global_attribute
        nodes["uv"].uv_map = self.uv_map
        nodes["detail"].image, nodes["local"].image = self.detail_image, self.local_image
        mul, add, scale = nodes["global_x_detail"], nodes["plus_local"], nodes["radiance"]
        for sock in (mul.inputs[0], mul.inputs[1], add.inputs[0], add.inputs[1], scale.inputs[0]):
            for link in list(sock.links):
                links.remove(link)
        g = nodes["global"].outputs["Color"]
        if self.detail_image is not None:
            links.new(g, mul.inputs[0])
            links.new(nodes["detail"].outputs["Color"], mul.inputs[1])
            g = mul.outputs["Vector"]
        if self.local_image is not None:
            links.new(g, add.inputs[0])
            links.new(nodes["local"].outputs["Color"], add.inputs[1])
            g = add.outputs["Vector"]
        links.new(g, scale.inputs[0])

    def draw_buttons(self, context, layout):
        col = layout.column(align=True)
        col.prop(self, "global_attribute")
        col.prop(self, "uv_map")
        col.template_ID(self, "detail_image")
        col.template_ID(self, "local_image")

    def draw_label(self):
        return "DISCO Translucency"

    @classmethod
    def register(cls):
        bpy.types.NODE_MT_category_shader_shader.append(_menu_add)

    @classmethod
    def unregister(cls):
        bpy.types.NODE_MT_category_shader_shader.remove(_menu_add)


def _menu_add(self, context):
    space = getattr(context, "space_data", None)
    if space is not None and getattr(space, "tree_type", "") != "ShaderNodeTree":
        return
    op = self.layout.operator("node.add_node", text="DISCO Translucency", icon="LIGHT_SUN")
    op.type = NODE_IDNAME
    op.use_transform = True


def material_name(obj_name: str) -> str:
    return f"DISCO {obj_name}"


def translucency_node(mat):
    """The material's DISCO Translucency node (None if it has none)."""
    nt = compat.node_tree(mat) if mat else None
    return next((n for n in nt.nodes if n.bl_idname == NODE_IDNAME), None) if nt is not None else None


def ensure_material(obj, detail_image, local_image, ior: float, strength: float):
    """Give ``obj`` (slot 0, mesh-linked) the material showing the relit model: a DISCO Translucency
    node into the Material Output, with the images, ``IOR = eta`` and ``Strength`` set. Returns the
    material (reused when it exists)."""
    name = material_name(obj.name)
    mat = bpy.data.materials.get(name) or bpy.data.materials.new(name)
    nt = compat.node_tree(mat, create=True)
    node = translucency_node(mat)
    if node is None:
        for n in list(nt.nodes):
            nt.nodes.remove(n)
        out = nt.nodes.new("ShaderNodeOutputMaterial")
        out.location = (300, 0)
        node = nt.nodes.new(NODE_IDNAME)
        nt.links.new(node.outputs["Emission"], out.inputs["Surface"])
    node.detail_image, node.local_image = detail_image, local_image
    node.inputs["IOR"].default_value = float(ior)
    node.inputs["Strength"].default_value = float(strength)
    me = obj.data
    if len(me.materials) == 0:
        me.materials.append(mat)
    else:
        me.materials[0] = mat
    return mat
