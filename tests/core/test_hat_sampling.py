"""Hat-function sampling (``ResampleOptions.sampling = "hat"``, :mod:`disco_core.process.sampling`)
against ground truth.

The synthetic one-view sphere capture of ``test_resample`` (every pixel Eq. 1 at its own surface point,
no beam footprint, no noise). The truth of the hat projection is computed here by dense quadrature of
the material field over every triangle: ``Fh[r, s] = int hat_r(x) R_d(x_s, x) dA / int hat_r dA``.
The hat samples must conserve each column's exitant flux ``sum_r A_r F[r, k]`` (the truth: the same sum
of the quadrature), better than the paper's point look-up, and agree with the point truth far from the
spot.
"""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from disco_core.capture.dataset import CaptureDataset
from disco_core.errors import InputError
from disco_core.process.resample import ResampleOptions, resample_capture

from test_resample import NO_SPEC, _truth_F, field, render_capture, scene_targets, sphere  # noqa: F401

#: quadrature: barycentric grid of this many subdivisions per triangle edge
LEVEL = 10


def _quadrature(mesh, faces):
    """Points ``(q, 3)``, their face's vertices ``(q, 3)``, barycentrics ``(q, 3)`` and area weights ``(q,)``
    of a midpoint rule on a ``LEVEL``-subdivision of each face in ``faces``."""
    i, j = np.mgrid[0:LEVEL, 0:LEVEL]
    up = (i + j) < LEVEL
    b_up = np.column_stack([(i[up] + 1 / 3), (j[up] + 1 / 3)]) / LEVEL
    dn = (i + j) < LEVEL - 1
    b_dn = np.column_stack([(i[dn] + 2 / 3), (j[dn] + 2 / 3)]) / LEVEL
    b12 = np.vstack([b_up, b_dn])  # LEVEL^2 sub-triangle centroids, equal areas
    bary = np.column_stack([1 - b12.sum(1), b12])
    V = mesh.vertices[mesh.faces[faces]]  # (f, 3, 3)
    pts = np.einsum("qj,fjk->fqk", bary, V).reshape(-1, 3)
    fv = np.repeat(mesh.faces[faces], len(bary), axis=0)
    w = np.repeat(mesh.face_areas[faces] / len(bary), len(bary))
    return pts, fv, np.tile(bary, (len(faces), 1)), w


@pytest.fixture(scope="module")
def hat_capture(tmp_path_factory, sphere, field, scene_targets):
    root = tmp_path_factory.mktemp("hat") / "capture"
    pts, kinds = scene_targets
    truth = render_capture(root, sphere, field, pts)
    ds = CaptureDataset(root)
    res = {s: resample_capture(ds, ResampleOptions(sampling=s, **NO_SPEC)) for s in ("hat", "bilinear")}
    return truth, np.flatnonzero(kinds == "good"), res


def test_hat_conserves_column_flux_and_agrees_far_from_the_spot(sphere, field, hat_capture):
    truth, sel, res = hat_capture
    mesh = sphere
    N = mesh.n_vertices
    A = mesh.vertex_areas
    hat = res["hat"]
    rows = np.flatnonzero(hat.observed.any(1))
    cols = np.flatnonzero(hat.lit)
    # truth of the hat projection at the rows the hat sampling observed, per spot, by quadrature
    faces = np.flatnonzero(np.isin(mesh.faces, rows).any(1))
    q, qv, qb, qw = _quadrature(mesh, faces)
    rd = field.rd_cross(truth["point"][sel], q)  # (s, q, 3)
    Hq = sp.csr_matrix(((qb * qw[:, None]).ravel(), (qv.ravel(), np.repeat(np.arange(len(q)), 3))),
                       shape=(N, len(q)))
    hat_int = np.asarray(Hq.sum(axis=1)).ravel()
    assert np.allclose(hat_int[rows], A[rows], rtol=1e-9)  # the quadrature integrates the hats exactly
    Fh_spot = np.einsum("rq,sqc->src", Hq[rows].toarray(), rd) / A[rows][None, :, None]  # (s, R, 3)
    # splat the spots over their faces' vertices as the resampler does (weights cos_i * b_j)
    Ws = np.zeros((len(sel), N))
    np.add.at(Ws, (np.repeat(np.arange(len(sel)), 3), mesh.faces[truth["face"][sel]].ravel()),
              (truth["cos_i"][sel, None] * truth["bary"][sel]).ravel())
    den = Ws.sum(0)
    Fh = np.einsum("sk,src->rkc", Ws[:, cols], Fh_spot) / den[cols][None, :, None]  # (R, K, 3)
    Fp, _ = _truth_F(mesh, field, truth, sel, rows)  # the point truth R_d(x_s, x_r)
    Fp = Fp[:, cols]

    obs = hat.observed[np.ix_(rows, cols)]
    assert obs.all()  # a one-view capture: every sampled row saw every lit column

    def flux(F):  # (K, 3) sum_r A_r F[r, k] over the hat-observed rows
        return np.einsum("r,rkc->kc", A[rows], F)

    true_flux = flux(Fh)
    err_hat = np.abs(flux(hat.F[np.ix_(rows, cols)]) / true_flux - 1)
    bil = res["bilinear"]
    both = bil.observed[rows].any(1)  # the point look-up samples fewer rows: compare over the common ones
    Fb = np.where(both[:, None, None], bil.F[np.ix_(rows, cols)], 0.0)
    err_bil = np.abs(np.einsum("r,rkc->kc", A[rows] * both, Fb) /
                     np.einsum("r,rkc->kc", A[rows] * both, Fh) - 1)
    err_hat_common = np.abs(np.einsum("r,rkc->kc", A[rows] * both, hat.F[np.ix_(rows, cols)]) /
                            np.einsum("r,rkc->kc", A[rows] * both, Fh) - 1)
    # measured: the hat samples conserve the columns' flux to 0.2 % (median; p90 0.9 %, max 4.4 %: the
    # pixels' quadrature of the steep near field), the point look-up misses it by 31 % (max 47 %)
    assert np.median(err_hat) < 0.005 and np.percentile(err_hat, 90) < 0.02 and np.max(err_hat) < 0.07
    assert np.median(err_hat_common) < 0.1 * np.median(err_bil)
    assert np.mean(err_hat_common) < 0.1 * np.mean(err_bil)

    # entries: against the quadrature truth everywhere, against the point truth far from the spot
    X = mesh.vertices
    d = np.linalg.norm(X[rows][:, None] - X[cols][None], axis=2)
    F = hat.F[np.ix_(rows, cols)]
    rel_h = np.abs(F / Fh - 1)
    far = (d > 12.0)[..., None] & np.ones(3, bool)
    rel_p = np.abs(F[far] / Fp[far] - 1)
    # measured: median 0.08 %, p90 3.7 %, p99 14 % (rows at the silhouette: only the visible part of the fan
    # is projected, the truth integrates all of it); against the point value 12+ mm off, median 3.5 %, p90
    # 11 %: the hat average of a convex fall-off lies above its value at the vertex
    assert np.median(rel_h) < 0.005 and np.percentile(rel_h, 90) < 0.06 and np.percentile(rel_h, 99) < 0.25
    assert np.median(rel_p) < 0.05 and np.percentile(rel_p, 90) < 0.15
    assert np.median(F[far] / Fp[far]) > 1.0
    assert np.all(np.isfinite(hat.F)) and np.all(hat.F >= 0)


def test_sampling_option_is_checked():
    with pytest.raises(InputError):
        ResampleOptions(sampling="nearest").check()


def test_silhouette_and_contour_pixels_are_found():
    """Two spheres, one in front of the other: ``contour_pixels`` flags exactly the object pixels with a
    4-neighbour on the background or on the other sphere (margin 1), one more ring with margin 2, none with 0."""
    import trimesh

    from disco_core.geometry.frames import Camera, intrinsics, look_at
    from disco_core.geometry.mesh import make_mesh
    from disco_core.geometry.raycast import first_hits
    from disco_core.process.sampling import contour_pixels

    a = trimesh.creation.icosphere(subdivisions=3, radius=10.0)
    b = trimesh.creation.icosphere(subdivisions=3, radius=6.0)
    v = np.vstack([a.vertices, b.vertices + [4.0, -25.0, 3.0]])
    f = np.vstack([a.faces, b.faces + len(a.vertices)])
    mesh = make_mesh(v, f, "two spheres")
    R, t = look_at([0.0, -120.0, 0.0], [0.0, 0.0, 0.0])
    cam = Camera(intrinsics(64, 64, 20.0), R, t, 64, 64)
    o, d = cam.all_pixel_rays()
    hit, face, pt, _ = first_hits(mesh, o, d)
    label = np.where(hit, (face >= len(a.faces)).astype(int), -1).reshape(64, 64)
    pad = np.pad(label, 1, constant_values=-1)
    nb = np.stack([pad[:-2, 1:-1], pad[2:, 1:-1], pad[1:-1, :-2], pad[1:-1, 2:]])
    expect = (label >= 0) & np.any(nb != label[None], axis=0)
    assert (label == 0).sum() > 100 and (label == 1).sum() > 100 and expect.sum() > 20
    assert not contour_pixels(hit, pt, cam, 0).any()
    one = contour_pixels(hit, pt, cam, 1).reshape(64, 64)
    assert np.array_equal(one, expect)
    two = contour_pixels(hit, pt, cam, 2).reshape(64, 64)
    grown = np.zeros_like(one)
    grown[1:] |= one[:-1]
    grown[:-1] |= one[1:]
    grown[:, 1:] |= one[:, :-1]
    grown[:, :-1] |= one[:, 1:]
    assert np.array_equal(two, (one | grown) & (label >= 0))
    with pytest.raises(InputError):
        ResampleOptions(silhouette_px=-1).check()
    from disco_core.cli import build_parser

    assert build_parser().parse_args(["process", "c", "--out", "o", "--silhouette-margin", "2"]).silhouette_margin == 2
    assert build_parser().parse_args(["process", "c", "--out", "o"]).silhouette_margin == 0
