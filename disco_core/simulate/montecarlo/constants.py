"""Constants of the Monte Carlo truth engine, in one place (trimesh's ``constants.py`` manner).

Lengths in mm, coefficients in mm^-1. Each scene-facing default is also documented in
``docs/montecarlo.md`` (the ``[montecarlo]`` table and the ``[material]`` keys ``g``, ``roughness``).
"""
from __future__ import annotations

#: Henyey-Greenstein anisotropy when a scene does not give ``[material] g``: isotropic scattering. With
#: ``sigma_s = sigma_s' / (1 - g)`` (similarity), multiple scattering hardly depends on g; g = 0 needs the
#: fewest collisions per millimetre of transport (the walk's cost is proportional to sigma_s)
G_DEFAULT = 0.0
#: |g| below this is sampled as exactly isotropic (the HG inversion formula cancels catastrophically)
G_ISOTROPIC_EPS = 1e-4
#: largest |g| accepted (HG with |g| -> 1 is a delta; sigma_s = sigma_s'/(1-g) explodes)
G_MAX = 0.99

#: photons pushed off the boundary by this (mm) after a crossing or reflection (Embree is float32:
#: ~4e-6 mm resolution at 35 mm from the scene centre)
SURFACE_EPS_MM = 2e-4
#: Russian roulette on a photon's weight: below this fraction of its starting weight ...
RR_WEIGHT_MIN = 0.1
#: ... it survives with probability weight / (this fraction), weighted up to it
RR_WEIGHT_SURVIVE = 0.2
#: a walk is cut (and counted as truncated) after this many tentative collisions: never reached with
#: roulette (a marble photon lives ~1e3-1e4 collisions); a guard against a leaking boundary
MAX_STEPS = 200_000
#: photons walked at once (structure-of-arrays batch); the source tops the batch up when it drains
BATCH_PHOTONS = 32768
#: ... topped up when fewer than this fraction of the batch is still alive
REFILL_FRACTION = 0.5

#: camera/light connections are always made within this many mean free paths (1/sigma_t,min) of the
#: boundary; deeper vertices connect with probability exp(-(depth*sigma_t,min - this)) (weighted 1/q)
CONNECT_DEPTH_MFP = 3.0
#: laser frames: each real collision connects (to every camera) with this probability, weighted 1/q (unbiased).
#: A photon's ~50-100 connections within the depth are strongly correlated, so thinning them costs little noise:
#: measured on the bench's marble sphere, 4 cameras, q = 0.25 raises the far-field pixel noise per photon by
#: ~8 % and the bright core's by ~30 % but runs 3.6x faster (2-3x more efficient for both; docs/montecarlo.md)
CONNECT_PROBABILITY = 0.25
#: refraction-path search: fixed-point iterations facet -> refraction point -> ray -> facet
CONNECT_ITERATIONS = 6
#: ... then every facet near the straight path's exit is solved too: those within this factor of the
#: straight path's length (at least CONNECT_BALL_MIN_MM, at most CONNECT_BALL_MAX_MM) of that exit (the
#: kernel: facets of the BVH leaves within it; numpy: facets whose centroid lies within it plus their
#: circumradius). The fixed point and the one-ring with a verifying ray limited to the refraction point
#: missed 6-9 % of the connections' weight inside the thin-limbed figure (a refraction point on the plane's
#: extension, a cycle between two facets, a second solution a few facets away;
#: tests/core/test_montecarlo_connect.py). A larger ball costs time, a refraction solve per facet the cull
#: keeps; measured on 392 points inside the figure (share of a camera's weight found by the kernel) and
#: 6000 (microseconds per connection, two busy cores; the fixed point alone 7-11, with its one-ring 20):
#: 1.0 x length within 1.5-4 mm: 0.99986, 69 us; 0.5 within 1-3 mm: 0.998, 48 us; 0.3 within 0.8-2 mm:
#: 0.988, 38 us; no ball: 0.91. The middle one is the default: its 0.2 % is far below a frame's noise
#: (docs/montecarlo.md, "Method")
CONNECT_BALL_FACTOR = 0.5
CONNECT_BALL_MIN_MM = 1.0
CONNECT_BALL_MAX_MM = 3.0
#: Newton-bisection steps of the planar refraction solve (quartic in one unknown; quadratic convergence)
REFRACT_NEWTON_STEPS = 30
#: a solved exit point counts as inside its facet with this barycentric slack (the neighbour test
#: then decides which facet owns a point on a shared edge)
BARY_SLACK = 1e-9

#: distance-grid cell (mm) of the safe-distance lower bound (skips ray casts and sets connection roulette)
SDF_CELL_MM = 1.0
#: surface samples per cell side used to build the distance grid (the sampling error enters the bound)
SDF_SAMPLES_PER_CELL = 4
#: cells within this many cells of the surface get the exact distance to the samples (kd-tree); farther ones
#: a distance-transform bound (a little smaller: they are never near a flight's length from the surface)
SDF_NEAR_CELLS = 4

#: independent batches for standard errors (images, tallies)
N_BATCHES = 8

#: the walk's implementations (``[montecarlo] kernel``): "numba", the compiled kernel (kernel.py), and "numpy",
#: the vectorised reference (walk.py, connect.py); both compute the same estimators
KERNELS = ("numba", "numpy")
#: the default: the compiled kernel (the walk falls back to numpy where numba or a feature is missing)
KERNEL_DEFAULT = "numba"
#: photons the compiled walk takes from the source per round (memory: ~100 bytes each)
FAST_ROUND_PHOTONS = 65536
#: chunks per round, walked in parallel (each owns whole sources: no two threads write one tally); fixed,
#: not the thread count, so that a seed gives the same result on any machine
FAST_CHUNKS = 64

#: the version of the truth engine's estimators: a cached validation capture simulated by another version is
#: simulated again (``report.validation.simulate_cached``). 2: the connections' complete refraction-path
#: search (connect.py); version 1 captures lack part of the light a few mm from where it entered on thin parts.
#: 3: the ball's radius 0.3 straight-path lengths within 0.8-2 mm (was 1.0 within 1.5-4 mm)
ENGINE_VERSION = 3
