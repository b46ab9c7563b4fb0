"""What differs between the Blender versions the extension supports (4.2 LTS to 5.3; bpy adapter).

- **Node trees of lights, worlds and materials.** In Blender 4.x an ID block's ``node_tree`` is in use
  only while ``use_nodes`` is set (and does not exist before). From 5.0 materials and worlds always have
  their tree in use and ``Material.use_nodes`` raises a DeprecationWarning ("expected to be removed in
  Blender 6.0"); a 5.0 light still gets its tree from ``use_nodes``; from 5.1 lights always have one too
  (``SpotLight.use_nodes`` deprecated). :func:`node_tree` hides the difference.
"""
import bpy

#: the Blender version from which an existing node tree is always the one in use
NODES_ALWAYS_FROM = (5, 0, 0)


def node_tree(idb, create: bool = False):
    """The node tree ``idb`` (a light, world or material) renders with, or None when it renders without one;
    ``create`` switches nodes on first where a version needs that (``use_nodes`` is touched only where no tree
    exists yet, so never where it is deprecated)."""
    nt = getattr(idb, "node_tree", None)
    if nt is not None and tuple(bpy.app.version) >= NODES_ALWAYS_FROM:
        return nt
    if create and not idb.use_nodes:
        idb.use_nodes = True
    return idb.node_tree if idb.use_nodes else None
