"""The extension's preferences (Edit > Preferences > Add-ons > DISCO).

``bl_idname`` must be the extension's own package name, which Blender chooses when it installs it
(``bl_ext.<repository>.disco``): it is taken from ``__package__``, never written out.
"""
import bpy

#: the extension's root package (this module lives in ``<root>.disco_addon``)
ADDON_PACKAGE = __package__.rpartition(".")[0]


class DISCO_AddonPreferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_PACKAGE

    camera_width: bpy.props.IntProperty(
        name="Camera width", description="Image width (pixels) of new rig cameras (the paper's Lars III: 768)",
        default=768, min=8, max=16384)
    camera_height: bpy.props.IntProperty(
        name="Camera height", description="Image height (pixels) of new rig cameras (the paper's Lars III: 496)",
        default=496, min=8, max=16384)

    def draw(self, context):
        col = self.layout.column()
        col.label(text="New rig cameras")
        row = col.row(align=True)
        row.prop(self, "camera_width")
        row.prop(self, "camera_height")


def get(context) -> DISCO_AddonPreferences | None:
    """The preferences, or None when the extension is not enabled under its package name."""
    addon = context.preferences.addons.get(ADDON_PACKAGE)
    return addon.preferences if addon is not None else None
