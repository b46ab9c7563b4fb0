"""Per-view precomputation (paper §5, "Efficient Data Access").

Everything that is constant for a view (camera position x turntable angle) is computed once and
reused for every frame of that view:

- the mapping from mesh vertices to image coordinates (``Camera.project``) and the bilinear
  look-up stencil of each vertex (four flat pixel indices and weights);
- visibility: the ray from the camera centre to the vertex must hit the mesh at the vertex
  (:func:`geometry.raycast.visible_from`), the vertex must face the camera and lie in the frame
  with a one-pixel margin (so all four bilinear neighbours exist);
- the viewing angle (cosine to the vertex normal), the Fresnel transmittance ``F_t,o`` of Eq. 1 and
  a per-vertex confidence from the viewing angle; grazing vertices (``cos < min_cos_view``) are
  rejected, as §5 says ("seen under grazing angles");
- a per-vertex specular risk: the cosine between the vertex normal and the half vector of the
  directions to the laser projector and to the camera (§5: "reject ... pixels close to a specular
  highlight");
- the projector's predicted ray for every laser position captured in the view, ray cast against the
  mesh: hit face, barycentric coordinates, point, normal, cosine of incidence, ``F_t,i``, whether
  the camera sees the hit point, whether the mirror direction there points at the camera.

Departures from the paper, and why:

- **Bilinear-stencil check.** §5 only rejects grazing pixels. We additionally require that the
  camera rays through the four pixel centres of a vertex's bilinear stencil hit the mesh close to
  the vertex (within ``STENCIL_TOL_PX`` foreshortened pixel footprints, and never farther than
  ``STENCIL_MAX_EDGES`` mean edge lengths, so that the sample still represents the vertex) on triangles
  whose normals agree with the vertex normal (``STENCIL_MIN_COS_NORMAL``), each seen under a non-grazing
  angle (``min_cos_view``, as for the vertex: a pixel's value is divided by its own F_t,o, which
  vanishes at grazing — on the demo cow 114 of 5526 stencils, one of which had made an F entry 1e4x too
  high). Otherwise a vertex just inside a
  silhouette or next to an occluding contour would mix background or another surface part into
  its sample — at 160x128 pixels (the demo) that is a large fraction of the visible vertices.
- ``F_t,o`` is evaluated per stencil pixel, at the pixel's own surface point and triangle normal
  (what the camera sees), and divided out of each pixel before interpolation (``stencil_ft``); the
  vertex's ``ft_o`` is their bilinear mean. With the vertex normal instead, oblique views were off by
  up to 15 % on a 642-vertex sphere (the Fresnel factor is steep there and jumps between facets).
- The confidence is the plain cosine of the viewing angle (zero below the threshold); the paper
  does not say which function it used.
- Normals are the project's one shading normal (``geometry.mesh.interpolated_normals``: the smooth
  surface the mesh approximates) for the laser's incidence (cosine, ``F_t,i``, mirror direction) and
  for ``F_t,o`` at the pixels; the vertex normal for a vertex's viewing angle.
- **Split beams.** The beam has a finite footprint (§4.1: about 2 mm). Rays on its 1/e^2 radius are
  cast too; where one misses or lands on another part of the object (the beam straddles an
  occluding contour) the laser position is flagged ``pred_split``: part of the power goes elsewhere
  and the frame's samples far from the spot would be wrong (:func:`split_beams`).

Shapes: ``N`` mesh vertices, ``n`` usable vertices of the view, ``k`` laser positions of the view.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..capture.dataset import CaptureDataset, Manifest, View
from ..constants import (EPS_LENGTH_MM, SPLIT_FACTOR, SPLIT_RAYS, STENCIL_MAX_EDGES, STENCIL_MIN_COS_NORMAL,
                         STENCIL_TOL_PX,
                         VISIBILITY_TOL_MM)
from ..errors import InputError
from ..geometry.mesh import Mesh, interpolated_normals
from ..geometry.raycast import first_hits, visible_from
from ..optics.fresnel import fresnel_transmittance


@dataclass
class ViewPrecompute:
    """What §5 computes once per view. Per-vertex arrays have length ``N``; stencils ``n``; lasers ``k``."""

    view: int
    # --- per vertex (N,) -----------------------------------------------------------------------
    uv: np.ndarray  # (N, 2) float64 projected pixel coordinates (column, row)
    depth: np.ndarray  # (N,) float64 mm along the optical axis
    visible: np.ndarray  # (N,) bool: unoccluded, front-facing, in frame with a 1-px margin
    cos_view: np.ndarray  # (N,) float64 cosine between vertex normal and direction to the camera (>= 0)
    ft_o: np.ndarray  # (N,) float64 Fresnel transmittance towards the camera (Eq. 1, F_t,o); see below
    usable: np.ndarray  # (N,) bool: visible, not grazing, bilinear stencil on the same surface
    conf: np.ndarray  # (N,) float32 viewing confidence (cos_view where usable, else 0)
    spec_cos: np.ndarray  # (N,) float64 cos(normal, half vector of projector and camera directions)
    # --- per usable vertex (n,) ----------------------------------------------------------------
    idx: np.ndarray  # (n,) int64 vertex indices of the usable vertices (ascending)
    stencil: np.ndarray  # (n, 4) int64 flat pixel indices row*W + col of the bilinear corners
    stencil_w: np.ndarray  # (n, 4) float32 bilinear weights (sum 1)
    stencil_ft: np.ndarray  # (n, 4) float64 F_t,o at each stencil pixel's own surface point and triangle
    background: np.ndarray  # (m,) int64 flat pixel indices that see no object (noise estimate), m <= 4096
    # --- per laser position of the view (k,) ---------------------------------------------------
    lasers: np.ndarray  # (k,) int64 laser-grid indices (View.lasers order)
    ray_o: np.ndarray  # (k, 3) projector ray origins (world mm)
    ray_d: np.ndarray  # (k, 3) unit directions
    pred_hit: np.ndarray  # (k,) bool the projector ray hits the mesh
    pred_face: np.ndarray  # (k,) int64 (-1 if no hit)
    pred_bary: np.ndarray  # (k, 3) float64
    pred_point: np.ndarray  # (k, 3) float64 mm
    pred_normal: np.ndarray  # (k, 3) float64 unit shading normal at the hit (interpolated vertex normals)
    pred_cos_i: np.ndarray  # (k,) float64 cosine of incidence (0 where no hit)
    pred_ft_i: np.ndarray  # (k,) float64 Fresnel transmittance of the incident beam
    pred_visible: np.ndarray  # (k,) bool the camera sees the predicted hit (in frame, unoccluded)
    pred_uv: np.ndarray  # (k, 2) float64 projection of the predicted hit
    pred_specular: np.ndarray  # (k,) bool mirror direction within specular_reject_deg of the camera
    pred_split: np.ndarray  # (k,) bool the beam's footprint leaves the hit's surface (partial miss or a
    #                        ring ray landing on another part of the object)
    hat: object = None  # a :class:`.sampling.HatProjection` when the samples are hat projections (else None)

    @property
    def n_usable(self) -> int:
        return int(self.idx.size)


def incidence(points, normals, origin, cam_center, eta: float, specular_cos: float):
    """Laser incidence at surface ``points (n, 3)`` from the projector at ``origin (3,)``.

    Returns ``(cos_i (n,), ft_i (n,), specular (n,) bool)``: cosine of incidence clipped at 0, the
    Fresnel transmittance, and whether the mirror direction lies within the specular cone (cosine
    ``specular_cos``) around the direction to the camera.
    """
    p = np.asarray(points, float)
    d = p - np.asarray(origin, float)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), EPS_LENGTH_MM)
    dn = np.einsum("ij,ij->i", d, normals)
    cos_i = np.clip(-dn, 0.0, 1.0)
    mirror = d - 2.0 * dn[:, None] * normals
    to_cam = np.asarray(cam_center, float) - p
    to_cam /= np.maximum(np.linalg.norm(to_cam, axis=1, keepdims=True), EPS_LENGTH_MM)
    specular = (np.einsum("ij,ij->i", mirror, to_cam) >= specular_cos) & (cos_i > 0)
    return cos_i, fresnel_transmittance(cos_i, eta), specular


def surface_weights(points, x, normal, w0) -> np.ndarray:
    """Stencil weights exact for linear functions *on the surface*: the least change to the bilinear
    weights ``w0 (n, 4)`` such that ``sum w = 1`` and the weighted stencil points ``points (n, 4, 3)``
    projected on the tangent plane at ``x (n, 3)`` (normal ``normal (n, 3)``) average to ``x``.

    Bilinear weights are exact for functions linear in the *image*; at oblique views and across facet
    kinks the pixels' surface points are spread unevenly (up to 1.5 mm from the vertex on the demo), and
    R_d, which falls off by ~50 % per mm near the spot, is then sampled at the wrong place. Where the
    correction would extrapolate (a weight below -0.25) or the points are degenerate, ``w0`` is kept.
    """
    n = len(x)
    if n == 0:
        return w0
    helper = np.where(np.abs(normal[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    t1 = np.cross(normal, helper)
    t1 /= np.maximum(np.linalg.norm(t1, axis=1, keepdims=True), 1e-12)
    t2 = np.cross(normal, t1)
    d = points - x[:, None, :]
    A = np.stack([np.ones((n, 4)), np.einsum("njk,nk->nj", d, t1), np.einsum("njk,nk->nj", d, t2)], axis=1)
    r = np.zeros((n, 3))
    r[:, 0] = 1.0
    r -= np.einsum("nij,nj->ni", A, w0)  # residual of the constraints
    M = np.einsum("nij,nkj->nik", A, A)  # (n, 3, 3)
    good = np.abs(np.linalg.det(M)) > 1e-12 * np.maximum(np.einsum("nii->n", M), 1e-300) ** 3
    lam = np.zeros((n, 3))
    lam[good] = np.linalg.solve(M[good], r[good][..., None])[..., 0]
    w = w0 + np.einsum("nij,ni->nj", A, lam)
    keep = ~good | (w.min(axis=1) < -0.25)
    w[keep] = w0[keep]
    return w


def split_beams(mesh: Mesh, origin, directions, points, hit, cos_i, beam_radius_mm: float) -> np.ndarray:
    """``(k,) bool``: does a ray on the beam's 1/e^2 radius miss the mesh or land far from the central hit?

    ``directions (k, 3)`` unit central rays from ``origin (3,)``, ``points (k, 3)`` their hits. Eight
    rays on a cone of half-angle ``atan(radius / distance)`` are cast per beam; a ring hit farther than
    ``SPLIT_FACTOR * radius / max(cos_i, 0.2)`` from the centre means the footprint straddles an occluding
    contour (part of the power lands elsewhere, or misses): the frame's R_d samples would be wrong.
    """
    k = len(directions)
    split = np.zeros(k, bool)
    sel = np.flatnonzero(hit)
    if beam_radius_mm <= 0 or sel.size == 0:
        return split
    d = np.asarray(directions, float)[sel]
    p = np.asarray(points, float)[sel]
    helper = np.where(np.abs(d[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    u = np.cross(d, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    w = np.cross(d, u)
    dist = np.linalg.norm(p - origin, axis=1)
    tan = beam_radius_mm / np.maximum(dist, EPS_LENGTH_MM)
    ang = np.arange(SPLIT_RAYS) * (2.0 * np.pi / SPLIT_RAYS)
    ring = d[:, None, :] + tan[:, None, None] * (np.cos(ang)[None, :, None] * u[:, None, :]
                                                 + np.sin(ang)[None, :, None] * w[:, None, :])
    ring /= np.linalg.norm(ring, axis=2, keepdims=True)
    m = sel.size
    rh, _, rp, _ = first_hits(mesh, np.broadcast_to(origin, (m * SPLIT_RAYS, 3)), ring.reshape(-1, 3))
    far = np.linalg.norm(rp.reshape(m, SPLIT_RAYS, 3) - p[:, None, :], axis=2)
    lim = SPLIT_FACTOR * beam_radius_mm / np.maximum(np.asarray(cos_i, float)[sel], 0.2)
    split[sel] = np.any(~rh.reshape(m, SPLIT_RAYS) | (far > lim[:, None]), axis=1)
    return split


def _background_pixels(mesh: Mesh, cam, step: int = 2, max_pixels: int = 4096) -> np.ndarray:
    """Flat indices of pixels that see no object, at least ``step`` pixels from it (noise estimation).

    Rays through every ``step``-th pixel; a pixel counts when it and its 8 neighbours on that coarse grid miss.
    """
    W, H = int(cam.width), int(cam.height)
    vv, uu = np.mgrid[0:H:step, 0:W:step]
    o, d = cam.pixel_rays(np.column_stack([uu.ravel(), vv.ravel()]).astype(np.float64))
    miss = ~first_hits(mesh, o, d)[0].reshape(uu.shape)
    pad = np.pad(miss, 1, constant_values=True)
    clear = np.ones_like(miss)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            clear &= pad[1 + dy:1 + dy + miss.shape[0], 1 + dx:1 + dx + miss.shape[1]]
    flat = (vv * W + uu)[clear].astype(np.int64)
    if flat.size > max_pixels:
        flat = flat[np.linspace(0, flat.size - 1, max_pixels).astype(np.int64)]
    return flat


def _laser_grid(source) -> np.ndarray:
    if isinstance(source, CaptureDataset):
        return source.manifest.laser_grid
    if isinstance(source, Manifest):
        return source.laser_grid
    g = np.asarray(source, dtype=np.float64)
    if g.ndim != 2 or g.shape[1] != 2:
        raise InputError(f"laser grid has shape {g.shape}, expected (L, 2)",
                         fix="pass a CaptureDataset, its Manifest or the (L, 2) deflection grid")
    return g


def precompute_view(source, view: View, mesh: Mesh, eta: float | None = None, options=None,
                    beam_radius_mm: float | None = None) -> ViewPrecompute:
    """Compute the §5 per-view data of ``view``.

    ``source``: a :class:`CaptureDataset`, its :class:`Manifest`, or the ``(L, 2)`` laser grid (radians).
    ``eta``: relative index of refraction (default: the manifest's). ``options``: a
    :class:`~disco_core.process.resample.ResampleOptions` (``min_cos_view``, ``specular_reject_deg``).
    ``beam_radius_mm``: the laser's 1/e^2 radius for the split-beam test (default: the manifest's).
    """
    if options is None:
        from .resample import ResampleOptions

        options = ResampleOptions()
    if eta is None:
        if isinstance(source, CaptureDataset):
            eta = source.manifest.eta
        elif isinstance(source, Manifest):
            eta = source.eta
        else:
            raise InputError("precompute_view needs eta when given a bare laser grid")
    if beam_radius_mm is None:
        man = source.manifest if isinstance(source, CaptureDataset) else source
        beam_radius_mm = float(man.beam_radius_mm) if isinstance(man, Manifest) else 0.0
    grid = _laser_grid(source)
    cam = view.camera
    W, H = int(cam.width), int(cam.height)
    V = mesh.vertices
    vn = mesh.vertex_normals
    N = mesh.n_vertices
    where = f"view {view.index}"

    # ---- vertices -> pixels, visibility, viewing angle, Fresnel -----------------------------------
    uv, depth = cam.project(V)
    c = cam.center
    to_cam = c - V
    dist = np.linalg.norm(to_cam, axis=1)
    to_cam /= np.maximum(dist, EPS_LENGTH_MM)[:, None]
    cos_view = np.clip(np.einsum("ij,ij->i", vn, to_cam), 0.0, 1.0)
    in_frame = (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] < H - 1)
    visible = np.zeros(N, bool)
    cand = np.flatnonzero(in_frame & (cos_view > 0))
    if cand.size:
        visible[cand] = visible_from(mesh, V[cand], c, normals=vn[cand], tol_mm=VISIBILITY_TOL_MM)
    ft_o = fresnel_transmittance(cos_view, eta)
    good = visible & (cos_view >= options.min_cos_view)

    # ---- bilinear stencils and the same-surface check ------------------------------------------
    u0 = np.clip(np.floor(uv[:, 0]), 0, max(W - 2, 0)).astype(np.int64)
    v0 = np.clip(np.floor(uv[:, 1]), 0, max(H - 2, 0)).astype(np.int64)
    fu = np.clip(uv[:, 0] - u0, 0.0, 1.0)
    fv = np.clip(uv[:, 1] - v0, 0.0, 1.0)
    stencil_all = np.stack([v0 * W + u0, v0 * W + u0 + 1, (v0 + 1) * W + u0, (v0 + 1) * W + u0 + 1], axis=1)
    wts_all = np.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv], axis=1)
    gidx = np.flatnonzero(good)
    if gidx.size:
        pix = np.unique(stencil_all[gidx].ravel())
        pu, pv = pix % W, pix // W
        o, d = cam.pixel_rays(np.column_stack([pu, pv]).astype(np.float64))
        hit, hface, hp, hbary = first_hits(mesh, o, d)
        n_hit = interpolated_normals(mesh, np.maximum(hface, 0), hbary)  # the smooth surface's normals
        pos = np.searchsorted(pix, stencil_all[gidx])  # (g, 4) positions into pix
        fx = float(cam.K[0, 0])
        footprint = depth[gidx] / max(fx, 1e-12) / np.maximum(cos_view[gidx], options.min_cos_view)
        adj = mesh.adjacency
        deg = np.maximum(np.diff(adj.indptr), 1)
        mean_edge = np.asarray(adj.sum(axis=1)).ravel() / deg
        tol = np.minimum(STENCIL_TOL_PX * footprint, STENCIL_MAX_EDGES * mean_edge[gidx]) + VISIBILITY_TOL_MM
        dev = np.linalg.norm(hp[pos] - V[gidx][:, None, :], axis=2)  # (g, 4)
        n_pix = n_hit[pos]  # (g, 4, 3)
        agree = np.einsum("gjk,gk->gj", n_pix, vn[gidx]) >= STENCIL_MIN_COS_NORMAL
        # each pixel must see its own surface point under a non-grazing angle too: its value is divided by
        # its F_t,o, which vanishes at grazing (one such pixel of 5526 stencils made F 1e4x too high)
        cos_pix = np.clip(-np.einsum("ij,ij->i", d, n_hit), 0.0, 1.0)
        ok = np.all(hit[pos] & (dev <= tol[:, None]) & agree & (cos_pix[pos] >= options.min_cos_view), axis=1)
        good[gidx[~ok]] = False
        # F_t,o as the camera sees it: at each stencil pixel's own surface point, bilinearly weighted
        ft_pix = fresnel_transmittance(cos_pix, eta)
        gk = gidx[ok]
        wts_all[gk] = surface_weights(hp[pos[ok]], V[gk], vn[gk], wts_all[gk])
        ft_o = ft_o.copy()
        ft_o[gk] = np.einsum("gj,gj->g", ft_pix[pos[ok]], wts_all[gk])
        stencil_ft_all = np.ones((N, 4))
        stencil_ft_all[gidx] = ft_pix[pos]
    else:
        stencil_ft_all = np.ones((N, 4))
    idx = np.flatnonzero(good).astype(np.int64)
    conf = np.where(good, cos_view, 0.0).astype(np.float32)
    background = _background_pixels(mesh, cam)

    # ---- specular risk per vertex ---------------------------------------------------------------
    to_proj = view.projector.position - V
    to_proj /= np.maximum(np.linalg.norm(to_proj, axis=1, keepdims=True), EPS_LENGTH_MM)
    half = to_proj + to_cam
    half /= np.maximum(np.linalg.norm(half, axis=1, keepdims=True), EPS_LENGTH_MM)
    spec_cos = np.clip(np.einsum("ij,ij->i", vn, half), -1.0, 1.0)

    # ---- the projector's predicted rays for the view's lasers --------------------------------------
    lasers = np.asarray(view.lasers, dtype=np.int64)
    if lasers.size and (lasers.min() < 0 or lasers.max() >= len(grid)):
        raise InputError(f"laser indices outside the grid of {len(grid)}", where)
    ro, rd = view.projector.rays(grid[lasers])
    hit, face, point, bary = first_hits(mesh, ro, rd)
    normal = interpolated_normals(mesh, np.maximum(face, 0), bary)
    spec_c = float(np.cos(np.radians(options.specular_reject_deg)))
    cos_i, ft_i, spec = incidence(point, normal, view.projector.position, c, eta, spec_c)
    cos_i = np.where(hit, cos_i, 0.0)
    ft_i = np.where(hit, ft_i, 0.0)
    spec &= hit
    puv, pdepth = cam.project(point)
    pvis = hit & (pdepth > 0) & (puv[:, 0] >= 0) & (puv[:, 0] <= W - 1) & (puv[:, 1] >= 0) & (puv[:, 1] <= H - 1)
    if pvis.any():
        k = np.flatnonzero(pvis)
        fnorm = mesh.face_normals[face[k]]
        pvis[k] = visible_from(mesh, point[k], c, normals=fnorm, tol_mm=VISIBILITY_TOL_MM)
    puv = np.where(hit[:, None], puv, 0.0)
    split = split_beams(mesh, view.projector.position, rd, point, hit, cos_i, beam_radius_mm)

    return ViewPrecompute(
        view=int(view.index), uv=uv, depth=depth, visible=visible, cos_view=cos_view, ft_o=ft_o,
        usable=good, conf=conf, spec_cos=spec_cos, idx=idx,
        stencil=stencil_all[idx], stencil_w=wts_all[idx].astype(np.float32),
        stencil_ft=np.maximum(stencil_ft_all[idx], 1e-6), background=background,
        lasers=lasers, ray_o=ro, ray_d=rd, pred_hit=hit, pred_face=face, pred_bary=bary, pred_point=point,
        pred_normal=normal, pred_cos_i=cos_i, pred_ft_i=ft_i, pred_visible=pvis, pred_uv=puv,
        pred_specular=spec, pred_split=split)
