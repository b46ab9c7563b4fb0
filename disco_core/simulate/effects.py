"""The effects of the virtual rig (paper §3.2, §4.1, §4.2): only listed effects are computed.

Each effect is a small pure function (or, for interreflection, a once-per-scene precomputation) that the
drivers (:mod:`disco_core.simulate.rig`, :mod:`disco_core.simulate.rig_frame`, :func:`apply_camera`) call
only when the scene lists the effect: the branch is in the driver, so an unlisted effect's code is never
entered, costs nothing and consumes no random numbers (``tests/core/test_simulate_effects_only.py``
makes every function of an effect raise and simulates a capture without it).

- ``fresnel``: :func:`transmittance` — exact unpolarised Fresnel transmittance in and out (η from the
  material); without it the drivers use 1.
- ``beam_footprint``: :func:`beam_subrays` — the Gaussian beam (§4.1: "about 2 mm") as a 7-point cubature
  of the 2D Gaussian (Stroud's degree-5 rule: the centre with weight 1/2 and six rays on the 1/e² radius
  with 1/12 each), realised as small angular offsets of the projector ray, so that each sub-ray hits the
  real surface (foreshortening, partial misses at silhouettes). Without it the driver casts a single ray.
- ``specular``: :func:`specular_glints` — the laser's surface reflection. Power ``P F_r(θ_i)`` goes into a
  Gaussian lobe of width ``SPECULAR_LOBE_RAD`` around the mirror direction (a slightly rough surface);
  the camera sees the intensity in its direction as a point source at the hit point, blurred to a
  Gaussian of ``GLINT_SIGMA_PX`` pixels. The lobe is taken about the smooth (interpolated vertex) normal,
  the surface the mesh approximates, so glints do not jump from facet to facet. With the demo rig an
  aligned glint is about as bright as the subsurface peak (a few percent of the lasers glint per view).
- ``shot_noise``, ``read_noise``, ``dynamic_range``: :func:`shot_noise`, :func:`read_noise`,
  :func:`quantise_lars`, applied in that order by :func:`apply_camera` — Poisson photon noise
  (``photons_at_full_scale`` photons at full scale), Gaussian read noise of ``read_noise * floor``, and the
  LARS III response (§4.2): clipping at full scale and a floating quantiser. The LARS pixel picks an
  exposure time among powers of two and digitises the charge; we model that as a float with
  ``LARS_MANTISSA_BITS`` (10) bits of mantissa whose smallest step is the 120 dB floor: uniform steps of
  ``floor`` up to ``2^10 floor``, relative steps of ``2^-10`` above (the "denormal" range is the longest
  exposure). Negative readings clip to 0.
- ``laser_drift``: :func:`drift_factor` — ``P(t) = P (1 + a sin(2π t / T + φ_c))`` with a different,
  seeded phase per laser; and, to monitor it, revisits of a lab-fixed grey reference tile
  (:class:`ReferenceTile`, :func:`reference_radiance`) every ``[rig.drift] reference_every`` laser frames
  (``disco_core.calibrate.drift`` estimates and corrects the drift from them).
- ``interreflection``: :class:`Interreflection` — one bounce, see its docstring for the approximation.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..constants import (GLINT_SIGMA_PX, INTERREFLECTION_SAMPLES, LARS_MANTISSA_BITS, SPECULAR_LOBE_RAD,
                         VISIBILITY_TOL_MM)
from ..geometry.frames import Camera
from ..geometry.mesh import Mesh
from ..geometry.raycast import first_hits, visible_from
from ..optics.fresnel import fresnel_reflectance, fresnel_transmittance
from .lit_image import rd_weighted_sum
from .scene import CameraModel

#: Stroud's 7-point degree-5 cubature of the 2D Gaussian: (radius / (1/e^2 radius), angle, weight)
_BEAM_RULE = [(0.0, 0.0, 0.5)] + [(1.0, j * np.pi / 3.0, 1.0 / 12.0) for j in range(6)]
#: lobe values below this are no glint (no cost, exact zero)
_LOBE_CUTOFF = 1e-6


def transmittance(cos_theta, eta: float) -> np.ndarray:
    """The ``fresnel`` effect: Fresnel transmittance ``(n,)`` for cosines ``(n,)`` (the drivers use 1
    without it)."""
    return fresnel_transmittance(np.asarray(cos_theta, dtype=np.float64), eta)


def central_ray(directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A beam without the ``beam_footprint`` effect: ``(directions (k, 1, 3), weights [1.0])``."""
    return np.asarray(directions, dtype=np.float64)[:, None, :].copy(), np.ones(1)


def beam_subrays(directions: np.ndarray, distance_mm: np.ndarray,
                 beam_radius_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Sub-rays of a Gaussian beam (the ``beam_footprint`` effect).

    ``directions (k, 3)`` unit central rays, ``distance_mm (k,)`` distance to their hit. Returns
    ``(sub (k, S, 3) unit directions, weights (S,) summing to 1)``; the ring rays are tilted by
    ``atan(beam_radius / distance)`` so that they land on the 1/e² radius in the plane normal to the beam.
    ``S = 1`` (the central ray) when the radius is 0.
    """
    d = np.asarray(directions, dtype=np.float64)
    if beam_radius_mm <= 0:
        return central_ray(d)
    helper = np.where(np.abs(d[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    u = np.cross(d, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(d, u)
    tan = beam_radius_mm / np.maximum(np.asarray(distance_mm, float), 1e-6)
    rule = np.array(_BEAM_RULE)
    off = rule[:, 0][None, :, None] * tan[:, None, None] * (
        np.cos(rule[:, 1])[None, :, None] * u[:, None, :] + np.sin(rule[:, 1])[None, :, None] * v[:, None, :])
    sub = d[:, None, :] + off
    sub /= np.linalg.norm(sub, axis=2, keepdims=True)
    return sub, rule[:, 2].copy()


def specular_glints(mesh: Mesh, camera: Camera, points: np.ndarray, normals: np.ndarray, dirs: np.ndarray,
                    weights: np.ndarray, eta: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Glints of the laser's surface reflection in one view, per milliwatt of laser power.

    ``points, normals, dirs (k, S, 3)`` sub-ray hits, unit normals and unit incident directions;
    ``weights (k, S)`` sub-ray power fractions (0 for a miss). Returns sparse ``(laser (n,) int64, pixel
    (n,) int64 row-major, radiance (n,) float64 per mW)``, to be added to the laser frames; only sub-rays
    whose mirror lobe reaches the camera and whose hit point the camera sees are rendered.
    """
    k, S = weights.shape
    p, n, d = points.reshape(-1, 3), normals.reshape(-1, 3), dirs.reshape(-1, 3)
    w = weights.reshape(-1)
    cos_i = -np.einsum("ij,ij->i", d, n)
    mirror = d + 2.0 * cos_i[:, None] * n
    to_cam = camera.center - p
    dist = np.linalg.norm(to_cam, axis=1)
    to_cam /= np.maximum(dist, 1e-12)[:, None]
    ang = np.arccos(np.clip(np.einsum("ij,ij->i", mirror, to_cam), -1.0, 1.0))
    lobe = np.exp(-0.5 * (ang / SPECULAR_LOBE_RAD) ** 2)
    cand = np.flatnonzero((w > 0) & (cos_i > 0) & (lobe > _LOBE_CUTOFF))
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
    if len(cand) == 0:
        return empty
    cand = cand[visible_from(mesh, p[cand], camera.center, n[cand])]
    if len(cand) == 0:
        return empty
    # intensity (mW/sr per mW) of a point source; sum over pixels of L = I f^2 / dist^2 (pinhole)
    intensity = w[cand] * fresnel_reflectance(cos_i[cand], eta) * lobe[cand] / (2.0 * np.pi * SPECULAR_LOBE_RAD**2)
    f = camera.K[0, 0]
    total = intensity * f * f / dist[cand] ** 2
    uv, _ = camera.project(p[cand])
    rad = int(np.ceil(3.0 * GLINT_SIGMA_PX))
    oy, ox = np.mgrid[-rad:rad + 1, -rad:rad + 1]
    cu = np.rint(uv[:, 0]).astype(np.int64)[:, None] + ox.ravel()[None, :]
    cv = np.rint(uv[:, 1]).astype(np.int64)[:, None] + oy.ravel()[None, :]
    g = np.exp(-0.5 * ((cu - uv[:, :1]) ** 2 + (cv - uv[:, 1:]) ** 2) / GLINT_SIGMA_PX**2)
    g /= 2.0 * np.pi * GLINT_SIGMA_PX**2
    ok = (cu >= 0) & (cu < camera.width) & (cv >= 0) & (cv < camera.height)
    laser = np.broadcast_to((cand // S)[:, None], cu.shape)
    val = total[:, None] * g
    return laser[ok].astype(np.int64), (cv * camera.width + cu)[ok], val[ok]


def quantise_lars(radiance: np.ndarray, floor: float, full_scale: float,
                  bits: int = LARS_MANTISSA_BITS) -> np.ndarray:
    """The LARS III response: clip to ``[0, full_scale]``, then a float quantiser with ``bits`` of
    mantissa whose smallest (uniform, "denormal") step is ``floor``. Shape of the input; float32 stays
    float32 (exact: the quantised values have 10 significant bits), anything else becomes float64."""
    r = np.asarray(radiance)
    if r.dtype != np.float32:
        r = r.astype(np.float64)
    dt = r.dtype.type
    x = np.clip(r, dt(0.0), dt(full_scale))
    x *= dt(1.0 / floor)
    # step = 1 below 2^bits, 2^(e - bits) above, e = floor(log2 x) (frexp: x = m 2^p, m in [0.5, 1))
    _, p = np.frexp(x)
    p -= 1 + bits
    np.maximum(p, 0, out=p)
    step = np.ldexp(np.ones_like(x), p)
    x /= step
    np.rint(x, out=x)
    x *= step
    x *= dt(floor)
    np.minimum(x, dt(full_scale), out=x)
    x[r >= full_scale] = dt(full_scale)
    return x


def shot_noise(radiance: np.ndarray, model: CameraModel, rng: np.random.Generator) -> tuple[np.ndarray, int]:
    """The ``shot_noise`` effect: Poisson photon noise, ``photons_at_full_scale`` photons at full scale.
    Returns ``(radiance (new array, negatives clipped to 0), draws)``; only lit pixels draw (Poisson(0) is 0)."""
    scale = model.photons_at_full_scale / model.full_scale
    x = np.maximum(radiance, 0.0)
    lit = x > 0
    x[lit] = rng.poisson(x[lit] * scale) / scale
    return x, int(lit.sum())


def read_noise(radiance: np.ndarray, model: CameraModel, rng: np.random.Generator) -> tuple[np.ndarray, int]:
    """The ``read_noise`` effect: Gaussian noise of ``read_noise * floor`` on every pixel -> ``(radiance, draws)``."""
    x = radiance + rng.normal(0.0, model.read_noise * model.floor, size=radiance.shape)
    return x, x.size


def apply_camera(radiance: np.ndarray, model: CameraModel, effects, rng: np.random.Generator) -> tuple[np.ndarray, int]:
    """Camera effects on radiance frames ``(..., P) float64`` (mW mm^-2 sr^-1) -> ``(radiance, draws)``
    (float32 after ``dynamic_range``, whose output has 10 significant bits; float64 otherwise).

    The driver of the camera effects: calls, in this order and only if listed, :func:`shot_noise`,
    :func:`read_noise` (when ``model.read_noise > 0``) and :func:`quantise_lars` (``dynamic_range``).
    ``draws`` counts the random numbers taken from ``rng`` (0 when no noise is listed).
    """
    x = radiance
    draws = 0
    if "shot_noise" in effects:
        x, n = shot_noise(x, model, rng)
        draws += n
    if "read_noise" in effects and model.read_noise > 0:
        x, n = read_noise(x, model, rng)
        draws += n
    if "dynamic_range" in effects:
        x = quantise_lars(np.asarray(x, dtype=np.float32), model.floor, model.full_scale)
    return x, draws


def drift_phases(seed: int) -> np.ndarray:
    """``(3,)`` phases (radians) of the power drift of the r, g, b lasers; seeded, independent of the
    noise stream, and at least 60° apart."""
    base = np.random.default_rng([int(seed) & 0xFFFFFFFF, 0xD81F7]).uniform(0.0, 2.0 * np.pi)
    return np.mod(base + np.array([0.0, 2.0, 4.0]) * np.pi / 3.0 + np.array([0.0, 0.3, -0.2]), 2.0 * np.pi)


def drift_factor(t_s, amplitude: float, period_s: float, phase: float) -> np.ndarray:
    """Relative laser power ``1 + a sin(2π t / T + φ)`` at times ``t_s (n,)`` seconds."""
    return 1.0 + amplitude * np.sin(2.0 * np.pi * np.asarray(t_s, float) / period_s + phase)


@dataclass
class DriftCurve:
    """The recorded drift of one laser (written to the truth folder)."""

    name: str
    amplitude: float
    period_s: float
    phase: float

    def __call__(self, t_s) -> np.ndarray:
        return drift_factor(t_s, self.amplitude, self.period_s, self.phase)


class Interreflection:
    """One bounce of light between parts of the object (the ``interreflection`` effect).

    Approximation (documented departure; a real object's interreflections are a full radiosity solution):

    - The surface is represented by ``N = INTERREFLECTION_SAMPLES`` area-weighted random points ``x_j``
      (seeded, independent of the noise stream), each standing for ``A = area / N``.
    - The light that the laser response makes leave sample ``j`` has radiance ``Ft(θ) B_j / π`` with
      ``B_j = sum_s R_d(x_s, x_j) Ft_i(s) P w_s`` (the same subsurface term as the frames). It reaches
      sample ``i`` with the form factor ``cos θ_i cos θ_j A_i A_j V_ij / (π r²)`` (visibility by ray
      casting, ``r² >= A`` so neighbours do not blow up), enters with ``Ft(θ_i)``, scatters again through
      ``R_d`` and leaves towards the pixels: ``L += Ft_o / π sum_i R_d(x_i, x_o) Φ_i``. The transfer
      matrix is precomputed once per scene.
    - A sample stands for a patch, not a point: both R_d evaluations use the sample pushed ``sqrt(A)/2``
      below the surface along its normal, which smooths the kernel's peak over the patch (no bright dots).
    - Only the laser's subsurface response bounces (not the glints), and only once; the lit image has none.
    """

    def __init__(self, points, normals, areas, transfer, field):
        self.points, self.normals, self.areas = points, normals, areas
        self.transfer = transfer.astype(np.float32)  # (N, N) symmetric
        self.params = field.params(points)

    @staticmethod
    def build(scene, n_samples: int | None = None) -> "Interreflection":
        """Sample the surface and precompute the one-bounce transfer matrix (O(N²) rays once)."""
        mesh = scene.mesh
        n = int(n_samples or INTERREFLECTION_SAMPLES)
        rng = np.random.default_rng([int(scene.seed) & 0xFFFFFFFF, 0x1B0])
        face = rng.choice(mesh.n_faces, size=n, p=mesh.face_areas / mesh.face_areas.sum())
        r1, r2 = rng.random(n), rng.random(n)
        s = np.sqrt(r1)
        bary = np.column_stack([1 - s, s * (1 - r2), s * r2])
        x = np.einsum("ij,ijk->ik", bary, mesh.vertices[mesh.faces[face]])
        nrm = mesh.face_normals[face]
        area = float(mesh.face_areas.sum()) / n
        ia, ib = np.triu_indices(n, 1)
        d = x[ib] - x[ia]
        dist = np.linalg.norm(d, axis=1)
        d /= np.maximum(dist, 1e-12)[:, None]
        ci = np.einsum("ij,ij->i", nrm[ia], d)
        cj = -np.einsum("ij,ij->i", nrm[ib], d)
        ok = (ci > 1e-6) & (cj > 1e-6) & (dist > 1e-9)
        ia, ib, d, dist, ci, cj = ia[ok], ib[ok], d[ok], dist[ok], ci[ok], cj[ok]
        o = x[ia] + nrm[ia] * 1e-3
        hit, _, hp, _ = first_hits(mesh, o, d)
        vis = ~(hit & (np.linalg.norm(hp - o, axis=1) < dist - VISIBILITY_TOL_MM))
        ia, ib, dist, ci, cj = ia[vis], ib[vis], dist[vis], ci[vis], cj[vis]
        g = area * area * ci * cj / (np.pi * np.maximum(dist * dist, area))
        if scene.has("fresnel"):  # the light leaves through one boundary and enters through the other
            g = g * transmittance(ci, scene.material.eta) * transmittance(cj, scene.material.eta)
        T = np.zeros((n, n))
        T[ia, ib] = g
        T[ib, ia] = g
        shifted = x - nrm * (0.5 * np.sqrt(area))
        return Interreflection(shifted, nrm, np.full(n, area), T, scene.material)

    def entering_flux(self, field, sub_points, sub_entry, sub_params) -> np.ndarray:
        """``(k, N, 3) float32`` flux (per mW of laser power) entering each sample after one bounce, for
        laser sub-ray hits ``sub_points (k, S, 3)`` with entry weights ``sub_entry (k, S)``."""
        w = np.repeat(np.asarray(sub_entry, float)[..., None], 3, axis=2)
        B = rd_weighted_sum(field, sub_points, w, sub_params, self.points, self.params)  # (k, N, 3)
        return np.einsum("knc,nm->kmc", B, self.transfer, optimize=True).astype(np.float32)

    def pixel_kernel(self, field, points, params, channels=(0, 1, 2)) -> np.ndarray:
        """``(N, m, len(channels)) float32`` R_d from each sample to pixel surface ``points (m, 3)`` (with
        their ``params``); the bounced radiance per mW is ``Ft_o / pi * flux[..., c] @ kernel[..., i]``."""
        n = len(self.points)
        return rd_weighted_sum(field, self.points[:, None, :], np.ones((n, 1)), self.params, points, params,
                               channels=channels)


# ------------------------------------------------------------------------------------------------
# Drift monitoring (disco_core.calibrate.drift): a lab-fixed grey reference tile that the laser
# revisits during the scan. Only simulated with ``laser_drift``; it adds frames, never changes the others.

@dataclass
class ReferenceTile:
    """A small flat Lambertian tile fixed in the lab (it does not turn with the turntable): the laser's
    reference spot. ``position``/``normal`` in the lab frame (mm), ``radius_mm``, spectrally flat
    ``albedo``, and ``deflection (2,)`` radians of the galvo that aims the beam at its centre."""

    position: np.ndarray
    normal: np.ndarray
    radius_mm: float
    albedo: float
    deflection: np.ndarray

    def to_dict(self) -> dict:
        return {"position": self.position.tolist(), "normal": self.normal.tolist(), "radius_mm": self.radius_mm,
                "albedo": self.albedo, "deflection": self.deflection.tolist()}


def reference_slots(k: int, every: int) -> tuple[np.ndarray, np.ndarray]:
    """Order of one colour's captures with reference revisits every ``every`` laser frames: a reference
    opens the colour, follows every ``every`` laser frames, and closes it (the order of
    ``disco_core.rig.plan.ScanPlan.items``). Returns ``(slot of laser frame j (k,), slot of reference n
    (m,))`` as int64 positions in the colour's sequence of ``k + m`` captures."""
    j = np.arange(int(k))
    n_open = -(-int(k) // int(every)) if k else 0
    lasers = j + j // every + 1
    refs = np.append(np.arange(n_open) * (every + 1), int(k) + n_open)
    return lasers.astype(np.int64), refs.astype(np.int64)


def place_reference_tile(mesh: Mesh, poses, proj_lab, beam_radius_mm: float, full_scale: float,
                         power_mw: float, spec: dict | None = None) -> ReferenceTile:
    """The reference tile: from ``spec`` (the scene's ``[rig.reference]``: ``position``, optional
    ``normal``, ``radius_mm``, ``albedo``) or placed automatically on a ring around the turntable axis at
    the height of the object's base, where every camera of ``poses`` (``rig.view_poses``) sees it inside
    its frame and neither the cameras nor the projector are blocked by the object at any turntable angle.
    The albedo makes the spot's peak radiance about 30 % of the camera's ``full_scale`` (a grey card of the
    right shade) unless given. Raises ``InputError`` when no such place exists."""
    from ..errors import InputError
    from ..geometry.frames import rot_z

    spec = dict(spec or {})
    v = mesh.vertices
    r_obj = float(np.linalg.norm(v[:, :2], axis=1).max())
    views = [(np.radians(a), cam) for _, _, a, cam, _ in poses]
    if "position" in spec:
        cand = np.asarray(spec["position"], float).reshape(1, 3)
    else:
        ang = np.radians(np.arange(0.0, 360.0, 7.5))
        rr = np.array([1.25, 1.5, 1.8]) * r_obj + 3.0
        zz = v[:, 2].min() + np.array([0.0, 0.15, 0.3]) * float(np.ptp(v[:, 2]))
        A, Rr, Z = np.meshgrid(ang, rr, zz, indexing="ij")
        cand = np.column_stack([Rr.ravel() * np.cos(A.ravel()), Rr.ravel() * np.sin(A.ravel()), Z.ravel()])
    cam_centres = np.array([rot_z(a) @ cam.center for a, cam in views])  # lab frame
    toward = cam_centres.mean(0)[None, :] + proj_lab.position[None, :] - 2.0 * cand
    normals = toward / np.linalg.norm(toward, axis=1, keepdims=True)
    if "normal" in spec:
        nn = np.asarray(spec["normal"], float)
        normals = np.broadcast_to(nn / np.linalg.norm(nn), cand.shape).copy()
    ok = np.ones(len(cand), bool)
    score = np.full(len(cand), np.inf)
    for a, cam in views:
        Rinv = rot_z(-a)
        pw = cand @ Rinv.T  # world frame of this view
        uv, z = cam.project(pw)
        m = 4.0
        ok &= (z > 0) & (uv[:, 0] > m) & (uv[:, 0] < cam.width - 1 - m) & (uv[:, 1] > m) & (uv[:, 1] < cam.height - 1 - m)
        for src in (cam.center, Rinv @ proj_lab.position):
            d = pw - src
            dist = np.linalg.norm(d, axis=1)
            hit, _, hp, _ = first_hits(mesh, np.broadcast_to(src, d.shape), d / dist[:, None])
            ok &= ~(hit & (np.linalg.norm(hp - src, axis=1) < dist - 1.0))
        to_cam = cam.center - pw
        cos = np.einsum("ij,ij->i", to_cam / np.linalg.norm(to_cam, axis=1, keepdims=True), normals @ Rinv.T)
        score = np.minimum(score, cos)
    ok &= score > 0.2
    if not ok.any():
        raise InputError("no place for the drift reference tile that every camera sees at every turntable angle",
                         "scene [rig.reference]", "give [rig.reference] position = [x, y, z] (lab frame, mm)")
    i = int(np.flatnonzero(ok)[np.argmax(score[ok])])
    p, n = cand[i], normals[i]
    defl = proj_lab.deflections_towards(p[None])[0]
    cos_i = float(np.clip(np.dot(n, (proj_lab.position - p) / np.linalg.norm(proj_lab.position - p)), 0.05, 1.0))
    peak = 2.0 * power_mw * cos_i / (np.pi * max(float(beam_radius_mm), 0.5) ** 2) / np.pi  # radiance per unit albedo at the peak
    albedo = float(spec.get("albedo", min(0.95, 0.3 * full_scale / max(peak, 1e-12))))
    return ReferenceTile(p, n, float(spec.get("radius_mm", 6.0)), albedo, defl)


def reference_radiance(tile: ReferenceTile, mesh: Mesh, camera: Camera, proj_world, turntable_rad: float,
                       beam_radius_mm: float) -> np.ndarray:
    """``(H*W,) float64`` radiance per mW of laser power of the camera's view of the reference spot (one
    ray per pixel centre, like the laser frames): Lambertian ``albedo / pi * E``, ``E`` the Gaussian beam's
    irradiance (1/e² radius ``beam_radius_mm``, foreshortened) on the tile; the object occludes."""
    from ..geometry.frames import rot_z

    Rinv = rot_z(-turntable_rad)
    p, n = Rinv @ tile.position, Rinv @ tile.normal
    o, d = camera.all_pixel_rays()
    den = d @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = ((p - o) @ n) / den
    on = np.isfinite(lam) & (lam > 0) & (den < 0)
    x = o + d * np.where(on, lam, 0.0)[:, None]
    on &= np.linalg.norm(x - p, axis=1) <= tile.radius_mm
    idx = np.flatnonzero(on)
    L = np.zeros(len(d))
    if idx.size == 0:
        return L
    hit, _, hp, _ = first_hits(mesh, o[idx], d[idx])
    vis = ~(hit & (np.linalg.norm(hp - o[idx], axis=1) < lam[idx] - 0.05))
    idx = idx[vis]
    beam_radius_mm = max(float(beam_radius_mm), 0.5)  # the physical beam, also when beam_footprint is off
    src = proj_world.position
    axis = p - src
    axis /= np.linalg.norm(axis)
    rel = x[idx] - src
    r_perp2 = np.einsum("ij,ij->i", rel, rel) - (rel @ axis) ** 2
    cos_i = max(float(-(axis @ n)), 0.0)
    E = 2.0 / (np.pi * beam_radius_mm ** 2) * np.exp(-2.0 * np.maximum(r_perp2, 0.0) / beam_radius_mm ** 2) * cos_i
    L[idx] = tile.albedo / np.pi * E
    return L
