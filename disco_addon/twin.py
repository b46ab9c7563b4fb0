"""The Cycles twin of a DISCO model: the same mesh with a Principled BSDF using Random Walk subsurface
scattering of the fitted homogeneous material (bpy adapter; the mapping is
:func:`disco_core.render.cycles_twin.twin_parameters`).

The twin is a second object sharing the model's mesh data (it follows every edit) with its material
linked to the *object* (the mesh keeps the DISCO material). It stands beside the model, one model
width along world +X; the comparison moves it into the model's place while it renders. Its Principled
BSDF: Base Color, Subsurface Weight 1, Random Walk, Subsurface Radius (mm) and Scale (Blender units per
mm), IOR = Subsurface IOR = eta, Subsurface Anisotropy 0, Roughness 0.5, Specular IOR Level 0.5 (the
physical reflectance of the IOR). The parameters and the fit go into the ``disco_twin`` custom
property of the twin and the model.
"""
import bpy
import numpy as np
from mathutils import Matrix, Vector

from ..disco_core.render.cycles_twin import TwinParameters
from . import compat

#: the model's custom property naming its twin, and the twin's holding the parameters
TWIN_KEY = "disco_twin"
TWIN_OF_KEY = "disco_twin_of"


def twin_name(obj_name: str) -> str:
    return f"{obj_name} twin"


def find_twin(obj):
    """The model's twin object, or None."""
    rec = obj.get(TWIN_KEY)
    name = rec.get("object") if rec is not None else None
    return bpy.data.objects.get(name) if name else None


def twin_material(name: str, p: TwinParameters):
    mat = bpy.data.materials.get(name) or bpy.data.materials.new(name)
    nt = compat.node_tree(mat, create=True)
    for n in list(nt.nodes):
        nt.nodes.remove(n)
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    out.location = (300, 0)
    b = nt.nodes.new("ShaderNodeBsdfPrincipled")
    # the walk disco_core.render.cycles_twin models (Blender 4.0 - 5.0): from Blender 5.1 it is called
    # "Random Walk (Legacy)", and "Random Walk" is a newer walk with other formulas
    methods = {e.identifier for e in b.bl_rna.properties["subsurface_method"].enum_items}
    b.subsurface_method = "RANDOM_WALK_LEGACY" if "RANDOM_WALK_LEGACY" in methods else "RANDOM_WALK"
    i = b.inputs
    i["Base Color"].default_value = [float(x) for x in p.base_color] + [1.0]
    i["Subsurface Weight"].default_value = 1.0
    i["Subsurface Radius"].default_value = [float(x) for x in p.radius_mm]
    i["Subsurface Scale"].default_value = float(p.scale)
    i["IOR"].default_value = float(p.ior)
    if "Subsurface IOR" in i:
        i["Subsurface IOR"].default_value = float(p.ior)
    if "Subsurface Anisotropy" in i:
        i["Subsurface Anisotropy"].default_value = 0.0
    i["Roughness"].default_value = 0.5
    nt.links.new(b.outputs[0], out.inputs["Surface"])
    return mat


def make_twin(context, obj, p: TwinParameters, fit_info: dict):
    """Create or update the twin of model ``obj`` with parameters ``p``; returns the twin object."""
    twin = find_twin(obj) or bpy.data.objects.get(twin_name(obj.name))
    if twin is None or twin.data != obj.data:
        twin = bpy.data.objects.new(twin_name(obj.name), obj.data)
        context.scene.collection.objects.link(twin)
    me = obj.data
    if len(me.materials) == 0:
        me.materials.append(None)
    mat = twin_material(f"DISCO twin {obj.name}", p)
    slot = twin.material_slots[0]
    slot.link = "OBJECT"
    slot.material = mat
    w = float(max(obj.dimensions)) * 1.25
    twin.matrix_world = Matrix.Translation(Vector((w, 0.0, 0.0))) @ obj.matrix_world
    rec = {"object": twin.name, "material": mat.name, **p.as_dict(), **fit_info}
    twin[TWIN_KEY] = rec
    twin[TWIN_OF_KEY] = obj.name
    obj[TWIN_KEY] = rec
    return twin


def twin_parameters_of(obj) -> dict:
    """The recorded twin parameters of a model (``{}`` when it has no twin)."""
    rec = obj.get(TWIN_KEY)
    if rec is None:
        return {}
    return {k: (v if isinstance(v, (str, int, float)) else np.asarray(v, np.float64).tolist())
            for k, v in rec.to_dict().items()}
