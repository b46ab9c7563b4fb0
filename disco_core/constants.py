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

# --- local term: the fit of m(d) per laser spot and the correction texture C (paper §7.1) ----------
#: the paper's split distances (mm): far part fitted on d > xi1, near part on d < xi2 (Figure 8's values)
LOCAL_XI1_MM = 3.0
LOCAL_XI2_MM = 1.0
#: a sample counts as signal where it exceeds this many noise sigmas (per channel)
LOCAL_SIGNAL_SIGMA = 3.0
#: the standard deviation (log units) of the multiplicative surface detail the fit must average over:
#: the error model of every weighted step is var(v) = (LOCAL_DETAIL_LOG * m)^2 + sigma^2
LOCAL_DETAIL_LOG = 0.2
#: the far (log-space) fit needs this many signal points with d > xi1 ...
LOCAL_MIN_FAR_POINTS = 3
#: ... and at least this fraction of the valid samples with d > xi1 (3-sigma noise peaks are ~0.4 % of them) ...
LOCAL_MIN_FAR_FRACTION = 0.25
#: ... spread over at least this weighted standard deviation of d (mm)
LOCAL_MIN_D_SPREAD_MM = 0.25
#: the near fit needs this many signal points with d < xi2
LOCAL_MIN_NEAR_POINTS = 3
#: a near exponent must be resolved: at least LOCAL_MIN_NEAR_POINTS samples within this many decay lengths
LOCAL_NEAR_SUPPORT = 2.0
#: |alpha| bounds (mm^-1): the far part must decay at least this fast (else: no far signal) ...
LOCAL_ALPHA_MIN = 0.01
#: ... and no exponent is steeper than this (a 20 um decay length: below any texel)
LOCAL_ALPHA_MAX = 50.0
#: candidate near exponents searched between LOCAL_MERGE_RATIO * |alpha1| and LOCAL_ALPHA_MAX (log-spaced)
LOCAL_ALPHA2_GRID = 48
#: |alpha2| / |alpha1| below this: the two exponentials are merged into one
LOCAL_MERGE_RATIO = 1.25
#: the near exponential is kept only where it lowers the weighted squared error by this many residual
#: variances (an F-test-like criterion for its 4 parameters; chi^2_4 has its 99.7 % point near 16)
LOCAL_NEAR_MIN_CHI2 = 16.0
#: the far exponent used when neither the spot nor a prior gives one (mm^-1): about the dipole's log slope
#: of Jensen's marble between 3 and 8 mm (-0.56 to -0.69 by channel; the paper's example material)
LOCAL_ALPHA1_DEFAULT = -0.65
#: the automatic prior (median over the call's good spots) needs at least this many of them
LOCAL_PRIOR_MIN_SPOTS = 8
#: reweighting passes of the final colour fit (weights from the model, not the noisy data)
LOCAL_IRLS_ITERATIONS = 2
#: Levenberg-Marquardt steps of the joint refinement after the paper's staged fit (0: the paper's fit alone)
LOCAL_REFINE_ITERATIONS = 10
#: correction texture: data and fit are floored at this many noise sigmas before the ratio m / v ...
LOCAL_C_FLOOR_SIGMA = 2.0
#: ... a sample's weight is halved where the fit is this many noise sigmas (weight q / (1 + q), q = (snr/this)^2)
LOCAL_C_SNR_HALF = 5.0
#: ... without a noise estimate, sigma is taken as this fraction of the spot's fitted peak (per channel)
LOCAL_C_NOISE_REL = 1e-3

# --- baselines (disco_core.render.dipole_fit, disco_core.render.mc_sampling) ---
#: the homogeneous-dipole fit uses F entries above this times the median observed diagonal (per
#: channel): on the demo rig entries under ~2e-5 mm^-2 are at the camera's noise floor
DIPOLE_FIT_MIN_REL = 3e-4
#: ... and above this times the measured floor (the quantile below of the positive entries; a floored
#: or censored F piles its far entries up there)
DIPOLE_FIT_FLOOR_FACTOR = 3.0
DIPOLE_FIT_FLOOR_QUANTILE = 0.01
#: the default fit mode: ``"joint"`` (entries and energy), ``"shape"`` (entries) or ``"match_energy"``
DIPOLE_FIT_MODE = "joint"
#: the joint fit's weight of the energy term against the mean robust cost of one entry ...
DIPOLE_FIT_ENERGY_WEIGHT = 1.0
#: ... and the scale of its robust (soft_l1) loss, natural log: energy residuals under ~5 % count fully
DIPOLE_FIT_ENERGY_SCALE = 0.05
#: a fitted parameter within this (natural log, i.e. ~5 %) of its bound is "at its bound": a warning
DIPOLE_FIT_BOUND_TOL_LOG = 0.05
#: warn when a diffusion length exceeds this times the largest row-column distance among the fitted
#: entries (the fall-off is not resolved)
DIPOLE_FIT_WARN_LENGTH_REACH = 1.5
#: warn when the fit misses the measured energy by more than this fraction
DIPOLE_FIT_WARN_ENERGY = 0.1
#: warn when the RMS log residual of the entries (natural log) exceeds this: far from homogeneous
DIPOLE_FIT_WARN_LOG_RESIDUAL = 0.5

# --- texture atlas (§7: border, bounded stretch; disco_core.geometry.atlas) ----------------------------
#: the chart ladder: xatlas ChartOptions tried in turn until the L-infinity stretch meets the bound
#: (xatlas's defaults, then max_cost 1: smaller, flatter charts). On a scanned horse and the shipped
#: figure no setting measured meets a bound of 2 (docs/atlas.md); max_cost 1 leaves the fewest faces
#: over it (2-7 of 16k) for the splitting that follows, a third rung bought < 3 % of used texels
#: for ~1-2 s more
ATLAS_CHART_LADDER = ({}, {"max_cost": 1.0})
#: when no rung meets the bound, faces over it become charts of their own in at most this many
#: rounds of splitting and packing again ...
ATLAS_SPLIT_ROUNDS = 4
#: ... while their padded charts take at most this fraction of the atlas (the rest stays over the
#: bound, with a warning) ...
ATLAS_SPLIT_BUDGET = 0.05
#: ... and a one-triangle chart that packing pushed over the bound is laid out at most this many
#: times larger than the atlas's texel scale
ATLAS_SPLIT_MAX_GROW = 8.0
#: the worker aims at the bound less this fraction (float32 uv must not tip a face over it)
ATLAS_STRETCH_MARGIN = 1e-3
#: meshes whose smallest triangle is below this area (file units^2, a mesh in metres) are scaled up
#: for xatlas, which drops faces under FLT_EPSILON of area as degenerate
ATLAS_MIN_FACE_AREA = 1e-4
#: barycentric tolerance of the texel-centre-in-triangle test (centres on shared edges go to one face)
ATLAS_BARY_EPS = 1e-9
#: most (triangle, texel) candidate pairs tested at once by the rasteriser (bounded temporaries)
ATLAS_RASTER_BATCH = 2_000_000
#: the straightest-path walk that finds a gutter texel's surface point stops after this many triangles
ATLAS_WALK_MAX_STEPS = 200

# --- real rig: device control (disco_core.rig, paper §4) ---
#: pyserial read timeout of one poll inside a read with a deadline (s): a read overshoots its timeout by at most this
RIG_READ_POLL_S = 0.01
#: a received line longer than this (bytes) without an end of line is garbage (both protocols stay far below)
RIG_MAX_LINE_BYTES = 256
#: default reply timeout of one command (s)
RIG_REPLY_TIMEOUT_S = 1.0
#: default re-sends of an idempotent command after a timeout / garbled reply / disconnect
RIG_RETRIES = 3
#: status polling interval while waiting for the turntable or the galvo (s)
RIG_POLL_S = 0.02
#: an idle turntable must be within this (degrees) of its commanded angle (GRBL reports 3 decimals)
TURNTABLE_POSITION_TOL_DEG = 0.01
#: optical deflection limit of the galvanometer scanner (degrees, each axis), the protocol default
GALVO_LIMIT_DEG = 20.0
#: deflections are sent with this many decimals (degrees): 1e-6 deg, far below a 16-bit DAC step
GALVO_DECIMALS = 6

# --- second pass: local-term samples and the detail texture T_rho (paper §6.3, §7; disco_core.process) ---
#: T_rho: a frame's weight is confidence x min(SNR, this) (one bright frame cannot outweigh all others)
DETAIL_SNR_CAP = 100.0
#: T_rho is renormalised until it samples to 1 within this at every atlas vertex ...
DETAIL_NORM_TOL = 1e-4
#: ... in at most this many rounds
DETAIL_NORM_ITERATIONS = 20
#: kernel parameters are interpolated as ln c (§7.2); c is floored at this fraction of the spot's largest c
#: (a spot without a near part, c2 = 0, stays finite in log)
LOCAL_C_FLOOR_REL = 1e-6

# --- full relighting: the local term's operator (render/local.py) ---
#: the kernels' radial window is 1 up to this fraction of rho1 (the distance to the nearest texel outside
#: the kernel's box), then a smoothstep down to 0 at rho1: the near part the kernels carry and that is
#: taken out of F
LOCAL_WINDOW_INNER = 0.5
#: a kernel entry farther than this many (kernel radius + 1) texel sizes (3D) is not a neighbour (a
#: direct hit on another chart through a too-narrow gutter) and is dropped
LOCAL_MAX_REACH = 4.0
#: ... then polished so the renderer's bilinear look-up at every atlas vertex is 1: least squares regularised
#: towards no change with this weight (relative to a look-up's unit weight) ...
DETAIL_POLISH_LAMBDA = 3e-3
#: ... per-vertex polish factors kept within [1 / this, this]
DETAIL_POLISH_MAX = 2.0
#: fixed-point iterations of the seam operator (gutter values = bilinear reconstruction at their exact
#: surface point, whose taps may be gutter texels again); the error shrinks geometrically, ~1e-4 by 12
ATLAS_SEAM_ITERATIONS = 12
#: seam-operator weights below this are dropped (rows are renormalised)
ATLAS_SEAM_PRUNE = 1e-4
#: Monte Carlo exit sampling: this fraction of the global term's samples is drawn uniformly by area
#: ("defensive" importance sampling: every point with a positive response has a positive density)
MC_DEFENSIVE = 1e-3

# --- calibration (disco_core.calibrate, paper §4.4) ---
#: a board image needs at least this many ChArUco corners to enter the intrinsics fit
CALIB_MIN_CORNERS = 8
#: ... and is dropped (named) when its own reprojection RMS exceeds this many times the median
CALIB_OUTLIER_FACTOR = 3.0

# --- cameras and acquisition (disco_core.rig.cameras, disco_core.rig.acquire, paper §4, §4.2) ---
#: a camera that delivers no frame within this many seconds raises CameraTimeout
CAMERA_TIMEOUT_S = 10.0
#: the folder camera takes a new EXR once its size stayed the same for this long (s) ...
CAMERA_FOLDER_STABLE_S = 0.05
#: ... looking for new files this often (s)
CAMERA_FOLDER_POLL_S = 0.02
#: on resume, the CRCs of this many last committed files are checked (all with --verify-all)
ACQUIRE_VERIFY_LAST = 16
#: device faults on one capture before the acquisition gives up (safe stop, resumable)
ACQUIRE_MAX_ATTEMPTS = 5
#: silhouette segmentation: threshold between the border's background and the object's 99th percentile
SIL_THRESHOLD_REL = 0.002
#: ... and silhouette components smaller than this many pixels are specks
SIL_MIN_AREA_PX = 20
#: silhouette rendering: samples per pixel side (coverage in steps of 1 / this^2)
SIL_SUPERSAMPLE = 4
#: registration: Gaussian blur widths (pixels) of the coarse-to-fine schedule
SIL_BLUR_SCHEDULE_PX = (4.0, 2.0, 1.0, 0.5)
#: ... finite-difference step of the numeric Jacobian (pixels of contour motion; at least blur / 4)
SIL_FD_STEP_PX = 0.3

# --- scan planning (disco_core.plan; the Blender extension's Scan plan panel) ---
#: bytes per pixel of one laser frame by (storage, compression): the demo rig's measured bytes per frame
#: (demo_scene.toml's [rig] comments, `disco bench exr`, 160 x 128 = 20480 pixels) / 20480. Compressed sizes
#: depend on the content (noise defeats compression): an estimate for other frame sizes, not a bound
PLAN_FRAME_BYTES_PER_PIXEL = {
    ("half", "none"): 43.3e3 / 20480, ("half", "rle"): 37.3e3 / 20480, ("half", "zips"): 18.9e3 / 20480,
    ("half", "zip"): 11.1e3 / 20480, ("half", "piz"): 10.1e3 / 20480,
    ("float", "none"): 84.3e3 / 20480, ("float", "rle"): 58.9e3 / 20480, ("float", "zips"): 26.3e3 / 20480,
    ("float", "zip"): 15.8e3 / 20480, ("float", "piz"): 41.3e3 / 20480,
}
#: the fully lit image of a view (RGB half/zips, capture.dataset.CaptureWriter.write_lit), bytes per pixel:
#: 25.0 kB per 160 x 128 image measured in a virtual capture of the demo cow
PLAN_LIT_BYTES_PER_PIXEL = 25.0e3 / 20480
#: suggest_cameras: default number of candidate positions on the sphere around the object ...
PLAN_CANDIDATES = 48
#: ... between these elevations (degrees above the horizontal through the object's centre: the turntable
#: plate blocks views from below)
PLAN_CANDIDATE_ELEVATION_DEG = (0.0, 70.0)
#: ... at this many bounding radii from the centre when the rig has no camera to copy the distance from
PLAN_CANDIDATE_DISTANCE_RADII = 4.0
#: the paper's HDR camera (§4.2: Silicon Vision Lars III, 768 x 496 pixels) for a rig without cameras
PAPER_CAMERA_SIZE = (768, 496)
#: its horizontal field of view (degrees) when nothing else is known (25 mm lens, 2/3" class sensor)
PAPER_CAMERA_FOV_X_DEG = 24.0
#: white balance / drift reference: the smallest half-size (pixels) of the window summed around a spot
WB_WINDOW_PX = 4
#: drift gauge across a camera move: lines fitted to this many reference revisits per colour on each side
DRIFT_CONTINUITY_REFS = 4
#: projector pose fit: soft-L1 loss scale (mm of hit-to-ray distance; ~3x a good back-projection's error)
PROJ_LOSS_MM = 0.5
#: ... and the fewest hit points it accepts
PROJ_MIN_HITS = 12
#: ... from a capture: hits whose surface faces the camera and the projector with at least this cosine
PROJ_MIN_COS = 0.5
#: Blender lights (render.blender_lights): a spot or model object whose axes' scales differ by more than this
#: fraction is scaled non-uniformly (refused: Cycles would stretch a spot's cone into an ellipse)
BLENDER_UNIFORM_SCALE_TOL = 1e-4
#: ... a projector made in Blender gets a cone this many times its slide's frustum diagonal (the cone's hard
#: edge stays clear of the slide's corners)
BLENDER_PROJECTOR_CONE_MARGIN = 1.01
#: Cycles comparison (render.cycles_twin): pixels count where every render's alpha is at least this (the
#: silhouette's partly covered pixels are left out)
COMPARE_MIN_ALPHA = 0.999

# --- environment lights (disco_core.specs; the renderer's render.lights, the truth's simulate.truth_lights) ---
#: the model renderer integrates an environment over this many fixed Fibonacci-sphere directions (each a
#: directional light of solid angle 4 pi / n, shadowed); on the demo cow (vertices) the irradiance differs from
#: that of 4x the directions by 0.28 % RMS (uniform sky), 0.27 % / 0.44 % / 0.75 % (lobes, kappa = 4 / 8 / 16;
#: docs/rendering.md): sharper lobes need more (``env_directions``)
ENV_DIRECTIONS = 1024
#: point x direction pairs per Embree call of the environment integration (bounded temporaries, ~250 MB)
ENV_RAY_BLOCK = 2_000_000
#: samples (shadow rays per point) of a soft light: an area light, a point/spot light with a radius, a sun with an
#: angle (render.lights); the penumbra is resolved in steps of 1/32
LIGHT_SAMPLES = 32
#: an image sky (an HDRI) is integrated over this many Fibonacci cells, each a directional light at the cell's
#: brightness-weighted mean direction: on the demo cow under a sky with a 2.5-degree sun, 1.1 % rel. RMSE
#: against every pixel as a light with 1024 cells, 0.4 % with 2048 (tests/core/test_environment_image.py)
ENV_IMAGE_DIRECTIONS = 2048
#: order of the spherical harmonics of the precomputed environment transfer (render.env_transfer):
#: (order + 1)^2 coefficients per chart texel; ``disco bench environment`` measures its error
ENV_SH_ORDER = 8
#: the ground truth integrates an environment over each point's own hemisphere: this many rings (Gauss-Legendre
#: in cos theta, cosine-weighted) x angles (each ring turned by the golden ratio); on the demo cow its
#: irradiance differs from that of 4x the directions by 0.35 % RMS (uniform sky), 0.55 % (a lobe, kappa = 8):
#: the self-shadowing's edges dominate (exact for an unshadowed uniform sky)
TRUTH_ENV_GRID = (16, 32)
#: the truth's shadow rays start this far (mm) above the surface along its normal
TRUTH_SHADOW_OFFSET_MM = 2e-3

# --- the realism stage of the virtual rig: the scanned mesh (disco_core.simulate.scan_mesh) -----------
#: the scan's base (the truth split by midpoint subdivision) has this many times the target's vertices
SCAN_BASE_FACTOR = 4
#: rounds of (Delaunay flips, tangential relaxation, projection onto the truth) of the isotropic remesh
SCAN_REMESH_ROUNDS = 8
#: an edge is flipped only where its two triangles are this flat (cosine of their dihedral angle)
SCAN_FLIP_MIN_COS = 0.94
#: scan vertices equal to this many decimals of a millimetre count as one position
SCAN_COINCIDENT_DECIMALS = 6
#: area-uniform samples per surface for the scan-to-truth distances
SCAN_DISTANCE_SAMPLES = 20000
# ---- the beam light (a collimated Gaussian laser beam, render/lights.py; specs/emission.py) -----------
#: the beam's Gaussian profile is cut at this many 1/e^2 radii (it holds 1 - e^-18 of the power there;
#: the profile is renormalised to carry the full power)
BEAM_TRUNCATION_RADII = 3.0
#: rays of the beam's cross-section cubature (a Fibonacci disc of BEAM_TRUNCATION_RADII radii, Gaussian
#: weights): ~0.17 mm apart for a 1 mm beam, finer than the 512^2 atlas's texels on the demo cow
BEAM_RAYS = 1024
#: the light map keeps its texel evaluation of a beam (rescaled to the cubature's exact entering power)
#: while the two totals agree to this fraction; otherwise (texels too coarse for the beam) it splats the
#: cubature's rays onto their nearest chart texels
BEAM_TEXEL_TOLERANCE = 0.25

# ---- closure of the training data (process/closure.py) -------------------------------------------
#: accepted laser frames a finished model re-renders by default (ProcessOptions.closure_frames)
CLOSURE_FRAMES = 150
#: distance bands (mm, 3D from the spot's hit point) the closure ratio is also reported in
CLOSURE_BANDS_MM = (2.0, 6.0, 15.0)
#: a pixel takes part when the model predicts at least this many noise sigmas ...
CLOSURE_MODEL_SIGMA = 3.0
#: ... or the frame measures at least this many (a model too dark somewhere still shows there)
CLOSURE_MEASURED_SIGMA = 5.0
#: beams relit at once (the light map and local term hold n_lights x atlas^2 x 3 floats)
CLOSURE_BATCH = 16
#: at most this many pairs of neighbouring accepted frames per colour from which the photon (shot-noise)
#: gain is estimated when the capture does not state it ...
CLOSURE_SHOT_PAIRS = 48
#: ... read until a colour has this many usable pixels (their residuals)
CLOSURE_SHOT_PIXELS = 3000
#: ... from their pixels at least this far (mm) from both spots, where the log ratio of the two frames is
#: smooth on the pixel scale (its curvature there is < 10 % of the noise on the demo rig)
CLOSURE_SHOT_FAR_MM = 8.0
