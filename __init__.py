"""DISCO Blender extension root (DESIGN.md layout): hands off to :mod:`disco_addon`.

Blender imports this folder as the package ``bl_ext.<repository>.disco``; everything below it is
imported relatively (``from . import disco_addon``), so the package name may be anything.

The import is inside the functions: pytest treats the repository root as a package and imports this
file when it collects ``tests/``, where ``bpy`` may be absent (the core tests never need it).
"""


def register():
    from . import disco_addon

    disco_addon.register()


def unregister():
    from . import disco_addon

    disco_addon.unregister()
