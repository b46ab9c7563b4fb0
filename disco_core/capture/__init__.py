"""Capture: the dataset format (manifest, EXR frames, journal) and HDR frame I/O."""
