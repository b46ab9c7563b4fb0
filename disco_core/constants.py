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

# --- per-view precompute, spot detection and resampling (paper §5, §6.1) -----------------------------
#: a vertex's four bilinear pixel rays must hit the mesh within this many (foreshortened) pixel footprints
STENCIL_TOL_PX = 2.0
#: ... and never farther than this many mean edge lengths of the vertex (the sample must represent it)
STENCIL_MAX_EDGES = 1.0
#: ... on triangles whose normal is within acos(this) of the vertex normal
STENCIL_MIN_COS_NORMAL = 0.7
#: grazing-angle limit (degrees) for viewing and laser incidence (§3.2, §5)
GRAZING_LIMIT_DEG = 80.0
#: a spot is visible if its peak exceeds this many times the median of a ring around it
SPOT_THRESHOLD = 6.0
#: radius (pixels, Chebyshev) of the ring whose median is the spot's local background
SPOT_RING_PX = 3
#: camera-derived laser hit and projector-predicted hit may differ by this much (mm)
HIT_TOLERANCE_MM = 2.0
#: mirror direction within this angle (degrees) of the camera: the frame may hold a specular highlight
SPECULAR_REJECT_DEG = 15.0
#: in such frames, samples closer than this (mm) to the spot are rejected
SPECULAR_RADIUS_MM = 4.0
#: a barycentric weight above this makes the vertex "lit"
LIT_MIN_BARY = 1e-6

# --- virtual rig (disco_core.simulate) ---
#: seconds of laser warm-up before each colour of a view (paper §4: breaks when the colour changes)
SIM_LASER_WARMUP_S = 5.0
#: seconds to rotate the turntable to the next angle
SIM_TURNTABLE_MOVE_S = 10.0
#: seconds to move the camera to its next position (done by hand in the paper)
SIM_CAMERA_MOVE_S = 60.0
#: width (radians, Gaussian sigma) of the specular lobe of the laser's surface reflection
SPECULAR_LOBE_RAD = 0.06
#: width (pixels, Gaussian sigma) of a specular glint in the image
GLINT_SIGMA_PX = 1.0
#: mantissa bits of the LARS III floating quantiser (paper §4.2)
LARS_MANTISSA_BITS = 10
#: surface samples of the one-bounce interreflection
INTERREFLECTION_SAMPLES = 1500
#: hole filling (§6.2): edges shorter than this fraction of the median edge count as this long for the
#: 1/e filter weights, so a sliver or zero-length edge cannot make a weight overflow (caps w at 1e3 x typical)
FILTER_MIN_EDGE_REL = 1e-3
#: hole filling, close points: softening of the distance weights 1/(|e_mn - e_kc| + s), relative to the
#: median edge length
CLOSE_DISTANCE_SOFTENING_REL = 0.1
#: hole filling, median (psi = sign) by IRLS: differences below this (log units) count as this
IRLS_EPS_LOG = 1e-3
#: rays cast on the beam's 1/e^2 radius to detect a footprint that straddles an occluding contour
SPLIT_RAYS = 8
#: a ring ray landing farther than this many (foreshortened) beam radii from the centre splits the beam
SPLIT_FACTOR = 2.0
#: log-space bilinear interpolation only where all four pixels exceed this many noise floors
LOG_INTERP_SNR = 20.0
#: background pixels exactly 0 in at least this fraction: the camera clips at 0 (noise sigma = sqrt(2) RMS)
CLIPPED_ZERO_FRACTION = 0.25
#: censoring (§6.1 departure): an F entry below this many noise sigmas (R_d units) is "observed: tiny"
DETECT_SIGMA = 3.0
#: with the projector's hits, the back-projected peak only checks consistency: this many hit tolerances
PROJECTOR_CHECK_FACTOR = 2.0
#: hat-function sampling (§6.1 departure): a vertex is sampled in a view only where the pixels that see its
#: triangle fan (non-grazing) cover at least this fraction of its hat-function integral A_r
HAT_MIN_COVERAGE = 0.5
