"""Irradiance of point, spot, directional and projector lights against closed forms; shadows; light files."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from disco_core.errors import DiscoError, InputError
from disco_core.geometry.mesh import make_mesh
from disco_core.render.lights import irradiance, irradiance_and_cosine
from disco_core.specs import LightSpec, inside_mesh, load_lights, smoothstep
from conftest import grid_plane


def plane_mesh(size=200.0, n=5):
    return grid_plane(size, n)


def sphere(radius=10.0, center=(0, 0, 0), sub=3):
    tm = trimesh.creation.icosphere(sub, radius=radius)
    return tm.vertices + np.asarray(center, float), tm.faces


def plane_points(n=400, half=60.0, seed=0):
    rng = np.random.default_rng(seed)
    p = np.column_stack([rng.uniform(-half, half, (n, 2)), np.zeros(n)])
    return p, np.tile([0.0, 0.0, 1.0], (n, 1))


def test_point_light_on_plane_is_inverse_square_times_cosine():
    mesh = plane_mesh()
    p, n = plane_points()
    pos = np.array([3.0, -2.0, 50.0])
    I = np.array([100.0, 200.0, 50.0])
    E = irradiance(mesh, p, n, [LightSpec("pt", "point", I, position=pos)])
    d = pos - p
    r = np.linalg.norm(d, axis=1)
    expected = (d[:, 2] / r**3)[:, None] * I[None, :]  # I cos / r^2
    assert E.shape == (1, len(p), 3)
    np.testing.assert_allclose(E[0], expected, rtol=1e-12)


def test_shadow_of_a_sphere_behind_a_sphere():
    v1, f1 = sphere(10.0)
    v2, f2 = sphere(3.0, (0, 0, 20.0))
    mesh = make_mesh(np.r_[v1, v2], np.r_[f1, f2 + len(v1)], "two spheres")
    light = np.array([0.0, 0.0, 40.0])
    I = np.array([1000.0, 1000.0, 1000.0])
    p = v1
    n = p / np.linalg.norm(p, axis=1, keepdims=True)
    E = irradiance(mesh, p, n, LightSpec("pt", "point", I, position=light))[0, :, 0]
    # analytic: distance of the segment p -> light from the small sphere's centre
    d = light - p
    L = np.linalg.norm(d, axis=1)
    u = d / L[:, None]
    c = np.array([0.0, 0.0, 20.0])
    t = np.clip(np.einsum("ij,ij->i", c - p, u), 0, L)
    dist = np.linalg.norm(p + t[:, None] * u - c, axis=1)
    cos = np.einsum("ij,ij->i", n, u)
    shadowed = (dist < 3.0 * 0.93) & (cos > 0)
    lit = (dist > 3.0 * 1.03) & (cos > 0.05)
    assert shadowed.sum() > 10 and lit.sum() > 50
    assert np.all(E[shadowed] == 0.0)
    np.testing.assert_allclose(E[lit], 1000.0 * cos[lit] / L[lit] ** 2, rtol=1e-9)
    assert np.all(E[cos <= 0] == 0.0)  # the far side faces away


def test_spot_cone_and_blend():
    mesh = plane_mesh()
    h, cone, blend = 50.0, 20.0, 0.5
    r = np.linspace(0.0, 30.0, 301)
    p = np.column_stack([r, np.zeros_like(r), np.zeros_like(r)])
    n = np.tile([0.0, 0.0, 1.0], (len(r), 1))
    I = np.array([500.0, 500.0, 500.0])
    spot = LightSpec("s", "spot", I, position=np.array([0, 0, h]), target=np.array([0, 0, 0.0]),
                     cone_deg=cone, blend=blend)
    E = irradiance(mesh, p, n, spot)[0, :, 1]
    c = h / np.hypot(r, h)  # cosine to the axis = cosine of incidence here
    c0 = np.cos(np.radians(cone))
    fall = smoothstep((c - c0) / ((1 - c0) * blend))
    np.testing.assert_allclose(E, I[1] * fall * c / (r**2 + h**2), rtol=1e-12, atol=1e-15)
    theta = np.degrees(np.arctan(r / h))
    assert np.all(E[theta > cone] == 0)
    inner = c - c0 > (1 - c0) * blend
    np.testing.assert_allclose(E[inner], I[1] * c[inner] ** 3 / h**2, rtol=1e-12)
    soft = (~inner) & (theta < cone)
    assert soft.any() and np.all((E[soft] > 0) & (E[soft] < I[1] * c[soft] ** 3 / h**2))
    hard = LightSpec("h", "spot", I, position=np.array([0, 0, h]), target=np.zeros(3), cone_deg=cone, blend=0.0)
    Eh = irradiance(mesh, p, n, hard)[0, :, 1]
    np.testing.assert_allclose(Eh[theta < cone], I[1] * c[theta < cone] ** 3 / h**2, rtol=1e-12)
    assert np.all(Eh[theta > cone + 1e-9] == 0)


def test_directional_cosine_on_a_sphere():
    v, f = sphere(10.0)
    mesh = make_mesh(v, f, "sphere")
    d = np.array([0.3, -0.5, -0.8])
    d /= np.linalg.norm(d)
    irr = np.array([1.0, 2.0, 3.0])
    E, cos = irradiance_and_cosine(mesh, mesh.vertices, mesh.vertex_normals, LightSpec("sun", "directional", irr, direction=d))
    c = mesh.vertex_normals @ -d
    front = c > 0.3  # well away from the terminator: no grazing self-shadow rays
    np.testing.assert_allclose(E[0, front], c[front, None] * irr[None, :], rtol=1e-12)
    np.testing.assert_allclose(cos[0, front], c[front], rtol=1e-12)
    assert np.all(E[0, c < 0] == 0)


def test_light_inside_the_object_is_rejected():
    v, f = sphere(10.0)
    mesh = make_mesh(v, f, "sphere")
    assert inside_mesh(mesh, [[0, 0, 0], [1, 2, 3], [0, 0, 30]]).tolist() == [True, True, False]
    with pytest.raises(InputError, match="inside the object"):
        irradiance(mesh, mesh.vertices, mesh.vertex_normals,
                   [LightSpec("ok", "point", np.ones(3), position=np.array([0, 0, 50.0])),
                    LightSpec("buried", "spot", np.ones(3), position=np.array([1.0, 0, 0]), target=np.array([0, 0, 20.0]))])


def test_all_lights_off_give_zeros():
    v, f = sphere(10.0)
    mesh = make_mesh(v, f, "sphere")
    lights = [LightSpec("p", "point", np.zeros(3), position=np.array([0, 0, 50.0])),
              LightSpec("d", "directional", np.zeros(3), direction=np.array([0, 0, -1.0]))]
    E = irradiance(mesh, mesh.vertices, mesh.vertex_normals, lights)
    assert E.shape == (2, mesh.n_vertices, 3) and np.all(E == 0)


def test_load_lights_files(tmp_path):
    many = tmp_path / "lights.toml"
    many.write_text("""
[[lights]]
name = "key"
type = "spot"
position = [0, -100, 50]
target = [0, 0, 20]
intensity = [10, 20, 30]
cone_deg = 15
blend = 0.2
[[lights]]
name = "sun"
type = "directional"
direction = [0, 0, -2]
irradiance = [1, 1, 1]
""")
    ls = load_lights(many)
    assert [l.name for l in ls] == ["key", "sun"]
    assert ls[0].type == "spot" and ls[0].cone_deg == 15 and np.allclose(ls[0].color, [10, 20, 30])
    np.testing.assert_allclose(ls[1].direction, [0, 0, -1])
    one = tmp_path / "one.toml"
    one.write_text('name = "p"\ntype = "point"\nposition = [1, 2, 3]\nintensity = [5, 5, 5]\n')
    (l,) = load_lights(one)
    assert l.type == "point" and np.allclose(l.position, [1, 2, 3])


@pytest.mark.parametrize("text, what", [
    ('[[lights]]\nname = "x"\ntype = "laser"\nposition = [0, 0, 1]\n', "laser"),
    ('[[lights]]\nname = "x"\ntype = "point"\n', "position"),
    ('[[lights]]\nname = "a"\ntype = "point"\nposition = [0,0,1]\n[[lights]]\nname = "a"\ntype = "point"\n'
     'position = [0,0,2]\n', "repeat"),
    ("lights = [", "TOML"),
    ('title = "nothing here"\n', "no lights"),
])
def test_bad_light_files_name_the_file(tmp_path, text, what):
    p = tmp_path / "bad_lights.toml"
    p.write_text(text)
    with pytest.raises(DiscoError, match=what) as e:
        load_lights(p)
    assert "bad_lights.toml" in str(e.value)
    with pytest.raises(DiscoError, match="not found"):
        load_lights(tmp_path / "missing.toml")


# ------------------------------------------------------------------------------------------ projector

def projector(**kw):
    base = dict(position=np.array([0.0, 0.0, 100.0]), target=np.zeros(3), up=np.array([0.0, 1.0, 0.0]), fov_deg=40.0,
                pattern="edge", pattern_params={"angle_deg": 0.0, "offset": 0.0, "aspect": 1.0})
    base.update(kw)
    return LightSpec("proj", "projector", np.array([300.0, 200.0, 100.0]), **base)


@pytest.mark.parametrize("angle, offset, aspect", [(0.0, 0.0, 1.0), (35.0, 0.2, 1.0), (-120.0, -0.3, 2.0)])
def test_projector_edge_on_a_plane_is_exact(angle, offset, aspect):
    """Straight down from h = 100 (up = +Y: slide u = world x, v = world y): E = I slide cos / d^2, the
    edge u cos(a) + v sin(a) = offset exactly, nothing outside the frustum."""
    mesh = plane_mesh()
    h, fov = 100.0, 40.0
    light = projector(pattern_params={"angle_deg": angle, "offset": offset, "aspect": aspect})
    p, n = plane_points(4000, half=80.0, seed=3)
    E = irradiance(mesh, p, n, light)[0]
    t = h * np.tan(np.radians(fov / 2))  # half-width of the lit rectangle on the plane
    u, v = p[:, 0] / t, p[:, 1] / t
    a = np.radians(angle)
    lit = (u * np.cos(a) + v * np.sin(a) > offset) & (np.abs(u) <= 1) & (np.abs(v) <= 1 / aspect)
    d = np.linalg.norm(light.position - p, axis=1)
    expected = (lit * h / d**3)[:, None] * light.color[None, :]
    np.testing.assert_allclose(E, expected, rtol=1e-12, atol=0)
    assert lit.sum() > 200 and (~lit).sum() > 200
    # the edge is sharp: points 1 um either side of it
    s = np.linspace(-0.7, 0.7, 15) / aspect
    nrm, tan_ = np.array([np.cos(a), np.sin(a)]), np.array([-np.sin(a), np.cos(a)])
    on = (offset * nrm[None] + s[:, None] * tan_[None]) * t
    eps = 1e-3 * nrm  # 1 um along the normal
    for sign in (1, -1):
        q = np.column_stack([on + sign * eps, np.zeros(len(s))])
        Eq = irradiance(mesh, q, np.tile([0, 0, 1.0], (len(q), 1)), light)[0, :, 0]
        assert np.all(Eq > 0) if sign > 0 else np.all(Eq == 0)


def test_projector_checker_and_frustum():
    mesh = plane_mesh()
    light = projector(pattern="checker", pattern_params={"cells": 4, "aspect": 1.0})
    t = 100.0 * np.tan(np.radians(20.0))
    c = 2 * t / 4  # cell width on the plane
    # cell centres: column i from the left (-x), row j from the top (+y); the upper-left one is lit
    i, j = np.meshgrid(np.arange(4), np.arange(4), indexing="ij")
    x = -t + (i.ravel() + 0.5) * c
    y = t - (j.ravel() + 0.5) * c
    p = np.column_stack([x, y, np.zeros(16)])
    E = irradiance(mesh, p, np.tile([0, 0, 1.0], (16, 1)), light)[0, :, 1]
    assert np.array_equal(E > 0, ((i + j).ravel() % 2) == 0)
    out = np.array([[t * 1.01, 0, 0], [0, -t * 1.01, 0], [-t * 1.2, t * 0.5, 0]])
    assert np.all(irradiance(mesh, out, np.tile([0, 0, 1.0], (3, 1)), light) == 0)
    # behind the projector: nothing (a plane above it, facing down)
    up = np.array([[0.0, 0.0, 150.0]])
    assert np.all(irradiance(mesh, up, np.array([[0, 0, -1.0]]), light) == 0)


def _write_png(path, rgb8):
    from PIL import Image

    Image.fromarray(np.asarray(rgb8, np.uint8), "RGB").save(path)


def _srgb_to_linear(c8):
    x = np.asarray(c8, float) / 255.0
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def test_projector_texture_orientation_png_and_exr(tmp_path):
    """A projector at y = -100 looking along +Y at a wall (y = 0, facing it), up = +Z: the slide's first
    row is the top (+z), its first column the left (-x, as seen from the projector: right = axis x up = +x)."""
    from disco_core.capture.exr import write_rgb

    v, f = trimesh.creation.box((200.0, 1.0, 200.0)).vertices, trimesh.creation.box((200.0, 1.0, 200.0)).faces
    wall = make_mesh(v + [0, 0.5, 0], f, "wall")  # front face at y = 0, normal -Y
    slide = np.zeros((2, 4, 3), np.uint8)
    slide[0, 0] = [255, 0, 0]      # upper left: red
    slide[0, 3] = [0, 255, 0]      # upper right: green
    slide[1, 0] = [0, 0, 255]      # lower left: blue
    slide[1, 3] = [255, 255, 255]  # lower right: white
    slide[:, 1:3] = [128, 64, 32]
    png = tmp_path / "slide.png"
    _write_png(png, slide)
    lin = _srgb_to_linear(slide)
    exr = tmp_path / "slide.exr"
    write_rgb(exr, lin.astype(np.float32), storage="float")
    d, fov = 100.0, 60.0
    t = d * np.tan(np.radians(fov / 2))  # half-width; aspect 2 -> half-height t / 2
    # texel centres (row r, col c) on the wall: x = -t + (c + 0.5) 2t / 4, z = t/2 - (r + 0.5) t / 2
    rr, cc = np.meshgrid(np.arange(2), np.arange(4), indexing="ij")
    x = -t + (cc.ravel() + 0.5) * 2 * t / 4
    z = t / 2 - (rr.ravel() + 0.5) * t / 2
    p = np.column_stack([x, np.zeros(8), z])
    n = np.tile([0.0, -1.0, 0.0], (8, 1))
    dist = np.linalg.norm(p - [0, -d, 0], axis=1)
    geo = (d / dist**3)[:, None]  # cos / d^2
    for tex in (png, exr):
        light = LightSpec("slide", "projector", np.array([50.0, 50.0, 50.0]), position=np.array([0.0, -d, 0.0]),
                          target=np.zeros(3), up=np.array([0, 0, 1.0]), fov_deg=fov, texture=str(tex))
        E = irradiance(wall, p, n, light)[0]
        np.testing.assert_allclose(E, 50.0 * geo * lin.reshape(8, 3), rtol=2e-6, atol=1e-12)
        assert "slide" in light._cache  # loaded once, kept on the spec
        # bilinear between the two left texels of the top row
        mid = np.array([[-t + 2 * t / 4, 0.0, t / 4]])
        Em = irradiance(wall, mid, n[:1], light)[0, 0]
        dm = np.linalg.norm(mid[0] - [0, -d, 0])
        np.testing.assert_allclose(Em, 50.0 * d / dm**3 * 0.5 * (lin[0, 0] + lin[0, 1]), rtol=2e-6)


def test_projector_light_files_and_errors(tmp_path):
    sub = tmp_path / "lights"
    sub.mkdir()
    _write_png(sub / "slide.png", np.full((4, 4, 3), 200, np.uint8))
    f = sub / "proj.toml"
    f.write_text('[[lights]]\nname = "slide"\ntype = "projector"\nposition = [0, -100, 20]\ntarget = [0, 0, 20]\n'
                 'fov_deg = 25\nintensity = [1, 2, 3]\ntexture = "slide.png"\n'
                 '[[lights]]\nname = "edge"\ntype = "projector"\nposition = [0, 0, 100]\ntarget = [0, 0, 0]\n'
                 'up = [0, 1, 0]\npattern = "edge"\nangle_deg = 30\noffset = 0.25\n')
    a, b = load_lights(f)
    assert a.type == "projector" and a.texture == str(sub / "slide.png") and a.fov_deg == 25
    np.testing.assert_allclose(a.up, [0, 0, 1])  # the default
    assert b.pattern == "edge" and b.pattern_params == {"angle_deg": 30.0, "offset": 0.25, "aspect": 1.0}
    bad = [('texture = "missing.png"', "missing.png"),
           ('pattern = "edge"\nup = [0, 1, 0]', "parallel"),
           ('pattern = "stripes"', "stripes"),
           ('pattern = "edge"\ntexture = "slide.png"', "exactly one"),
           ('', "exactly one")]
    for extra, what in bad:
        g = sub / "bad.toml"
        g.write_text(f'name = "p1"\ntype = "projector"\nposition = [0, -100, 20]\ntarget = [0, 0, 20]\n{extra}\n')
        with pytest.raises(DiscoError, match=what) as e:
            load_lights(g)
        assert "bad.toml" in str(e.value)
        if what == "missing.png":
            assert "p1" in str(e.value)
    # programmatic specs are checked too
    mesh = plane_mesh()
    p, n = plane_points(10)
    with pytest.raises(InputError, match="parallel"):
        irradiance(mesh, p, n, projector(up=np.array([0.0, 0.0, 1.0])))
    with pytest.raises(InputError, match="gone.png"):
        irradiance(mesh, p, n, projector(pattern=None, pattern_params={}, texture=str(tmp_path / "gone.png")))


def test_projector_shadows_and_inside_rejected():
    v1, f1 = sphere(4.0, (0, 0, 30.0))
    plane = plane_mesh()
    mesh = make_mesh(np.r_[plane.vertices, v1], np.r_[plane.faces, f1 + plane.n_vertices], "plane+ball")
    light = projector(pattern_params={"angle_deg": 0.0, "offset": -1.0, "aspect": 1.0})  # all of the slide lit
    p = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 0.0], [20.0, 0.0, 0.0], [0.0, -20.0, 0.0]])
    E = irradiance(mesh, p, np.tile([0, 0, 1.0], (4, 1)), light)[0, :, 0]
    assert np.all(E[:2] == 0) and np.all(E[2:] > 0)  # under the ball: shadowed
    v, f = sphere(10.0)
    ball = make_mesh(v, f, "sphere")
    with pytest.raises(InputError, match="inside the object"):
        irradiance(ball, ball.vertices, ball.vertex_normals, projector(position=np.array([1.0, 0, 0])))
