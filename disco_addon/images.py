"""Float images in and out of Blender (``pixels.foreach_set`` / ``foreach_get``, no per-pixel loop).

Model textures are data, not colour: float buffers, ``Non-Color``, packed into the .blend as 32-bit
OpenEXR (exact: a round trip through the packed file returns the same floats). Row 0 of an array is
Blender's bottom pixel row, which is also the atlas's v = 0 (disco_core.model.arrays), so nothing flips.
"""
import bpy
import numpy as np


def float_image(name: str, rgba, pack: bool = True):
    """An ``(H, W, 4)`` float32 array as a packed float image ``name`` (an older image of that name is
    replaced)."""
    a = np.ascontiguousarray(rgba, np.float32)
    if a.ndim != 3 or a.shape[2] != 4:
        raise ValueError(f"image {name!r}: array of shape {a.shape}, expected (H, W, 4)")
    old = bpy.data.images.get(name)
    if old is not None:
        bpy.data.images.remove(old)
    h, w = a.shape[:2]
    img = bpy.data.images.new(name, w, h, alpha=True, float_buffer=True, is_data=True)
    img.colorspace_settings.is_data = True
    img.pixels.foreach_set(a.ravel())
    if pack:
        img.file_format = "OPEN_EXR"
        img.pack()
    return img


def image_array(img) -> np.ndarray:
    """An image's pixels as an ``(H, W, C)`` float32 array."""
    w, h = img.size
    out = np.empty(w * h * img.channels, np.float32)
    img.pixels.foreach_get(out)
    return out.reshape(h, w, img.channels)
