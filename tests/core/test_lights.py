"""Irradiance of point, spot and directional lights against closed forms; shadows; light files."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from disco_core.errors import DiscoError, InputError
from disco_core.geometry.mesh import make_mesh
from disco_core.render.lights import inside_mesh, irradiance, irradiance_and_cosine, load_lights, smoothstep
from disco_core.simulate.scene import LightSpec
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
