"""Tolerances and physical defaults in one place (trimesh's ``constants.py`` manner)."""
from __future__ import annotations

#: relative index of refraction used when a scene does not say (paper §3.2, after Jensen et al. 2001)
ETA_DEFAULT = 1.3
#: laser wavelengths in nm (paper §4.1): red diode, green and blue solid-state
LASER_WAVELENGTHS_NM = (635.0, 532.0, 476.0)
#: the colour channels, in order
CHANNELS = ("r", "g", "b")
#: frames per second of the paper's acquisition (§4)
ACQUISITION_FPS = 15.0

#: lengths below this (mm) count as zero: degenerate edges, coincident points
EPS_LENGTH_MM = 1e-9
#: areas below this (mm^2) count as a degenerate triangle
EPS_AREA_MM2 = 1e-12
#: generic guard against division by zero in ratios of positive quantities
EPS_DIV = 1e-30
#: floor, relative to a column's peak, below which throughput values are clamped before log
LOG_FLOOR_REL = 1e-7
#: absolute floor for log-space filtering of throughput factors (mm^-2)
LOG_FLOOR_ABS = 1e-12
#: ray origins are pushed off the surface by this (mm) to avoid self hits
RAY_OFFSET_MM = 1e-4
#: a surface point counts as visible when the camera ray hits within this distance (mm) of it
VISIBILITY_TOL_MM = 0.05
