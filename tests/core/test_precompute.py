"""Per-view precompute (paper §5) against known geometry: a sphere seen by a camera, an occluder,
projector rays aimed at known surface points."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from disco_core.capture.dataset import View
from disco_core.errors import InputError
from disco_core.geometry.frames import Camera, intrinsics, look_at, projector_looking_at
from disco_core.geometry.mesh import interpolated_normals, make_mesh
from disco_core.geometry.raycast import first_hits
from disco_core.optics.fresnel import fresnel_transmittance
from disco_core.process.precompute import precompute_view
from disco_core.process.resample import ResampleOptions

R_SPHERE = 15.0
CAM_POS = np.array([90.0, 0.0, 0.0])


def _sphere(subdiv=3, radius=R_SPHERE, center=(0.0, 0.0, 0.0)):
    s = trimesh.creation.icosphere(subdivisions=subdiv, radius=radius)
    return np.asarray(s.vertices) + np.asarray(center), np.asarray(s.faces)


@pytest.fixture(scope="module")
def sphere():
    v, f = _sphere()
    return make_mesh(v, f, "sphere")


def _camera(pos=CAM_POS, w=160, h=128, fov=30.0):
    R, t = look_at(pos, [0.0, 0.0, 0.0])
    return Camera(intrinsics(w, h, fov), R, t, w, h)


def _view(cam, proj, k):
    return View(0, 0, 0.0, cam, proj, np.arange(k, dtype=np.int64), "lit/v000.exr")


def test_visibility_viewing_angle_and_fresnel_on_a_convex_sphere(sphere):
    cam = _camera()
    proj = projector_looking_at([80.0, 40.0, 10.0], [0, 0, 0])
    pre = precompute_view(np.zeros((1, 2)), _view(cam, proj, 1), sphere, eta=1.3)
    V, n = sphere.vertices, sphere.vertices / R_SPHERE
    to_cam = CAM_POS - V
    cos_true = np.einsum("ij,ij->i", n, to_cam / np.linalg.norm(to_cam, axis=1, keepdims=True))
    clear = np.abs(cos_true) > 0.05  # away from the silhouette, where facets decide
    assert np.array_equal(pre.visible[clear], cos_true[clear] > 0)
    assert np.allclose(pre.cos_view[pre.visible], cos_true[pre.visible], atol=0.03)
    # usable = visible and not grazing; on a smooth convex surface every stencil lies on the surface
    cmin = ResampleOptions().min_cos_view
    assert np.all(pre.cos_view[pre.usable] >= cmin)
    assert np.all(pre.usable[pre.visible & (pre.cos_view > 0.35)])  # nearer the rim a stencil pixel may miss
    # F_t,o: per stencil pixel at its own triangle (usable vertices), else at the vertex normal
    assert np.allclose(pre.ft_o[~pre.usable], fresnel_transmittance(pre.cos_view[~pre.usable], 1.3))
    front = pre.usable & (pre.cos_view > 0.5)  # there F_t is flat and the facets agree with the vertex normal
    assert np.allclose(pre.ft_o[front], fresnel_transmittance(pre.cos_view[front], 1.3), atol=0.02)
    assert np.allclose(pre.ft_o[pre.idx], np.einsum("nj,nj->n", pre.stencil_ft, pre.stencil_w), atol=0.02)
    assert np.allclose(pre.conf, np.where(pre.usable, pre.cos_view, 0.0))
    assert np.array_equal(np.sort(pre.idx), np.flatnonzero(pre.usable))


def test_stencil_reproduces_a_function_linear_on_the_surface(sphere):
    """The stencil weights are exact for functions linear on the surface (not merely in the image)."""
    cam = _camera()
    pre = precompute_view(np.zeros((1, 2)), _view(cam, projector_looking_at([80, 40, 10], [0, 0, 0]), 1),
                          sphere, eta=1.3)
    o, d = cam.all_pixel_rays()
    hit, _, pts, _ = first_hits(sphere, o, d)
    a = np.array([0.37, -1.9, 0.8])
    img = pts @ a  # a linear function of the surface point each pixel sees
    val = np.einsum("nj,nj->n", img[pre.stencil], pre.stencil_w)
    assert hit[pre.stencil].all()
    assert np.allclose(pre.stencil_w.sum(1), 1.0, atol=1e-6)
    # exact for the tangential part: what remains is the stencil points' offsets along the vertex normal
    x, nrm = sphere.vertices[pre.idx], sphere.vertex_normals[pre.idx]
    p = pts[pre.stencil]  # (n, 4, 3)
    normal_part = np.einsum("nj,nj->n", pre.stencil_w, np.einsum("njk,nk->nj", p - x[:, None], nrm)) * (nrm @ a)
    err = np.abs(val - x @ a - normal_part)
    ok = err < 1e-6 * np.linalg.norm(a)
    assert ok.mean() > 0.97  # the rest keep bilinear weights (the correction would extrapolate)
    # plain bilinear weights in the image are not exact
    uv = pre.uv[pre.idx]
    f = uv - np.floor(uv)
    wb = np.column_stack([(1 - f[:, 0]) * (1 - f[:, 1]), f[:, 0] * (1 - f[:, 1]), (1 - f[:, 0]) * f[:, 1],
                          f[:, 0] * f[:, 1]])
    err_b = np.abs(np.einsum("nj,nj->n", img[pre.stencil], wb) - x @ a
                   - np.einsum("nj,nj->n", wb, np.einsum("njk,nk->nj", p - x[:, None], nrm)) * (nrm @ a))
    assert np.median(err_b) > 1e-3 * np.linalg.norm(a)
    uv_true, _ = cam.project(sphere.vertices)
    assert np.allclose(pre.uv, uv_true)


def test_occluded_vertices_are_not_visible():
    vb, fb = _sphere(3, 15.0)
    vs, fs = _sphere(2, 5.0, center=(40.0, 3.0, 2.0))  # between the camera and the big sphere
    mesh = make_mesh(np.vstack([vb, vs]), np.vstack([fb, fs + len(vb)]), "two spheres")
    pre = precompute_view(np.zeros((1, 2)), _view(_camera(), projector_looking_at([80, 40, 10], [0, 0, 0]), 1),
                          mesh, eta=1.3)
    big = np.arange(len(vb))
    d = vb - CAM_POS
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    oc = np.array([40.0, 3.0, 2.0]) - CAM_POS
    t = d @ oc
    miss = np.linalg.norm(oc[None, :] - t[:, None] * d, axis=1)  # distance of the line to the small centre
    facing = np.einsum("ij,ij->i", vb / 15.0, -d) > 0.1
    shadowed = facing & (miss < 5.0 - 0.4)
    free = facing & (miss > 5.0 + 0.4)
    assert shadowed.sum() > 10
    assert not pre.visible[big[shadowed]].any()
    assert pre.visible[big[free]].all()


def _targets(mesh, proj_pos, cam_pos):
    """Face centroids facing the projector, a vertex and an edge midpoint facing both devices."""
    V, F = mesh.vertices, mesh.faces
    cen = V[F].mean(1)
    to_p = proj_pos - cen
    facing = np.einsum("ij,ij->i", mesh.face_normals, to_p / np.linalg.norm(to_p, axis=1, keepdims=True))
    faces = np.flatnonzero(facing > 0.5)
    n = V / np.linalg.norm(V, axis=1, keepdims=True)
    dp = proj_pos - V
    dc = cam_pos - V
    both = (np.einsum("ij,ij->i", n, dp / np.linalg.norm(dp, axis=1, keepdims=True)) > 0.8) & \
           (np.einsum("ij,ij->i", n, dc / np.linalg.norm(dc, axis=1, keepdims=True)) > 0.8)
    vert = int(np.flatnonzero(both)[0])
    e = mesh.edges[np.all(both[mesh.edges], axis=1)][0]
    return faces, cen[faces], vert, e


def test_projector_predictions_at_known_points(sphere):
    cam = _camera()
    ppos = np.array([60.0, 60.0, 20.0])
    proj = projector_looking_at(ppos, [0, 0, 0])
    faces, cen, vert, edge = _targets(sphere, ppos, CAM_POS)
    pts = np.vstack([cen, sphere.vertices[vert], sphere.vertices[edge].mean(0)])
    grid = proj.deflections_towards(pts)
    pre = precompute_view(grid, _view(cam, proj, len(pts)), sphere, eta=1.3, beam_radius_mm=0.0)
    assert pre.pred_hit.all()
    assert np.abs(pre.pred_point - pts).max() < 1e-6
    nf = len(faces)
    assert np.array_equal(pre.pred_face[:nf], faces)
    assert np.allclose(pre.pred_bary[:nf], 1.0 / 3.0, atol=1e-6)
    # a spot on a vertex: one barycentric weight 1 on that vertex
    bv = pre.pred_bary[nf]
    fv = sphere.faces[pre.pred_face[nf]]
    assert np.isclose(bv.max(), 1.0, atol=1e-6) and fv[np.argmax(bv)] == vert
    # on an edge: 1/2 on each of its two vertices
    be, fe = pre.pred_bary[nf + 1], sphere.faces[pre.pred_face[nf + 1]]
    w = {int(k): float(x) for k, x in zip(fe, be)}
    assert np.isclose(w[int(edge[0])], 0.5, atol=1e-6) and np.isclose(w[int(edge[1])], 0.5, atol=1e-6)
    # incidence: cosine with the interpolated normal, Fresnel of it
    to_p = ppos - pts
    nrm = interpolated_normals(sphere, pre.pred_face, pre.pred_bary)  # the one shading normal
    cos_i = np.einsum("ij,ij->i", nrm, to_p / np.linalg.norm(to_p, axis=1)[:, None])
    assert np.allclose(pre.pred_cos_i, cos_i, atol=1e-9)
    assert np.allclose(pre.pred_ft_i, fresnel_transmittance(cos_i, 1.3))
    # visibility of the hits from the camera: convex sphere -> facing the camera
    to_c = CAM_POS - pts
    cam_facing = np.einsum("ij,ij->i", sphere.face_normals[pre.pred_face], to_c) > 0
    clear = np.abs(np.einsum("ij,ij->i", sphere.face_normals[pre.pred_face],
                             to_c / np.linalg.norm(to_c, axis=1)[:, None])) > 0.05
    assert np.array_equal(pre.pred_visible[clear], cam_facing[clear])
    assert (~pre.pred_visible).sum() > 5  # some spots are hidden from the camera
    uv, _ = cam.project(pts)
    assert np.allclose(pre.pred_uv[pre.pred_visible], uv[pre.pred_visible])


def test_split_beam_and_specular_flags(sphere):
    ppos = np.array([60.0, 60.0, 20.0])
    proj = projector_looking_at(ppos, [0, 0, 0])
    # the mirror direction at the sphere point facing the projector points back at it: a camera next to
    # the projector sees the glint
    p_front = ppos / np.linalg.norm(ppos) * R_SPHERE
    # a point ~0.3 mm inside the sphere's silhouette seen from the projector: the beam's edge misses
    side = np.cross(ppos, [0, 0, 1.0])
    side /= np.linalg.norm(side)
    back = -ppos / np.linalg.norm(ppos)
    ang = np.linspace(0.0, 0.25, 2001)
    dirs = np.cos(ang)[:, None] * back + np.sin(ang)[:, None] * side
    hit, _, pts, _ = first_hits(sphere, np.broadcast_to(ppos, dirs.shape), dirs)
    last = np.flatnonzero(hit).max()
    p_edge = pts[last - 30]  # 30 steps of ~0.011 mm at the object's distance
    grid = proj.deflections_towards(np.vstack([p_front, p_edge]))
    cam = _camera(pos=ppos + np.array([0.0, 0.0, 3.0]))
    pre = precompute_view(grid, _view(cam, proj, 2), sphere, eta=1.3, beam_radius_mm=1.0)
    assert pre.pred_hit.all()
    assert pre.pred_split.tolist() == [False, True]
    assert pre.pred_specular[0]
    near = np.linalg.norm(sphere.vertices - p_front, axis=1) < 3.0
    assert np.all(pre.spec_cos[near] > 0.95)
    cam2 = _camera()
    pre2 = precompute_view(grid, _view(cam2, proj, 2), sphere, eta=1.3, beam_radius_mm=1.0)
    assert not pre2.pred_specular[0]


def test_bad_laser_indices_raise(sphere):
    cam = _camera()
    v = View(0, 0, 0.0, cam, projector_looking_at([80, 40, 10], [0, 0, 0]), np.array([3]), "lit/v000.exr")
    with pytest.raises(InputError):
        precompute_view(np.zeros((2, 2)), v, sphere, eta=1.3)
    with pytest.raises(InputError):
        precompute_view(np.zeros((2, 2)), v, sphere)


def test_every_stencil_pixel_sees_its_surface_point_under_a_non_grazing_angle():
    """The demo cow's ears and legs: a vertex seen at 55 degrees can have a stencil pixel whose ray grazes
    (or meets from behind) the smooth surface it hits; its F_t,o vanishes and dividing the pixel by it
    made one F entry 1e4x too high. Such stencils are rejected; the rest keep F_t,o >= F_t(cos_min)."""
    from disco_core.simulate.rig import view_poses
    from disco_core.simulate.scene import default_scene_path, load_scene

    scene = load_scene(default_scene_path())
    mesh = scene.mesh
    opts = ResampleOptions()
    ft_min = float(fresnel_transmittance(np.array([opts.min_cos_view]), 1.3)[0])
    n_usable = 0
    for _, _, _, cam, proj in view_poses(scene)[:2]:
        pre = precompute_view(np.zeros((1, 2)), _view(cam, proj, 1), mesh, eta=1.3, options=opts)
        n_usable += pre.n_usable
        W = cam.width
        pix = pre.stencil.ravel()
        o, d = cam.pixel_rays(np.column_stack([pix % W, pix // W]).astype(np.float64))
        hit, face, _, bary = first_hits(mesh, o, d)
        assert hit.all()
        cos = -np.einsum("ij,ij->i", d, interpolated_normals(mesh, face, bary))
        assert cos.min() >= opts.min_cos_view - 1e-9
        assert pre.stencil_ft.min() >= ft_min - 1e-9
    assert n_usable > 1000
