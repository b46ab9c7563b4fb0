"""Blender operators of the DISCO extension: thin translators (glTF-Blender-IO's manner).

Each ``execute`` copies its properties into a settings object, calls one ``disco_core`` function, and
turns a :class:`disco_core.errors.DiscoError` into ``self.report({'ERROR'}, ...)`` + ``{'CANCELLED'}``.
The classes are registered by :mod:`disco_addon` (its one tuple of classes).
"""
